"""What Octo's block-wise attention mask costs cuDNN flash attention at the b256 step's shapes.

On both cards (docs/BENCHMARKS.md) cuDNN attention is ~28% of the octo-base b256 train step, at
~200 TFLOP/s counted densely. The model hands it the whole mask as a (B, 1, N, N) boolean, which
JAX turns into an additive bf16 bias (``jax.nn.dot_product_attention``), so every tile is computed,
the masked ones included, and the bias is read in both passes. About a quarter of Octo's (N, N)
rule mask is False, by blocks: the task prefix sees only itself, the first timestep's
observations see the prefix and themselves, and no one attends the readouts. This times one
attention layer's forward and backward, several ways, on the same q, k, v:

  full_mask      the model's way: the rule mask AND a per-example key mask, (B, 1, N, N);
  rule_b1        the rule mask alone as a (1, 1, N, N) mask, not broadcast over the batch;
  no_mask        no mask at all (a ceiling, not Octo's attention);
  blocks_bias    the sequence with the readouts moved last (octo_layout), split into query
                 blocks whose keys are a prefix of the sequence; each big block is its own call on
                 only its keys, with the key mask as its bias; small blocks (the task prefix, the
                 readouts) as masked einsums. The same attention as full_mask;
  blocks_padding the same blocks with no bias: each call's key count as ``key_value_seq_lengths``
                 on the whole k and v (cuDNN's padding mask, so no copies of k and v). Equal to
                 full_mask only where no key is padded, so it is the split's ceiling;
  mask_features  the rule mask and the key mask as a few extra query/key features of 0, 1 and
                 -LARGE (bench/mask_features.py), the heads padded to a multiple of 8, and
                 cuDNN's unmasked kernel. The same attention as full_mask;
  no_mask_padded no mask at mask_features' padded head width (its ceiling).

On an H200 (2026-12-25, docs/BENCHMARKS.md) full_mask took 8.62 ms, no_mask 5.55, rule_b1 8.00,
blocks_bias 11.73 and blocks_padding 8.99: the mask costs cuDNN about a third of the layer, but
splitting it costs more (the slices of q, k and v, their gradients' pads and adds, the extra
calls), and the model's step with the split (``attention_impl="cudnn_blocks"`` at commit f436f28,
since taken out) ran 331.6 ms against 288.9. So the split lives here only. A second H200 run
(2026-12-25) timed the features too: mask_features 10.29 ms against full_mask's 8.31 and
no_mask's 5.39, because padding the heads from 64 to 72 alone costs more than the mask
(no_mask_padded 8.61 ms), and the model's step with them (``attention_impl="cudnn_features"``
at commit 840ccb6, since taken out) ran 315.8 ms against 294.0. So they live here only too.

Each row has the step time (variants in turns over --rounds), its rate counted as dense attention
(4 * B * H * N^2 * hd per pass, three passes) and its largest difference from full_mask's output
and gradients (blocks_padding against full_mask with no padded key).

  python bench/bench_attn_mask.py                  # octo-base b256: B 256, N 690, 12 heads of 64
  python bench/bench_attn_mask.py --batch 2 --heads 2 --head-dim 8 --impl xla --steps 2 \\
      --task-tokens 4 --image-tokens 6,2           # a CPU smoke run
"""

from __future__ import annotations

import dataclasses
import sys
from functools import partial
from pathlib import Path
from typing import Optional, Sequence

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mjx_octo  # noqa: E402,F401  (installs the JAX compat shim)
from bench_norm_grads import DTYPES, check_dtype_and_timing, comma_choices, time_in_turns  # noqa: E402
from mjx_octo.config import cli, write_json  # noqa: E402
from mjx_octo.octo.components.block_transformer import rule_mask  # noqa: E402
from mjx_octo.octo.components.transformer import attention_weights  # noqa: E402
from mjx_octo.octo.octo_module import OBS_RULES, TASK_RULES  # noqa: E402
from mask_features import feature_attention, mask_features, padded_head_dim  # noqa: E402

VARIANTS = ("full_mask", "rule_b1", "no_mask", "blocks_bias", "blocks_padding", "mask_features",
            "no_mask_padded")

# query rows [start, stop), then keys [0, L) for a call, or None and the rows' rule mask (nested
# tuples, so that the blocks stay hashable and static under jit) for a masked einsum
Block = tuple[int, int, Optional[int], Optional[tuple]]

