"""FrankaReach: move the Panda's fingertip to a green target sphere, as a brax ``Env`` on MJX.

One env step = ``n_substeps`` MJX physics steps of 0.05 s (default 1, i.e. 20 Hz control).
The action is a joint-space delta: new target = qpos + ACTION_SCALE * clip(action, -1, 1),
clipped to the joint limits and tracked by stiff position servos (docs/ENV.md).
The env counts its own steps and truncates at ``max_steps``, so no brax EpisodeWrapper is
needed; ``wrappers.wrap_for_brax_training`` adds vmapping and fresh-target auto-reset.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from mjx_octo.envs import panda_model

ACTION_SCALE = 0.1  # rad of joint-target change per unit action
SUCCESS_DIST = 0.05  # m, fingertip-target distance that counts as reached (and ends the episode)
MAX_STEPS = 200  # control steps per episode before truncation
# Target zone (world frame, m): a box in front of the robot, all of it reachable (docs/ENV.md).
TARGET_LOW = np.array([0.25, -0.35, 0.40])
TARGET_HIGH = np.array([0.65, 0.35, 0.75])
MIN_START_DIST = 0.10  # m: no target starts closer than this to the initial fingertip
INIT_NOISE = 0.15  # rad, half-width of the uniform noise added to HOME_QPOS at reset
_NUM_CANDIDATES = 8  # targets drawn per reset; the first far enough is used (jittable rejection)

OBS_SIZE = 20
OBS_QPOS = slice(0, 7)
OBS_QVEL = slice(7, 14)
OBS_FINGERTIP = slice(14, 17)
OBS_TARGET = slice(17, 20)
OBS_SLICES: dict[str, slice] = {
    "qpos": OBS_QPOS, "qvel": OBS_QVEL, "fingertip": OBS_FINGERTIP, "target": OBS_TARGET}


def reward_fn(distance: jax.Array, success: jax.Array) -> jax.Array:
  """Dense -distance plus a +1 bonus on the (terminal) success step."""
  return -distance + success.astype(distance.dtype)


class FrankaReach(Env):
  """Reach task; ``state.pipeline_state`` is an ``mjx.Data`` (target in ``mocap_pos[0]``).

  The scene is fully given by ``(qpos, target)`` = ``(pipeline_state.qpos, info['target'])``:
  a renderer calls ``panda_model.pose_scene(model, data, qpos, target)``. Derived positions
  inside ``pipeline_state`` (``xpos``, ``site_xpos``) are MuJoCo's post-``mj_step`` values,
  i.e. one step stale, and zero after reset; the obs fingertip is exact FK at ``qpos``.

  ``state.info``: ``rng`` (raw key for the next auto-reset), ``target`` (3,), ``steps`` (int32
  control steps taken), ``truncation`` (1.0 when the step hit ``max_steps`` without success).
  ``state.metrics``: ``success``, ``distance``, ``steps`` (float32).
  """

  def __init__(self, n_substeps: int = 1, init_noise: float = INIT_NOISE,
               max_steps: int = MAX_STEPS, menagerie_dir: str | None = None,
               mj_model: mujoco.MjModel | None = None):
    if n_substeps < 1:
      raise ValueError(f"FrankaReach(n_substeps={n_substeps}): need at least one physics step")
    if max_steps < 1:
      raise ValueError(f"FrankaReach(max_steps={max_steps}): need at least one step")
    self.mj_model = mj_model if mj_model is not None else panda_model.load_mj_model(menagerie_dir)
    panda_model.check_model(self.mj_model, where="FrankaReach(mj_model=...)")
    # ``sys`` is the name brax's DomainRandomizationVmapWrapper swaps per env.
    self.sys = mjx.put_model(self.mj_model)
    self.n_substeps = n_substeps
    self.init_noise = float(init_noise)
    self.max_steps = int(max_steps)
    self._fingertip_fk = panda_model.SiteFK(self.mj_model, panda_model.FINGERTIP_SITE)
    self._lower = jnp.asarray(self.mj_model.jnt_range[:, 0], jnp.float32)
    self._upper = jnp.asarray(self.mj_model.jnt_range[:, 1], jnp.float32)
    self._home = jnp.asarray(panda_model.HOME_QPOS, jnp.float32)
    self._zone_low = jnp.asarray(TARGET_LOW, jnp.float32)
    self._zone_high = jnp.asarray(TARGET_HIGH, jnp.float32)
    corners = np.stack(np.meshgrid(*zip(TARGET_LOW, TARGET_HIGH), indexing="ij"), -1)
    self._zone_corners = jnp.asarray(corners.reshape(8, 3), jnp.float32)

  @property
  def dt(self) -> float:
    return float(self.mj_model.opt.timestep) * self.n_substeps

  @property
  def observation_size(self) -> int:
    return OBS_SIZE

  @property
  def action_size(self) -> int:
    return 7

  @property
  def backend(self) -> str:
    return "mjx"

  def reset(self, rng: jax.Array) -> State:
    if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
      rng = jax.random.key_data(rng)  # keep raw keys in info so jnp.where can select them
    rng, key_q, key_t = jax.random.split(rng, 3)
    noise = jax.random.uniform(key_q, (7,), minval=-self.init_noise, maxval=self.init_noise)
    qpos = jnp.clip(self._home + noise, self._lower, self._upper)
    fingertip = self._fingertip_fk(qpos)
    target = self.sample_target(key_t, fingertip)
    data = mjx.make_data(self.sys).replace(qpos=qpos, ctrl=qpos, mocap_pos=target[None])
    distance = jnp.linalg.norm(fingertip - target)
    zero = jnp.zeros((), jnp.float32)
    info = {"rng": rng, "target": target, "steps": jnp.zeros((), jnp.int32), "truncation": zero}
    metrics = {"success": zero, "distance": distance, "steps": zero}
    return State(pipeline_state=data, obs=self._obs(data, fingertip, target), reward=zero,
                 done=zero, metrics=metrics, info=info)

  def step(self, state: State, action: jax.Array) -> State:
    data = state.pipeline_state
    action = jnp.clip(action, -1.0, 1.0)
    ctrl = jnp.clip(data.qpos + ACTION_SCALE * action, self._lower, self._upper)
    data = data.replace(ctrl=ctrl)
    for _ in range(self.n_substeps):
      data = mjx.step(self.sys, data)
    fingertip = self._fingertip_fk(data.qpos)  # data.site_xpos is still at the pre-step qpos
    target = state.info["target"]
    distance = jnp.linalg.norm(fingertip - target)
    success = distance < SUCCESS_DIST
    steps = state.info["steps"] + 1
    timeout = steps >= self.max_steps
    done = success | timeout
    info = {**state.info, "steps": steps,
            "truncation": (timeout & ~success).astype(jnp.float32)}
    metrics = {"success": success.astype(jnp.float32), "distance": distance,
               "steps": steps.astype(jnp.float32)}
    return state.replace(pipeline_state=data, obs=self._obs(data, fingertip, target),
                         reward=reward_fn(distance, success), done=done.astype(jnp.float32),
                         metrics=metrics, info=info)

  def sample_target(self, key: jax.Array, fingertip: jax.Array) -> jax.Array:
    """Uniform in the zone, at least MIN_START_DIST from ``fingertip`` (first of K draws)."""
    cands = jax.random.uniform(key, (_NUM_CANDIDATES, 3), minval=self._zone_low,
                               maxval=self._zone_high)
    far = jnp.linalg.norm(cands - fingertip, axis=-1) >= MIN_START_DIST
    # All K draws too close has probability < 1e-10; the farthest zone corner is then used,
    # which is > 0.3 m from any point of the zone, so the guarantee holds unconditionally.
    corner_dists = jnp.linalg.norm(self._zone_corners - fingertip, axis=-1)
    corner = self._zone_corners[jnp.argmax(corner_dists)]
    return jnp.where(jnp.any(far), cands[jnp.argmax(far)], corner)

  def fingertip_pos(self, qpos: jax.Array) -> jax.Array:
    """Fingertip site position (world) at ``qpos``: exact FK, jittable."""
    return self._fingertip_fk(qpos)

  def _obs(self, data: mjx.Data, fingertip: jax.Array, target: jax.Array) -> jax.Array:
    return jnp.concatenate([data.qpos, data.qvel, fingertip, target]).astype(jnp.float32)
