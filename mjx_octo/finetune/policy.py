"""Octo as a closed-loop Policy (docs/CONTRACTS.md), and its loaders for ``train.eval``.

Per control step, for all N envs at once, one jitted call: resize the rendered frames
to the model's input sizes with the train step's function (``mjx_octo.finetune.resize``;
no op when they already match), push them into each env's history window (the first
frame of an episode fills the window, the padded slots masked by ``timestep_pad_mask``,
exactly as in training), run the transformer and the diffusion sampler (a ``lax.scan``;
the update is ``SAMPLERS``, below),
denormalise with the dataset's mean/std, and convert radians to env units
(/ ACTION_SCALE, clipped to [-1, 1]). With ``actions_per_chunk = k`` a chunk is sampled
every k steps and its actions are executed in turn. With ``ensemble`` (octo's temporal
ensembling) a chunk is sampled every step and the action executed is the weighted mean of what
the last ``action_horizon`` chunks predicted for this step. The program takes the params as an
argument and is cached per (module, shapes), so the evals during training and every
checkpoint of a run share one compile.

Loaders: ``octo`` (a finetune run dir, one of its ``checkpoints/<step>`` dirs, or an
exported octo-layout dir) and ``octo-zero-shot`` (pretrained backbone, fresh head).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_octo.compilation import gemm_compiler_options, sample_gemm
from mjx_octo.finetune.config import SAMPLERS
from mjx_octo.finetune.resize import check_resizable, describe, image_sizes_of, resize_cameras

log = logging.getLogger(__name__)

ACTION_SCALE = 0.1  # rad per env action unit (mjx_octo.envs.ACTION_SCALE)
DEFAULT_INSTRUCTION = "reach the green target"
# SAMPLERS, the diffusion update at eval: "clip-x0" clips the predicted clean chunk to the
# head's max_action (the range training clips actions to) before each step; "official" is
# octo's update, which turns a fresh head's small eps errors at the first, pure-noise step
# into +-max_action garbage.
_PROGRAMS: dict[tuple, Any] = {}


def action_scale() -> float:
  try:
    from mjx_octo import envs
    return float(envs.ACTION_SCALE)
  except (ImportError, AttributeError):
    return ACTION_SCALE


def check_sampler(sampler: str) -> str:
  if sampler not in SAMPLERS:
    raise ValueError(f"--sampler {sampler!r}: expected one of {', '.join(SAMPLERS)}")
  return sampler


def _sample_chunk(module, params, obs, tasks, key, clip_x0, num_samples: int = 1):
  """(N, horizon, action_dim) normalised actions for the last window step.

  ``num_samples > 1`` averages that many denoised chunks from one transformer pass: less
  sampling noise in each action, at the price of averaging distinct modes if there are any.
  """
  def body(mdl):
    out = mdl.octo_transformer(obs, tasks, obs["timestep_pad_mask"], train=False)
    head = mdl.heads["action"]
    if num_samples == 1:
      return head.predict_action(out, rng=key, train=False, clip_x0=clip_x0)
    chunks = head.predict_action(out, rng=key, train=False, clip_x0=clip_x0,
                                 sample_shape=(num_samples,))
    return chunks.mean(axis=0)
  return module.apply({"params": params}, method=body)


def ensemble_weights(horizon: int, t: jax.Array, exp_weight: float) -> jax.Array:
  """(horizon,) weights of the chunks made 0..horizon-1 steps ago for the action at step t.

  Chunks made before the episode (age > t) get 0. As in octo's TemporalEnsembleWrapper, the
  oldest chunk gets weight 1 and each newer one exp(-exp_weight) times the one before: with
  ``exp_weight`` > 0 older predictions dominate (smoother), 0 is a plain mean.
  """
  age = jnp.arange(horizon)
  valid = age <= t
  oldest = jnp.minimum(t, horizon - 1)
  w = jnp.where(valid, jnp.exp(-exp_weight * (oldest - age).astype(jnp.float32)), 0.0)
  return w / w.sum()


def _act_program(module: Any, window: int, k: int, cams: tuple[str, ...],
                 clip_x0: float | None, num_samples: int = 1, proprio_dim: int = 0,
                 ensemble: float | None = None, gemm: str = "default"):
  """``gemm`` names the compilation.SAMPLE_GEMM_OPTIONS set the program compiles with."""
  cache_key = (id(module), window, k, cams, clip_x0, num_samples, proprio_dim, ensemble, gemm)
  hit = _PROGRAMS.get(cache_key)
  if hit is not None and hit[0] is module:
    return hit[1]

  def act(params, tasks, stats, carry, images, state, key):
    t = carry["t"]
    sizes = {c: carry["hist"][c].shape[2:] for c in cams}  # the model's (H, W, 3)
    inputs = dict(resize_cameras(images, sizes))
    if proprio_dim:  # the env obs' leading columns, normalised as in training
      inputs["proprio"] = (state[:, :proprio_dim] - stats["proprio_mean"]) / stats["proprio_std"]
    hist = {}
    for name, x in inputs.items():
      rolled = jnp.concatenate([carry["hist"][name][:, 1:], x[:, None]], axis=1)
      fresh = jnp.broadcast_to(x[:, None], rolled.shape)
      hist[name] = jnp.where(t == 0, fresh, rolled)
    n = next(iter(images.values())).shape[0]
    tpm = jnp.broadcast_to(jnp.arange(window)[None] >= (window - 1 - t), (n, window))
    obs = {**hist, "timestep_pad_mask": tpm,
           "pad_mask_dict": {c: jnp.ones((n, window), bool) for c in hist}}
    tasks_n = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape[1:]), tasks)

    def plan(_):
      return _sample_chunk(module, params, obs, tasks_n, key, clip_x0, num_samples)

    new_carry = {"hist": hist, "t": t + 1}
    if ensemble is not None:  # past[:, j] = the chunk made j steps ago; its entry j is for now
      chunk = plan(None)
      horizon = chunk.shape[1]
      past = jnp.concatenate([chunk[:, None], carry["past"][:, :-1]], axis=1)
      now = past[:, jnp.arange(horizon), jnp.arange(horizon)]  # (N, horizon, action_dim)
      w = ensemble_weights(horizon, t, ensemble)
      a = jnp.einsum("j,nja->na", w, now)
      new_carry.update(chunk=chunk, past=past)
    else:
      if k == 1:
        chunk = plan(None)
      else:
        chunk = jax.lax.cond(t % k == 0, plan, lambda _: carry["chunk"], None)
      a = chunk[:, t % k]
      new_carry["chunk"] = chunk
    rad = a * stats["std"] + stats["mean"]
    action = jnp.clip(rad / stats["scale"], -1.0, 1.0)
    return new_carry, action

  # The carry (N frame histories) is reused in place where the backend can donate.
  fn = jax.jit(act, donate_argnums=(3,) if jax.default_backend() != "cpu" else (),
               compiler_options=gemm_compiler_options(gemm))
  _PROGRAMS[cache_key] = (module, fn)
  return fn


class OctoPolicy:
  """Batched Octo policy over N envs; ``act`` is one jitted call per control step.

  The carry counts steps since ``init_carry``: all N episodes start together, as the
  closed-loop runner runs them (one episode per env; finished envs are frozen).
  ``image_shapes`` are the model's input sizes; frames of another height/width (the
  renderer's, at the dataset's sizes) are resized in the jitted call, as in training.
  """

  needs_images = True

  def __init__(self, module: Any, params: Any, tasks: Mapping[str, Any], action_mean: Any,
               action_std: Any, *, window: int, action_horizon: int, action_dim: int,
               image_shapes: Mapping[str, Sequence[int]], actions_per_chunk: int = 1,
               sampler: str = "clip-x0", max_action: float = 5.0, num_samples: int = 1,
               name: str = "octo", info: Mapping[str, Any] | None = None,
               render: Mapping[str, Any] | None = None, proprio_dim: int = 0,
               proprio_norm: tuple[Any, Any] | None = None, ensemble: float | None = None):
    if not 1 <= actions_per_chunk <= action_horizon:
      raise ValueError(f"OctoPolicy: actions_per_chunk must be in [1, {action_horizon}], got "
                       f"{actions_per_chunk} (--actions-per-chunk)")
    if ensemble is not None:
      ensemble = float(ensemble)
      if not (np.isfinite(ensemble) and ensemble >= 0):
        raise ValueError(f"OctoPolicy: the ensemble's exp weight must be a finite number >= 0, "
                         f"got {ensemble} (--ensemble-exp-weight)")
      if actions_per_chunk != 1:
        raise ValueError(f"OctoPolicy: temporal ensembling samples a chunk every step, so it "
                         f"needs --actions-per-chunk 1 (got {actions_per_chunk}); drop one of "
                         f"--ensemble and --actions-per-chunk")
    self.ensemble = ensemble
    self.name = name
    self.render_kwargs = dict(render or {})  # BatchRenderer kwargs of the training frames' look
    self.module, self.params = module, params
    self.tasks = jax.tree.map(jnp.asarray, dict(tasks))
    self.window, self.horizon, self.action_dim = int(window), int(action_horizon), int(action_dim)
    self.k = int(actions_per_chunk)
    self.sampler = check_sampler(sampler)
    if int(num_samples) < 1:
      raise ValueError(f"OctoPolicy: num_samples must be >= 1, got {num_samples} (--num-samples)")
    self.num_samples = int(num_samples)
    clip_x0 = float(max_action) if sampler == "clip-x0" else None
    self.image_shapes = {k: tuple(v) for k, v in image_shapes.items()}  # "image_primary" -> (H,W,3)
    mean, std = (np.asarray(x, np.float32).reshape(-1) for x in (action_mean, action_std))
    if mean.shape != (self.action_dim,) or std.shape != (self.action_dim,):
      raise ValueError(f"OctoPolicy: action stats {mean.shape}/{std.shape} do not match the "
                       f"head's action_dim {self.action_dim}")
    self.stats = {"mean": jnp.asarray(mean), "std": jnp.asarray(std),
                  "scale": jnp.asarray(action_scale(), jnp.float32)}
    self.proprio_dim = int(proprio_dim)
    if self.proprio_dim:
      if proprio_norm is None:
        raise ValueError("OctoPolicy: a proprio input needs its (mean, std) normalisation")
      p_mean, p_std = (np.asarray(x, np.float32).reshape(-1) for x in proprio_norm)
      if p_mean.shape != (self.proprio_dim,) or p_std.shape != (self.proprio_dim,):
        raise ValueError(f"OctoPolicy: proprio stats {p_mean.shape}/{p_std.shape} do not match "
                         f"the model's {self.proprio_dim}-dim proprio input")
      self.stats.update(proprio_mean=jnp.asarray(p_mean), proprio_std=jnp.asarray(p_std))
    cams = ["overhead" if c == "image_primary" else c.removeprefix("image_")
            for c in self.image_shapes]
    if self.proprio_dim:
      cams.append(f"proprio({self.proprio_dim})")
    self.info = {"params": _param_count(params), "input": "+".join(cams), "training": "",
                 "sampler": sampler, **({"num_samples": self.num_samples} if self.num_samples > 1
                                        else {}),
                 **({"ensemble_exp_weight": ensemble} if ensemble is not None else {}),
                 **({"sample_gemm": gemm} if (gemm := sample_gemm()) != "default" else {}),
                 **dict(info or {})}
    self._act = _act_program(module, self.window, self.k, tuple(sorted(self.image_shapes)),
                             clip_x0, self.num_samples, self.proprio_dim, self.ensemble, gemm)
    self._resize_logged: set[str] = set()

  def init_carry(self, num_envs: int) -> dict[str, Any]:
    hist = {c: jnp.zeros((num_envs, self.window, *s), jnp.uint8)
            for c, s in self.image_shapes.items()}
    if self.proprio_dim:
      hist["proprio"] = jnp.zeros((num_envs, self.window, self.proprio_dim), jnp.float32)
    carry = {"hist": hist, "t": jnp.zeros((), jnp.int32),
             "chunk": jnp.zeros((num_envs, self.horizon, self.action_dim), jnp.float32)}
    if self.ensemble is not None:
      carry["past"] = jnp.zeros((num_envs, self.horizon, self.horizon, self.action_dim),
                                jnp.float32)
    return carry

  def act(self, carry: Any, obs: Mapping[str, Any], key: jax.Array) -> tuple[Any, jax.Array]:
    images = {}
    for cam, shape in self.image_shapes.items():
      if cam not in obs:
        raise KeyError(f"OctoPolicy: obs lacks {cam!r} (has {sorted(obs)}); the model reads "
                       f"{sorted(self.image_shapes)}")
      img = obs[cam]
      frames = tuple(np.shape(img)[1:])
      if frames != shape:
        check_resizable(cam, frames, shape, "OctoPolicy")  # ResizeError (a ValueError)
        if cam not in self._resize_logged:
          self._resize_logged.add(cam)
          log.info("OctoPolicy: %s (resized in the jitted call, as in training)",
                   describe(cam, frames, shape, source="rendered"))
      images[cam] = jnp.asarray(img, jnp.uint8)
    state = None
    if self.proprio_dim:
      if "state" not in obs:
        raise KeyError(f"OctoPolicy: obs lacks 'state' (has {sorted(obs)}); the model reads "
                       f"{self.proprio_dim} proprio dims from it")
      state = jnp.asarray(obs["state"], jnp.float32)
    return self._act(self.params, self.tasks, self.stats, carry, images, state, key)


def _param_count(params: Any) -> int:
  return int(sum(int(np.prod(np.shape(x))) for path, x in
                 jax.tree_util.tree_leaves_with_path(params)
                 if "hf_model" not in jax.tree_util.keystr(path)))


# ------------------------------------------------------------------- building from a model


def instruction_of(config: Mapping[str, Any]) -> str:
  return str(dict(config.get("finetune", {})).get("instruction", DEFAULT_INSTRUCTION))


def make_tasks(model: Any, instruction: str) -> dict[str, Any]:
  """Tasks for one instruction (batch 1), language precomputed by the frozen encoder."""
  if model.text_processor is None:  # ids cannot be made from text: the example batch's ids
    tasks: dict[str, Any] = {"pad_mask_dict": {}}
    for k, v in model.example_batch["task"].items():
      if k == "pad_mask_dict":
        continue
      if k == "language_instruction":
        tasks[k] = jax.tree.map(lambda x: np.asarray(x)[:1], v)
        tasks["pad_mask_dict"][k] = np.ones(1, bool)
      else:  # goal images: absent (padded), as create_tasks(texts=...) makes them
        tasks[k] = np.zeros_like(np.asarray(v)[:1])
        tasks["pad_mask_dict"][k] = np.zeros(1, bool)
    log.info("text_processor null: the task is the example batch's language ids, not %r",
             instruction)
  else:
    tasks = model.create_tasks(texts=[instruction])
  try:
    return model.encode_tasks(tasks)
  except ValueError:  # no language encoder: nothing to precompute
    return dict(tasks)


def image_shapes_of(model: Any) -> dict[str, tuple[int, ...]]:
  """The model's input image sizes {"image_<cam>": (H, W, 3)} (its example batch fixes them)."""
  return image_sizes_of(model.example_batch)