MIN_BLOCK_ROWS = 32


def query_blocks(rules: np.ndarray, min_rows: int = MIN_BLOCK_ROWS) -> tuple[Block, ...]:
  """Runs of query rows with equal mask rows; a run of at least ``min_rows`` rows whose row is a
  key prefix [0, L) gets L, any other run None and its rows of ``rules``."""
  rules = np.asarray(rules, bool)
  n = rules.shape[0]
  change = np.flatnonzero(np.any(rules[1:] != rules[:-1], axis=1)) + 1
  starts = [0, *change.tolist()]
  stops = [*change.tolist(), n]
  blocks = []
  for start, stop in zip(starts, stops):
    row = rules[start]
    count = int(row.sum())
    is_prefix = count > 0 and bool(row[:count].all())
    if is_prefix and stop - start >= min_rows:
      blocks.append((start, stop, count, None))
    else:
      blocks.append((start, stop, None, tuple(map(tuple, rules[start:stop].tolist()))))
  return tuple(blocks)


def masked_einsum_attention(q: jax.Array, k: jax.Array, v: jax.Array,
                            mask: Optional[jax.Array]) -> jax.Array:
  """(B, T, H, hd) attention as the model's einsum path computes it."""
  return jnp.einsum("...hqk,...khd->...qhd", attention_weights(q, k, mask).astype(v.dtype), v)


def block_attention(q: jax.Array, k: jax.Array, v: jax.Array, key_mask: Optional[jax.Array],
                    blocks: Sequence[Block], implementation: str) -> jax.Array:
  """Self-attention under the rule mask that ``blocks`` came from AND ``key_mask`` (B, N).

  ``implementation`` is jax.nn.dot_product_attention's for the prefix blocks. cuDNN takes a
  bias in training only at even lengths, so an odd block falls back to XLA's attention.
  """
  b, n = q.shape[:2]
  if not blocks or blocks[0][0] != 0 or blocks[-1][1] != n:
    raise ValueError(f"block attention: blocks {[blk[:3] for blk in blocks]} do not cover "
                     f"{n} tokens")
  keys = jnp.ones((b, n), bool) if key_mask is None else jnp.asarray(key_mask, bool)
  outs = []
  for start, stop, length, rows in blocks:
    qb = q[:, start:stop]
    if length is None:
      rule_rows = jnp.asarray(np.asarray(rows, bool))
      mask = jnp.logical_and(rule_rows[None, None], keys[:, None, None, :])
      outs.append(masked_einsum_attention(qb, k, v, mask))
      continue
    impl = implementation
    if impl == "cudnn" and ((stop - start) % 2 or length % 2):
      impl = "xla"
    mask = jnp.broadcast_to(keys[:, None, None, :length], (b, 1, stop - start, length))
    outs.append(jax.nn.dot_product_attention(qb, k[:, :length], v[:, :length], mask=mask,
                                             implementation=impl))
  return outs[0] if len(outs) == 1 else jnp.concatenate(outs, axis=1)


@dataclasses.dataclass
class BenchAttnMaskConfig:
  """One attention layer, forward and backward, under Octo's mask several ways."""
  batch: int = 256
  heads: int = 12
  head_dim: int = 64
  task_tokens: int = 16  # the language prefix, repeated at every step (repeat_task_tokens)
  image_tokens: str = "256,64"  # per camera and step: primary 256x256 and wrist 128x128
  readouts: int = 1
  window: int = 2
  padded_fraction: float = 0.33  # examples whose first step is padding (episodes of ~3 frames)
  min_block_rows: int = 32  # query blocks smaller than this go to a masked einsum
  impl: str = "cudnn"  # or "xla" (the CPU smoke run)
  dtype: str = "bf16"
  variants: str = ",".join(VARIANTS)
  steps: int = 10
  rounds: int = 2
  seed: int = 0
  out: Optional[str] = None


def camera_tokens(cfg: BenchAttnMaskConfig) -> list[int]:
  return [int(n) for n in cfg.image_tokens.split(",") if n]


