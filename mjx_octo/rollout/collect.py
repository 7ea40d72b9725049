"""Teacher demonstrations: one episode per env, all envs in one jitted ``lax.scan``.

Each env runs exactly one episode from its own reset. The outcome is latched at
the first ``done`` (as in ``teacher.evaluate``): success iff the env reported
``success`` while active, length = the step it ended at. Finished envs keep
stepping (cheaper than freezing them), and their later steps are recorded but
marked invalid.

Every random draw is keyed by the episode's index (reset: ``fold_in(reset_key,
e)``; action noise at step t: ``fold_in(fold_in(action_key, e), t)``), so an
episode is the same whatever the chunk size or the number of episodes.

Demo resets come from their own stream, ``reset_key = fold_in(PRNGKey(seed),
DEMO_RESET_STREAM)``, which the closed-loop eval never uses (its episodes are
``fold_in(fold_in(PRNGKey(s), 0), i)``): demos of seed 0 are not the episodes of
eval seed 0, so no eval seed replays a model's training targets.

``action_noise`` is DART-style noise injection (Laskey et al. 2017): the env executes
``clip(a + action_noise * N(0, I), -1, 1)`` while the recorded labels stay the teacher's
``a`` for the state it saw. The teacher's own corrections from the perturbed states are
what a cloned policy lacks when it drifts off the demonstrated paths.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

# obs layout (docs/CONTRACTS.md): qpos[0:7], qvel[7:14], fingertip[14:17], target[17:20]
QPOS, FINGERTIP, TARGET = slice(0, 7), slice(14, 17), slice(17, 20)
DEFAULT_CHUNK = 4096
_NOISE_SALT = 0x0DA27  # executed-action noise key = fold_in(policy key, salt)
# Demo reset keys: fold_in(PRNGKey(seed), this). Until 2026-12-20 demos used stream 0, the eval's,
# so demos of seed s were the first episodes of eval seed s (mjx_octo.evaluation.closed_loop).
DEMO_RESET_STREAM = 2

STEP_FIELDS = ("qpos", "target", "state", "action", "teacher_action", "distance", "success")


@dataclasses.dataclass
class Rollouts:
  """Host arrays of ``E`` episodes x ``T`` steps; step ``t`` is the frame before action ``t``."""
  qpos: np.ndarray            # (E, T, 7) float32 joint positions shown at step t
  target: np.ndarray          # (E, T, 3) float32 target position shown at step t
  state: np.ndarray           # (E, T, 20) float32 observation at step t
  action: np.ndarray          # (E, T, 7) float32 commanded joint delta (rad), see format.ACTION_DEFINITION
  teacher_action: np.ndarray  # (E, T, 7) float32 the teacher's action in env units
  distance: np.ndarray        # (E, T) float32 fingertip-target distance at step t
  success: np.ndarray         # (E, T) bool the env reported success after action t
  valid: np.ndarray           # (E, T) bool step t belongs to the episode (t < length)
  length: np.ndarray          # (E,) int32 control steps until done (T if never done)
  episode_success: np.ndarray  # (E,) bool the env reported success before the episode ended
  final_distance: np.ndarray  # (E,) float32 env distance after the episode's last action
  seed: int = 0
  deterministic: bool = False
  action_noise: float = 0.0   # std of the executed-action noise (labels are noise-free)
  seconds: float = 0.0        # wall time of the rollout (compile included)

  @property
  def num_episodes(self) -> int:
    return int(self.length.shape[0])

  @property
  def num_steps(self) -> int:
    return int(self.valid.shape[1])

  @property
  def success_rate(self) -> float:
    return float(self.episode_success.mean()) if self.num_episodes else 0.0

  def summary(self) -> dict[str, Any]:
    ok = self.episode_success
    return {"num_episodes": self.num_episodes, "num_success": int(ok.sum()),
            "success_rate": self.success_rate,
            "mean_length": float(self.length.mean()) if self.num_episodes else 0.0,
            "mean_length_success": float(self.length[ok].mean()) if ok.any() else None,
            "mean_final_distance": float(self.final_distance.mean()) if self.num_episodes else 0.0,
            "env_steps": self.num_episodes * self.num_steps, "seconds": self.seconds,
            "seed": self.seed, "deterministic": self.deterministic,
            "action_noise": self.action_noise}

  def flatten(self, keep_failures: bool = False) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Valid frames of kept episodes, concatenated: ``(frames, episodes)``.

    ``frames`` holds the per-frame arrays of ``dataset.format.FRAME_ARRAYS``;
    ``episodes`` the index: ``start``, ``length``, ``success``, ``final_distance``
    and ``source_index`` (the episode's index in this rollout).
    """
    keep = np.ones_like(self.episode_success) if keep_failures else self.episode_success
    idx = np.flatnonzero(keep)
    lengths = self.length[idx].astype(np.int64)
    mask = self.valid[idx]
    frames = {k: getattr(self, k)[idx][mask] for k in STEP_FIELDS}
    frames["episode_id"] = np.repeat(np.arange(idx.size, dtype=np.int32), lengths)
    frames["step"] = np.concatenate([np.arange(n, dtype=np.int32) for n in lengths]) \
        if idx.size else np.zeros((0,), np.int32)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if idx.size \
        else np.zeros((0,), np.int64)
    episodes = {"start": starts, "length": lengths, "success": self.episode_success[idx],
                "final_distance": self.final_distance[idx], "source_index": idx.astype(np.int64)}
    return frames, episodes


