"""Finetune Octo on a demo dataset and evaluate it closed loop: ``python -m train.octo_ft``.

  python -m train.octo_ft --dataset runs/demos --num-envs 16           # seed recipe, from scratch
  python -m train.octo_ft --pretrained ~/octo-small-1.5 --num-envs 256  # backbone in, head swapped
  python -m train.octo_ft --preset ft_octo_recipe --model octo_base     # Octo's optimiser recipe
  python -m train.octo_ft --preset ft_cpu --dataset runs/demos_cpu     # tiny, on CPU
  python -m train.octo_ft --val-episodes 30 ...   # + val_loss on 30 demos it never trains on

Everything is checked before training: the dataset against the model (action dim,
cameras and their shapes), a ``--pretrained`` checkpoint's cameras, and a checkpoint
in ``--out`` being resumed. Rerunning the same command resumes from ``--out``.
The model's input image sizes are its own (the preset's ``resize_size``, or the
checkpoint's example batch); dataset frames of other sizes are resized on the device
in the train step, and the eval policy resizes rendered frames the same way.

Outputs (``--out``): ``config.json`` (this run), ``model/`` (model config, example
batch, action statistics), ``checkpoints/<step>`` (orbax train states),
``metrics.jsonl``, ``tb/`` (TensorBoard: loss, lr, grad_norm, steps_per_s, val_loss
with ``--val-episodes``/``--val-dataset``, eval_success), ``eval/step_<n>.json``
(closed-loop results with every episode),
``export/`` (the final model in the octo layout, loadable by ``OctoModel.load_pretrained``
and ``train.eval --policy octo``), ``episodes.mp4`` and ``results.json``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_octo.compilation import enable_compile_cache, sample_gemm, sample_gemm_asked
from mjx_octo.config import cli, to_dict, write_json, write_text_atomic
from mjx_octo.finetune import checkpointing as ckpt_lib
from mjx_octo.finetune import data as data_lib
from mjx_octo.finetune import parallel
from mjx_octo.finetune.config import FinetuneConfig
from mjx_octo.finetune.optim import count_params, make_optimizer, merge_frozen, split_frozen
from mjx_octo.finetune.resize import ResizeError, check_resizable, describe, image_sizes_of
from mjx_octo.finetune.state import TrainState, create_state, step_keys
from mjx_octo.finetune.step import compute_dtype, jit_step, make_train_step, scan_steps
from mjx_octo.finetune.validation import ValSplitError, hold_out, make_val_loss, make_val_set

log = logging.getLogger("octo_ft")
ENV_ACTION_DIM = 7


class InputMismatch(ValueError):
  """The dataset, model preset, pretrained checkpoint or resumed checkpoint do not fit."""


class Diverged(RuntimeError):
  """A non-finite loss: the run stops and keeps its last good checkpoint."""


# ------------------------------------------------------------------ model and inputs


def _tokenizer_cameras(model_config: Mapping[str, Any]) -> dict[str, list[str]]:
  """{tokenizer: [image keys it reads]} for the ImageTokenizers of a model config."""
  out = {}
  for name, spec in model_config["observation_tokenizers"].items():
    if spec.get("name") == "ImageTokenizer":
      out[name] = [k for k in spec.get("kwargs", {}).get("obs_stack_keys", ())]
  return out


def model_input_shapes(cfg: FinetuneConfig, base: Mapping[str, Any] | None = None,
                       pre_batch: Mapping[str, Any] | None = None
                       ) -> dict[str, tuple[int, ...]]:
  """{"image_<cam>": (H, W, C)} the model reads: a ``--pretrained`` checkpoint's example batch
  (its sizes fix the token counts), else the preset's ``resize_size`` (256/128 by default)."""
  from mjx_octo.octo import load_config
  from mjx_octo.octo import checkpoint as octo_ckpt
  from mjx_octo.octo.presets import resize_sizes

  if cfg.pretrained:
    return image_sizes_of(pre_batch if pre_batch is not None
                          else octo_ckpt.read_example_batch(cfg.pretrained))
  base = base if base is not None else load_config(cfg.model)
  return {f"image_{cam}": (h, w, 3) for cam, (h, w) in resize_sizes(base).items()}


