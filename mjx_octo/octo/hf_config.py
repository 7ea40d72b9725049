"""Resolve a LanguageTokenizer ``encoder`` string (an HF model name) to a T5 config, offline.

The official code calls ``AutoConfig.from_pretrained(encoder)``. We look, in order, at: the string
as a directory or JSON file; ``<dir>/<encoder>/config.json`` for each dir in the explicit list and
in ``$MJX_OCTO_HF_CONFIGS`` (os.pathsep-separated), then in the package's own ``hf_configs/``
(shipped small configs such as ``t5-tiny``, used by ``configs/octo_cpu.json``); the built-in
``t5-base`` values; and, when loading a checkpoint, the shapes of the stored T5 params
(``t5_config_from_params``).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

ENV_DIRS = "MJX_OCTO_HF_CONFIGS"
KNOWN_T5_BASE = ("t5-base", "google-t5/t5-base")
# HF configs shipped as package data (pyproject.toml), found by name after the user's dirs.
PACKAGE_DIR = Path(__file__).resolve().parent / "hf_configs"


def _t5_module() -> Any:
  try:
    from mjx_octo.octo.components import t5
  except ImportError as e:  # the colleague-owned file is missing or broken
    raise ImportError("mjx_octo/octo/components/t5.py (T5Encoder, T5Config) is needed for a "
                      f"LanguageTokenizer with an encoder: {e}") from e
  return t5


def search_dirs(extra: Optional[Sequence[str | os.PathLike]] = None) -> list[Path]:
  """Explicit dirs, then ``$MJX_OCTO_HF_CONFIGS``, then the package's shipped configs."""
  dirs = [Path(d) for d in (extra or [])]
  dirs += [Path(d) for d in os.environ.get(ENV_DIRS, "").split(os.pathsep) if d]
  dirs.append(PACKAGE_DIR)
  return dirs


def find_config_json(encoder: str, dirs: Optional[Sequence[str | os.PathLike]] = None
                     ) -> Optional[Path]:
  p = Path(encoder)
  if p.is_file() and p.suffix == ".json":
    return p
  if (p / "config.json").is_file():
    return p / "config.json"
  for d in search_dirs(dirs):
    if (d / encoder / "config.json").is_file():
      return d / encoder / "config.json"
  return None


def t5_config_from_dict(d: Mapping[str, Any]) -> Any:
  """Build a ``T5Config`` from HF config keys, through its ``from_json`` contract."""
  t5 = _t5_module()
  if hasattr(t5.T5Config, "from_dict"):
    return t5.T5Config.from_dict(dict(d))
  with tempfile.TemporaryDirectory() as tmp:
    path = Path(tmp) / "config.json"
    path.write_text(json.dumps(dict(d)))
    return t5.T5Config.from_json(str(path))


def t5_config_from_params(hf_params: Mapping[str, Any]) -> Any:
  """Infer a T5 encoder config from a stored ``hf_model`` param subtree (HF Flax naming).

  Only the relative-attention max distance and the norm epsilon are not in the shapes; they take
  the T5 defaults (128, 1e-6).
  """
  try:
    vocab, d_model = np.shape(hf_params["shared"]["embedding"])
    blocks = hf_params["encoder"]["block"]
    attn0 = blocks["0"]["layer"]["0"]["SelfAttention"]
    buckets, heads = np.shape(attn0["relative_attention_bias"]["embedding"])
    inner = np.shape(attn0["q"]["kernel"])[1]
    d_ff = np.shape(blocks["0"]["layer"]["1"]["DenseReluDense"]["wi"]["kernel"])[1]
  except (KeyError, TypeError, ValueError) as e:
    raise ValueError(f"hf_model params do not look like an HF Flax T5 encoder (missing {e})") from e
  return t5_config_from_dict({
      "model_type": "t5", "vocab_size": int(vocab), "d_model": int(d_model),
      "d_kv": int(inner // heads), "d_ff": int(d_ff), "num_layers": len(blocks),
      "num_heads": int(heads), "relative_attention_num_buckets": int(buckets),
      "relative_attention_max_distance": 128, "layer_norm_epsilon": 1e-6,
      "feed_forward_proj": "relu", "dropout_rate": 0.0, "pad_token_id": 0, "eos_token_id": 1})


def resolve_t5_config(encoder: str, dirs: Optional[Sequence[str | os.PathLike]] = None,
                      hf_params: Optional[Mapping[str, Any]] = None) -> Any:
  if "t5" not in encoder.lower() and find_config_json(encoder, dirs) is None and hf_params is None:
    raise ValueError(f"LanguageTokenizer.encoder={encoder!r}: only T5 encoders are supported")
  path = find_config_json(encoder, dirs)
  if path is not None:
    cfg = json.loads(path.read_text())
    if cfg.get("model_type", "t5") != "t5":
      raise ValueError(f"{path}: model_type {cfg.get('model_type')!r} is not t5")
    return _t5_module().T5Config.from_json(str(path))
  if hf_params is not None:
    return t5_config_from_params(hf_params)
  if encoder in KNOWN_T5_BASE:
    return _t5_module().T5Config.t5_base()
  raise FileNotFoundError(
      f"LanguageTokenizer.encoder={encoder!r}: no HF config found. Put {encoder}/config.json in a "
      f"directory listed in ${ENV_DIRS} (searched: {[str(d) for d in search_dirs(dirs)]}), or load "
      "from a checkpoint whose params include the T5 weights.")


def make_t5_encoder(encoder: str, t5_config: Any = None) -> Any:
  """The ``hf_model`` submodule of a LanguageTokenizer."""
  t5 = _t5_module()
  cfg = t5_config if t5_config is not None else resolve_t5_config(encoder)
  return t5.T5Encoder(cfg)
