"""Octo speed: sampling latency / throughput and train-step time / MFU, per model preset.

  python bench/bench_octo.py --presets octo_base,octo_small,octo_tiny --out runs/bench/octo.json
  python bench/bench_octo.py --quick --out /tmp/octo_quick.json      # CPU smoke (octo_tiny)

What is timed (every variant is independent: a failure, OOM included, is reported, the rest go on):

* ``sample latency``: one full ``model.sample_actions`` call (its one jitted program: transformer
  pass, then the 20-step ``lax.scan`` denoiser) at batch 1, window 2, both cameras (256^2 primary,
  128^2 wrist, random uint8), a language task given as precomputed (B, 16, 768) embeddings: T5 is
  NOT timed (with a frozen encoder it runs once per instruction, see docs/OCTO.md). The T5 encoder
  is removed from the benchmarked config, so it is not even in memory; the timed programs are the
  same as for a checkpoint fed ``model.encode_tasks`` output. Median of ``--latency-iters`` calls
  after warm-up, each ended by ``jax.block_until_ready``; inputs already on the device
  (``latency_ms_host_inputs_median`` also moves numpy inputs each call).
* ``sample throughput``: the same call at batch 256, ``--throughput-iters`` calls queued back to
  back, samples/s = calls * batch / wall time.
* ``train step``: one jitted step = ``jax.value_and_grad(model.loss_fn)`` (diffusion eps-MSE) +
  clip-by-global-norm + optax AdamW, fp32 master params and optimizer state, compute in the
  variant's dtype, state donated. ms/step = wall time of ``--train-iters`` steps / iters. MFU =
  analytic model FLOPs per step / step time / ``--peak-tflops`` (bf16 dense peak, also for the fp32
  rows). Analytic FLOPs: 2 * kernel size * rows for every conv/dense (read from the module's own
  output shapes) + 4 * N^2 * D per attention layer (dense, masked entries included), x3 for
  forward + backward (remat recompute is not counted: model FLOPs). ``xla`` FLOPs come from
  ``compiled.cost_analysis()`` (hardware count: includes remat and optimizer, may miss fused
  custom calls such as cuDNN attention).
* ``loss check``: the loss and the transformer outputs (readout and observation tokens) of the xla /
  cudnn attention against einsum (the exact reference) on the same params, batch and rng; the
  tolerance is max(floor, 2 x the bf16-vs-fp32 einsum difference).

``--time-budget-s`` (default 190 s from start) skips variants that would start later. Order: the
headline variants (bf16 / cudnn: latency, throughput, train at each batch) of every preset, then
the comparisons (loss check, fp32 and einsum, remat) preset by preset; a cudnn or xla variant
that fails (not OOM) moves its einsum twin to the front. ``--rows`` runs only the variants it
names, in its order but for that move (``train:256:bf16:xla:remat``: kind, batch, dtype,
attention, remat). ``--out`` is rewritten after every row, so a run cut off keeps what it
measured (``meta.complete`` false). The device kind, the JAX version and a markdown
table are printed last; ``--out`` writes every number as JSON.

``--quick`` is a CPU smoke of the harness (fp32 einsum; cudnn is tried and reported as failing):
octo_tiny cut to 1 transformer layer, batch 1, 1-2 iterations, XLA backend optimisation off for the
train / loss-check programs. Its numbers mean nothing beyond "the code runs".
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import gc
import math
import os
import platform
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/trace_summary.py

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mjx_octo  # noqa: E402,F401  (installs the JAX compat shim)
from mjx_octo.compilation import sample_gemm  # noqa: E402
from mjx_octo.config import write_json  # noqa: E402
from mjx_octo.octo.components.param_grads import param_grads_impl  # noqa: E402

ANCHOR_4090_MS = 77.0  # official octo-base sampling latency on an RTX 4090 (issue 4's anchor)
GOAL_H100_MS = 10.0
DTYPES = {"fp32": jnp.float32, "bf16": jnp.bfloat16}
# loss-check tolerance floors: (loss relative diff, token relative L2 diff)
TOL_FLOOR = {"fp32": (1e-4, 1e-3), "bf16": (1e-2, 3e-2)}
_T0 = time.perf_counter()


def log(msg: str) -> None:
  print(f"[{time.perf_counter() - _T0:7.1f}s cpu {time.process_time():6.1f}] {msg}", flush=True)


# ---- variants --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Variant:
  """One independent measurement."""

  kind: str  # sample_latency | sample_throughput | train | loss_check
  batch: int
  dtype: str = "bf16"
  impl: str = "cudnn"
  remat: bool = False
  priority: int = 1
  checks: tuple[tuple[str, str], ...] = ()  # loss_check: (attention_impl, dtype) vs einsum

  @property
  def label(self) -> str:
    if self.kind == "loss_check":
      return f"loss check b{self.batch}"
    name = {"sample_latency": "sample latency", "sample_throughput": "sample throughput",
            "train": "train step"}[self.kind]
    return f"{name} b{self.batch} {self.dtype}/{self.impl}{' remat' if self.remat else ''}"


ROW_KINDS = ("sample_latency", "sample_throughput", "train")


def parse_rows(text: str) -> list[Variant]:
  """``--rows`` specs, ``kind:batch[:dtype[:impl[:remat]]]`` (e.g. ``train:256:bf16:xla``): one
  side-by-side question in one short call, instead of the whole plan's order."""
  from mjx_octo.octo.components.transformer import ATTENTION_IMPLS  # the model's own list
  rows = []
  for spec in (s.strip() for s in text.split(",") if s.strip()):
    parts = spec.split(":")
    if not 2 <= len(parts) <= 5 or parts[0] not in ROW_KINDS:
      raise ValueError(f"{spec!r}: want kind:batch[:dtype[:impl[:remat]]], kind one of "
                       f"{', '.join(ROW_KINDS)}")
    dtype = parts[2] if len(parts) > 2 else "bf16"
    impl = parts[3] if len(parts) > 3 else "cudnn"
    if not parts[1].isdigit() or int(parts[1]) < 1:
      raise ValueError(f"{spec!r}: batch {parts[1]!r} is not a positive integer")
    if dtype not in DTYPES:
      raise ValueError(f"{spec!r}: dtype {dtype!r} is not one of {', '.join(DTYPES)}")
    if impl not in ATTENTION_IMPLS:
      raise ValueError(f"{spec!r}: attention {impl!r} is not one of {', '.join(ATTENTION_IMPLS)}")
    if len(parts) == 5 and (parts[4] != "remat" or parts[0] != "train"):
      raise ValueError(f"{spec!r}: the fifth field can only be 'remat', on a train row")
    rows.append(Variant(parts[0], int(parts[1]), dtype, impl, remat=len(parts) == 5))
  if not rows:
    raise ValueError("no rows given")
  return rows


