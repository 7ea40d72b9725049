"""Whether XLA puts the MLP's bias and GELU into the GEMMs' cuBLASLt epilogues.

In octo-base's b256 step on an H200 (2026-12-24, with ``pos_dot``) every one of the 223 cuBLASLt
matmuls ran with epilogue DEFAULT, and the MLP's GELU line cost 23 of the step's ~68 ms of
memory-bound kernels: the GELU backward fused with the first Dense bias's gradient (12 ms) and
the GELU's elementwise pass (11 ms), each over the 3072-wide hidden (docs/BENCHMARKS.md, the MFU
row). XLA's GEMM rewriter can fold a vector bias add and the tanh-GELU into the matmul (BIAS,
GELU, BIAS_GELU and their _AUX forms, which also write the pre-activation for the backward), but
only for patterns it matches. This asks which of them it matches at the step's shapes, on a
stack of the model's own ``MlpBlock`` with residuals, one way per row:

  train          forward and backward, as the model trains;
  train_no_bias  the same with bias-free Dense layers: does the GELU fuse when no bias add
                 stands between it and the matmul?
  forward        the forward pass alone (as the sampler runs it): the matmul's output has no
                 backward use;
  forward_f32    the forward pass with the first matmul accumulating to f32 and its bias and
                 GELU in f32, cast to the compute dtype after: no bf16 tanh for XLA's float
                 normalisation to wrap in converts. Its first GEMM writes f32, twice forward's
                 bytes, so its time is no like-for-like saving; it asks whether the GELU folds.

On an H200 (2026-12-24) the first three ways stayed DEFAULT everywhere, the forward pass
included. XLA's source (read, not run) gives two reasons that need not exclude each other: the
cuBLAS rewriter folds epilogues only into cuBLASLt calls, which ``xla_gpu_enable_cublaslt``
(off by default) asks for; and its Triton GEMM rewriter claims the dots before the cuBLAS
rewriter runs, the autotuner putting cuBLAS calls back later with the bias and GELU already in
loop fusions. So each way also compiles under named XLA option sets (--option-sets, passed as
``compiler_options`` to that compile alone):

  default        XLA's own settings;
  cublas         no Triton GEMMs and cuBLASLt on: the dots reach the cuBLAS rewriter as dots;
  triton_only    no cuBLAS fallback from the autotuner: were the cuBLAS calls its fallback?
  no_triton_any  Triton takes only dots with something to fuse into them (an operand's convert,
                 say); plain dots go to cuBLAS.

XLA caches autotuning results in the process, keyed by the fusion and not by these options, so
a later option set can reuse an earlier one's choice: for a clean comparison run one option set
per process (bench/gpu_rest.sh does), as --option-sets with several names warns.

Each row gives the step time (rows interleaved over --rounds), the GEMM calls by kind (cuBLASLt,
legacy cuBLAS, Triton), the cuBLAS calls by epilogue, the matmul count and the compile time.
DEFAULT everywhere means nothing was folded into a cuBLAS call (a Triton GEMM's own fused
epilogue is not counted). A row whose compile fails keeps its error and the rest still run; the
JSON is rewritten after each compile. On the CPU there are no GEMM calls; the rows only show
that the programs run.

  python bench/bench_mlp_epilogue.py                 # octo-base b256: (256, 690, 768) -> 3072
  python bench/bench_mlp_epilogue.py --ways train,forward --option-sets default,cublas
  python bench/bench_mlp_epilogue.py --batch 2 --tokens 8 --width 16 --hidden 32 --steps 2
"""

from __future__ import annotations

import dataclasses
import sys
import time
from functools import partial
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import mjx_octo  # noqa: E402,F401  (installs the JAX compat shim)
from bench_norm_grads import (DTYPES, check_dtype_and_timing, comma_choices,  # noqa: E402
                              matmuls, time_in_turns)
from hlo_fusions import epilogues, gemm_calls  # noqa: E402
from mjx_octo.compilation import SAMPLE_GEMM_OPTIONS  # noqa: E402
from mjx_octo.config import cli, write_json  # noqa: E402
from mjx_octo.octo.components.transformer import MlpBlock  # noqa: E402