def octo_layout(cfg: BenchAttnMaskConfig) -> tuple[np.ndarray, np.ndarray, list[str]]:
  """Octo's (N, N) rule mask, each token's group, with the readouts moved to the end.

  The groups and rules are the model's own (octo_module's TASK_RULES/OBS_RULES and its readout
  rule), in its order: the task prefix, then per step the cameras, the repeated task, the readouts.
  """
  cams = camera_tokens(cfg)
  names = [f"obs_cam{i}" for i in range(len(cams))]
  prefix = [("task_language", cfg.task_tokens, TASK_RULES)]
  steps = [(n, c, OBS_RULES) for n, c in zip(names, cams)]
  steps.append(("obs_task_language", cfg.task_tokens, OBS_RULES))
  steps.append(("readout_action", cfg.readouts, {**OBS_RULES, "readout_action": "CAUSAL"}))
  rules = rule_mask(prefix, steps, cfg.window, use_correct_attention=True)
  group = [g for g, n, _ in prefix for _ in range(n)]
  group += [g for _ in range(cfg.window) for g, n, _ in steps for _ in range(n)]
  order = np.argsort([g.startswith("readout_") for g in group], kind="stable")
  return rules[np.ix_(order, order)], order, [group[i] for i in order]


def key_mask(cfg: BenchAttnMaskConfig, order: np.ndarray) -> np.ndarray:
  """(B, N): the first step's camera tokens padded out for ``padded_fraction`` of the examples,
  as timestep_pad_mask does at an episode's start (the repeated task tokens stay valid)."""
  cams = camera_tokens(cfg)
  per_step = sum(cams) + cfg.task_tokens + cfg.readouts
  n = cfg.task_tokens + cfg.window * per_step
  valid = np.ones((cfg.batch, n), bool)
  padded = np.random.default_rng(cfg.seed).random(cfg.batch) < cfg.padded_fraction
  valid[padded, cfg.task_tokens:cfg.task_tokens + sum(cams)] = False
  return valid[:, order]


def attention(variant: str, q, k, v, rules: np.ndarray, keys: jax.Array, impl: str,
              blocks: list) -> jax.Array:
  full = jnp.logical_and(jnp.asarray(rules)[None, None], keys[:, None, None, :])
  if variant == "full_mask":
    mask = jnp.broadcast_to(full, (q.shape[0], 1, q.shape[1], k.shape[1]))
    return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=impl)
  if variant == "rule_b1":
    return jax.nn.dot_product_attention(q, k, v, mask=jnp.asarray(rules)[None, None],
                                        implementation=impl)
  if variant == "no_mask":
    return jax.nn.dot_product_attention(q, k, v, implementation=impl)
  if variant in ("mask_features", "no_mask_padded"):
    feats = mask_features(rules, keys, q.shape[0])
    if variant == "mask_features":
      return feature_attention(q, k, v, feats, impl)
    hd = q.shape[-1]
    pad = padded_head_dim(hd, feats.query.shape[-1]) - hd
    wide = [jnp.pad(x, ((0, 0), (0, 0), (0, 0), (0, pad))) for x in (q, k, v)]
    return jax.nn.dot_product_attention(*wide, scale=1.0 / np.sqrt(hd),
                                        implementation=impl)[..., :hd]
  if variant == "blocks_bias":
    return block_attention(q, k, v, keys, blocks, impl)
  outs = []
  for start, stop, length, _ in blocks:
    qb = q[:, start:stop]
    if length is None:
      outs.append(masked_einsum_attention(qb, k, v, full[:, :, start:stop]))
    elif variant == "blocks_padding":
      lengths = jnp.full((q.shape[0],), length, jnp.int32)
      outs.append(jax.nn.dot_product_attention(qb, k, v, key_value_seq_lengths=lengths,
                                               implementation=impl))
    else:
      raise ValueError(f"--variants: {variant!r} is not one of {VARIANTS}")
  return jnp.concatenate(outs, axis=1)


def loss_fn(variant, qkv, probe, rules, keys, impl, blocks):
  q, k, v = qkv
  out = attention(variant, q, k, v, rules, keys, impl, blocks)
  return jnp.sum(out.astype(jnp.float32) * probe), out


