"""The closed-loop runner: one policy, N FrankaReach envs at once, until every episode is done.

Seeds fix episodes: env ``i`` of seed ``s`` is reset from ``fold_in(fold_in(PRNGKey(s), 0), i)``,
so every policy sees the same targets and start states for the same seed (and episode ``i``
does not depend on N). The policy's randomness is a separate stream, ``fold_in(PRNGKey(s), 1)``,
folded with the step index.

State-only policies run the whole episode, after one jitted reset shared by all policies, as
one jitted ``lax.while_loop`` (a scan that stops when every env is done): no Python per step. Image policies step from Python: render the envs still running,
one batched ``policy.act``, one jitted vmapped env step. Finished envs are frozen: their state,
distance and step count no longer change, whatever the policy outputs for them.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_octo.evaluation.episodes import EpisodeRecord
from mjx_octo.evaluation.stats import SuccessStats, success_stats

# Observation layout (docs/CONTRACTS.md): qpos[0:7], qvel[7:14], fingertip[14:17], target[17:20].
QPOS = slice(0, 7)
FINGERTIP = slice(14, 17)
TARGET = slice(17, 20)


def env_constants() -> tuple[float, int]:
  """(SUCCESS_DIST, MAX_STEPS) from ``mjx_octo.envs``; the contract's values if it is absent."""
  try:
    from mjx_octo import envs
    return float(envs.SUCCESS_DIST), int(envs.MAX_STEPS)
  except (ImportError, AttributeError):
    return 0.05, 200


@dataclasses.dataclass
class EpisodeResults:
  """N episodes of one policy under one seed; arrays are numpy, indexed by episode."""
  policy: str
  seed: int
  success: np.ndarray  # (N,) bool
  steps: np.ndarray  # (N,) int: control steps until success or the step cap
  start_distance: np.ndarray  # (N,) m
  final_distance: np.ndarray  # (N,) m, at the step the episode ended
  min_distance: np.ndarray  # (N,) m, closest approach
  target: np.ndarray  # (N, 3)
  init_qpos: np.ndarray  # (N, 7)
  qpos_traj: np.ndarray | None = None  # (T+1, N, 7): reset pose then one row per step
  dist_traj: np.ndarray | None = None  # (T+1, N): fingertip-target distance, same rows
  frames: dict[str, np.ndarray] | None = None  # {"overhead": (T, K, ...), "wrist": ...}: what
  #   the policy saw in the first K envs, when the image path ran with record_video_envs=K
  wall_s: float = 0.0
  num_steps_run: int = 0  # loop iterations (max over envs of steps)
  checkpoint_step: int | None = None

  @property
  def num_envs(self) -> int:
    return int(self.success.shape[0])

  def stats(self) -> SuccessStats:
    return success_stats(self.success, self.steps, self.final_distance)

  def records(self) -> list[EpisodeRecord]:
    return [EpisodeRecord(
        policy=self.policy, seed=int(self.seed), episode=i, success=bool(self.success[i]),
        steps=int(self.steps[i]), start_distance=float(self.start_distance[i]),
        final_distance=float(self.final_distance[i]), min_distance=float(self.min_distance[i]),
        target=tuple(float(x) for x in self.target[i]),
        init_qpos=tuple(float(x) for x in self.init_qpos[i]),
        checkpoint_step=self.checkpoint_step) for i in range(self.num_envs)]

  def summary(self) -> dict[str, Any]:
    s = self.stats().to_dict()
    env_steps = int(self.steps.sum())
    s.update(policy=self.policy, seed=int(self.seed), success_rate=s["rate"], wall_s=self.wall_s,
             episodes_per_s=(self.num_envs / self.wall_s if self.wall_s else None),
             env_steps=env_steps, checkpoint_step=self.checkpoint_step)
    return s


# The runner's per-env bookkeeping is a plain dict pytree (a dict subclass would be a jax leaf).
_Loop = dict


def _where(mask: jax.Array, new: Any, old: Any) -> Any:
  """Per-env select over a batched pytree: ``new`` where mask, else ``old``."""
  def sel(n, o):
    m = mask.reshape(mask.shape + (1,) * (n.ndim - mask.ndim))
    return jnp.where(m, n, o)
  return jax.tree_util.tree_map(sel, new, old)