def plan(args: argparse.Namespace) -> list[Variant]:
  """The variants per preset, priority 1 first (``--rows``: just those, in their order)."""
  if args.rows:
    return parse_rows(args.rows)
  lb, tb, trains = args.latency_batch, args.throughput_batch, args.train_batches
  if args.quick:
    return [Variant("sample_latency", lb, "fp32", "einsum"),
            Variant("sample_throughput", tb, "fp32", "einsum"),
            Variant("train", trains[0], "fp32", "einsum"),
            Variant("loss_check", trains[0], "-", "-", checks=(("xla", "fp32"),
                                                                ("cudnn", "bf16")))]
  lo, hi = min(trains), max(trains)
  p1 = [Variant("sample_latency", lb, "bf16", "cudnn"),
        Variant("sample_throughput", tb, "bf16", "cudnn")]
  p1 += [Variant("train", b, "bf16", "cudnn") for b in trains]
  p2 = [Variant("loss_check", lo, "-", "-", checks=(("cudnn", "bf16"), ("xla", "bf16"))),
        Variant("sample_latency", lb, "fp32", "einsum"),
        Variant("sample_latency", lb, "bf16", "einsum"),
        Variant("sample_throughput", tb, "bf16", "einsum")]
  p2 += [Variant("train", b, "bf16", "einsum") for b in trains if b != hi or hi == lo]
  p2.append(Variant("train", lo, "fp32", "einsum"))
  if hi != lo:  # remat on/off at the big batch; einsum without remat (the likeliest OOM) last
    p2 += [Variant("train", hi, "bf16", "cudnn", remat=True),
           Variant("train", hi, "bf16", "einsum", remat=True),
           Variant("train", hi, "bf16", "einsum")]
  return p1 + [dataclasses.replace(v, priority=2) for v in p2]


# ---- per-preset context ----------------------------------------------------------------------


def bench_config(name: str, num_layers: Optional[int] = None) -> tuple[dict, int]:
  """The preset with its T5 encoder removed (language fed as embeddings), and the embedding width.

  ``num_layers`` overrides the transformer depth (``--quick`` only, to keep CPU compiles short).
  """
  from mjx_octo.octo import load_config

  config = copy.deepcopy(load_config(name))
  if num_layers:
    config["model"]["transformer_kwargs"]["num_layers"] = int(num_layers)
  width = 768
  for spec in config["model"]["task_tokenizers"].values():
    if spec.get("name") == "LanguageTokenizer" and spec.get("kwargs", {}).get("encoder"):
      try:
        from mjx_octo.octo.hf_config import resolve_t5_config
        width = int(resolve_t5_config(spec["kwargs"]["encoder"]).d_model)
      except Exception:  # noqa: BLE001 - unresolvable: T5-base width
        pass
      spec["kwargs"]["encoder"] = None
  config["text_processor"] = None
  return config, width


def make_inputs(config: dict, batch: int, emb_width: int, seed: int) -> dict:
  """Host batch: random uint8 images, goal images padded out, random language embeddings/actions."""
  from mjx_octo.octo import make_example_batch

  ex = make_example_batch(config, batch)
  rng = np.random.default_rng(seed)
  obs, task = ex["observation"], ex["task"]
  b, w = obs["timestep_pad_mask"].shape
  for k, v in list(obs.items()):
    if k.startswith("image_"):
      obs[k] = rng.integers(0, 256, v.shape, dtype=np.uint8)
  obs["timestep"] = np.broadcast_to(np.arange(w, dtype=np.int32), (b, w)).copy()
  for k in list(task):
    if k.startswith("image_"):  # a language task: goal images present but padded out
      task["pad_mask_dict"][k] = np.zeros((b,), bool)
  if "language_instruction" in task:
    length = np.shape(task["language_instruction"]["input_ids"])[1]
    task["language_instruction"] = rng.standard_normal((b, length, emb_width)).astype(np.float32)
  ex["action"] = rng.standard_normal(ex["action"].shape).astype(np.float32)
  return ex