def head_kwargs(config: Mapping[str, Any]) -> dict[str, Any]:
  return dict(config["model"]["heads"]["action"].get("kwargs", {}))


def _stats_entry(stats: Mapping[str, Any], key: str) -> tuple[Mapping[str, Any] | None, list[str]]:
  """(``stats[key]``, []) in our layout, or from the one dataset of octo's ({name: {key: ...}});
  (None, the datasets that have it) when there is none or more than one."""
  if key in stats:
    return stats[key], []
  names = [k for k, v in stats.items() if isinstance(v, Mapping) and key in v]
  return (stats[names[0]][key] if len(names) == 1 else None), names


def action_stats_of(stats: Mapping[str, Any] | None, where: str) -> tuple[np.ndarray, np.ndarray]:
  """mean/std from ``dataset_statistics``: ours ({"action": ...}) or octo's ({name: {"action"}})."""
  if stats is None:
    raise ValueError(f"{where}: no dataset_statistics.json; cannot denormalise actions")
  act, names = _stats_entry(stats, "action")
  if act is None:
    raise ValueError(f"{where}: dataset_statistics has no 'action' entry (datasets: {names})")
  return np.asarray(act["mean"], np.float32), np.asarray(act["std"], np.float32)


def proprio_of(model: Any) -> tuple[int, tuple[np.ndarray, np.ndarray] | None]:
  """(dims, (mean, std)) of the model's proprio input; (0, None) for an images-only model.

  The dims come from the example batch; that they are the env obs' leading columns, from the
  run's ``finetune.proprio`` (``mjx_octo.finetune.data.PROPRIO_DIMS``)."""
  from mjx_octo.finetune.data import PROPRIO_DIMS, proprio_norm

  low = model.example_batch["observation"].get("proprio")
  if low is None:
    return 0, None
  dims = int(np.shape(low)[-1])
  name = dict(model.config.get("finetune", {})).get("proprio")
  if PROPRIO_DIMS.get(name) != dims:
    raise ValueError(f"OctoPolicy: the model reads a {dims}-dim 'proprio' input, but its config's "
                     f"finetune.proprio is {name!r}, so which env state it is is unknown (ours "
                     f"are {PROPRIO_DIMS})")
  stats = model.dataset_statistics
  entry = None if stats is None else _stats_entry(stats, "proprio")[0]
  if entry is None:
    raise ValueError("OctoPolicy: the model reads 'proprio' but its dataset_statistics have no "
                     "'proprio' entry to normalise it with")
  return dims, proprio_norm(entry)


