"""Training wrappers: vmapping plus an auto-reset that draws a FRESH episode each time.

brax's ``AutoResetWrapper`` swaps in the cached first state of the batch slot, so a slot sees
the same target forever; ``FreshAutoReset`` instead calls ``reset`` again with the per-env key
kept in ``state.info['rng']``, so every episode gets a new target and new initial joints.

Timing convention (the same as brax's, which SAC and the evaluator rely on): the state
returned by a step that ends an episode carries two halves --
  * ``reward``, ``done``, ``metrics``, ``info['steps']`` and ``info['truncation']`` describe
    the transition that just ended the old episode (SAC masks truncated transitions with
    ``info['truncation']``; ``EvalWrapper`` reads the episode length from ``info['steps']``);
  * ``obs``, ``pipeline_state`` and every other ``info`` field (``target``, ``rng``, ...) are
    already the new episode's first state.
The next ``step`` zeroes ``steps``/``truncation`` of those slots before stepping them.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import DomainRandomizationVmapWrapper, VmapWrapper

# Fields of info that belong to the finished transition, not to the freshly reset episode.
_TRANSITION_INFO = ("steps", "truncation")


def _select(done: jax.Array, new: jax.Array, old: jax.Array) -> jax.Array:
  mask = jnp.reshape(done, done.shape + (1,) * (old.ndim - done.ndim))
  return jnp.where(mask, new, old)


class FreshAutoReset(Wrapper):
  """Auto-reset for a BATCHED env (wrap a vmapped env): done slots restart with a new key."""

  def reset(self, rng: jax.Array) -> State:
    state = self.env.reset(rng)
    if "rng" not in state.info:
      raise KeyError(f"FreshAutoReset: {type(self.env.unwrapped).__name__}.reset must put a "
                     "per-env key in state.info['rng'] (FrankaReach does)")
    return state

  def step(self, state: State, action: jax.Array) -> State:
    was_done = state.done.astype(bool)
    info = dict(state.info)
    for key in _TRANSITION_INFO:
      if key in info:
        info[key] = jnp.where(was_done, jnp.zeros_like(info[key]), info[key])
    state = state.replace(done=jnp.zeros_like(state.done), info=info)
    state = self.env.step(state, action)
    return jax.lax.cond(jnp.any(state.done > 0), self._reset_done, lambda s: s, state)

  def _reset_done(self, state: State) -> State:
    done = state.done > 0
    fresh = self.env.reset(state.info["rng"])
    sel = lambda new, old: _select(done, new, old)
    info = {key: value if key in _TRANSITION_INFO else jax.tree.map(sel, fresh.info[key], value)
            for key, value in state.info.items()}
    return state.replace(pipeline_state=jax.tree.map(sel, fresh.pipeline_state,
                                                     state.pipeline_state),
                         obs=jax.tree.map(sel, fresh.obs, state.obs), info=info)


class RepeatAction(Wrapper):
  """Apply one action ``repeat`` times (unbatched env); stop stepping once an episode ends."""

  def __init__(self, env: Env, repeat: int):
    super().__init__(env)
    if repeat < 1:
      raise ValueError(f"RepeatAction(repeat={repeat}): action_repeat must be >= 1")
    self.repeat = repeat

  def step(self, state: State, action: jax.Array) -> State:
    def body(carry, _):
      current, total = carry
      stepped = self.env.step(current, action)
      over = current.done > 0
      nxt = jax.tree.map(lambda old, new: jnp.where(over, old, new), current, stepped)
      return (nxt, total + jnp.where(over, 0.0, stepped.reward)), None

    (state, total), _ = jax.lax.scan(body, (state, jnp.zeros_like(state.reward)), (),
                                     self.repeat)
    return state.replace(reward=total)


def wrap_for_brax_training(
    env: Env,
    episode_length: int,
    action_repeat: int = 1,
    randomization_fn: Callable | None = None,
) -> Env:
  """Drop-in for brax's ``envs.training.wrap`` (SAC/PPO ``wrap_env_fn``): vmap + fresh reset.

  Episodes are ended by the env itself (``FrankaReach.max_steps``), so ``episode_length``
  must equal it: brax's evaluator unrolls exactly ``episode_length // action_repeat`` steps.
  ``reset`` takes a batch of keys, shape (num_envs, 2), like brax's ``VmapWrapper``.
  """
  max_steps = getattr(env.unwrapped, "max_steps", None)
  if max_steps is not None and episode_length != max_steps:
    raise ValueError(
        f"wrap_for_brax_training: episode_length={episode_length} but "
        f"{type(env.unwrapped).__name__} ends episodes at max_steps={max_steps}; pass "
        f"episode_length={max_steps} (or build the env with max_steps={episode_length})")
  if action_repeat != 1:
    env = RepeatAction(env, action_repeat)
  if randomization_fn is None:
    env = VmapWrapper(env)
  else:
    env = DomainRandomizationVmapWrapper(env, randomization_fn)
  return FreshAutoReset(env)