def matmul_flops(model: Any, inputs1: dict) -> dict[str, float]:
  """Analytic forward FLOPs per example from the module's captured output shapes (batch 1).

  Every conv / dense: 2 * output size * contracted size; every attention layer: 4 * N^2 * D.
  """
  import flax.traverse_util as tu

  obs, task = inputs1["observation"], inputs1["task"]

  def fwd(params):
    return model.module.apply({"params": params}, obs, task, obs["timestep_pad_mask"],
                              inputs1["action"], inputs1["action_pad_mask"], train=True,
                              method="loss", rngs={"dropout": jax.random.PRNGKey(0)},
                              capture_intermediates=True, mutable=["intermediates"])

  _, state = jax.eval_shape(fwd, model.params)
  inter = tu.flatten_dict(dict(state["intermediates"]))
  params = tu.flatten_dict(dict(model.params))
  parts = dict(stems=0.0, projections=0.0, transformer_dense=0.0, attention=0.0, head=0.0,
               other=0.0)
  tokens = 0
  for path, outs in inter.items():
    if path[-1] != "__call__":
      continue
    mod, name = path[:-1], path[-2]
    for out in outs if isinstance(outs, tuple) else (outs,):
      if not hasattr(out, "shape"):
        continue
      if name.startswith("encoderblock_"):
        _, n, d = out.shape
        tokens = n
        parts["attention"] += 4.0 * n * n * d
        continue
      kernel = params.get(mod + ("kernel",))
      if kernel is None or name == "time_preprocess":  # Fourier features: (t x 1) @ (1 x 16)
        continue
      k = kernel.shape
      contract = (math.prod(k[:3]) if len(k) == 4 else
                  math.prod(k[:2]) if len(k) == 3 and name == "out" else k[0])
      flops = 2.0 * math.prod(out.shape) * contract
      if mod[0].startswith("heads_"):
        parts["head"] += flops
      elif any(p.startswith(("observation_tokenizers", "task_tokenizers")) for p in mod):
        parts["stems"] += flops
      elif name.endswith("_projection"):
        parts["projections"] += flops
      elif "Transformer_0" in mod:
        parts["transformer_dense"] += flops
      else:
        parts["other"] += flops
  head_kw = model.config["model"]["heads"]["action"].get("kwargs", {})
  window = obs["timestep_pad_mask"].shape[1]
  head_rows = int(head_kw.get("n_diffusion_samples", 1)) * window
  steps = int(head_kw.get("diffusion_steps", 20))
  backbone = sum(v for k, v in parts.items() if k != "head")
  fwd_total = backbone + parts["head"]
  return {**{f"fwd_{k}": v for k, v in parts.items()}, "tokens": tokens,
          "fwd_per_example": fwd_total, "train_per_example": 3.0 * fwd_total,
          # sampling: one backbone pass, then `steps` denoiser passes on the last window step only
          "sample_per_example": backbone + steps * parts["head"] / head_rows}


@dataclasses.dataclass
class PresetCtx:
  name: str
  config: dict
  emb_width: int
  model: Any  # fp32 / einsum model holding the shared params
  flops: dict
  n_params: int
  setup_s: float
  seed: int
  _host: dict = dataclasses.field(default_factory=dict)
  _models: dict = dataclasses.field(default_factory=dict)

  def host_inputs(self, batch: int) -> dict:
    if batch not in self._host:
      self._host[batch] = make_inputs(self.config, batch, self.emb_width, self.seed + batch)
    return self._host[batch]

  def device_inputs(self, batch: int) -> dict:
    return jax.device_put(self.host_inputs(batch))

  def variant_model(self, dtype: str, impl: str, remat: bool) -> Any:
    """The shared params under a module built with this dtype / attention / remat.

    One model (and program cache) per setting, so equal programs compile once.
    """
    from mjx_octo.octo import OctoModel

    key = (dtype, impl, bool(remat))
    if key not in self._models:
      module, _ = OctoModel.build_module(self.config, dtype=DTYPES[dtype], attention_impl=impl,
                                         remat=remat)
      self._models[key] = dataclasses.replace(self.model, module=module,
                                              _cache=type(self.model._cache)())
    return self._models[key]


def setup_preset(name: str, seed: int, num_layers: Optional[int] = None) -> PresetCtx:
  from mjx_octo.octo import OctoModel, param_count

  t0 = time.perf_counter()
  config, width = bench_config(name, num_layers)
  ctx = PresetCtx(name, config, width, None, {}, 0, 0.0, seed)
  example = ctx.host_inputs(1)
  ctx.model = OctoModel.from_config(config, example, rng=jax.random.PRNGKey(seed))
  ctx.n_params = param_count(ctx.model.params)
  try:
    ctx.flops = matmul_flops(ctx.model, example)
  except Exception as e:  # noqa: BLE001 - timings still work, MFU is then left out
    ctx.flops = {"error": _first_line(e)}
    log(f"{name}: analytic FLOPs failed ({ctx.flops['error']}); no MFU")
  jax.block_until_ready(ctx.model.params)
  ctx.setup_s = time.perf_counter() - t0
  return ctx


# ---- measurements ----------------------------------------------------------------------------


def _flops(ctx: PresetCtx, key: str, times: int) -> Optional[float]:
  per = ctx.flops.get(key)
  return per * times if per else None


def _keys(seed: int, n: int) -> list[jax.Array]:
  return list(jax.random.split(jax.random.PRNGKey(seed), n))


def _check_actions(actions: Any, batch: int) -> None:
  a = np.asarray(actions)
  if a.shape[0] != batch or not np.isfinite(a).all():
    raise FloatingPointError(f"sample_actions gave shape {a.shape}, finite={np.isfinite(a).all()}")


def _compile_and_warm(model: Any, obs: Any, tasks: Any, keys: list, warmup: int,
                      batch: int) -> float:
  """First call (compile) time; then ``warmup`` untimed calls. Uses keys[0 : 1 + warmup]."""
  t0 = time.perf_counter()
  out = jax.block_until_ready(model.sample_actions(obs, tasks, rng=keys[0]))
  first_s = time.perf_counter() - t0
  _check_actions(out, batch)
  for k in keys[1:1 + warmup]:
    jax.block_until_ready(model.sample_actions(obs, tasks, rng=k))
  return first_s


