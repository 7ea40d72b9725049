"""One episode per env, all envs at once: a jitted ``lax.scan`` over the horizon.

Unlike brax's evaluator (which sums per-step metrics), the outcome of each env
is latched at its first ``done``: an episode counts as a success iff the env
reported ``success`` while still active, and its length is the control step at
which it ended. Envs that finished keep stepping (cheaper than freezing their
state) but nothing they do after ``done`` is counted, so every env contributes
exactly one episode.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

ActFn = Callable[[jax.Array, jax.Array], jax.Array]  # (obs (N, obs), key) -> action (N, act)


class EpisodeStats(NamedTuple):
  """Per-env outcome of one episode each (arrays of shape (N,))."""
  success: jax.Array         # bool: reached the target before the episode ended
  length: jax.Array          # int32: control steps until done (horizon if never done)
  ret: jax.Array             # float32: undiscounted return
  final_distance: jax.Array  # float32: env metric `distance` at the episode's last step


def run_episodes(env: Any, act: ActFn, key: jax.Array, num_envs: int,
                 num_steps: int) -> EpisodeStats:
  """Trace-friendly core: reset ``num_envs`` raw envs, scan ``num_steps`` steps."""
  reset_key, run_key = jax.random.split(key)
  state = jax.vmap(env.reset)(jax.random.split(reset_key, num_envs))
  step = jax.vmap(env.step)
  zeros_f = jnp.zeros((num_envs,), jnp.float32)
  init = (state, jnp.ones((num_envs,), bool),
          EpisodeStats(jnp.zeros((num_envs,), bool), jnp.full((num_envs,), num_steps, jnp.int32),
                       zeros_f, state.metrics.get("distance", zeros_f).astype(jnp.float32)))

  def body(carry, xs):
    state, active, stats = carry
    t, k = xs
    nstate = step(state, act(state.obs, k))
    done = nstate.done > 0
    stats = EpisodeStats(
        success=stats.success | (active & (nstate.metrics["success"] > 0)),
        length=jnp.where(active & done, t + 1, stats.length),
        ret=stats.ret + jnp.where(active, nstate.reward, 0.0),
        final_distance=jnp.where(active, nstate.metrics.get("distance", zeros_f), stats.final_distance))
    return (nstate, active & ~done, stats), None

  xs = (jnp.arange(num_steps, dtype=jnp.int32), jax.random.split(run_key, num_steps))
  (_, _, stats), _ = jax.lax.scan(body, init, xs)
  return stats


@functools.lru_cache(maxsize=8)
def make_teacher_evaluator(env: Any, num_envs: int, num_steps: int | None = None
                           ) -> Callable[..., EpisodeStats]:
  """``(teacher, key, deterministic) -> EpisodeStats``, jitted once per network shape.

  Params and normaliser are traced arguments and ``deterministic`` is a traced
  bool, so every teacher of one shape, in both modes, reuses one compiled program
  (CPU compiles of the MJX step take tens of seconds). Cached per ``env`` object.
  """
  from mjx_octo.teacher.policy import Teacher

  if num_steps is None:
    num_steps = int(getattr(env, "max_steps", 0)) or _default_steps()
  if num_envs < 1:
    raise ValueError(f"--num-eval-envs must be >= 1, got {num_envs}")

  @functools.partial(jax.jit, static_argnames="network")
  def core(params: Any, normalizer: Any, key: jax.Array, deterministic: jax.Array,
           network: Any) -> EpisodeStats:
    teacher = Teacher(params=params, normalizer=normalizer, network=network)
    act = lambda obs, k: teacher.act(obs, k, deterministic)
    return run_episodes(env, act, key, num_envs, num_steps)

  def evaluate(teacher: Any, key: jax.Array, deterministic: bool | jax.Array = True) -> EpisodeStats:
    return core(teacher.params, teacher.normalizer, key, jnp.asarray(deterministic),
                network=teacher.network)

  evaluate.jitted = core  # type: ignore[attr-defined]  (tests count compiles)
  return evaluate


def _default_steps() -> int:
  from mjx_octo.envs import MAX_STEPS
  return MAX_STEPS


def summarize(stats: EpisodeStats) -> dict[str, float | int | None]:
  """Plain-Python summary: success rate, mean steps to success (None if no success)."""
  success = np.asarray(stats.success, bool)
  length = np.asarray(stats.length)
  n, k = int(success.size), int(success.sum())
  return {
      "num_episodes": n,
      "num_success": k,
      "success_rate": k / n,
      "mean_steps_to_success": float(length[success].mean()) if k else None,
      "mean_length": float(length.mean()),
      "mean_return": float(np.asarray(stats.ret).mean()),
      "mean_final_distance": float(np.asarray(stats.final_distance).mean()),
  }


def evaluate_teacher(teacher: Any, env: Any, num_envs: int, seed: int = 0,
                     num_steps: int | None = None) -> dict[str, dict[str, Any]]:
  """Deterministic and stochastic evaluation, ``num_envs`` episodes each (same targets)."""
  run = make_teacher_evaluator(env, num_envs, num_steps)
  key = jax.random.PRNGKey(seed)
  out = {}
  for mode, det in (("deterministic", True), ("stochastic", False)):
    out[mode] = summarize(jax.device_get(run(teacher, key, det)))
  return out