WAYS = ("train", "train_no_bias", "forward", "forward_f32")
OPTION_SETS: dict[str, dict[str, bool]] = {
    "default": {},
    "cublas": SAMPLE_GEMM_OPTIONS["cublaslt"],  # the sampling programs' set on a GPU
    "triton_only": {"xla_gpu_cublas_fallback": False},
    "no_triton_any": {"xla_gpu_triton_gemm_any": False},
}


@dataclasses.dataclass
class BenchMlpEpilogueConfig:
  """The model's MLP blocks at the b256 step's shapes: which epilogues XLA gives their GEMMs."""
  batch: int = 256
  tokens: int = 690  # the b256 step's sequence length
  width: int = 768
  hidden: int = 3072  # octo-base's mlp_dim
  blocks: int = 2
  dtype: str = "bf16"  # compute dtype; params stay fp32
  ways: str = "train,train_no_bias,forward,forward_f32"
  option_sets: str = "default"  # comma list of OPTION_SETS names; every way compiles under each
  steps: int = 10  # timed steps per way and round, after one warm-up step
  rounds: int = 2
  seed: int = 0
  out: str | None = None  # JSON of every row


class _BiasFreeMlp(nn.Module):
  """MlpBlock's layers without the biases (same GELU, same widths)."""
  hidden: int
  dtype: object

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    h = nn.gelu(nn.Dense(self.hidden, use_bias=False, dtype=self.dtype)(x), approximate=True)
    return nn.Dense(x.shape[-1], use_bias=False, dtype=self.dtype)(h)


class _F32EpilogueMlp(nn.Module):
  """MlpBlock's layers with the first matmul's output, bias and GELU in f32."""
  hidden: int
  dtype: object

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    kernel = self.param("kernel", nn.initializers.xavier_uniform(), (x.shape[-1], self.hidden))
    bias = self.param("bias", nn.initializers.normal(stddev=1e-6), (self.hidden,))
    h = jax.lax.dot_general(x.astype(self.dtype), kernel.astype(self.dtype),
                            (((x.ndim - 1,), (0,)), ((), ())),
                            preferred_element_type=jnp.float32)
    h = nn.gelu(h + bias, approximate=True).astype(self.dtype)
    return nn.Dense(x.shape[-1], dtype=self.dtype)(h)


class _Stack(nn.Module):
  hidden: int
  blocks: int
  mlp: str  # "model", "no_bias" or "f32_epilogue"
  dtype: object

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    for _ in range(self.blocks):
      if self.mlp == "model":
        x = x + MlpBlock(mlp_dim=self.hidden, dtype=self.dtype, dropout_rate=0.0)(
            x, deterministic=True)
      elif self.mlp == "no_bias":
        x = x + _BiasFreeMlp(self.hidden, self.dtype)(x)
      else:
        x = x + _F32EpilogueMlp(self.hidden, self.dtype)(x)
    return x


_MLP_OF_WAY = {"train": "model", "train_no_bias": "no_bias", "forward": "model",
               "forward_f32": "f32_epilogue"}


def _program(way: str, cfg: BenchMlpEpilogueConfig, x: jax.Array, probe: jax.Array,
             options: str = "default"):
  """(compiled program, its params), compiled under the option set ``options``."""
  lowered, params = _lowered(way, cfg, x, probe)
  opts = OPTION_SETS[options]
  return (lowered.compile(compiler_options=opts) if opts else lowered.compile()), params


def _lowered(way: str, cfg: BenchMlpEpilogueConfig, x: jax.Array, probe: jax.Array):
  """(lowered program, its params): the loss's gradient for train ways, the output otherwise."""
  dtype = DTYPES[cfg.dtype]
  stack = _Stack(cfg.hidden, cfg.blocks, mlp=_MLP_OF_WAY[way], dtype=dtype)
  params = stack.init(jax.random.PRNGKey(cfg.seed), x)

  def loss(p, x):
    return jnp.sum(stack.apply(p, x).astype(jnp.float32) * probe)

  fn = jax.grad(loss, argnums=(0, 1)) if way.startswith("train") else stack.apply
  return jax.jit(fn).lower(params, x), params