def bench_sample_latency(ctx: PresetCtx, v: Variant, args: argparse.Namespace) -> dict:
  model = ctx.variant_model(v.dtype, v.impl, v.remat)
  inputs = ctx.device_inputs(v.batch)
  obs, tasks = inputs["observation"], inputs["task"]
  n, nh = args.latency_iters, args.host_input_iters
  keys = _keys(args.seed, 1 + args.warmup + n + 1 + nh)
  first_s = _compile_and_warm(model, obs, tasks, keys, args.warmup, v.batch)
  times = []
  for k in keys[1 + args.warmup:1 + args.warmup + n]:
    t = time.perf_counter()
    jax.block_until_ready(model.sample_actions(obs, tasks, rng=k))
    times.append(time.perf_counter() - t)
  ms = np.asarray(times) * 1e3
  res = {"compile_s": first_s, "iters": n, "latency_ms_median": float(np.median(ms)),
         "latency_ms_mean": float(ms.mean()), "latency_ms_p10": float(np.percentile(ms, 10)),
         "latency_ms_p90": float(np.percentile(ms, 90)), "latency_ms_min": float(ms.min()),
         "flops_per_call": _flops(ctx, "sample_per_example", v.batch)}
  if nh:
    host = ctx.host_inputs(v.batch)
    hk = keys[1 + args.warmup + n:]
    jax.block_until_ready(model.sample_actions(host["observation"], host["task"], rng=hk[0]))
    ht = []
    for k in hk[1:]:
      t = time.perf_counter()
      jax.block_until_ready(model.sample_actions(host["observation"], host["task"], rng=k))
      ht.append(time.perf_counter() - t)
    res["latency_ms_host_inputs_median"] = float(np.median(ht) * 1e3)
  return res


def bench_sample_throughput(ctx: PresetCtx, v: Variant, args: argparse.Namespace) -> dict:
  model = ctx.variant_model(v.dtype, v.impl, v.remat)
  inputs = ctx.device_inputs(v.batch)
  obs, tasks = inputs["observation"], inputs["task"]
  n = args.throughput_iters
  keys = _keys(args.seed, 1 + args.warmup + n)
  first_s = _compile_and_warm(model, obs, tasks, keys, args.warmup, v.batch)
  t0 = time.perf_counter()
  outs = [model.sample_actions(obs, tasks, rng=k) for k in keys[1 + args.warmup:]]
  jax.block_until_ready(outs)
  wall = time.perf_counter() - t0
  flops = _flops(ctx, "sample_per_example", v.batch * n)
  return {"compile_s": first_s, "iters": n, "call_ms": wall / n * 1e3,
          "samples_per_s": n * v.batch / wall,
          "tflops_achieved": flops / wall / 1e12 if flops else None,
          "mfu": flops / wall / (args.peak_tflops * 1e12) if flops else None}


def cost_flops(compiled: Any) -> Optional[float]:
  """FLOPs from XLA's cost analysis: a dict, a list of dicts, or None depending on JAX version."""
  try:
    cost = compiled.cost_analysis()
  except Exception:  # noqa: BLE001 - not available on this backend
    return None
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else None
  if not cost or not hasattr(cost, "get"):
    return None
  flops = cost.get("flops")
  return float(flops) if flops is not None and flops > 0 else None


def gemm_census(compiled: Any) -> dict:
  """The compiled program's GEMM calls by kind and its cuBLAS calls by epilogue ({} each on the
  CPU): which library XLA gave the GEMMs and whether it folded any bias or activation into
  them, which the step time alone does not say."""
  from hlo_fusions import epilogues, gemm_calls

  try:
    text = compiled.as_text()
  except Exception:  # noqa: BLE001 - a runtime without the optimised text
    return {"gemm_calls": None, "cublas_epilogues": None}
  return {"gemm_calls": gemm_calls(text), "cublas_epilogues": epilogues(text)}


def memory_gb(compiled: Any) -> Optional[dict]:
  try:
    m = compiled.memory_analysis()
    return {k: getattr(m, f"{k}_size_in_bytes") / 2**30
            for k in ("argument", "output", "temp", "alias")}
  except Exception:  # noqa: BLE001 - not available on this backend
    return None


def compile_lowered(lowered: Any, fast: bool) -> Any:
  """``lowered.compile()``; ``fast`` (--quick) skips XLA's backend optimisation (CPU smoke)."""
  if fast:
    try:
      return lowered.compile(compiler_options={"xla_backend_optimization_level": 0})
    except Exception:  # noqa: BLE001 - an XLA that does not know the option
      pass
  return lowered.compile()


def make_train_step(model: Any, tx: Any) -> Callable:
  import optax

  def step(state: dict, batch: dict) -> tuple[dict, jax.Array]:
    rng = jax.random.fold_in(state["rng"], state["step"])
    grad_fn = jax.value_and_grad(lambda p: model.loss_fn(p, batch, rng, train=True), has_aux=True)
    (loss, _), grads = grad_fn(state["params"])
    updates, opt = tx.update(grads, state["opt"], state["params"])
    params = optax.apply_updates(state["params"], updates)
    return {"params": params, "opt": opt, "step": state["step"] + 1, "rng": state["rng"]}, loss

  return step