def model_config_for(cfg: FinetuneConfig, base: Mapping[str, Any], arrays: data_lib.DemoArrays,
                     where: str, model_shapes: Mapping[str, Sequence[int]] | None = None
                     ) -> dict[str, Any]:
  """``base`` (a preset or a pretrained config) fitted to this run: cameras, window, head.

  Image sizes stay the model's (``model_shapes``, default ``model_input_shapes``): the
  dataset's frames are resized to them in the step, logged once per camera.
  """
  config = copy.deepcopy(dict(base))
  model = config["model"]
  cams = {f"image_{c}" for c in cfg.cameras}
  kept = {}
  for name, spec in model["observation_tokenizers"].items():
    keys = _tokenizer_cameras({"observation_tokenizers": {name: spec}}).get(name)
    if keys is None or any(k in cams for k in keys):
      kept[name] = spec
    else:
      log.info("model: dropping observation tokenizer %r (%s not in --cameras)", name, keys)
  low = {n for n, spec in kept.items() if spec.get("name") == "LowdimObsTokenizer"}
  if cfg.proprio == "none":
    for name in sorted(low):
      log.info("model: dropping observation tokenizer %r (--proprio none)", name)
      del kept[name]
  elif not low:
    # octo's finetuning example's tokenizer: one token per (normalised) dim, no binning
    kept["proprio"] = {"module": "octo.model.components.tokenizers", "name": "LowdimObsTokenizer",
                       "args": [], "kwargs": {"obs_keys": ["proprio"], "n_bins": 256,
                                              "bin_type": "normal", "low": -2.0, "high": 2.0}}
  elif any(kept[n].get("kwargs", {}).get("obs_keys") != ["proprio"] for n in low):
    raise InputMismatch(f"{where}: the model's low-dim tokenizers {sorted(low)} read other keys "
                        "than ['proprio']; --proprio feeds only 'proprio'")
  model["observation_tokenizers"] = kept
  read = {k for keys in _tokenizer_cameras(model).values() for k in keys}
  missing = sorted(read - set(arrays.images))
  if missing:
    raise InputMismatch(f"{where}: the model reads {missing}, which --cameras {list(cfg.cameras)} "
                        f"or the dataset do not provide (dataset gives {sorted(arrays.images)})")
  unused = sorted(set(arrays.images) - read)
  if unused:
    raise InputMismatch(f"{where}: no image tokenizer reads {unused}; drop them from --cameras")
  head = model["heads"]["action"]
  kw = dict(head.get("kwargs", {}))
  if kw.get("action_dim", ENV_ACTION_DIM) != arrays.action_dim:
    raise InputMismatch(
        f"{where}: the action head has action_dim {kw.get('action_dim')} but the dataset's "
        f"actions are {arrays.action_dim}-dim (action.npy {tuple(arrays.actions.shape)})")
  kw["action_horizon"] = cfg.action_horizon
  head["kwargs"] = kw
  if cfg.window > int(model.get("max_horizon", 10)):
    raise InputMismatch(f"{where}: --window {cfg.window} exceeds the model's max_horizon "
                        f"{model.get('max_horizon')}")
  config["window_size"] = cfg.window
  if model_shapes is None:
    model_shapes = model_input_shapes(cfg, base)
  sizes = {}
  for k, shape in arrays.image_shapes().items():
    model = tuple(model_shapes.get(k, shape))
    try:
      check_resizable(k, shape, model, where)
    except ResizeError as e:
      raise InputMismatch(str(e)) from None
    sizes[k[len("image_"):]] = list(model[:2])
    log.info("images: %s", describe(k, shape, model))
  config.setdefault("dataset_kwargs", {}).setdefault("frame_transform_kwargs", {})[
      "resize_size"] = sizes
  config["finetune"] = {"instruction": cfg.instruction, "cameras": list(cfg.cameras),
                        "proprio": cfg.proprio,
                        "model": cfg.model if not cfg.pretrained else None,
                        "pretrained": cfg.pretrained, "dataset": str(cfg.dataset)}
  return config


def check_dataset(arrays: data_lib.DemoArrays, cfg: FinetuneConfig, where: str) -> None:
  if arrays.action_dim != ENV_ACTION_DIM and cfg.num_envs > 0:
    raise InputMismatch(f"{where}: actions are {arrays.action_dim}-dim but the FrankaReach env "
                        f"takes {ENV_ACTION_DIM} joint deltas (closed-loop eval needs them)")
  for k, shape in arrays.image_shapes().items():
    if len(shape) != 3 or shape[-1] != 3:
      raise InputMismatch(f"{where}: {k} frames are {shape}, expected (H, W, 3)")


def split_validation(cfg: FinetuneConfig, arrays: data_lib.DemoArrays, where: str
                     ) -> tuple[data_lib.DemoArrays, data_lib.DemoArrays | None, str]:
  """(train arrays, val arrays or None, where the val demos come from)."""
  if cfg.val_episodes:
    try:
      train, val = hold_out(arrays, cfg.val_episodes, where)
    except ValSplitError as e:
      raise InputMismatch(str(e)) from None
    return train, val, f"{where} (its last {cfg.val_episodes} episodes, held out of training)"
  if not cfg.val_dataset:
    return arrays, None, ""
  from mjx_octo.dataset import load_dataset
  if Path(cfg.val_dataset).expanduser().resolve() == Path(where).resolve():
    raise InputMismatch(f"--val-dataset {cfg.val_dataset} is --dataset itself, so nothing would "
                        "be held out; use --val-episodes N to hold out its last N episodes")
  try:
    vds = load_dataset(cfg.val_dataset, verify="fast")
  except Exception as e:  # noqa: BLE001 - any unreadable dataset: name the flag
    raise InputMismatch(f"--val-dataset: {e}") from None
  vwhere = f"--val-dataset {vds.path}"
  try:
    val = data_lib.from_dataset(vds, cfg.cameras, cfg.proprio)
  except ValueError as e:
    raise InputMismatch(f"{vwhere}: {e}") from None
  if val.action_dim != arrays.action_dim:
    raise InputMismatch(f"{vwhere}: actions are {val.action_dim}-dim, --dataset {where}'s are "
                        f"{arrays.action_dim}-dim")
  if val.image_shapes() != arrays.image_shapes():
    raise InputMismatch(f"{vwhere}: frames {val.image_shapes()} differ from --dataset {where}'s "
                        f"{arrays.image_shapes()}; render both the same way")
  return arrays, val, str(vds.path)