def _distance(obs: jax.Array) -> jax.Array:
  return jnp.linalg.norm(obs[..., FINGERTIP] - obs[..., TARGET], axis=-1)


class ClosedLoopRunner:
  """Holds one env and its compiled reset/step/episode functions, reused across seeds."""

  def __init__(self, env: Any = None, max_steps: int | None = None,
               success_dist: float | None = None):
    dist, cap = env_constants()
    if env is None:
      env = default_env()
    self.env = env
    self.max_steps = int(cap if max_steps is None else max_steps)
    self.success_dist = float(dist if success_dist is None else success_dist)
    if self.max_steps < 1:
      raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
    self._reset = jax.jit(self._reset_impl, static_argnums=1)
    self._step = jax.jit(self._step_impl)
    self._episode_tree = jax.jit(self._episode_impl)
    self._episodes: dict[int, tuple[Any, Callable]] = {}

  # --- pure pieces -------------------------------------------------------------------------

  def _reset_impl(self, seed_key: jax.Array, num_envs: int) -> _Loop:
    base = jax.random.fold_in(seed_key, 0)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(num_envs))
    state = jax.vmap(self.env.reset)(keys)
    d = _distance(state.obs)
    return _Loop(state=state, done=jnp.zeros(num_envs, bool), success=jnp.zeros(num_envs, bool),
                 steps=jnp.zeros(num_envs, jnp.int32), dist=d, min_dist=d, start_dist=d,
                 target=state.obs[:, TARGET], init_qpos=state.obs[:, QPOS],
                 t=jnp.zeros((), jnp.int32))

  def _step_impl(self, ls: _Loop, action: jax.Array) -> _Loop:
    action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    new = jax.vmap(self.env.step)(ls["state"], action)
    active = ~ls["done"]
    state = _where(active, new, ls["state"])
    dist = jnp.where(active, _distance(new.obs), ls["dist"])
    steps = ls["steps"] + active.astype(jnp.int32)
    reached = dist < self.success_dist
    env_done = jnp.asarray(new.done) > 0
    done = ls["done"] | (active & (reached | env_done | (steps >= self.max_steps)))
    return _Loop(state=state, done=done, success=ls["success"] | (active & reached),
                 steps=steps, dist=dist, min_dist=jnp.minimum(ls["min_dist"], dist),
                 start_dist=ls["start_dist"], target=ls["target"], init_qpos=ls["init_qpos"],
                 t=ls["t"] + 1)

  def _episode_impl(self, ls, seed_key, pcarry, policy):
    """The rest of the episode after reset, for a state-only policy: one ``lax.while_loop``.

    Reset is a separate jitted program shared by every policy and path: an MJX compile
    costs tens of seconds on CPU, and reset is a large part of it.
    """
    max_steps = self.max_steps
    num_envs = ls["done"].shape[0]
    pkey = jax.random.fold_in(seed_key, 1)
    traj = (jnp.zeros((max_steps + 1, num_envs, 7), jnp.float32).at[0].set(ls["state"].obs[:, QPOS]),
            jnp.zeros((max_steps + 1, num_envs), jnp.float32).at[0].set(ls["dist"]))

    def cond(c):
      ls = c[0]
      return (ls["t"] < max_steps) & ~jnp.all(ls["done"])

    def body(c):
      ls, pc, traj = c
      pc, action = policy.act(pc, {"state": ls["state"].obs}, jax.random.fold_in(pkey, ls["t"]))
      ls = self._step_impl(ls, action)
      traj = (traj[0].at[ls["t"]].set(ls["state"].obs[:, QPOS]),
              traj[1].at[ls["t"]].set(ls["dist"]))
      return ls, pc, traj

    ls, _, traj = jax.lax.while_loop(cond, body, (ls, pcarry, traj))
    return ls, traj

  def _episode_fn(self, policy: Any) -> Callable:
    """Jitted episode ``(seed_key, pcarry, num_envs)``.

    A policy that is a pytree (e.g. ``TeacherPolicy``) goes in as a jit argument, so one
    compile serves every checkpoint of the same shape; any other policy is closed over and
    compiled once per policy object (and N).
    """
    leaves, _ = jax.tree_util.tree_flatten(policy)
    if not (len(leaves) == 1 and leaves[0] is policy):
      run = lambda ls, key, pc: self._episode_tree(ls, key, pc, policy)
    else:
      hit = self._episodes.get(id(policy))
      if hit is not None and hit[0] is policy:
        run = hit[1]
      else:
        run = jax.jit(lambda ls, key, pc: self._episode_impl(ls, key, pc, policy))
        self._episodes[id(policy)] = (policy, run)
    return lambda key, pc, n: run(self._reset(key, n), key, pc)

  # --- drivers -----------------------------------------------------------------------------

  def run(self, policy: Any, num_envs: int, seed: int, renderer: Any = None,
          record_video_envs: int = 0, keep_trajectory: bool = True, progress: bool = True,
          checkpoint_step: int | None = None) -> EpisodeResults:
    """Run ``num_envs`` episodes of ``policy`` under ``seed``; see the module docstring."""
    if num_envs < 1:
      raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    needs_images = bool(getattr(policy, "needs_images", False))
    if needs_images and renderer is None:
      raise ValueError(f"policy {getattr(policy, 'name', policy)!r} needs images: pass renderer= "
                       "(render.batch_renderer.BatchRenderer)")
    seed_key = jax.random.PRNGKey(int(seed))
    pcarry = policy.init_carry(num_envs)
    t0 = time.perf_counter()
    frames = None
    if needs_images:
      ls, traj, frames = self._run_images(policy, pcarry, seed_key, num_envs, renderer,
                                          record_video_envs, progress)
    else:
      ls, traj = self._episode_fn(policy)(seed_key, pcarry, num_envs)
      traj = jax.device_get(traj)
    host = jax.device_get({k: v for k, v in ls.items() if k != "state"})
    t_run = int(host["t"])
    wall = time.perf_counter() - t0
    return EpisodeResults(
        policy=str(getattr(policy, "name", type(policy).__name__)), seed=int(seed),
        success=np.asarray(host["success"], bool), steps=np.asarray(host["steps"], np.int64),
        start_distance=np.asarray(host["start_dist"], np.float64),
        final_distance=np.asarray(host["dist"], np.float64),
        min_distance=np.asarray(host["min_dist"], np.float64),
        target=np.asarray(host["target"], np.float64),
        init_qpos=np.asarray(host["init_qpos"], np.float64),
        qpos_traj=np.asarray(traj[0][: t_run + 1]) if keep_trajectory else None,
        dist_traj=np.asarray(traj[1][: t_run + 1]) if keep_trajectory else None,
        frames=frames, wall_s=wall,
        num_steps_run=t_run, checkpoint_step=checkpoint_step)

  def _run_images(self, policy, pcarry, seed_key, num_envs, renderer, record_video_envs,
                  progress):
    ls = self._reset(seed_key, num_envs)
    pkey = jax.random.fold_in(seed_key, 1)
    obs = np.asarray(ls["state"].obs)
    primary, wrist = (np.array(x) for x in renderer.render(obs[:, QPOS], obs[:, TARGET]))
    traj = [obs[:, QPOS].copy()]
    dtraj = [np.asarray(ls["dist"])]
    k = min(int(record_video_envs), num_envs)
    kept = {"overhead": [], "wrist": []}
    done = np.zeros(num_envs, bool)
    bar = _progress(self.max_steps, progress, f"{getattr(policy, 'name', 'policy')} closed loop")
    for t in range(self.max_steps):
      if t > 0:  # re-render only the envs still running; frozen envs keep their last frame
        idx = np.flatnonzero(~done)
        p, w = renderer.render(obs[idx, QPOS], obs[idx, TARGET])
        # Fresh arrays each step: a policy may keep the previous ones (history) in its carry.
        primary, wrist = primary.copy(), wrist.copy()
        primary[idx], wrist[idx] = p, w
      if k:
        kept["overhead"].append(primary[:k].copy())
        kept["wrist"].append(wrist[:k].copy())
      pcarry, action = policy.act(
          pcarry, {"state": ls["state"].obs, "image_primary": primary, "image_wrist": wrist},
          jax.random.fold_in(pkey, t))
      ls = self._step(ls, action)
      obs, done, dist = jax.device_get((ls["state"].obs, ls["done"], ls["dist"]))
      traj.append(np.asarray(obs[:, QPOS]))
      dtraj.append(np.asarray(dist))
      if bar is not None:
        bar.update(1)
        bar.set_postfix(running=int((~done).sum()))
      if done.all():
        break
    if bar is not None:
      bar.close()
    frames = {k_: np.stack(v, axis=0) for k_, v in kept.items()} if k else None
    return ls, (np.stack(traj, axis=0), np.stack(dtraj, axis=0)), frames