def bench_train(ctx: PresetCtx, v: Variant, args: argparse.Namespace) -> dict:
  import optax

  model = ctx.variant_model(v.dtype, v.impl, v.remat)
  batch = ctx.device_inputs(v.batch)
  tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(3e-4, weight_decay=0.01))
  params = jax.tree_util.tree_map(lambda x: jnp.array(x, dtype=jnp.float32, copy=True),
                                  ctx.model.params)  # fp32 master copy (the state is donated)
  state = {"params": params, "opt": tx.init(params), "step": jnp.zeros((), jnp.int32),
           "rng": jax.random.PRNGKey(args.seed + 1)}
  t0 = time.perf_counter()
  lowered = jax.jit(make_train_step(model, tx), donate_argnums=0).lower(state, batch)
  compiled = compile_lowered(lowered, args.fast_compile)
  compile_s = time.perf_counter() - t0
  xla_flops, mem = cost_flops(compiled), memory_gb(compiled)
  gemms = gemm_census(compiled)
  t0 = time.perf_counter()
  state, loss = compiled(state, batch)
  loss_first = float(loss)
  first_step_s = time.perf_counter() - t0
  for _ in range(max(args.warmup - 1, 0)):
    state, loss = compiled(state, batch)
  jax.block_until_ready(state)
  n = args.train_iters
  t0 = time.perf_counter()
  for _ in range(n):
    state, loss = compiled(state, batch)
  jax.block_until_ready((state, loss))
  step_s = (time.perf_counter() - t0) / n
  loss_last = float(loss)
  if not (np.isfinite(loss_first) and np.isfinite(loss_last)):
    raise FloatingPointError(f"non-finite loss: first {loss_first}, last {loss_last}")
  flops = _flops(ctx, "train_per_example", v.batch)
  peak = args.peak_tflops * 1e12
  res = {"compile_s": compile_s, "first_step_s": first_step_s, "iters": n,
         "step_ms": step_s * 1e3, "examples_per_s": v.batch / step_s,
         "flops_per_step": flops, "tflops_achieved": flops / step_s / 1e12 if flops else None,
         "mfu": flops / step_s / peak if flops else None, "loss_first": loss_first,
         "loss_last": loss_last, "xla_flops_per_step": xla_flops, "memory_gb": mem, **gemms}
  if xla_flops:
    res.update(mfu_xla=xla_flops / step_s / peak,
               xla_over_analytic=xla_flops / flops if flops else None)
  if args.profile_dir:  # a profiler failure (CUPTI rights, say) must not cost the row
    try:
      res["profile"] = profile_steps(compiled, state, batch, args,
                                     Path(args.profile_dir) / _slug(f"{ctx.name}_{v.label}"))
    except Exception as e:  # noqa: BLE001
      res["profile"] = {"error": _first_line(e)}
      log(f"profile failed: {_first_line(e)}")
  return res


def _slug(label: str) -> str:
  return "".join(c if c.isalnum() else "_" for c in label).strip("_")


def profile_steps(compiled: Callable, state: dict, batch: dict, args: argparse.Namespace,
                  where: Path) -> dict:
  """A few already-compiled steps under the profiler; what their kernels took."""
  from trace_summary import summarize, table

  where.mkdir(parents=True, exist_ok=True)
  with jax.profiler.trace(str(where), create_perfetto_trace=True):
    for _ in range(args.profile_steps):
      state, loss = compiled(state, batch)
    jax.block_until_ready((state, loss))
  summary = summarize(where)
  summary["steps"] = args.profile_steps
  log(f"profile ({args.profile_steps} steps, {where}):\n{table(summary)}")
  return summary


def _rel_l2(a: np.ndarray, b: np.ndarray) -> float:
  return float(np.linalg.norm((a - b).ravel()) / max(np.linalg.norm(b.ravel()), 1e-30))