def joint_limits(env: Any, nq: int = 7) -> tuple[np.ndarray, np.ndarray]:
  """Joint ranges the env clips position targets to (from its MuJoCo model)."""
  model = getattr(env, "mj_model", None)
  if model is None:
    model = getattr(getattr(env, "sys", None), "mj_model", None)
  if model is None:
    raise AttributeError(f"{type(env).__name__}: need `mj_model` (or `sys.mj_model`) for joint limits")
  rng = np.asarray(model.jnt_range[:nq], np.float32)
  return rng[:, 0], rng[:, 1]


def _env_constants() -> tuple[float, int]:
  from mjx_octo.envs import ACTION_SCALE, MAX_STEPS
  return float(ACTION_SCALE), int(MAX_STEPS)


def make_chunk_fn(env: Any, num_steps: int, action_scale: float, action_noise: float = 0.0
                  ) -> Callable[..., dict[str, jax.Array]]:
  """Jitted ``(policy, episode_ids, reset_key, action_key, deterministic) -> records``.

  ``policy`` is a pytree with ``act(obs, key, deterministic)`` (like ``Teacher``),
  so one compile serves every policy of the same shape and both modes.
  Records are episode-major: ``(C, T, ...)`` per step, ``(C,)`` per episode.
  """
  lo, hi = (jnp.asarray(x) for x in joint_limits(env))
  reset, step = jax.vmap(env.reset), jax.vmap(env.step)

  def run(policy, episode_ids, reset_key, action_key, deterministic):
    n = episode_ids.shape[0]
    fold = jax.vmap(jax.random.fold_in, in_axes=(None, 0))
    state = reset(fold(reset_key, episode_ids))
    ep_keys = fold(action_key, episode_ids)
    act = jax.vmap(lambda o, k: policy.act(o, k, deterministic))
    carry0 = (state, jnp.ones((n,), bool), jnp.full((n,), num_steps, jnp.int32),
              jnp.zeros((n,), bool), jnp.zeros((n,), jnp.float32))

    def body(carry, t):
      state, active, length, success, final_d = carry
      obs = state.obs
      keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(ep_keys, t)
      a = act(obs, keys)
      executed = a
      if action_noise > 0:  # static: without noise the program is the plain rollout
        nkeys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, _NOISE_SALT)
        noise = jax.vmap(lambda k: jax.random.normal(k, a.shape[-1:], a.dtype))(nkeys)
        executed = jnp.clip(a + action_noise * noise, -1.0, 1.0)
      qpos = obs[:, QPOS]
      delta = jnp.clip(qpos + action_scale * jnp.clip(a, -1.0, 1.0), lo, hi) - qpos
      dist = jnp.linalg.norm(obs[:, FINGERTIP] - obs[:, TARGET], axis=-1)
      nstate = step(state, executed)
      done = nstate.done > 0
      reached = nstate.metrics["success"] > 0
      rec = {"qpos": qpos, "target": obs[:, TARGET], "state": obs, "action": delta,
             "teacher_action": a, "distance": dist, "success": reached, "valid": active}
      success = success | (active & reached)
      length = jnp.where(active & done, t + 1, length)
      final_d = jnp.where(active, nstate.metrics["distance"].astype(jnp.float32), final_d)
      return (nstate, active & ~done, length, success, final_d), rec

    (_, _, length, success, final_d), recs = jax.lax.scan(
        body, carry0, jnp.arange(num_steps, dtype=jnp.int32))
    out = {k: jnp.swapaxes(v, 0, 1) for k, v in recs.items()}
    out.update(length=length, episode_success=success, final_distance=final_d)
    return out

  return jax.jit(run)