def render_look(config: Mapping[str, Any]) -> dict[str, Any] | None:
  """The training frames' look from a finetuned config; None (renderer defaults) otherwise."""
  ft = config.get("finetune")
  if ft is None:  # not one of our finetunes (a pretrained checkpoint): nothing to match
    return None
  if "render" not in ft:
    log.warning("OctoPolicy: this model's config has no finetune.render (made before it was "
                "recorded); rendering with the defaults (no shadows, the model's MSAA), which "
                "may differ from its training frames")
  return ft.get("render")


def policy_from_model(model: Any, params: Any = None, *, actions_per_chunk: int = 1,
                      sampler: str = "clip-x0", num_samples: int = 1,
                      tasks: Mapping[str, Any] | None = None, stats: Any = None,
                      name: str = "octo", info: Mapping[str, Any] | None = None,
                      ensemble: float | None = None) -> OctoPolicy:
  """An OctoPolicy for ``model`` (an ``OctoModel``), optionally with other ``params``."""
  cfg = model.config
  head = head_kwargs(cfg)
  mean, std = action_stats_of(model.dataset_statistics if stats is None else stats,
                              "OctoPolicy") if not isinstance(stats, tuple) else stats
  window = int(np.shape(model.example_batch["observation"]["timestep_pad_mask"])[1])
  low_dims, low_norm = proprio_of(model)
  return OctoPolicy(model.module, model.params if params is None else params,
                    make_tasks(model, instruction_of(cfg)) if tasks is None else tasks,
                    mean, std, window=window, action_horizon=int(head.get("action_horizon", 1)),
                    action_dim=int(head.get("action_dim", 7)),
                    image_shapes=image_shapes_of(model), actions_per_chunk=actions_per_chunk,
                    sampler=sampler, max_action=float(head.get("max_action", 5.0)),
                    num_samples=num_samples, name=name, info=info, render=render_look(cfg),
                    proprio_dim=low_dims, proprio_norm=low_norm, ensemble=ensemble)