def bench_loss_check(ctx: PresetCtx, v: Variant, args: argparse.Namespace) -> dict:
  """Loss and output tokens of each (impl, dtype) in ``v.checks`` against einsum (same batch)."""
  batch = ctx.device_inputs(v.batch)
  rng = jax.random.PRNGKey(args.seed + 2)
  obs, task = batch["observation"], batch["task"]
  tpm = obs["timestep_pad_mask"]
  apm = batch["action_pad_mask"]

  def body(mdl: Any) -> tuple:  # the body of OctoModule.loss, also returning the tokens
    out = mdl.octo_transformer(obs, task, tpm, train=True)
    loss, _ = mdl.heads["action"].loss(out, batch["action"], tpm, apm, train=True)
    return (loss, out["readout_action"].tokens.astype(jnp.float32),
            out["obs"].tokens.astype(jnp.float32))

  got: dict[str, Any] = {}

  def run(impl: str, dt: str) -> dict:
    key = f"{impl}_{dt}"
    if key in got:
      return got[key]
    try:
      module = ctx.variant_model(dt, impl, False).module
      fn = jax.jit(lambda p: module.apply({"params": p}, method=body, rngs={"dropout": rng}))
      fn = compile_lowered(fn.lower(ctx.model.params), args.fast_compile)
      loss, readout, toks = jax.device_get(fn(ctx.model.params))
      got[key] = {"loss": float(loss), "readout": readout, "obs": toks}
      log(f"  {ctx.name} loss check {key}: loss {float(loss):.6f}")
    except Exception as e:  # noqa: BLE001 - per-impl failure is a result
      got[key] = {"status": "oom" if _is_oom(e) else "error", "error": _first_line(e)}
      log(f"  {ctx.name} loss check {key}: FAILED {got[key]['error']}")
    return got[key]

  run("einsum", "fp32")
  for impl, dt in v.checks:  # a reference only where its check ran (a failed impl costs nothing)
    if "loss" in run(impl, dt):
      run("einsum", dt)
  if "loss" not in got["einsum_fp32"]:
    raise RuntimeError(f"einsum fp32 reference failed: {got['einsum_fp32']['error']}")

  def diff(a: dict, b: dict) -> dict:
    return {"loss_abs_diff": abs(a["loss"] - b["loss"]),
            "loss_rel_diff": abs(a["loss"] - b["loss"]) / max(abs(b["loss"]), 1e-30),
            "readout_rel_l2": _rel_l2(a["readout"], b["readout"]),
            "obs_rel_l2": _rel_l2(a["obs"], b["obs"])}

  ref32 = got["einsum_fp32"]
  floors: dict[str, dict] = {}
  for d in {d for _, d in v.checks}:
    lf, tf = TOL_FLOOR[d]
    noise = diff(got[f"einsum_{d}"], ref32) if d != "fp32" and "loss" in got.get(
        f"einsum_{d}", {}) else None
    floors[d] = {"loss_rel_tol": max(lf, 2 * noise["loss_rel_diff"]) if noise else lf,
                 "tokens_rel_tol": max(tf, 2 * max(noise["readout_rel_l2"], noise["obs_rel_l2"]))
                 if noise else tf, f"einsum_{d}_vs_einsum_fp32": noise}
  checks = {}
  for impl, dt in v.checks:
    key, ref_key = f"{impl}_{dt}", f"einsum_{dt}"
    entry: dict[str, Any] = {"impl": impl, "dtype": dt, "reference": ref_key}
    if "loss" not in got[key] or "loss" not in got[ref_key]:
      bad = got[key] if "loss" not in got[key] else got[ref_key]
      entry.update(status=bad["status"], error=bad["error"])
    else:
      d = diff(got[key], got[ref_key])
      tol = floors[dt]
      ok = (d["loss_rel_diff"] <= tol["loss_rel_tol"]
            and max(d["readout_rel_l2"], d["obs_rel_l2"]) <= tol["tokens_rel_tol"])
      entry.update(status="ok", match=bool(ok), loss=got[key]["loss"],
                   loss_reference=got[ref_key]["loss"], **d,
                   loss_rel_tol=tol["loss_rel_tol"], tokens_rel_tol=tol["tokens_rel_tol"])
    checks[key] = entry
  return {"losses": {k: g.get("loss") for k, g in got.items()}, "tolerances": floors,
          "checks": checks}


RUNNERS = {"sample_latency": bench_sample_latency, "sample_throughput": bench_sample_throughput,
           "train": bench_train, "loss_check": bench_loss_check}


def _first_line(e: BaseException) -> str:
  lines = [s for s in str(e).strip().splitlines() if s.strip()]
  return f"{type(e).__name__}: {lines[0] if lines else ''}"[:300]


def _is_oom(e: BaseException) -> bool:
  s = str(e)
  return "RESOURCE_EXHAUSTED" in s or "out of memory" in s.lower()


def summary(row: dict) -> str:
  """One short cell / progress string for a finished row."""
  if row["status"] != "ok":
    return {"oom": "OOM", "skipped": "skipped"}.get(row["status"], "error")
  k = row["kind"]
  if k == "sample_latency":
    return f"{row['latency_ms_median']:.2f} ms"
  if k == "sample_throughput":
    return f"{row['samples_per_s']:,.0f}/s"
  if k == "train":
    mfu = f", MFU {100 * row['mfu']:.1f}%" if row.get("mfu") else ""
    return f"{row['step_ms']:.1f} ms{mfu}"
  cells = []
  for c in row["checks"].values():
    if c["status"] == "ok":
      tok = max(c["readout_rel_l2"], c["obs_rel_l2"])
      cells.append(f"{c['impl']} {'ok' if c['match'] else 'MISMATCH'} ({tok:.0e})")
    else:
      cells.append(f"{c['impl']} {c['status']}")
  return ", ".join(cells)


def detail(row: dict) -> str:
  k = row["kind"]
  if k == "sample_latency":
    s = (f"median {row['latency_ms_median']:.3f} ms (p10 {row['latency_ms_p10']:.3f}, p90 "
         f"{row['latency_ms_p90']:.3f}) over {row['iters']} calls, first call "
         f"{row['compile_s']:.1f} s")
    if "latency_ms_host_inputs_median" in row:
      s += f", numpy inputs {row['latency_ms_host_inputs_median']:.3f} ms"
    return s
  if k == "sample_throughput":
    tf = f", {row['tflops_achieved']:.1f} TFLOP/s" if row.get("tflops_achieved") else ""
    return (f"{row['samples_per_s']:,.1f} samples/s ({row['call_ms']:.1f} ms/call{tf}), "
            f"first call {row['compile_s']:.1f} s")
  if k == "train":
    x = (f", XLA {row['xla_flops_per_step'] / 1e12:.2f} TFLOP/step = MFU "
         f"{100 * row['mfu_xla']:.1f}%" if row.get("mfu_xla") else ", XLA FLOPs n/a")
    m = (f", {row['tflops_achieved']:.1f} TFLOP/s, MFU {100 * row['mfu']:.1f}%"
         if row.get("mfu") else "")
    return (f"{row['step_ms']:.2f} ms/step{m}{x}, loss {row['loss_first']:.4f}->"
            f"{row['loss_last']:.4f}, compile {row['compile_s']:.1f} s")
  parts = []
  for c in row["checks"].values():
    if c["status"] == "ok":
      tok = max(c["readout_rel_l2"], c["obs_rel_l2"])
      parts.append(f"{c['impl']}/{c['dtype']} vs {c['reference']}: dloss {c['loss_rel_diff']:.1e}"
                   f" (tol {c['loss_rel_tol']:.0e}), tokens {tok:.1e} (tol "
                   f"{c['tokens_rel_tol']:.0e}) {'ok' if c['match'] else 'MISMATCH'}")
    else:
      parts.append(f"{c['impl']}/{c['dtype']}: {c['status']} ({c['error']})")
  return "; ".join(parts)


