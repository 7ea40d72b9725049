"""Octo in Flax, parameter-compatible with the official octo-small/base-1.5 checkpoints.

``from mjx_octo.octo import OctoModel``; see docs/OCTO.md.
"""

from mjx_octo.octo.head_swap import MergeReport, merge_params, swap_head
from mjx_octo.octo.octo_model import NormalizationType, OctoModel, param_count
from mjx_octo.octo.octo_module import OctoModule, OctoTransformer
from mjx_octo.octo.presets import load_config, make_example_batch

__all__ = ["OctoModel", "OctoModule", "OctoTransformer", "NormalizationType", "param_count",
           "merge_params", "swap_head", "MergeReport", "load_config", "make_example_batch"]