# ------------------------------------------------------------------- loaders


def _compute_dtype() -> Any:
  return jnp.bfloat16 if jax.default_backend() != "cpu" else jnp.float32


def resolve_checkpoint(path: str | Path) -> tuple[str, Path, int | None]:
  """("export", dir, None) | ("train", run_dir, step) for a run dir, step dir or export dir."""
  p = Path(path)
  if (p / "config.json").is_file() and (p / "example_batch.msgpack").is_file():
    return "export", p, None
  if p.name.isdigit() and p.parent.name == "checkpoints" and (p.parent.parent / "model").is_dir():
    return "train", p.parent.parent, int(p.name)
  if (p / "checkpoints").is_dir() and (p / "model").is_dir():
    steps = sorted(int(d.name) for d in (p / "checkpoints").iterdir() if d.name.isdigit())
    if (p / "export" / "config.json").is_file():
      return "export", p / "export", None
    if steps:
      return "train", p, steps[-1]
  raise FileNotFoundError(
      f"--checkpoint {p}: not an Octo checkpoint (want a train.octo_ft run dir, one of its "
      f"checkpoints/<step> dirs, or a dir with config.json + example_batch.msgpack)")


def load_model_and_params(path: str | Path) -> tuple[Any, Any, int | None]:
  """(OctoModel, params, step) for any path ``resolve_checkpoint`` accepts."""
  from mjx_octo.octo import OctoModel
  from mjx_octo.octo import checkpoint as octo_ckpt

  kind, root, step = resolve_checkpoint(path)
  if kind == "export":
    model = OctoModel.load_pretrained(root, dtype=_compute_dtype())
    return model, model.params, octo_ckpt.latest_step(root)
  from mjx_octo.finetune.checkpointing import Checkpointer, read_frozen
  from mjx_octo.finetune.optim import merge_frozen

  mdir = root / "model"
  config = octo_ckpt.read_config(mdir)
  batch = octo_ckpt.read_example_batch(mdir)
  run_cfg = json.loads((root / "config.json").read_text()) if (root / "config.json").is_file() \
      else {}
  model = OctoModel.from_config(config, batch, text_processor="config", dtype=_compute_dtype(),
                                dataset_statistics=octo_ckpt.read_dataset_statistics(mdir),
                                rng=jax.random.PRNGKey(int(run_cfg.get("seed", 0))))
  frozen = read_frozen(mdir)  # the run's T5 (pretrained or its seeded init), saved once
  like = model.params if frozen is None else merge_frozen(model.params, frozen)
  ck = Checkpointer(root / "checkpoints", keep=10**6, async_save=False)
  try:
    params = ck.restore_params(step, like)
  finally:
    ck.close()
  return model, params, step


