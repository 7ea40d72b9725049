"""Typed config of an Octo finetuning run (``python -m train.octo_ft``).

Defaults are the seed's recipe (``configs/ft_default.json`` says the same thing in
JSON); ``--preset ft_octo_recipe`` switches to Octo's own optimiser recipe and
``--preset ft_cpu`` to a tiny model and a few steps. Every field is a flag:
``--batch-size 256``, ``--optim.lr 1e-4``, ``--pretrained DIR``.
"""

from __future__ import annotations

import dataclasses
from typing import Literal


@dataclasses.dataclass(frozen=True)
class OptimConfig:
  """AdamW with a linear warmup, then constant or cosine decay."""

  name: str = "seed"  # a label, written to logs; the fields below are what count
  lr: float = 3e-4  # peak learning rate
  init_lr: float = 0.0  # learning rate at step 0; warmup is linear from here to ``lr``
  warmup_steps: int = 100
  schedule: Literal["constant", "cosine"] = "constant"
  decay_steps: int = 0  # cosine: steps from 0 to the end of the decay; 0 = ``num_steps``
  end_lr: float = 0.0  # cosine: final learning rate
  weight_decay: float = 1e-4  # optax.adamw's default, which the seed used
  weight_decay_on: Literal["all", "kernels"] = "all"  # octo decays only ``kernel`` leaves
  clip_grad_norm: float = 0.0  # global-norm clip; 0 = off
  b1: float = 0.9
  b2: float = 0.999
  eps: float = 1e-8
  # Param paths ("a/b/c") matched by these fnmatch patterns get zero updates and no
  # optimiser state: the T5 language encoder stays frozen, as in octo.
  frozen_keys: tuple[str, ...] = ("*hf_model*",)