def check_pretrained_cameras(pre_batch: Mapping[str, Any], arrays: data_lib.DemoArrays,
                             where: str) -> None:
  """A pretrained model's image sizes fix its token counts; dataset frames of other heights
  and widths are resized to them, but a camera no resize can fit (rank, channels) is refused."""
  model = image_sizes_of(pre_batch)
  for k, shape in arrays.image_shapes().items():
    if k in model:
      try:
        check_resizable(k, shape, model[k], f"{where}/example_batch.msgpack")
      except ResizeError as e:
        raise InputMismatch(f"{e} (the dataset's frames)") from None


def lowdim_dims(arrays: data_lib.DemoArrays) -> dict[str, int]:
  return {"proprio": arrays.proprio_dim} if arrays.proprio is not None else {}


def build_model(cfg: FinetuneConfig, arrays: data_lib.DemoArrays, dtype: Any,
                statistics: Mapping[str, Any], attention_impl: str = "einsum"
                ) -> tuple[Any, str]:
  """(OctoModel, how it was initialised). Shapes are checked before anything is built."""
  from mjx_octo.octo import OctoModel, load_config, make_example_batch, swap_head
  from mjx_octo.octo import checkpoint as octo_ckpt

  rng = jax.random.PRNGKey(cfg.seed)
  if cfg.pretrained:
    where = f"--pretrained {cfg.pretrained}"
    pre_config = octo_ckpt.read_config(cfg.pretrained)
    pre_batch = octo_ckpt.read_example_batch(cfg.pretrained)
    check_pretrained_cameras(pre_batch, arrays, where)
    pre_low = pre_batch.get("observation", {}).get("proprio")
    if pre_low is not None and arrays.proprio is not None and \
        int(np.shape(pre_low)[-1]) != arrays.proprio_dim:
      raise InputMismatch(f"{where}: the checkpoint's proprio input is {np.shape(pre_low)[-1]}-dim "
                          f"but --proprio {cfg.proprio} gives {arrays.proprio_dim}; pick the "
                          "--proprio it was trained with, or none")
    config = model_config_for(cfg, pre_config, arrays, where,
                              model_input_shapes(cfg, pre_config, pre_batch))
    batch = make_example_batch(config, window_size=cfg.window, lowdim_dims=lowdim_dims(arrays))
    model, report = swap_head(cfg.pretrained, config, batch, reinit=("heads_action/*",), rng=rng,
                              dataset_statistics=dict(statistics), dtype=dtype,
                              attention_impl=attention_impl, remat=cfg.remat)
    how = (f"--pretrained {cfg.pretrained}: backbone loaded, action head swapped "
           f"(horizon {cfg.action_horizon}, dim {arrays.action_dim}); {report.summary()}")
    return model, how
  where = f"--model {cfg.model}"
  config = model_config_for(cfg, load_config(cfg.model), arrays, where)
  batch = make_example_batch(config, window_size=cfg.window, lowdim_dims=lowdim_dims(arrays))
  model = OctoModel.from_config(config, batch, text_processor="config", rng=rng,
                                dataset_statistics=dict(statistics), dtype=dtype,
                                attention_impl=attention_impl, remat=cfg.remat)
  return model, f"no pretrained weights: training from scratch ({cfg.model})"


def sequence_length(model: Any) -> int:
  """Tokens the transformer attends over, from the output groups' shapes (no compute)."""
  obs, task = model.example_batch["observation"], model.example_batch["task"]
  out = jax.eval_shape(lambda p: model.module.apply(
      {"params": p}, obs, task, obs["timestep_pad_mask"], train=False, method="octo_transformer"),
      model.params)
  n = 0
  for name, group in out.items():
    if name in ("task", "obs"):
      continue
    shape = group.tokens.shape
    n += shape[1] if len(shape) == 3 else shape[1] * shape[2]
  return n


