"""Merge pretrained params into a freshly initialised model (new head, new tokenizers, ...).

Every leaf of the new tree whose path and shape exist in the pretrained tree is copied; leaves
matching ``reinit`` patterns (fnmatch on "a/b/c" paths) keep their fresh init; leaves missing from
the pretrained tree are fresh; pretrained leaves the new model lacks are dropped. A shape mismatch
on a leaf the user did not list in ``reinit`` is an error naming the key: silently reinitialising
a backbone weight would look like a successful load.
"""

from __future__ import annotations

import dataclasses
import logging
from fnmatch import fnmatch
from typing import Any, Mapping, Sequence

import flax.traverse_util as tu

log = logging.getLogger(__name__)


class HeadSwapError(ValueError):
  """Pretrained and new params disagree where the user did not allow it."""


@dataclasses.dataclass
class MergeReport:
  copied: list[str]
  reinitialised: list[str]
  dropped: list[str]

  def summary(self) -> str:
    return (f"head swap: copied {len(self.copied)}, reinitialised {len(self.reinitialised)}, "
            f"dropped {len(self.dropped)}")


def _flat(tree: Mapping[str, Any]) -> dict[str, Any]:
  return {"/".join(k): v for k, v in tu.flatten_dict(dict(tree)).items()}


def _shape(x: Any) -> tuple:
  return tuple(getattr(x, "shape", ()))


def merge_params(fresh: Mapping[str, Any], pretrained: Mapping[str, Any],
                 reinit: Sequence[str] = (), quiet: bool = False
                 ) -> tuple[dict[str, Any], MergeReport]:
  """(merged params, report). ``reinit``: fnmatch patterns, e.g. ``"heads_action/*"``."""
  new, old = _flat(fresh), _flat(pretrained)
  copied, reinitialised, mismatched = [], [], []
  merged = {}
  for key, value in new.items():
    forced = any(fnmatch(key, p) for p in reinit)
    if key in old and not forced:
      if _shape(old[key]) != _shape(value):
        mismatched.append(f"{key}: pretrained {_shape(old[key])} vs new {_shape(value)}")
        continue
      merged[key] = old[key]
      copied.append(key)
    else:
      merged[key] = value
      reinitialised.append(key)
  if mismatched:
    raise HeadSwapError("shape mismatch between pretrained and new params (add a reinit pattern "
                        "if this is intended): " + "; ".join(mismatched))
  dropped = sorted(set(old) - set(new))
  report = MergeReport(copied, reinitialised, dropped)
  if quiet:
    return {}, report
  log.info(report.summary())
  for k in reinitialised:
    log.info("  reinitialised: %s %s", k, _shape(new[k]))
  for k in dropped:
    log.info("  dropped: %s %s", k, _shape(old[k]))
  out = tu.unflatten_dict({tuple(k.split("/")): v for k, v in merged.items()})
  return out, report


def swap_head(pretrained: Any, config: Mapping[str, Any],
              example_batch: Mapping[str, Any] | None = None,
              *, reinit: Sequence[str] = (), rng: Any = None, dataset_statistics: Any = None,
              **from_config_kwargs: Any) -> tuple[Any, MergeReport]:
  """Build ``OctoModel.from_config(config, ...)`` and load ``pretrained`` (model or dir) into it.

  ``example_batch`` defaults to the pretrained one; the text processor and dataset statistics
  carry over unless given.
  """
  from mjx_octo.octo.octo_model import OctoModel

  if not isinstance(pretrained, OctoModel):
    pretrained = OctoModel.load_pretrained(str(pretrained))
  batch = pretrained.example_batch if example_batch is None else example_batch
  from_config_kwargs.setdefault("text_processor", pretrained.text_processor)
  t5 = dict(pretrained.t5_configs)
  t5.update(from_config_kwargs.pop("t5_configs", None) or {})
  build = {k: from_config_kwargs[k] for k in ("dtype", "attention_impl", "remat", "hf_config_dirs")
           if k in from_config_kwargs}
  shapes = OctoModel.abstract_params(config, batch, t5_configs=t5, **build)
  merge_params(shapes, pretrained.params, reinit, quiet=True)  # fail before the costly init
  fresh = OctoModel.from_config(
      config, batch, rng=rng, t5_configs=t5,
      dataset_statistics=(pretrained.dataset_statistics if dataset_statistics is None
                          else dataset_statistics), **from_config_kwargs)
  params, report = merge_params(fresh.params, pretrained.params, reinit)
  return fresh.replace(params=params), report