# Diffusion updates the eval policy can sample with (mjx_octo.finetune.policy; docs/FINETUNE.md).
SAMPLERS = ("clip-x0", "official")


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
  """Image augmentation inside the train step (octo's finetuning defaults)."""

  enabled: bool = True
  crop_scale: tuple[float, float] = (0.8, 1.0)  # random resized crop, primary camera only
  crop_ratio: tuple[float, float] = (0.9, 1.1)
  brightness: float = 0.1  # additive, uniform in [-b, b] on [0, 1] pixels
  contrast: tuple[float, float] = (0.9, 1.1)
  saturation: tuple[float, float] = (0.9, 1.1)
  hue: float = 0.05  # fraction of a full hue turn


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
  """Finetune Octo on a demo dataset and evaluate it closed loop in N MJX envs."""

  preset: str = ""  # set by --preset; recorded in the run's config.json
  # --- inputs
  dataset: str = "runs/demos"  # dataset dir (meta.json + arrays), as train.collect_demos writes
  model: str = "octo_small"  # model preset: configs/octo_{tiny,small,base}.json or a path
  pretrained: str | None = None  # official/our checkpoint dir; the action head is swapped
  instruction: str = "reach the green target"  # the language task (T5-embedded once)
  cameras: tuple[str, ...] = ("primary", "wrist")  # primary = the overhead camera
  # Low-dim robot state as an extra input (octo's "proprio", a LowdimObsTokenizer): "qpos" (the
  # 7 joint angles) or "qpos_qvel" (+ the 7 joint velocities); "none" = images only, the seed's.
  proprio: Literal["none", "qpos", "qpos_qvel"] = "none"
  # --- sampling
  window: int = 2  # observation frames per example: the current one plus window-1 history
  action_horizon: int = 4  # action chunk length
  # --- optimisation
  batch_size: int = 16  # global batch, split over the 'data' mesh axis
  num_steps: int = 25_000  # train steps (gradient updates)
  seed: int = 0  # fixes init, data order, augmentation and diffusion noise
  optim: OptimConfig = OptimConfig()
  augment: AugmentConfig = AugmentConfig()
  bf16: bool | None = None  # bf16 compute, fp32 params/optimiser; None = on for GPU/TPU, off on CPU
  steps_per_call: int = 1  # train steps fused into one jitted lax.scan (cuts dispatch overhead)
  # "auto": cuDNN fused attention on GPU with bf16 when it compiles at the model's shapes, else
  # XLA's; einsum (the exact reference numerics) on CPU.
  attention_impl: Literal["auto", "einsum", "xla", "cudnn"] = "auto"
  remat: bool = False  # rematerialise each transformer block in the backward pass (memory)
  compile_cache: str | None = "~/.cache/mjx_octo/jax"  # persistent XLA cache; none or off: off
  # --- data placement
  data_on_device: Literal["auto", "yes", "no"] = "auto"  # "no" = host prefetch, same batches
  device_memory_fraction: float = 0.5  # "auto": put the dataset on device if it fits in this share
  prefetch: int = 4  # host-prefetch queue depth (batches)
  # --- held-out loss (mjx_octo.finetune.validation): demos the run never trains on
  val_episodes: int = 0  # hold the dataset's last N episodes out of training for val_loss; 0 = off
  val_dataset: str | None = None  # or: a separate dataset (same cameras) for val_loss
  val_windows: int = 256  # fixed windows val_loss averages over (fewer if fewer val frames; rounded
  #   up to whole batches)
  # --- outputs
  out: str = "runs/octo_ft"  # run dir: checkpoints, logs, eval results, export
  resume: bool = True  # continue from the newest checkpoint in out/checkpoints if there is one
  log_every: int = 100  # steps between metrics.jsonl / TensorBoard rows
  checkpoint_every: int = 1000  # steps between orbax checkpoints
  keep: int = 3  # checkpoints kept
  progress: bool = True  # tqdm bar; --no-progress prints one plain line per log row instead
  # --- closed-loop eval
  eval_every: int = 5000  # 0 = only at the end
  num_envs: int = 16  # 0 = no closed-loop eval
  eval_seed: int = 1000  # targets/start states of the closed-loop episodes
  actions_per_chunk: int = 1  # actions executed from each sampled chunk before replanning
  sampler: str = "clip-x0"  # eval diffusion update: clip-x0 (predicted x0 clipped) | official
  eval_num_samples: int = 1  # eval: average this many denoised chunks per step
  video_episodes: int = 4  # episodes in the MP4 (0 = none)
  render_workers: int | None = None  # None = automatic
  render_readback: Literal["auto", "sync", "pbo"] = "auto"  # frames out of GL; auto: pbo on egl, sync on osmesa
  gl_backend: str | None = None  # osmesa | egl; None = $MUJOCO_GL, else egl on GPU, osmesa on CPU
  eval_max_steps: int | None = None  # episode cap; None = the env's MAX_STEPS (200)
  # --- drills
  stop_at_step: int = 0  # >0: checkpoint and exit cleanly at this step, as on SIGTERM
  time_limit_s: float = 0.0  # >0: end training after this many seconds of it (a lease's length):
  #   checkpoint, export and final eval as at --num-steps; the steps reached are recorded

  def validate(self) -> None:
    """Reject impossible settings early, naming the flag."""
    checks = [
        (self.window >= 1, f"--window must be >= 1 (got {self.window})"),
        (self.action_horizon >= 1, f"--action-horizon must be >= 1 (got {self.action_horizon})"),
        (self.batch_size >= 1, f"--batch-size must be >= 1 (got {self.batch_size})"),
        (self.num_steps >= 0, f"--num-steps must be >= 0 (got {self.num_steps})"),
        (self.steps_per_call >= 1, f"--steps-per-call must be >= 1 (got {self.steps_per_call})"),
        (self.checkpoint_every >= 1,
         f"--checkpoint-every must be >= 1 (got {self.checkpoint_every})"),
        (self.keep >= 1, f"--keep must be >= 1 (got {self.keep})"),
        (self.log_every >= 1, f"--log-every must be >= 1 (got {self.log_every})"),
        (self.eval_every >= 0, f"--eval-every must be >= 0 (got {self.eval_every})"),
        (self.num_envs >= 0, f"--num-envs must be >= 0 (got {self.num_envs})"),
        (self.val_episodes >= 0, f"--val-episodes must be >= 0 (got {self.val_episodes})"),
        (self.val_windows >= 1, f"--val-windows must be >= 1 (got {self.val_windows})"),
        (not (self.val_episodes and self.val_dataset),
         f"--val-episodes {self.val_episodes} and --val-dataset {self.val_dataset}: give one "
         "(held-out episodes of --dataset, or a separate dataset), not both"),
        (self.time_limit_s >= 0, f"--time-limit-s must be >= 0 (got {self.time_limit_s})"),
        (1 <= self.actions_per_chunk <= self.action_horizon,
         f"--actions-per-chunk must be in [1, --action-horizon={self.action_horizon}] "
         f"(got {self.actions_per_chunk})"),
        (self.eval_num_samples >= 1,
         f"--eval-num-samples must be >= 1 (got {self.eval_num_samples})"),
        (self.sampler in SAMPLERS,
         f"--sampler must be one of {', '.join(SAMPLERS)} (got {self.sampler!r})"),
        (self.proprio in ("none", "qpos", "qpos_qvel"),
         f"--proprio must be none, qpos or qpos_qvel (got {self.proprio!r})"),
        (len(self.cameras) >= 1 and len(set(self.cameras)) == len(self.cameras),
         f"--cameras must name distinct cameras (got {self.cameras})"),
        (0.0 < self.device_memory_fraction <= 1.0,
         f"--device-memory-fraction must be in (0, 1] (got {self.device_memory_fraction})"),
        (self.optim.schedule in ("constant", "cosine"),
         f"--optim.schedule must be constant or cosine (got {self.optim.schedule!r})"),
    ]
    from mjx_octo.config import ConfigError

    for ok, msg in checks:
      if not ok:
        raise ConfigError(f"FinetuneConfig: {msg}")
