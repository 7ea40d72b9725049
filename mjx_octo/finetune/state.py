"""The training state: one pytree, checkpointed whole, so a resumed run is the same run.

``rng`` is the run's base key (a raw uint32 ``PRNGKey``, so orbax stores it as a
plain array). It never changes: step ``s`` draws its keys from ``fold_in(rng, s)``, which
makes the data order and every other random draw a function of (seed, step).
"""

from __future__ import annotations

from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax


@flax.struct.dataclass
class TrainState:
  step: jax.Array  # () int32: steps taken
  params: Any  # fp32 model params (the full tree, frozen parts included)
  opt_state: Any
  rng: jax.Array  # (2,) uint32 base key


def create_state(params: Any, tx: optax.GradientTransformation, seed: int) -> TrainState:
  params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32)
                        if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else jnp.asarray(x),
                        params)
  return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params),
                    rng=jax.random.PRNGKey(seed))


def step_keys(rng: jax.Array, step: jax.Array | int) -> tuple[jax.Array, jax.Array, jax.Array]:
  """(sample, augment, model) keys of step ``step``: the only randomness a step uses."""
  k = jax.random.split(jax.random.fold_in(rng, step), 3)
  return k[0], k[1], k[2]