def _progress(total: int, enabled: bool, desc: str, unit: str = "step"):
  if not enabled:
    return None
  from tqdm.auto import tqdm
  return tqdm(total=total, desc=desc, unit=unit, leave=False)


_DEFAULT_ENV: list[Any] = []
_RUNNERS: dict[tuple[int, int], ClosedLoopRunner] = {}


def default_env() -> Any:
  """The shared ``FrankaReach`` instance (built once; model upload is not free)."""
  if not _DEFAULT_ENV:
    try:
      from mjx_octo.envs import FrankaReach
    except ImportError as e:
      raise ImportError(f"closed-loop eval needs mjx_octo.envs.FrankaReach ({e}); "
                        "or pass env= explicitly") from e
    _DEFAULT_ENV.append(FrankaReach())
  return _DEFAULT_ENV[0]


def get_runner(env: Any = None, max_steps: int | None = None) -> ClosedLoopRunner:
  """A cached runner per (env, max_steps), so sweeps over seeds compile once."""
  env = default_env() if env is None else env
  key = (id(env), -1 if max_steps is None else int(max_steps))
  runner = _RUNNERS.get(key)
  if runner is None or runner.env is not env:
    runner = _RUNNERS[key] = ClosedLoopRunner(env, max_steps)
  return runner


