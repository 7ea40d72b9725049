"""Whether the pre-LN block's parameter gradients can skip XLA's batch-minor transposes.

The octo-base b256 step's rejoined profile (docs/BENCHMARKS.md, 2026-12-24) charges 50.5 ms of
its ~315 ms to the LayerNorms' backward passes. In its HLO, XLA sums each (B, N, D) gradient over
batch and tokens for the norms' scale and bias (and the Dense biases) by summing over the batch
first, on a transposed batch-minor copy, in f32 for the norms. A hand-written LayerNorm backward
with the same sums changed nothing (c227eb9). This asks the next question on a small program,
a stack of pre-LN sub-blocks ``x + Dense(LayerNorm(x))`` at the step's shapes, forward and
backward, two ways:

  autodiff   flax's LayerNorm and Dense, differentiated by JAX, as the model is;
  ones_dot   the same maths, with the scale, bias and Dense-bias gradients written as dots of
             the flattened (B*N, D) gradient with a ones vector, which cuBLAS reads in place
             (the scale's product g * xhat is rounded to the compute dtype first, so in bf16
             its gradient differs from autodiff's by bf16 rounding; in fp32 they agree).

Each row gives the step time, the number of transposing fusions in the compiled program and the
largest gradient difference from ``autodiff``.

  python bench/bench_norm_grads.py                     # octo-base b256: (256, 690, 768), 4 blocks
  python bench/bench_norm_grads.py --batch 2 --tokens 8 --width 16 --steps 2   # a CPU smoke run
"""

from __future__ import annotations

import dataclasses
import re
import sys
import time
from functools import partial
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mjx_octo  # noqa: E402,F401  (installs the JAX compat shim)
from mjx_octo.config import cli, write_json  # noqa: E402

VARIANTS = ("autodiff", "ones_dot")
DTYPES = {"bf16": jnp.bfloat16, "fp32": jnp.float32}


@dataclasses.dataclass
class BenchNormGradsConfig:
  """Pre-LN sub-blocks at the b256 step's shapes, parameter gradients two ways."""
  batch: int = 256
  tokens: int = 690  # the sequence length in the b256 step's HLO (f32[690,768,256])
  width: int = 768
  blocks: int = 4
  dtype: str = "bf16"  # compute dtype; params stay fp32
  variants: str = "autodiff,ones_dot"
  steps: int = 20  # timed steps per variant, after one compile-and-warm-up step
  seed: int = 0
  out: str | None = None  # JSON of every row


def _sum_rows(g: jax.Array) -> jax.Array:
  """(..., D) -> (D,): a dot with a ones vector, accumulated in f32."""
  flat = g.reshape(-1, g.shape[-1])
  return jnp.dot(jnp.ones((flat.shape[0],), flat.dtype), flat,
                 preferred_element_type=jnp.float32)


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def _norm(x, scale, bias, eps):
  return _norm_fwd(x, scale, bias, eps)[0]


def _norm_fwd(x, scale, bias, eps):
  xf = x.astype(jnp.float32)
  mean = jnp.mean(xf, -1, keepdims=True)
  rstd = jax.lax.rsqrt(jnp.mean(jnp.square(xf - mean), -1, keepdims=True) + eps)
  y = (xf - mean) * rstd * scale + bias
  return y.astype(x.dtype), (x, mean, rstd, scale)


def _norm_bwd(eps, res, g):
  del eps
  x, mean, rstd, scale = res
  xhat = (x.astype(jnp.float32) - mean) * rstd
  gs = g.astype(jnp.float32) * scale
  dx = rstd * (gs - jnp.mean(gs, -1, keepdims=True)
               - xhat * jnp.mean(gs * xhat, -1, keepdims=True))
  return dx.astype(x.dtype), _sum_rows(g * xhat.astype(g.dtype)), _sum_rows(g)


_norm.defvjp(_norm_fwd, _norm_bwd)


@jax.custom_vjp
def _add_bias(y, b):
  return y + b.astype(y.dtype)


def _add_bias_fwd(y, b):
  return _add_bias(y, b), None


def _add_bias_bwd(_, g):
  return g, _sum_rows(g)


_add_bias.defvjp(_add_bias_fwd, _add_bias_bwd)


def init_params(cfg: BenchNormGradsConfig) -> list[dict]:
  keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.blocks * 4)
  d = cfg.width
  return [{"scale": 1.0 + 0.1 * jax.random.normal(keys[4 * i], (d,)),
           "bias": 0.1 * jax.random.normal(keys[4 * i + 1], (d,)),
           "kernel": jax.random.normal(keys[4 * i + 2], (d, d)) / np.sqrt(d),
           "dense_bias": 0.1 * jax.random.normal(keys[4 * i + 3], (d,))}
          for i in range(cfg.blocks)]