def run(cfg: BenchAttnMaskConfig) -> dict:
  variants = comma_choices("--variants", cfg.variants, VARIANTS)
  check_dtype_and_timing(cfg.dtype, cfg.steps, cfg.rounds)
  if cfg.impl not in ("cudnn", "xla"):
    raise SystemExit(f"--impl: {cfg.impl!r} is not one of ('cudnn', 'xla')")
  dtype = DTYPES[cfg.dtype]
  rules, order, groups = octo_layout(cfg)
  n = rules.shape[0]
  blocks = query_blocks(rules, cfg.min_block_rows)
  keys_padded = jnp.asarray(key_mask(cfg, order))
  keys_none = jnp.ones_like(keys_padded)
  kq, kk, kv, kp = jax.random.split(jax.random.PRNGKey(cfg.seed), 4)
  shape = (cfg.batch, n, cfg.heads, cfg.head_dim)
  qkv = tuple(jax.random.normal(key, shape).astype(dtype) for key in (kq, kk, kv))
  probe = jax.random.normal(kp, shape)

  def program(variant: str, keys: jax.Array):
    fn = jax.value_and_grad(partial(loss_fn, variant, rules=rules, impl=cfg.impl, blocks=blocks),
                            has_aux=True)
    return jax.jit(lambda qkv, probe, keys: fn(qkv, probe, keys=keys)).lower(
        qkv, probe, keys).compile()

  def outputs(prog, keys):
    (_, out), grads = prog(qkv, probe, keys)
    return [np.asarray(x, np.float32) for x in (out, *grads)]

  def max_rel(a, b):
    return max(float(np.max(np.abs(x - y)) / (np.max(np.abs(y)) + 1e-12)) for x, y in zip(a, b))

  reference = {"padded": outputs(program("full_mask", keys_padded), keys_padded),
               "none": outputs(program("full_mask", keys_none), keys_none)}
  rows, progs = {}, {}
  for variant in variants:
    keys = keys_none if variant == "blocks_padding" else keys_padded
    progs[variant] = (program(variant, keys), keys)
    ref = reference["none" if variant == "blocks_padding" else "padded"]
    diff = max_rel(outputs(*progs[variant]), ref)
    rows[variant] = {"variant": variant, "max_rel_diff_vs_full_mask": diff,
                     "exact_attention": variant in ("full_mask", "blocks_bias", "blocks_padding",
                                                    "mask_features")}
  timings = time_in_turns({v: partial(p, qkv, probe, k) for v, (p, k) in progs.items()},
                          cfg.steps, cfg.rounds)
  dense_flops = 3 * 4.0 * cfg.batch * cfg.heads * n * n * cfg.head_dim  # at the unpadded width
  for r in rows.values():
    r.update(timings[r["variant"]])
    r["dense_tflops_per_s"] = dense_flops / (r["ms_per_step"] * 1e-3) / 1e12
    print(f"[bench_attn_mask] {r['variant']}: {r['ms_per_step']:.3f} ms/step (by round "
          f"{', '.join(f'{t:.3f}' for t in r['ms_per_round'])}), "
          f"{r['dense_tflops_per_s']:.0f} dense TFLOP/s, "
          f"vs full_mask {r['max_rel_diff_vs_full_mask']:.1e}", flush=True)
  dev = jax.devices()[0]
  allowed = float(rules.mean())
  features = mask_features(rules, keys_padded[:1], 1).query.shape[-1]  # with the key mask's
  result = {"mask_features": features,
            "padded_head_dim": padded_head_dim(cfg.head_dim, features),
            "config": dataclasses.asdict(cfg), "device": dev.device_kind,
            "platform": dev.platform, "jax_version": jax.__version__, "tokens": n,
            "rule_mask_true_fraction": allowed,
            "blocks": [{"rows": [a, b], "keys": length, "group": groups[a]}
                       for a, b, length, _ in blocks],
            "rows": list(rows.values())}
  base = rows.get("full_mask", {}).get("ms_per_step")
  print(f"\nattention fwd+bwd, B {cfg.batch}, N {n}, {cfg.heads} heads of {cfg.head_dim}, "
        f"{cfg.dtype}, {cfg.impl} on {dev.device_kind}; rule mask {allowed:.1%} True; blocks "
        f"{[blk[:3] for blk in blocks]}\n"
        "| variant | ms/step | vs full_mask | dense TFLOP/s | max rel diff vs full_mask |\n"
        "|---|---|---|---|---|")
  for r in rows.values():
    ratio = f"{base / r['ms_per_step']:.2f}x" if base else "-"
    print(f"| {r['variant']} | {r['ms_per_step']:.3f} | {ratio} | {r['dense_tflops_per_s']:.0f} "
          f"| {r['max_rel_diff_vs_full_mask']:.1e} |")
  if cfg.out:
    write_json(cfg.out, result)
  return result


def main(argv: list[str] | None = None) -> dict:
  return run(cli(BenchAttnMaskConfig, argv))


if __name__ == "__main__":
  main()