def markdown_table(rows: list[dict], presets: Sequence[str], order: Sequence[str]) -> str:
  by = {(r["preset"], r["label"]): r for r in rows}
  lines = ["| measurement | " + " | ".join(presets) + " |",
           "|---|" + "---|" * len(presets)]
  for label in order:
    cells = [summary(by[(p, label)]) if (p, label) in by else "" for p in presets]
    lines.append(f"| {label} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


# ---- main ------------------------------------------------------------------------------------


def parse_args(argv: Optional[Sequence[str]]) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--presets", default=None, help="comma-separated (default octo_base; "
                 "--quick: octo_tiny)")
  p.add_argument("--out", default=None, help="JSON file for all numbers")
  p.add_argument("--quick", action="store_true",
                 help="CPU smoke: octo_tiny with 1 layer, batch 1, 1-2 iters, fast compile")
  p.add_argument("--peak-tflops", type=float, default=989.0,
                 help="peak for MFU (989 = H100 SXM bf16 dense)")
  p.add_argument("--latency-batch", type=int, default=None)
  p.add_argument("--throughput-batch", type=int, default=None)
  p.add_argument("--train-batches", default=None, help="comma-separated (default 16,256)")
  p.add_argument("--latency-iters", type=int, default=None, help="timed calls (default 50)")
  p.add_argument("--host-input-iters", type=int, default=None, help="latency with numpy inputs")
  p.add_argument("--throughput-iters", type=int, default=None)
  p.add_argument("--train-iters", type=int, default=None)
  p.add_argument("--warmup", type=int, default=None)
  p.add_argument("--time-budget-s", type=float, default=None,
                 help="skip variants starting after this many seconds (0 = no limit)")
  p.add_argument("--num-layers", type=int, default=None,
                 help="override the transformer depth (default: the preset's; --quick: 1)")
  p.add_argument("--fast-compile", action=argparse.BooleanOptionalAction, default=None,
                 help="XLA backend optimisation off for train / loss-check programs (--quick)")
  p.add_argument("--profile-dir", default=None,
                 help="also trace --profile-steps train steps per train row with jax.profiler "
                      "into DIR/<label>, and report the device's busy fraction and top kernels")
  p.add_argument("--profile-steps", type=int, default=3)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--rows", default=None,
                 help="only these variants, comma-separated kind:batch[:dtype[:impl[:remat]]]: "
                      "kind sample_latency|sample_throughput|train, dtype bf16|fp32 (default "
                      "bf16), impl cudnn|xla|einsum (default cudnn), e.g. "
                      "train:256:bf16:cudnn,train:256:bf16:xla:remat (default: the plan)")
  args = p.parse_args(argv)
  if args.rows is not None:
    try:
      parse_rows(args.rows)
    except ValueError as e:
      p.error(f"--rows: {e}")
  defaults = dict(presets="octo_base", latency_batch=1, throughput_batch=256,
                  train_batches="16,256", latency_iters=50, host_input_iters=20,
                  throughput_iters=10, train_iters=10, warmup=3, time_budget_s=190.0,
                  num_layers=0, fast_compile=False)
  if args.quick:
    defaults.update(presets="octo_tiny", latency_batch=1, throughput_batch=1, train_batches="1",
                    latency_iters=2, host_input_iters=1, throughput_iters=2, train_iters=1,
                    warmup=1, time_budget_s=0.0, num_layers=1, fast_compile=True)
  for k, val in defaults.items():
    if getattr(args, k) is None:
      setattr(args, k, val)
  if args.profile_steps < 1:
    p.error(f"--profile-steps {args.profile_steps}: need at least 1")
  args.presets = [s.strip() for s in args.presets.split(",") if s.strip()]
  args.train_batches = [int(s) for s in str(args.train_batches).split(",") if s.strip()]
  return args


