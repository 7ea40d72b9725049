"""Block-wise attention over token groups: prefix (task) groups, then per-timestep groups.

Each group carries fnmatch patterns mapping other group names to a rule; the first matching
pattern wins, no match means NEVER. The (N, N) rule mask depends only on group names, sizes and
the window, so it is built once in numpy at trace time (vectorised over groups, not tokens) and
the per-example padding enters as a (B, N) key mask. Query rows are never masked.
"""

from __future__ import annotations

import enum
from fnmatch import fnmatch
from typing import Any, Mapping, Sequence

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mjx_octo.octo.components.base import TokenGroup
from mjx_octo.octo.components.transformer import Transformer


class AttentionRule(str, enum.Enum):
  NEVER = "never"
  CAUSAL = "other.timestep <= self.timestep"
  CURRENT = "other.timestep == self.timestep"
  STRICT_PAST = "other.timestep < self.timestep"
  ALL = "all"  # breaks causality; rejected when enforce_causal


@flax.struct.dataclass
class PrefixGroup(TokenGroup):
  """Tokens (B, n, d) placed before all timesteps; timestep -1."""

  name: str = flax.struct.field(pytree_node=False, default="")
  attention_rules: Mapping[str, AttentionRule] = flax.struct.field(pytree_node=False,
                                                                   default=None)


@flax.struct.dataclass
class TimestepGroup(TokenGroup):
  """Tokens (B, T, n, d) repeated at every timestep of the window."""

  name: str = flax.struct.field(pytree_node=False, default="")
  attention_rules: Mapping[str, AttentionRule] = flax.struct.field(pytree_node=False,
                                                                   default=None)


def find_match(rules: Mapping[str, Any], name: str, default: Any) -> Any:
  for pattern, value in rules.items():
    if fnmatch(name, pattern):
      return value
  return default


def as_rule(rule: Any) -> AttentionRule:
  """An AttentionRule from itself, its value ("other.timestep <= self.timestep") or its name."""
  if isinstance(rule, str) and rule in AttentionRule.__members__:
    return AttentionRule[rule]
  return AttentionRule(rule)


def _attends(rule: Any, t_self: int, t_other: int) -> bool:
  rule = as_rule(rule)
  if rule == AttentionRule.CAUSAL:
    return t_other <= t_self
  if rule == AttentionRule.CURRENT:
    return t_other == t_self
  if rule == AttentionRule.STRICT_PAST:
    return t_other < t_self
  if rule == AttentionRule.ALL:
    return True
  return False


def rule_mask(prefix: Sequence[tuple[str, int, Mapping[str, Any]]],
              timestep: Sequence[tuple[str, int, Mapping[str, Any]]],
              horizon: int, use_correct_attention: bool = True) -> np.ndarray:
  """(N, N) bool, True where query i may attend key j, from (name, n_tokens, rules) per group.

  ``use_correct_attention=False`` reproduces the December-2023 models, whose token-to-group lookup
  used ``searchsorted(side="left")`` and so gave each group's first token to the group before it.
  """
  side = "right" if use_correct_attention else "left"
  metas = [(name, -1, rules) for name, _, rules in prefix]
  metas += [(name, t, rules) for t in range(horizon) for name, _, rules in timestep]
  n_prefix = [n for _, n, _ in prefix]
  n_step = [n for _, n, _ in timestep]
  p_total, s_total = sum(n_prefix), sum(n_step)

  idx = np.arange(p_total + s_total * horizon)
  meta_of = np.empty_like(idx)
  in_prefix = idx < p_total
  meta_of[in_prefix] = np.searchsorted(np.cumsum(n_prefix), idx[in_prefix], side=side)
  rest = idx[~in_prefix] - p_total
  t, within = np.divmod(rest, max(s_total, 1))
  meta_of[~in_prefix] = len(prefix) + t * len(timestep) + np.searchsorted(
      np.cumsum(n_step), within, side=side)

  table = np.array([[_attends(find_match(ri, nj, AttentionRule.NEVER), ti, tj)
                     for (nj, tj, _) in metas] for (_, ti, ri) in metas], dtype=bool)
  return table[meta_of[:, None], meta_of[None, :]]


def groups_layout(prefix_groups: Sequence[PrefixGroup],
                  timestep_groups: Sequence[TimestepGroup]) -> tuple[list, list]:
  pre = [(g.name, g.tokens.shape[1], dict(g.attention_rules)) for g in prefix_groups]
  ts = [(g.name, g.tokens.shape[2], dict(g.attention_rules)) for g in timestep_groups]
  return pre, ts


def key_mask(prefix_groups: Sequence[PrefixGroup],
             timestep_groups: Sequence[TimestepGroup]) -> jax.Array:
  """(B, N) validity of every token as a key: prefix masks, then timestep masks time-major."""
  b, t = timestep_groups[0].tokens.shape[:2]
  parts = [g.mask.astype(bool) for g in prefix_groups]
  ts = jnp.concatenate([g.mask.astype(bool) for g in timestep_groups], axis=2)
  parts.append(ts.reshape(b, -1))
  return jnp.concatenate(parts, axis=1)