def _counts(counts: dict[str, int]) -> str:
  return ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "none"


def row_label(way: str, options: str) -> str:
  return way if options == "default" else f"{way}@{options}"


def run(cfg: BenchMlpEpilogueConfig) -> dict:
  ways = comma_choices("--ways", cfg.ways, WAYS)
  option_sets = comma_choices("--option-sets", cfg.option_sets, tuple(OPTION_SETS))
  check_dtype_and_timing(cfg.dtype, cfg.steps, cfg.rounds)
  kx, kp = jax.random.split(jax.random.PRNGKey(cfg.seed + 1))
  shape = (cfg.batch, cfg.tokens, cfg.width)
  x = jax.random.normal(kx, shape).astype(DTYPES[cfg.dtype])
  probe = jax.random.normal(kp, shape)
  if len(option_sets) > 1:
    print("[bench_mlp_epilogue] note: several option sets in one process share XLA's autotuning "
          "cache; run one set per process for a clean comparison", flush=True)
  dev = jax.devices()[0]
  rows, programs = {}, {}

  def result() -> dict:
    out = {"config": dataclasses.asdict(cfg), "device": dev.device_kind,
           "platform": dev.platform, "jax_version": jax.__version__,
           "rows": list(rows.values())}
    if cfg.out:  # rewritten after each row too: a stage limit that cuts the timing off keeps them
      write_json(cfg.out, out)
    return out

  for options in option_sets:
    for way in ways:
      label = row_label(way, options)
      row = rows[label] = {"label": label, "way": way, "options": options,
                           "compiler_options": OPTION_SETS[options]}
      t0 = time.perf_counter()
      try:
        program, params = _program(way, cfg, x, probe, options)
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(program(params, x))
      except Exception as e:  # noqa: BLE001 - an XLA that rejects the set: the row says so
        row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"
        print(f"[bench_mlp_epilogue] {label}: failed: {row['error']}", flush=True)
        result()
        continue
      text = program.as_text()
      programs[label] = (program, params)
      row.update(compile_s=compile_s, gemm_calls=gemm_calls(text),
                 cublas_epilogues=epilogues(text), matmuls=matmuls(text))
      print(f"[bench_mlp_epilogue] {label}: compiled in {row['compile_s']:.1f} s, GEMM calls "
            f"{row['gemm_calls'] or 'none'}, cuBLAS epilogues {row['cublas_epilogues'] or 'none'}",
            flush=True)
      result()
  timings = time_in_turns({k: partial(*programs[k], x) for k in programs}, cfg.steps, cfg.rounds)
  for label, t in timings.items():
    r = rows[label]
    r.update(t)
    print(f"[bench_mlp_epilogue] {label}: {r['ms_per_step']:.2f} ms/step (medians by round "
          f"{', '.join(f'{t:.2f}' for t in r['ms_per_round'])}), cuBLAS epilogues "
          f"{r['cublas_epilogues'] or 'none'}, {r['matmuls']} matmuls, compile "
          f"{r['compile_s']:.1f} s", flush=True)
  print(f"\n{cfg.blocks} MLP blocks at ({cfg.batch}, {cfg.tokens}, {cfg.width}) -> {cfg.hidden} "
        f"{cfg.dtype} on {dev.device_kind}\n| way | options | ms/step | GEMM calls | "
        "cuBLAS epilogues | matmuls |\n|---|---|---|---|---|---|")
  for r in rows.values():
    if "error" in r:
      print(f"| {r['way']} | {r['options']} | error: {r['error'][:60]} | | | |")
      continue
    print(f"| {r['way']} | {r['options']} | {r['ms_per_step']:.2f} | "
          f"{_counts(r['gemm_calls'])} | {_counts(r['cublas_epilogues'])} | {r['matmuls']} |")
  return result()


def main(argv: list[str] | None = None) -> dict:
  return run(cli(BenchMlpEpilogueConfig, argv))


if __name__ == "__main__":
  main()