def load_octo_policy(checkpoint: str | None, actions_per_chunk: int = 1, sampler: str = "clip-x0",
                     num_samples: int = 1, ensemble: float | None = None,
                     **_: Any) -> OctoPolicy:
  """``--policy octo --checkpoint DIR``: a finetuned model of ours."""
  if checkpoint is None:
    raise ValueError("--policy octo needs --checkpoint DIR (a train.octo_ft run dir, one of its "
                     "checkpoints/<step> dirs, or an exported model dir)")
  model, params, step = load_model_and_params(checkpoint)
  ft = dict(model.config.get("finetune", {}))
  info = {"training": f"finetuned {step} steps" if step else "finetuned",
          "checkpoint": str(checkpoint), **{k: ft[k] for k in ("model", "pretrained") if k in ft}}
  return policy_from_model(model, params, actions_per_chunk=actions_per_chunk, sampler=sampler,
                           num_samples=num_samples, name="octo", info=info, ensemble=ensemble)


def load_octo_zero_shot_policy(checkpoint: str | None, actions_per_chunk: int = 1,
                               model: str = "octo_small", sampler: str = "clip-x0",
                               num_samples: int = 1, ensemble: float | None = None,
                               **_: Any) -> OctoPolicy:
  """``--policy octo-zero-shot``: pretrained backbone (or a fresh preset), untrained 7-dim head.

  Actions are denormalised with the checkpoint's statistics when it has 7-dim ones, else
  left in normalised units (mean 0, std 1 rad): the baseline the seed measured at 0%.
  """
  from mjx_octo.octo import OctoModel, load_config, make_example_batch, swap_head

  if checkpoint is not None:
    pre = OctoModel.load_pretrained(checkpoint, dtype=_compute_dtype())
    config = json.loads(json.dumps(pre.config))
    config["model"]["heads"]["action"]["kwargs"].update(action_horizon=4, action_dim=7)
    m, report = swap_head(pre, config, reinit=("heads_action/*",), dtype=_compute_dtype())
    log.info("zero-shot: %s", report.summary())
  else:
    config = load_config(model)
    m = OctoModel.from_config(config, make_example_batch(config), text_processor="config",
                              dtype=_compute_dtype())
  try:
    mean, std = action_stats_of(m.dataset_statistics, "octo-zero-shot")
    if mean.shape != (7,):
      raise ValueError
  except (ValueError, KeyError, TypeError):
    mean, std = np.zeros(7, np.float32), np.ones(7, np.float32)
  return policy_from_model(m, actions_per_chunk=actions_per_chunk, stats=(mean, std),
                           sampler=sampler, num_samples=num_samples, name="octo-zero-shot",
                           ensemble=ensemble,
                           info={"training": "0 (backbone loaded, head untrained)" if checkpoint
                                 else "0 (random init)"})


def list_run_checkpoints(run_dir: str) -> list[dict[str, Any]]:
  """Every train checkpoint of a run, for ``train.eval --training-curve``."""
  root = Path(run_dir)
  ck = root / "checkpoints"
  if not ck.is_dir():
    raise FileNotFoundError(f"{root}: no checkpoints/ (not a train.octo_ft run dir)")
  return [{"step": int(d.name), "checkpoint": str(d)}
          for d in sorted(ck.iterdir(), key=lambda d: int(d.name) if d.name.isdigit() else -1)
          if d.name.isdigit()]


def _register() -> None:
  from mjx_octo.evaluation.policies import register_checkpoint_lister, register_policy_loader
  register_policy_loader("octo", load_octo_policy)
  register_policy_loader("octo-zero-shot", load_octo_zero_shot_policy)
  register_checkpoint_lister("octo", list_run_checkpoints)


_register()