def run_closed_loop(policy: Any, num_envs: int, seed: int, renderer: Any = None,
                    max_steps: int | None = None, record_video_envs: int = 0,
                    progress: bool = True, env: Any = None, keep_trajectory: bool = True,
                    checkpoint_step: int | None = None) -> EpisodeResults:
  """Evaluate ``policy`` on ``num_envs`` episodes of ``seed`` (see ``ClosedLoopRunner``).

  ``policy`` follows the Policy protocol (docs/CONTRACTS.md). Image policies need
  ``renderer`` (a ``BatchRenderer``); ``record_video_envs=K`` keeps what the first K envs saw.
  """
  return get_runner(env, max_steps).run(
      policy, num_envs, seed, renderer=renderer, record_video_envs=record_video_envs,
      keep_trajectory=keep_trajectory, progress=progress, checkpoint_step=checkpoint_step)


def run_seeds(policy: Any, seeds: Sequence[int], num_envs: int, renderer: Any = None,
              max_steps: int | None = None, progress: bool = True, env: Any = None,
              record_video_envs: int = 0, checkpoint_step: int | None = None,
              reuse: Callable[[int], EpisodeResults | None] | None = None,
              on_result: Callable[[EpisodeResults], None] | None = None
              ) -> list[EpisodeResults]:
  """One ``run_closed_loop`` per seed, with a progress bar over seeds.

  ``reuse(seed)`` may return a seed's earlier results, which are then not run again (they may
  lack ``frames``: reuse and ``record_video_envs`` do not mix); ``on_result`` gets each newly
  run seed's results as soon as it ends (to save them).
  """
  if reuse is not None and record_video_envs:
    raise ValueError("run_seeds: reuse= gives back results without the frames that "
                     f"record_video_envs={record_video_envs} asks for")
  out = []
  seeds = list(seeds)
  bar = _progress(len(seeds), progress and len(seeds) > 1,
                  f"{getattr(policy, 'name', 'policy')} seeds", unit="seed")
  for s in seeds:
    r = reuse(s) if reuse is not None else None
    if r is None:
      r = run_closed_loop(policy, num_envs, s, renderer=renderer, max_steps=max_steps,
                          progress=progress, env=env, record_video_envs=record_video_envs,
                          checkpoint_step=checkpoint_step)
      if on_result is not None:
        on_result(r)
    out.append(r)
    if bar is not None:
      bar.update(1)
      bar.set_postfix(seed=s, success=f"{100 * r.success.mean():.1f}%")
  if bar is not None:
    bar.close()
  return out