def forward(variant: str, params: list[dict], x: jax.Array, dtype) -> jax.Array:
  for p in params:
    if variant == "autodiff":
      h = nn.LayerNorm(dtype=dtype).apply({"params": {"scale": p["scale"], "bias": p["bias"]}}, x)
      h = nn.Dense(x.shape[-1], dtype=dtype).apply(
          {"params": {"kernel": p["kernel"], "bias": p["dense_bias"]}}, h)
    elif variant == "ones_dot":
      h = _norm(x, p["scale"], p["bias"], 1e-6)
      h = _add_bias(jnp.dot(h, p["kernel"].astype(dtype)), p["dense_bias"])
    else:
      raise ValueError(f"--variants: {variant!r} is not one of {VARIANTS}")
    x = x + h
  return x


def loss_fn(variant, params, x, probe, dtype):
  return jnp.sum(forward(variant, params, x, dtype).astype(jnp.float32) * probe)


def _transposes(text: str) -> int:
  return len(re.findall(r"^\s*(?:ROOT\s+)?%[\w.\-]*transpose[\w.\-]* = ", text, re.M))


def run(cfg: BenchNormGradsConfig) -> dict:
  variants = [v for v in cfg.variants.split(",") if v]
  bad = [v for v in variants if v not in VARIANTS]
  if bad or not variants:
    raise SystemExit(f"--variants: {bad or cfg.variants!r}: expected a comma list of {VARIANTS}")
  if cfg.dtype not in DTYPES:
    raise SystemExit(f"--dtype: {cfg.dtype!r} is not one of {tuple(DTYPES)}")
  dtype = DTYPES[cfg.dtype]
  kx, kp = jax.random.split(jax.random.PRNGKey(cfg.seed + 1))
  x = (2.0 + jax.random.normal(kx, (cfg.batch, cfg.tokens, cfg.width))).astype(dtype)
  probe = jax.random.normal(kp, x.shape)
  params = init_params(cfg)
  rows, reference = [], None
  for variant in variants:
    step = jax.jit(jax.grad(partial(loss_fn, variant), argnums=(0, 1)), static_argnums=(3,))
    t0 = time.perf_counter()
    compiled = step.lower(params, x, probe, dtype).compile()
    compile_s = time.perf_counter() - t0
    grads = jax.block_until_ready(compiled(params, x, probe))
    times = []
    for _ in range(cfg.steps):
      t0 = time.perf_counter()
      jax.block_until_ready(compiled(params, x, probe))
      times.append(time.perf_counter() - t0)
    flat = [np.asarray(g, np.float32) for g in jax.tree.leaves(grads)]
    if reference is None:
      reference = flat
    diff = max(float(np.max(np.abs(a - b)) / (np.max(np.abs(b)) + 1e-12))
               for a, b in zip(flat, reference))
    row = {"variant": variant, "ms_per_step": 1e3 * float(np.median(times)),
           "compile_s": compile_s, "transpose_fusions": _transposes(compiled.as_text()),
           "max_rel_grad_diff_vs_first": diff}
    rows.append(row)
    print(f"[bench_norm_grads] {variant}: {row['ms_per_step']:.2f} ms/step (median of "
          f"{cfg.steps}), {row['transpose_fusions']} transposing fusions, compile "
          f"{compile_s:.1f} s, grads vs {variants[0]}: {diff:.2e} (relative)", flush=True)
  dev = jax.devices()[0]
  result = {"config": dataclasses.asdict(cfg), "device": dev.device_kind,
            "platform": dev.platform, "jax_version": jax.__version__, "rows": rows}
  print(f"\n{cfg.blocks} blocks at ({cfg.batch}, {cfg.tokens}, {cfg.width}) {cfg.dtype} on "
        f"{dev.device_kind}\n| variant | ms/step | transposing fusions | grad diff |\n|---|---|---|---|")
  for r in rows:
    print(f"| {r['variant']} | {r['ms_per_step']:.2f} | {r['transpose_fusions']} | "
          f"{r['max_rel_grad_diff_vs_first']:.1e} |")
  if cfg.out:
    write_json(cfg.out, result)
  return result


def main(argv: list[str] | None = None) -> dict:
  return run(cli(BenchNormGradsConfig, argv))


if __name__ == "__main__":
  main()