def main(argv: Optional[Sequence[str]] = None) -> dict:
  global _T0
  _T0 = t_start = time.perf_counter()
  warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
  args = parse_args(argv)
  dev = jax.devices()[0]
  meta = {"device_kind": dev.device_kind, "platform": dev.platform,
          "device_count": jax.device_count(), "jax_version": jax.__version__,
          "jaxlib_version": _version("jaxlib"),
          "flax_version": _version("flax"), "optax_version": _version("optax"),
          "python": platform.python_version(), "host": platform.node(),
          "peak_tflops": args.peak_tflops, "args": dict(vars(args)),
          "xla_flags": os.environ.get("XLA_FLAGS", ""),  # flag sweeps differ only here
          "param_grads": param_grads_impl(),  # $MJX_OCTO_PARAM_GRADS
          "sample_gemm": sample_gemm(),  # $MJX_OCTO_SAMPLE_GEMM: the sampling rows' XLA options
          "anchor_official_octo_base_rtx4090_ms": ANCHOR_4090_MS,
          "goal_h100_latency_ms": GOAL_H100_MS,
          "notes": ["language as precomputed T5 embeddings: T5 is neither timed nor loaded",
                    "MFU = analytic model FLOPs (3x forward) / step time / peak_tflops",
                    "latency = median of single block_until_ready'd sample_actions calls"]}
  log(f"device {dev.device_kind} ({dev.platform}), jax {jax.__version__}, "
      f"peak {args.peak_tflops:g} TFLOP/s for MFU, presets {args.presets}, "
      f"param grads {param_grads_impl()}, sample GEMM options {sample_gemm()}")
  kind = dev.device_kind
  if dev.platform == "gpu" and ("PCIe" in kind or not any(k in kind for k in ("H100", "H200"))):
    log(f"note: --peak-tflops {args.peak_tflops:g} is the H100 SXM bf16 dense peak; pass this "
        f"device's ({dev.device_kind}) for a meaningful MFU")
  variants = plan(args)
  order = list(dict.fromkeys(v.label for v in variants))
  # the headline (priority-1) variants of every preset first, then the comparisons
  work = [(p, v) for prio in sorted({v.priority for v in variants})
          for p in args.presets for v in variants if v.priority == prio]
  ctxs: dict[str, Any] = {}
  preset_info: dict[str, dict] = {}
  rows: list[dict] = []
  while work:
    preset, v = work.pop(0)
    row = {"preset": preset, "label": v.label, "kind": v.kind, "batch": v.batch,
           "dtype": v.dtype, "attention_impl": v.impl, "remat": v.remat, "priority": v.priority}
    elapsed = time.perf_counter() - t_start
    if args.time_budget_s and elapsed > args.time_budget_s:
      row.update(status="skipped", error=f"time budget {args.time_budget_s:g} s used up")
      rows.append(row)
      log(f"{preset} {v.label}: skipped (time budget)")
      continue
    if preset not in ctxs:
      try:
        log(f"{preset}: building model")
        ctxs[preset] = setup_preset(preset, args.seed, args.num_layers)
        c = ctxs[preset]
        preset_info[preset] = {"params": c.n_params, "tokens": c.flops.get("tokens"),
                               "setup_s": c.setup_s, "flops": c.flops}
        fl = (f"{c.flops['tokens']} tokens, {c.flops['fwd_per_example'] / 1e9:.1f} GFLOP "
              f"fwd/example, " if "tokens" in c.flops else "")
        log(f"{preset}: {c.n_params:,} params (no T5), {fl}setup {c.setup_s:.1f} s")
      except Exception as e:  # noqa: BLE001
        ctxs[preset] = e
        preset_info[preset] = {"error": _first_line(e)}
        log(f"{preset}: setup FAILED {_first_line(e)}")
    ctx = ctxs[preset]
    if isinstance(ctx, Exception):
      row.update(status="error", error=f"setup: {_first_line(ctx)}")
      rows.append(row)
      continue
    t0 = time.perf_counter()
    log(f"{preset} {v.label}: running")
    try:
      row.update(RUNNERS[v.kind](ctx, v, args))
      row["status"] = "ok"
    except Exception as e:  # noqa: BLE001 - every variant is independent
      row.update(status="oom" if _is_oom(e) else "error", error=_first_line(e))
    gc.collect()
    row["wall_s"] = time.perf_counter() - t0
    rows.append(row)
    if args.out:  # each row as it lands: a stage cut off mid-run keeps the rows before it
      write_json(args.out, {"meta": {**meta, "complete": False}, "presets": preset_info,
                            "rows": rows})
    if row["status"] == "ok":
      log(f"{preset} {v.label}: {detail(row)} [{row['wall_s']:.1f} s]")
    else:
      log(f"{preset} {v.label}: {row['status'].upper()} {row['error']} [{row['wall_s']:.1f} s]")
      if row["status"] == "error" and v.impl != "einsum" and v.kind != "loss_check":
        # the fused attention is unavailable: measure the einsum twins next, not last
        twins = [w for w in work if w[0] == preset and w[1].impl == "einsum" and
                 (w[1].kind, w[1].batch, w[1].dtype) == (v.kind, v.batch, v.dtype)]
        work = twins + [w for w in work if w not in twins]

  table = markdown_table(rows, args.presets, order)
  meta.update(total_s=time.perf_counter() - t_start, complete=True)
  result = {"meta": meta, "presets": preset_info, "rows": rows, "table": table}
  if args.out:
    write_json(args.out, result)
  print("", flush=True)
  failures: dict[tuple, list[str]] = {}
  for r in rows:
    if r["status"] != "ok":
      failures.setdefault((r["preset"], r["status"], r.get("error", "")), []).append(r["label"])
  for (preset, status, err), labels in failures.items():
    what = labels[0] if len(labels) == 1 else f"{len(labels)} variants"
    print(f"- {preset} {what}: {status}: {err[:200]}")
  lat = [r for r in rows if r["kind"] == "sample_latency" and r["status"] == "ok"]
  lat = [r for r in lat if r["preset"] == "octo_base"] or lat
  if lat:
    best = min(lat, key=lambda r: r["latency_ms_median"])
    print(f"latency anchor: official octo-base {ANCHOR_4090_MS:g} ms on an RTX 4090, goal "
          f"<= {GOAL_H100_MS:g} ms on H100; best here {best['preset']} {best['label']}: "
          f"{best['latency_ms_median']:.2f} ms. T5 not timed (precomputed embeddings).")
  print(f"total {meta['total_s']:.0f} s{'; JSON: ' + args.out if args.out else ''}")
  print(f"device: {dev.device_kind} ({dev.platform}) | jax {jax.__version__} | MFU peak "
        f"{args.peak_tflops:g} TFLOP/s (--peak-tflops; bf16 dense, also for fp32 rows)\n")
  print(table, flush=True)
  return result


def _version(pkg: str) -> Optional[str]:
  try:
    from importlib.metadata import version
    return version(pkg)
  except Exception:  # noqa: BLE001
    return None


if __name__ == "__main__":
  # more of the GPU for the batch-256 steps (read when the backend starts, i.e. later)
  os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.9")
  main()
