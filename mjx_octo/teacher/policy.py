"""The trained SAC teacher as a policy object for rollouts and evaluation.

``Teacher`` is a pytree (params and normaliser are leaves; the network spec and
config are static), so it can be passed into ``jax.jit`` as an argument and
one compiled program serves any teacher of the same shape.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from mjx_octo.config import ConfigError, apply_overrides
from mjx_octo.teacher import checkpoint
from mjx_octo.teacher.checkpoint import NetworkSpec, TeacherCheckpointError
from mjx_octo.teacher.sac import SacConfig


@functools.lru_cache(maxsize=None)
def sac_networks(spec: NetworkSpec) -> Any:
  """brax SAC networks for ``spec`` (the same code path brax trained with)."""
  from brax.training import types as brax_types
  from brax.training.acme import running_statistics
  from brax.training.agents.sac import networks as brax_sac_networks

  preprocess = (running_statistics.normalize if spec.normalize_observations
                else brax_types.identity_observation_preprocessor)
  # brax builds arrays (a dummy obs) at construction; keep them concrete even when the
  # first call happens inside a trace, or the cached networks would hold a leaked tracer.
  with jax.ensure_compile_time_eval():
    return brax_sac_networks.make_sac_networks(
        observation_size=spec.obs_size, action_size=spec.action_size,
        preprocess_observations_fn=preprocess, hidden_layer_sizes=spec.hidden_layer_sizes)


@flax.struct.dataclass
class Teacher:
  """A SAC policy: ``act(obs, key, deterministic)`` -> action in [-1, 1]."""
  params: Any
  """Policy network params (brax/flax ``{"params": {...}}``)."""
  normalizer: Any
  """Observation normaliser, ``running_statistics.NestedMeanStd(mean, std)``."""
  network: NetworkSpec = flax.struct.field(pytree_node=False)
  config: SacConfig = flax.struct.field(pytree_node=False, default=SacConfig())

  def logits(self, obs: jax.Array) -> jax.Array:
    """Distribution parameters (loc, pre-softplus scale) for ``obs`` of shape (..., obs_size)."""
    return sac_networks(self.network).policy_network.apply(self.normalizer, self.params, obs)

  def act(self, obs: jax.Array, key: jax.Array, deterministic: bool | jax.Array = True) -> jax.Array:
    """Actions for ``obs`` (..., obs_size): tanh(mean) if deterministic, else a sample.

    ``deterministic`` may be a traced bool, so one compiled program serves both
    modes. One ``key`` draws independent noise for every row of a batch; under
    ``jax.vmap`` pass one key per row.
    """
    dist = sac_networks(self.network).parametric_action_distribution
    logits = self.logits(obs)
    if isinstance(deterministic, bool):
      return dist.mode(logits) if deterministic else dist.sample(logits, key)
    return jnp.where(deterministic, dist.mode(logits), dist.sample(logits, key))

  @property
  def obs_size(self) -> int:
    return self.network.obs_size

  @property
  def action_size(self) -> int:
    return self.network.action_size


def make_teacher(policy_params: Any, normalizer: dict[str, Any], network: NetworkSpec,
                 config: SacConfig | None = None) -> Teacher:
  """Wrap raw arrays (from training or a checkpoint) as a ``Teacher``."""
  from brax.training.acme import running_statistics

  params = jax.tree_util.tree_map(jnp.asarray, policy_params)
  mean_std = running_statistics.NestedMeanStd(mean=jnp.asarray(normalizer["mean"], jnp.float32),
                                              std=jnp.asarray(normalizer["std"], jnp.float32))
  return Teacher(params=params, normalizer=mean_std, network=network,
                 config=config if config is not None else SacConfig())


def _check_shapes(params: Any, normalizer: dict[str, Any], network: NetworkSpec, where: str) -> None:
  expected = jax.eval_shape(sac_networks(network).policy_network.init, jax.random.PRNGKey(0))
  got = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
  shapes = lambda t: {jax.tree_util.keystr(k): tuple(v.shape)
                      for k, v in jax.tree_util.tree_leaves_with_path(t)}
  if shapes(expected) != shapes(got):
    raise TeacherCheckpointError(f"{where}: policy params do not match {checkpoint.NETWORK_FILE} "
                                 f"(expected {shapes(expected)}, got {shapes(got)})")
  for name in ("mean", "std"):
    if tuple(normalizer[name].shape) != (network.obs_size,):
      raise TeacherCheckpointError(f"{where}: normalizer {name} has shape {normalizer[name].shape}, "
                                   f"expected ({network.obs_size},)")


def load_teacher(path: str | os.PathLike) -> Teacher:
  """Load a teacher dir (or a run dir holding ``teacher/``); errors name the path."""
  p = checkpoint.resolve(path)
  network = checkpoint.load_network(p)
  try:
    config = apply_overrides(SacConfig(), checkpoint.load_config(p), str(p / checkpoint.CONFIG_FILE))
  except ConfigError as e:
    raise TeacherCheckpointError(str(e)) from e
  params, normalizer = checkpoint.load_arrays(p)
  _check_shapes(params, normalizer, network, str(p / checkpoint.POLICY_DIR))
  return make_teacher(params, normalizer, network, config)


def save_teacher(path: str | os.PathLike, teacher: Teacher,
                 summary: dict[str, Any] | None = None) -> None:
  """Write ``teacher`` as a checkpoint dir (see ``checkpoint`` for the layout)."""
  normalizer = {"mean": teacher.normalizer.mean, "std": teacher.normalizer.std}
  checkpoint.save(path, teacher.params, normalizer, teacher.network,
                  dataclasses.asdict(teacher.config), summary)
