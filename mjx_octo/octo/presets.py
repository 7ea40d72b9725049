"""Model presets (``configs/octo_{tiny,small,base}.json``) and example batches that fit them.

A preset is a full config in the official layout (``model`` of ModuleSpecs, ``window_size``,
``text_processor``, ``dataset_kwargs.frame_transform_kwargs.resize_size``), so it can be written
as a checkpoint's config.json unchanged. ``make_example_batch`` builds the zero batch
``OctoModel.from_config`` needs for shape inference.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np

from mjx_octo.octo.spec import is_spec

DEFAULT_RESIZE = {"primary": (256, 256), "wrist": (128, 128)}


def load_config(name_or_path: str) -> dict[str, Any]:
  """A preset by name (``octo_small``) from ``configs/``, or a JSON file path."""
  from mjx_octo.config import find_preset

  path = find_preset(name_or_path)
  config = json.loads(Path(path).read_text())
  if "model" not in config:
    raise ValueError(f"{path}: not an Octo model preset (no 'model' key)")
  return {k: v for k, v in config.items() if not k.startswith("_")}


def resize_sizes(config: Mapping[str, Any]) -> dict[str, tuple[int, int]]:
  """{camera: (H, W)} the model's images have: ``resize_size``, else the 256/128 defaults."""
  sizes = (config.get("dataset_kwargs", {}).get("frame_transform_kwargs", {})
           .get("resize_size", {}))
  return {k: tuple(int(d) for d in v) for k, v in {**DEFAULT_RESIZE, **sizes}.items()}


def make_example_batch(config: Mapping[str, Any], batch_size: int = 1,
                       window_size: Optional[int] = None,
                       lowdim_dims: Optional[Mapping[str, int]] = None) -> dict[str, Any]:
  """Zeros shaped like an official batch for ``config`` (images uint8, masks True).

  Image keys come from the ImageTokenizers' literal ``obs_stack_keys`` (``image_<cam>``, sized by
  ``resize_size[<cam>]``); low-dim keys (e.g. ``proprio``) need ``lowdim_dims``.
  """
  model = config["model"]
  b = int(batch_size)
  w = int(window_size or config.get("window_size", 2))
  sizes = resize_sizes(config)
  obs: dict[str, Any] = {"pad_mask_dict": {}}
  task: dict[str, Any] = {"pad_mask_dict": {}}
  for name, spec in model["observation_tokenizers"].items():
    kwargs = spec["kwargs"] if is_spec(spec) else {}
    if spec["name"] == "ImageTokenizer":
      for key in kwargs.get("obs_stack_keys", ()):
        cam = key[len("image_"):] if key.startswith("image_") else key
        if cam not in sizes:
          raise ValueError(f"make_example_batch: no resize_size for camera {cam!r} "
                           f"(observation_tokenizers.{name})")
        h, wd = sizes[cam]
        obs[key] = np.zeros((b, w, h, wd, 3), np.uint8)
        obs["pad_mask_dict"][key] = np.ones((b, w), bool)
        if kwargs.get("task_stack_keys"):
          task[key] = np.zeros((b, h, wd, 3), np.uint8)
          task["pad_mask_dict"][key] = np.ones((b,), bool)
    elif spec["name"] == "LowdimObsTokenizer":
      for key in kwargs.get("obs_keys", ()):
        dims = dict(lowdim_dims or {})
        if key not in dims:
          raise ValueError(f"make_example_batch: pass lowdim_dims={{{key!r}: d}} for "
                           f"observation_tokenizers.{name}")
        obs[key] = np.zeros((b, w, dims[key]), np.float32)
        obs["pad_mask_dict"][key] = np.ones((b, w), bool)
  obs["timestep"] = np.zeros((b, w), np.int32)
  obs["timestep_pad_mask"] = np.ones((b, w), bool)
  for name, spec in model["task_tokenizers"].items():
    if spec["name"] == "LanguageTokenizer":
      tp = config.get("text_processor") or {}
      length = int(tp.get("kwargs", {}).get("tokenizer_kwargs", {}).get("max_length", 16))
      ids = np.zeros((b, length), np.int32)
      ids[:, 0] = 1
      task["language_instruction"] = {"input_ids": ids,
                                      "attention_mask": (ids > 0).astype(np.int32)}
      task["pad_mask_dict"]["language_instruction"] = np.ones((b,), bool)
  head = model["heads"].get("action", {}).get("kwargs", {})
  horizon, dim = int(head.get("action_horizon", 1)), int(head.get("action_dim", 7))
  return {"observation": obs, "task": task,
          "action": np.zeros((b, w, horizon, dim), np.float32),
          "action_pad_mask": np.ones((b, w, horizon, dim), bool)}
