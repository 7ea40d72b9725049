"""AdamW, its learning-rate schedules, and the frozen-parameter split.

Two recipes, as config presets:
* the seed's (``ft_default``): linear warmup 0 -> 3e-4 over 100 steps, then constant;
  ``optax.adamw`` defaults otherwise (weight decay 1e-4 on every leaf, no clipping);
* Octo's (``ft_octo_recipe``): warmup then cosine decay to 0, weight decay 0.01 on
  ``kernel`` leaves only, global-norm clip 1.0.
Params matched by ``frozen_keys`` (T5) get ``set_to_zero`` through
``optax.multi_transform``: zero updates, no Adam moments, no weight decay.
"""

from __future__ import annotations

import fnmatch
from typing import Any

import jax
import optax

from mjx_octo.finetune.config import OptimConfig

TRAINABLE, FROZEN = "trainable", "frozen"


def path_str(path: tuple) -> str:
  """'octo_transformer/BlockTransformer_0/...' for a jax key path."""
  parts = []
  for k in path:
    for attr in ("key", "name", "idx"):
      if hasattr(k, attr):
        parts.append(str(getattr(k, attr)))
        break
    else:
      parts.append(str(k))
  return "/".join(parts)


def make_schedule(cfg: OptimConfig, num_steps: int) -> optax.Schedule:
  if cfg.schedule == "constant":
    if cfg.warmup_steps <= 0:
      return optax.constant_schedule(cfg.lr)
    return optax.join_schedules(
        [optax.linear_schedule(cfg.init_lr, cfg.lr, cfg.warmup_steps),
         optax.constant_schedule(cfg.lr)], [cfg.warmup_steps])
  if cfg.schedule == "cosine":
    decay = cfg.decay_steps or num_steps
    if decay <= cfg.warmup_steps:
      raise ValueError(f"optim: cosine decay_steps ({decay}) must exceed warmup_steps "
                       f"({cfg.warmup_steps}); set --optim.decay-steps or --num-steps")
    return optax.warmup_cosine_decay_schedule(cfg.init_lr, cfg.lr, cfg.warmup_steps, decay,
                                              cfg.end_lr)
  raise ValueError(f"optim: unknown schedule {cfg.schedule!r} (constant, cosine)")


def param_labels(params: Any, frozen_keys: tuple[str, ...]) -> Any:
  """TRAINABLE / FROZEN per leaf, by fnmatch of the '/'-joined path."""
  def label(path, _):
    p = path_str(path)
    return FROZEN if any(fnmatch.fnmatchcase(p, pat) for pat in frozen_keys) else TRAINABLE
  return jax.tree_util.tree_map_with_path(label, params)


def weight_decay_mask(on: str):
  if on == "all":
    return None
  if on == "kernels":
    return lambda params: jax.tree_util.tree_map_with_path(
        lambda path, _: path_str(path).rsplit("/", 1)[-1] == "kernel", params)
  raise ValueError(f"optim: weight_decay_on must be 'all' or 'kernels' (got {on!r})")


def make_optimizer(cfg: OptimConfig, num_steps: int,
                   frozen_keys: tuple[str, ...] | None = None
                   ) -> tuple[optax.GradientTransformation, optax.Schedule]:
  """The optimiser and its schedule (the schedule is also logged as ``lr``)."""
  schedule = make_schedule(cfg, num_steps)
  inner = optax.adamw(schedule, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps,
                      weight_decay=cfg.weight_decay, mask=weight_decay_mask(cfg.weight_decay_on))
  if cfg.clip_grad_norm > 0:
    inner = optax.chain(optax.clip_by_global_norm(cfg.clip_grad_norm), inner)
  keys = cfg.frozen_keys if frozen_keys is None else frozen_keys
  tx = optax.multi_transform({TRAINABLE: inner, FROZEN: optax.set_to_zero()},
                             lambda params: param_labels(params, keys))
  return tx, schedule


def count_params(params: Any, frozen_keys: tuple[str, ...]) -> dict[str, int]:
  labels = param_labels(params, frozen_keys)
  sizes = jax.tree.map(lambda x: int(x.size), params)
  out = {TRAINABLE: 0, FROZEN: 0}
  for lab, n in zip(jax.tree.leaves(labels), jax.tree.leaves(sizes)):
    out[lab] += n
  return out


def split_frozen(params: Any, frozen_keys: tuple[str, ...]) -> tuple[dict, dict]:
  """(trainable, frozen) nested dicts; ``merge_frozen`` puts them back together."""
  import flax.traverse_util as tu

  flat = tu.flatten_dict(dict(params), sep="/")
  frozen = {k: v for k, v in flat.items() if any(fnmatch.fnmatchcase(k, p) for p in frozen_keys)}
  trainable = {k: v for k, v in flat.items() if k not in frozen}
  return tu.unflatten_dict(trainable, sep="/"), tu.unflatten_dict(frozen, sep="/")


def merge_frozen(trainable: Any, frozen: Any) -> dict:
  import flax.traverse_util as tu

  flat = {**tu.flatten_dict(dict(trainable), sep="/"), **tu.flatten_dict(dict(frozen), sep="/")}
  return tu.unflatten_dict(flat, sep="/")