_CHUNK_FNS: dict[tuple, tuple[Any, Callable]] = {}


def cached_chunk_fn(env: Any, num_steps: int, action_scale: float,
                    action_noise: float = 0.0) -> Callable:
  """``make_chunk_fn`` once per env object and settings (an MJX compile takes a while)."""
  key = (id(env), num_steps, action_scale, action_noise)
  hit = _CHUNK_FNS.get(key)
  if hit is None or hit[0] is not env:  # the env is kept alive, so its id is not reused
    hit = _CHUNK_FNS[key] = (env, make_chunk_fn(env, num_steps, action_scale, action_noise))
  return hit[1]


def check_action_noise(action_noise: float) -> float:
  """The executed-action noise std as a float; a ValueError naming the flag otherwise."""
  action_noise = float(action_noise)
  if not (math.isfinite(action_noise) and action_noise >= 0):
    raise ValueError(f"--action-noise must be a finite std >= 0, got {action_noise}")
  return action_noise


def collect_rollouts(env: Any, policy: Any, num_episodes: int, seed: int = 0, *,
                     deterministic: bool = False, num_steps: int | None = None,
                     chunk_size: int | None = None, action_seed: int | None = None,
                     action_scale: float | None = None, action_noise: float = 0.0,
                     chunk_fn: Callable | None = None,
                     progress: Callable[[int], None] | None = None) -> Rollouts:
  """Roll ``policy`` out for ``num_episodes`` one-episode envs, ``chunk_size`` at a time.

  ``seed`` keys the resets (the targets) and, unless ``action_seed`` is given, the
  action noise. ``deterministic`` uses the mean action; ``action_noise`` perturbs
  only what the env executes (module docstring). The last chunk is padded to
  ``chunk_size`` so every chunk reuses one compiled program.
  """
  if num_episodes < 1:
    raise ValueError(f"collect_rollouts: --num-episodes must be >= 1, got {num_episodes}")
  action_noise = check_action_noise(action_noise)
  if action_scale is None or num_steps is None:
    scale0, steps0 = _env_constants()
    action_scale = scale0 if action_scale is None else action_scale
    num_steps = steps0 if num_steps is None else num_steps
  chunk = min(num_episodes, chunk_size or DEFAULT_CHUNK)
  if chunk < 1:
    raise ValueError(f"collect_rollouts: chunk_size must be >= 1, got {chunk_size}")
  fn = chunk_fn or cached_chunk_fn(env, num_steps, action_scale, action_noise)
  reset_key = jax.random.fold_in(jax.random.PRNGKey(seed), DEMO_RESET_STREAM)
  action_key = jax.random.fold_in(jax.random.PRNGKey(seed if action_seed is None else action_seed), 1)
  t0 = time.perf_counter()
  parts = []
  for c in range(math.ceil(num_episodes / chunk)):
    ids = np.arange(c * chunk, (c + 1) * chunk)
    real = int(min(chunk, num_episodes - c * chunk))
    out = fn(policy, jnp.asarray(ids, jnp.int32), reset_key, action_key, jnp.asarray(deterministic))
    parts.append({k: np.asarray(v)[:real] for k, v in jax.device_get(out).items()})
    if progress is not None:
      progress(real)
  cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
  return Rollouts(**{k: cat[k] for k in (*STEP_FIELDS, "valid", "length", "episode_success",
                                         "final_distance")},
                  seed=seed, deterministic=bool(deterministic), action_noise=action_noise,
                  seconds=time.perf_counter() - t0)