def attention_mask(prefix_groups: Sequence[PrefixGroup], timestep_groups: Sequence[TimestepGroup],
                   use_correct_attention: bool = True) -> jax.Array:
  """The full (B, 1, N, N) mask (rule AND key validity), for inspection and tests."""
  pre, ts = groups_layout(prefix_groups, timestep_groups)
  rules = rule_mask(pre, ts, timestep_groups[0].tokens.shape[1], use_correct_attention)
  keys = key_mask(prefix_groups, timestep_groups)
  return jnp.logical_and(jnp.asarray(rules)[None, None], keys[:, None, None, :])


def verify_causality(prefix_groups: Sequence[PrefixGroup],
                     timestep_groups: Sequence[TimestepGroup]) -> None:
  """A prefix must never see timestep groups, and no rule may be ALL."""
  groups = list(prefix_groups) + list(timestep_groups)
  for g in prefix_groups:
    for o in timestep_groups:
      rule = as_rule(find_match(g.attention_rules, o.name, AttentionRule.NEVER))
      if rule not in (AttentionRule.NEVER, AttentionRule.STRICT_PAST, AttentionRule.CAUSAL):
        raise ValueError(f"causality broken: prefix group {g.name} attends to timestep group "
                         f"{o.name} with {rule.name}")
  for g in groups:
    for o in groups:
      if as_rule(find_match(g.attention_rules, o.name, AttentionRule.NEVER)) == AttentionRule.ALL:
        raise ValueError(f"causality broken: {g.name} attends to {o.name} with ALL")


class BlockTransformer(nn.Module):
  """Assemble groups into one sequence, run the transformer, split the outputs back into groups."""

  transformer_kwargs: Mapping[str, Any]
  enforce_causal: bool = True
  use_correct_attention: bool = False
  dtype: Any = jnp.float32
  attention_impl: str = "einsum"
  remat: bool = False

  @nn.compact
  def __call__(self, prefix_groups: Sequence[PrefixGroup], timestep_groups: Sequence[TimestepGroup],
               train: bool) -> tuple[list[PrefixGroup], list[TimestepGroup]]:
    if not timestep_groups:
      raise ValueError("BlockTransformer: need at least one timestep group")
    b, horizon = timestep_groups[0].tokens.shape[:2]
    for g in timestep_groups:
      if g.tokens.shape[:2] != (b, horizon):
        raise ValueError(f"group {g.name}: tokens {g.tokens.shape} do not match "
                         f"(B, T)=({b},{horizon})")
    if self.enforce_causal:
      verify_causality(prefix_groups, timestep_groups)

    pre, ts = groups_layout(prefix_groups, timestep_groups)
    rules = rule_mask(pre, ts, horizon, self.use_correct_attention)
    keys = key_mask(prefix_groups, timestep_groups)
    tokens = self.assemble(prefix_groups, timestep_groups)
    self.sow("intermediates", "input_tokens", tokens)
    self.sow("intermediates", "attention_mask",
             jnp.logical_and(jnp.asarray(rules)[None, None], keys[:, None, None, :]))

    kwargs = dict(self.transformer_kwargs)
    out = Transformer(**kwargs, dtype=self.dtype, attention_impl=self.attention_impl,
                      remat=self.remat)(tokens, rules, keys, train=train)
    return self.split(out, prefix_groups, timestep_groups)

  @staticmethod
  def assemble(prefix_groups: Sequence[PrefixGroup],
               timestep_groups: Sequence[TimestepGroup]) -> jax.Array:
    b, t = timestep_groups[0].tokens.shape[:2]
    ts = jnp.concatenate([g.tokens for g in timestep_groups], axis=2)
    ts = ts.reshape(b, t * ts.shape[2], ts.shape[3])
    if not prefix_groups:
      return ts
    pre = jnp.concatenate([g.tokens.astype(ts.dtype) for g in prefix_groups], axis=1)
    return jnp.concatenate([pre, ts], axis=1)

  @staticmethod
  def split(out: jax.Array, prefix_groups: Sequence[PrefixGroup],
            timestep_groups: Sequence[TimestepGroup]) -> tuple[list, list]:
    b, t = timestep_groups[0].tokens.shape[:2]
    n_pre = [g.tokens.shape[1] for g in prefix_groups]
    pre_out, ts_out = out[:, :sum(n_pre)], out[:, sum(n_pre):]
    prefix, start = [], 0
    for g, n in zip(prefix_groups, n_pre):
      prefix.append(g.replace(tokens=pre_out[:, start:start + n]))
      start += n
    ts_out = ts_out.reshape(b, t, -1, out.shape[-1])
    steps, start = [], 0
    for g in timestep_groups:
      n = g.tokens.shape[2]
      steps.append(g.replace(tokens=ts_out[:, :, start:start + n]))
      start += n
    return prefix, steps