def choose_attention(cfg: FinetuneConfig, model: Any, dtype: Any, per_device: int) -> Any:
  """Resolve ``--attention-impl auto`` (probing cuDNN) and rebuild the module if it changes."""
  from mjx_octo.octo import OctoModule
  from mjx_octo.finetune.step import attention_supported

  impl = cfg.attention_impl
  gpu = jax.default_backend() == "gpu"
  if impl == "auto":
    impl = "einsum"
    if gpu:
      tk = model.config["model"]["transformer_kwargs"]
      heads = int(tk["num_attention_heads"])
      width = int(model.config["model"]["token_embedding_size"])
      ok, why = attention_supported("cudnn", per_device, sequence_length(model), heads,
                                    width // heads, dtype)
      impl = "cudnn" if ok else "xla"
      if not ok:
        log.warning("cuDNN fused attention unavailable here (%s): using XLA attention", why)
  log.info("attention: %s", impl)
  if impl != "einsum":
    module = OctoModule.from_model_config(model.config["model"], dtype=dtype,
                                          attention_impl=impl, remat=cfg.remat,
                                          t5_configs=model.t5_configs)
    model = model.replace(module=module)
  return model


def frozen_fingerprint(frozen: Any) -> list[float]:
  """Sum of squares per frozen leaf: resuming must see the very same frozen params."""
  leaves = jax.tree.leaves(frozen)
  return [float(jnp.sum(jnp.square(jnp.asarray(x, jnp.float32)))) for x in leaves]


def run_meta(cfg: FinetuneConfig, arrays: data_lib.DemoArrays,
             model_shapes: Mapping[str, Sequence[int]] | None = None) -> dict[str, Any]:
  """What a checkpoint records about its run (``check_meta`` compares it on resume).

  ``image_shapes`` are the model's input shapes (structural: they fix the token counts);
  ``dataset_image_shapes`` only earn a note when they change (frames are resized).
  """
  data_shapes = arrays.image_shapes()
  model_shapes = dict(model_shapes or {})
  return {"action_dim": arrays.action_dim, "action_horizon": cfg.action_horizon,
          "window": cfg.window, "cameras": list(cfg.cameras), "proprio": cfg.proprio,
          "image_shapes": {k: list(model_shapes.get(k, v)) for k, v in data_shapes.items()},
          "dataset_image_shapes": {k: list(v) for k, v in data_shapes.items()},
          "model": cfg.pretrained or cfg.model, "seed": cfg.seed, "batch_size": cfg.batch_size,
          "num_frames": arrays.num_frames, "dataset": str(cfg.dataset),
          "train_episodes": len(arrays.episode_starts), "optim": dataclasses.asdict(cfg.optim)}


# ------------------------------------------------------------------ eval


class Evaluator:
  """Closed-loop eval of the current params; one renderer and one compiled policy per run."""

  def __init__(self, cfg: FinetuneConfig, model: Any, tasks: Any, mean: np.ndarray,
               std: np.ndarray, image_shapes: Mapping[str, Sequence[int]], out: Path, tb: Any):
    self.cfg, self.model, self.tasks, self.mean, self.std = cfg, model, tasks, mean, std
    self.image_shapes = image_shapes
    self.out, self.tb = out, tb
    self._renderer = None
    self.history: list[dict[str, Any]] = []

  def renderer(self):
    if self._renderer is None:
      from render.batch_renderer import BatchRenderer
      backend = self.cfg.gl_backend or os.environ.get("MUJOCO_GL") or (
          "egl" if jax.default_backend() == "gpu" else "osmesa")
      p = self.image_shapes.get("image_primary", (256,))[0]
      w = self.image_shapes.get("image_wrist", (128,))[0]
      from mjx_octo.finetune.policy import render_look
      look = render_look(self.model.config) or {}
      self._renderer = BatchRenderer(num_workers=self.cfg.render_workers, backend=backend,
                                     overhead_size=int(p), wrist_size=int(w),
                                     readback=self.cfg.render_readback, **look)
    return self._renderer

  def __call__(self, params: Any, step: int, final: bool) -> dict[str, Any]:
    from mjx_octo.evaluation.closed_loop import run_closed_loop
    from mjx_octo.finetune.policy import policy_from_model

    cfg = self.cfg
    params = parallel.local_copy(params)  # uncommitted, as train.eval's loaded checkpoints are
    policy = policy_from_model(self.model, params, actions_per_chunk=cfg.actions_per_chunk,
                               sampler=cfg.sampler, num_samples=cfg.eval_num_samples,
                               tasks=self.tasks, stats=(self.mean, self.std), name="octo",
                               info={"training": f"finetuned {step} steps"})
    t0 = time.perf_counter()
    res = run_closed_loop(policy, cfg.num_envs, cfg.eval_seed, renderer=self.renderer(),
                          max_steps=cfg.eval_max_steps, progress=sys.stderr.isatty(),
                          checkpoint_step=step)
    summary = res.summary()
    episodes = [{"episode": r.episode, "start_distance": r.start_distance,
                 "result": "SUCCESS" if r.success else "TIMEOUT", "steps": r.steps,
                 "final_distance": r.final_distance, "min_distance": r.min_distance}
                for r in res.records()]
    doc = {"step": step, "final": final, "summary": summary, "episodes": episodes,
           "render": self.renderer().look,
           "sampler": cfg.sampler, "num_samples": cfg.eval_num_samples,
           "wall_s": time.perf_counter() - t0}
    if jax.process_index() == 0:
      write_json(self.out / "eval" / f"step_{step:07d}.json", doc)
      if self.tb is not None:
        self.tb.add_scalar("eval_success", float(summary["success_rate"]), step)
      if final and cfg.video_episodes > 0:
        from mjx_octo.evaluation import video
        path, _ = video.write_episodes_video(self.out / "episodes.mp4", [res], self.renderer(),
                                             k=cfg.video_episodes)
        doc["video"] = str(path)
    rate = summary["success_rate"]
    log.info("eval @ step %d: success %.1f%% (%d/%d), mean steps to success %s, %.1fs", step,
             100 * rate, int(res.success.sum()), res.num_envs,
             "—" if summary.get("mean_steps") is None else f"{summary['mean_steps']:.1f}",
             doc["wall_s"])
    self.history.append({"step": step, **{k: summary.get(k) for k in (
        "success_rate", "ci_low", "ci_high", "mean_steps", "median_steps", "episodes_per_s")}})
    return doc

  def close(self) -> None:
    if self._renderer is not None:
      self._renderer.close()
      self._renderer = None


# ------------------------------------------------------------------ the run


def _setup_logging() -> None:
  """INFO lines of this run on stdout, whatever another module did to the root logger."""
  for name, tag in (("octo_ft", "octo_ft"), ("mjx_octo.finetune", "finetune")):
    lg = logging.getLogger(name)
    if not any(getattr(h, "_mjx_octo_ft", False) for h in lg.handlers):
      h = logging.StreamHandler(sys.stdout)
      h.setFormatter(logging.Formatter(f"[{tag}] %(message)s"))
      h._mjx_octo_ft = True
      lg.addHandler(h)
    lg.setLevel(logging.INFO)
    lg.propagate = False
  for noisy in ("absl", "jax._src.xla_bridge", "orbax", "jax._src.dispatch"):
    logging.getLogger(noisy).setLevel(logging.WARNING)


def run(cfg: FinetuneConfig) -> dict[str, Any]:
  """Train (or resume), checkpoint, evaluate, export; returns what results.json holds."""
  from mjx_octo.dataset import format as fmt
  from mjx_octo.dataset import load_dataset

  _setup_logging()
  t_start = time.perf_counter()
  cfg.validate()
  sample_gemm_asked()  # a bad $MJX_OCTO_SAMPLE_GEMM fails here, not in eval
  enable_compile_cache(cfg.compile_cache)
  parallel.maybe_initialize_distributed()  # before anything starts a JAX backend
  mesh = parallel.make_mesh()
  if (gemm := sample_gemm()) != "default":
    log.info("sampling programs (the eval policy's step) compile with XLA option set %r", gemm)
  per_device = parallel.check_batch_size(cfg.batch_size, mesh)
  out = Path(cfg.out)
  is_main = jax.process_index() == 0

  # ---- inputs, all checked before anything heavy
  ds = load_dataset(cfg.dataset, verify="fast")
  try:
    arrays = data_lib.from_dataset(ds, cfg.cameras, cfg.proprio)
  except ValueError as e:
    raise InputMismatch(str(e)) from e
  check_dataset(arrays, cfg, str(ds.path))
  num_episodes = len(arrays.episode_starts)  # the exported statistics are the whole dataset's
  arrays, val_arrays, val_source = split_validation(cfg, arrays, str(ds.path))
  meta = run_meta(cfg, arrays, model_input_shapes(cfg))
  if val_arrays is not None:  # a resume with other held-out demos gets a note
    meta["val"] = {"source": val_source, "windows": cfg.val_windows}
  meta["render"] = fmt.render_settings(ds.meta)  # a resume on re-rendered data gets a note
  ck = ckpt_lib.Checkpointer(out / "checkpoints", keep=cfg.keep)
  resume_step = ck.latest_step()
  if resume_step is not None:
    where = str(ck.directory / str(resume_step))
    if not cfg.resume:
      raise InputMismatch(f"{where}: --out {out} already holds checkpoints (up to step "
                          f"{resume_step}); resume (the default) or pick another --out")
    for note in ckpt_lib.check_meta(ck.restore_meta(resume_step), meta, where):
      log.warning("resume: %s", note)
  stats = ckpt_lib.dataset_statistics(arrays.action_stats, arrays.num_frames, num_episodes,
                                      arrays.proprio_stats)
  low_norm = (data_lib.proprio_norm(arrays.proprio_stats) if arrays.proprio is not None
              else None)
  mean = np.asarray(arrays.action_stats["mean"], np.float32)
  std = np.asarray(arrays.action_stats["std"], np.float32)

  dtype = compute_dtype(cfg.bf16)
  t_build = time.perf_counter()
  model, how = build_model(cfg, arrays, dtype, stats)
  log.info("%s (model built in %.1f s)", how, time.perf_counter() - t_build)
  model.config["finetune"]["render"] = meta["render"]  # eval renders as the data was
  model = choose_attention(cfg, model, dtype, per_device)
  frozen_keys = tuple(cfg.optim.frozen_keys)
  counts = count_params(model.params, frozen_keys)
  log.info("params: %s trainable, %s frozen (%s); compute %s; %d device(s), %d per device",
           f"{counts['trainable']:,}", f"{counts['frozen']:,}", ", ".join(frozen_keys),
           jnp.dtype(dtype).name, mesh.size, per_device)

  # ---- state
  rep = parallel.replicated(mesh)
  tx, schedule = make_optimizer(cfg.optim, cfg.num_steps, frozen_keys)
  trainable, frozen = split_frozen(parallel.replicate(model.params, mesh), frozen_keys)
  meta["frozen_fingerprint"] = frozen_fingerprint(frozen)
  state = jax.jit(lambda p: create_state(p, tx, cfg.seed), out_shardings=rep)(trainable)
  del trainable
  start = 0
  if resume_step is not None:
    state = ck.restore_state(resume_step, state)
    saved = ck.restore_meta(resume_step)
    if saved.get("frozen_fingerprint") is not None and not np.allclose(
        saved["frozen_fingerprint"], meta["frozen_fingerprint"], rtol=1e-6):
      raise InputMismatch(f"{ck.directory / str(resume_step)}: the frozen params (T5) differ from "
                          "the ones this checkpoint was trained with (another --pretrained or "
                          "--seed?)")
    start = int(jax.device_get(state.step))
    log.info("resumed from %s at step %d", ck.directory / str(resume_step), start)

  # ---- data
  want = cfg.data_on_device
  fits, why = data_lib.images_fit_on_device(arrays.image_bytes(), cfg.device_memory_fraction)
  on_device = want == "yes" or (want == "auto" and fits)
  log.info("data: %d frames, %d train episodes; %s -> %s", arrays.num_frames,
           len(arrays.episode_starts), why,
           "images on device" if on_device else "host prefetch")
  if arrays.proprio is not None:
    log.info("proprio: %s, the first %d columns of state.npy, normalised by the dataset's "
             "mean/std (stored in dataset_statistics.json)", cfg.proprio, arrays.proprio_dim)
  data = data_lib.place_data(arrays, mean, std, rep, on_device, proprio=low_norm)
  from mjx_octo.finetune.policy import make_tasks
  tasks_host = make_tasks(model, cfg.instruction)
  tasks = parallel.replicate(tasks_host, mesh)

  # ---- step programs
  train_step = make_train_step(model.module, tx, schedule, batch_size=cfg.batch_size,
                               window=cfg.window, horizon=cfg.action_horizon, augment=cfg.augment,
                               mesh=mesh, frozen_keys=frozen_keys,
                               image_sizes=image_sizes_of(model.example_batch))
  single = jit_step(train_step, mesh)
  k = cfg.steps_per_call
  multi = jit_step(scan_steps(train_step, k), mesh) if k > 1 else None
  validate, val_info = None, None
  if val_arrays is not None:
    val_set = make_val_set(val_arrays, mean, std, num_windows=cfg.val_windows,
                           batch_size=cfg.batch_size, window=cfg.window,
                           horizon=cfg.action_horizon, mesh=mesh, source=val_source,
                           proprio=low_norm)
    val_fn = make_val_loss(model.module, mesh, cfg.batch_size, image_sizes_of(model.example_batch))
    val_info = {"source": val_set.source, "episodes": val_set.num_episodes,
                "frames": val_set.num_frames, "windows": val_set.num_windows}
    log.info("val_loss: %d fixed windows from %d episodes (%d frames) of %s", val_set.num_windows,
             val_set.num_episodes, val_set.num_frames, val_set.source)

    def validate(st: TrainState) -> float:
      return float(jax.device_get(val_fn(st.params, frozen, val_set.batch, tasks, cfg.seed)))
  prefetch = None
  if not on_device:
    sample = jax.jit(lambda rng, s: data_lib.sample_window_index(
        step_keys(rng, s)[0], data.index, cfg.batch_size, cfg.window, cfg.action_horizon))
    rng0 = state.rng
    prefetch = data_lib.HostPrefetcher(
        arrays.images, lambda s: sample(rng0, s),
        lambda x: parallel.put_batch(x, mesh, leading=1), depth=cfg.prefetch)

  # ---- outputs
  tb = None
  if is_main:
    out.mkdir(parents=True, exist_ok=True)
    trim_metrics(out / "metrics.jsonl", start)
    write_json(out / "config.json", to_dict(cfg))
    from mjx_octo.octo import checkpoint as octo_ckpt
    octo_ckpt.write_metadata(out / "model", model.config, model.example_batch, stats)
    ckpt_lib.write_frozen(out / "model", frozen)
    from tensorboardX import SummaryWriter
    tb = SummaryWriter(str(out / "tb"))
  # Eval runs on process 0 only (its own devices, no collectives); the others wait in the
  # next step's all-reduce.
  evaluator = Evaluator(cfg, model, tasks_host, mean, std, arrays.image_shapes(), out, tb) \
      if cfg.num_envs > 0 and is_main else None

  result: dict[str, Any] = {"status": "running", "init": how, "start_step": start,
                            "num_steps": cfg.num_steps, "devices": mesh.size,
                            "compute_dtype": jnp.dtype(dtype).name,
                            "data": "device" if on_device else "host-prefetch",
                            "device": jax.devices()[0].device_kind}
  if val_info is not None:
    result["val"] = val_info
  try:
    state, train_info = train_loop(cfg, state, frozen, single, multi, data, tasks, prefetch, ck,
                                   meta, start, tb, out, evaluator, is_main, validate)
    result.update(train_info)
    step = int(jax.device_get(state.step))
    if result["status"] in ("done", "time_limit"):
      ck.save(step, saveable(state), meta)
      ck.wait()
      full = merge_frozen(state.params, frozen)
      if is_main:
        model.config["finetune"]["steps"] = step
        ckpt_lib.export_pretrained(model, full, step, out / "export", stats)
        result["export"] = str(out / "export")
        log.info("exported %s (octo layout, with dataset_statistics)", out / "export")
      if evaluator is not None:
        final = evaluator(full, step, final=True)
        result["final_eval"] = final["summary"]
        result["video"] = final.get("video")
    if evaluator is not None:
      result["evals"] = evaluator.history
  except Diverged as e:
    result.update(status="diverged", error=str(e), last_checkpoint=ck.latest_step())
    log.error("%s", e)
  finally:
    if prefetch is not None:
      prefetch.close()
    if evaluator is not None:
      evaluator.close()
    ck.close()
    if tb is not None:
      tb.close()
  result["total_s"] = time.perf_counter() - t_start
  if is_main:
    write_json(out / "results.json", result)
  return result


def trim_metrics(path: Path, step: int) -> None:
  """On resume, drop rows logged after the checkpoint (a hard kill leaves them behind)."""
  if not path.exists():
    return
  keep = []
  for line in path.read_text().splitlines():
    try:
      if json.loads(line)["step"] <= step:
        keep.append(line)
    except (ValueError, KeyError, TypeError):
      continue
  write_text_atomic(path, "".join(f"{line}\n" for line in keep))


def saveable(state: TrainState) -> TrainState:
  """Where the step donates its input, save copies: an async save must not read buffers
  the next step reuses. (The state holds no frozen params: T5 alone would be 440 MB.)"""
  if jax.default_backend() != "cpu":
    return jax.tree.map(jnp.copy, state)
  return state


def train_loop(cfg: FinetuneConfig, state: TrainState, frozen: Any, single, multi, data, tasks,
               prefetch, ck: ckpt_lib.Checkpointer, meta: dict, start: int, tb, out: Path,
               evaluator, is_main: bool,
               validate: Callable[[TrainState], float] | None = None
               ) -> tuple[TrainState, dict[str, Any]]:
  from tqdm.auto import tqdm

  k = cfg.steps_per_call
  stop_at = cfg.num_steps if cfg.stop_at_step <= 0 else min(cfg.num_steps, cfg.stop_at_step)
  bounds = [cfg.log_every, cfg.checkpoint_every, cfg.eval_every, stop_at]
  chunks = list(data_lib.iter_steps(start, stop_at, k, bounds))
  if prefetch is not None:
    for c in chunks[:cfg.prefetch]:
      prefetch.schedule(*c)
  pending: list[tuple[int, int, Any]] = []  # dispatched, not yet checked
  acc = {"loss": 0.0, "grad_norm": 0.0, "n": 0}
  last = {"loss": None, "lr": None, "grad_norm": None, "val_loss": None}
  metrics_f = open(out / "metrics.jsonl", "a") if is_main else None
  t_log, steps_log, paused = time.perf_counter(), 0, 0.0
  t_train0, not_training_s = time.perf_counter(), 0.0  # evals and val passes: not training time
  status = "done"

  def off_the_clock(fn: Callable[[], Any]) -> Any:
    """Run an eval or a val pass: its time counts neither in steps/s nor in --time-limit-s."""
    nonlocal paused, not_training_s
    t0 = time.perf_counter()
    got = fn()
    dt = time.perf_counter() - t0
    paused += dt
    not_training_s += dt
    return got

  def resolve(keep_last: bool) -> None:
    """Fetch and check the metrics of dispatched calls (all but the newest if keep_last)."""
    nonlocal pending
    todo, pending = (pending[:-1], pending[-1:]) if keep_last else (pending, [])
    for first, n, m in todo:
      host = jax.device_get(m)
      loss = np.atleast_1d(np.asarray(host["loss"], np.float64))
      gn = np.atleast_1d(np.asarray(host["grad_norm"], np.float64))
      bad = np.flatnonzero(~(np.isfinite(loss) & np.isfinite(gn)))
      if bad.size:
        s = first + int(bad[0]) + 1  # 1-based: the step whose update it would have been
        good = ck.latest_step()
        raise Diverged(f"non-finite loss/grad norm at step {s} (loss {loss[bad[0]]}, grad norm "
                       f"{gn[bad[0]]}): stopping; the last good checkpoint is "
                       f"{'none' if good is None else ck.directory / str(good)}")
      acc["loss"] += float(loss.sum())
      acc["grad_norm"] += float(gn.sum())
      acc["n"] += loss.size
      last.update(loss=float(loss[-1]), grad_norm=float(gn[-1]),
                  lr=float(np.atleast_1d(host["lr"])[-1]))

  bar = tqdm(total=stop_at, initial=start, desc="finetune", unit="step",
             disable=not (is_main and cfg.progress),
             dynamic_ncols=True, mininterval=1.0 if sys.stderr.isatty() else 30.0)
  sigs = ckpt_lib.StopSignals()
  try:
    with sigs:
      for i, (first, n) in enumerate(chunks):
        if prefetch is not None:
          imgs = prefetch.get()
          if i + cfg.prefetch < len(chunks):
            prefetch.schedule(*chunks[i + cfg.prefetch])
        else:
          imgs = None
        if n == k and multi is not None:
          state, m = multi(state, frozen, data, tasks, imgs)
          pending.append((first, n, m))
        else:
          for j in range(n):
            state, m = single(state, frozen, data, tasks,
                              None if imgs is None else {c: v[j] for c, v in imgs.items()})
            pending.append((first + j, 1, m))
        resolve(keep_last=True)
        step = first + n
        bar.update(n)
        steps_log += n
        out_of_time = bool(cfg.time_limit_s) and \
            time.perf_counter() - t_train0 - not_training_s >= cfg.time_limit_s
        stopping = sigs.requested is not None or step >= stop_at or out_of_time
        if step % cfg.log_every == 0 or stopping:
          resolve(keep_last=False)
          val_loss = None
          # On a signal the checkpoint comes first.
          if validate is not None and sigs.requested is None:
            val_loss = last["val_loss"] = off_the_clock(lambda: validate(state))
          now = time.perf_counter()
          sps = steps_log / max(now - t_log - paused, 1e-9)
          row = {"step": step, "loss": acc["loss"] / max(acc["n"], 1),
                 "grad_norm": acc["grad_norm"] / max(acc["n"], 1), "lr": last["lr"],
                 "steps_per_s": sps}
          if val_loss is not None:
            row["val_loss"] = val_loss
          if is_main:
            for key in ("loss", "lr", "grad_norm", "steps_per_s", "val_loss"):
              if key in row:
                tb.add_scalar(key, row[key], step)
            metrics_f.write(json.dumps(row) + "\n")
            metrics_f.flush()
          bar.set_postfix(loss=f"{row['loss']:.4f}", sps=f"{sps:.1f}", **(
              {"val_loss": f"{row['val_loss']:.4f}"} if "val_loss" in row else {}))
          if is_main and not cfg.progress:  # a log file gets lines, not carriage returns
            log.info("step %d/%d loss %.4f%s %.1f steps/s", step, stop_at, row["loss"],
                     f" val_loss {row['val_loss']:.4f}" if "val_loss" in row else "", sps)
          acc.update(loss=0.0, grad_norm=0.0, n=0)
          t_log, steps_log, paused = now, 0, 0.0
        if step % cfg.checkpoint_every == 0 or stopping:
          resolve(keep_last=False)
          t0 = time.perf_counter()
          ck.save(step, saveable(state), meta)
          paused += time.perf_counter() - t0
        if evaluator is not None and cfg.eval_every and step % cfg.eval_every == 0 \
            and step < cfg.num_steps and not stopping:
          resolve(keep_last=False)
          off_the_clock(lambda: evaluator(merge_frozen(state.params, frozen), step, final=False))
        if stopping:
          if sigs.requested is not None:
            status = "interrupted"
            log.warning("%s: checkpoint saved at step %d; rerun the same command to resume",
                        sigs.requested, step)
          elif out_of_time and step < stop_at:
            status = "time_limit"
            log.info("--time-limit-s %.0f: training ends at step %d of %d", cfg.time_limit_s,
                     step, cfg.num_steps)
          elif step < cfg.num_steps:
            status = "stopped"
            log.info("--stop-at-step %d: checkpoint saved; rerun without it to resume", step)
          break
      resolve(keep_last=False)
      ck.wait()
  finally:
    bar.close()
    if metrics_f is not None:
      metrics_f.close()
  train_s = time.perf_counter() - t_train0 - not_training_s
  done_steps = int(jax.device_get(state.step)) - start
  info = {"status": status, "steps": int(jax.device_get(state.step)), "final_loss": last["loss"],
          "train_s": train_s, "steps_per_s_overall": done_steps / max(train_s, 1e-9)}
  if validate is not None:
    info["final_val_loss"] = last["val_loss"]
  return state, info


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
  """CLI entry; input and checkpoint mismatches exit with their message (no traceback)."""
  from mjx_octo.config import ConfigError
  from mjx_octo.dataset import DatasetError

  cfg = cli(FinetuneConfig, argv, description=__doc__)
  try:
    return run(cfg)
  except (InputMismatch, ckpt_lib.CheckpointMismatch, DatasetError, ConfigError) as e:
    raise SystemExit(f"train.octo_ft: {e}") from e


if __name__ == "__main__":
  res = main()
  sys.exit(0 if res.get("status") in ("done", "interrupted", "stopped", "time_limit") else 1)
