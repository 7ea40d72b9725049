"""FrankaReach and its fresh auto-reset wrapper (CPU, 2 envs, a handful of steps).

Compiles are the cost here (MJX step: tens of seconds on a shared CPU), so every test uses
the same three jitted functions from module fixtures, with fixed shapes and dtypes.
"""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from brax.envs.base import Env, State

from mjx_octo.envs import (ACTION_SCALE, HOME_QPOS, INIT_NOISE, JOINT_LOWER, JOINT_UPPER,
                           MAX_STEPS, MIN_START_DIST, OBS_FINGERTIP, OBS_QPOS, OBS_QVEL,
                           OBS_SIZE, OBS_SLICES, OBS_TARGET, SUCCESS_DIST, TARGET_HIGH,
                           TARGET_LOW, FrankaReach, RepeatAction, pose_scene, reward_fn,
                           wrap_for_brax_training)

NUM_ENVS = 2


@pytest.fixture(scope="module")
def sim() -> SimpleNamespace:
  env = FrankaReach()
  wrapped = wrap_for_brax_training(env, episode_length=MAX_STEPS, action_repeat=1,
                                   randomization_fn=None)
  keys = jax.random.split(jax.random.PRNGKey(0), NUM_ENVS)
  ns = SimpleNamespace(env=env, wrapped=wrapped, keys=keys, reset_one=jax.jit(env.reset),
                       reset=jax.jit(wrapped.reset), step=jax.jit(wrapped.step))
  ns.state0 = ns.reset(keys)
  return ns


def _c_fingertip(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
  data = mujoco.MjData(model)
  pose_scene(model, data, qpos, np.zeros(3))
  return data.site("fingertip").xpos.copy()


def _with(state, **info):
  """State with some info fields replaced, keeping dtypes (no recompile)."""
  new = {k: jnp.asarray(v, state.info[k].dtype) for k, v in info.items()}
  return state.replace(info={**state.info, **new})


def _with_target(state, targets):
  targets = jnp.asarray(targets, jnp.float32)
  ps = state.pipeline_state
  ps = ps.replace(mocap_pos=targets[:, None, :].astype(ps.mocap_pos.dtype))
  obs = state.obs.at[:, OBS_TARGET].set(targets)
  return _with(state, target=targets).replace(pipeline_state=ps, obs=obs)


def test_constants_match_contract():
  assert (ACTION_SCALE, SUCCESS_DIST, MAX_STEPS, OBS_SIZE) == (0.1, 0.05, 200, 20)
  assert [OBS_SLICES[k] for k in ("qpos", "qvel", "fingertip", "target")] == [
      OBS_QPOS, OBS_QVEL, OBS_FINGERTIP, OBS_TARGET]
  assert (OBS_QPOS, OBS_QVEL, OBS_FINGERTIP, OBS_TARGET) == (
      slice(0, 7), slice(7, 14), slice(14, 17), slice(17, 20))
  assert TARGET_LOW[2] >= 0.40 and TARGET_HIGH[2] <= 0.75
  assert np.all(HOME_QPOS > JOINT_LOWER) and np.all(HOME_QPOS < JOINT_UPPER)


def test_reset_shapes_dtypes_and_consistency(sim):
  s = sim.state0
  assert sim.wrapped.observation_size == OBS_SIZE and sim.wrapped.action_size == 7
  assert s.obs.shape == (NUM_ENVS, OBS_SIZE) and s.obs.dtype == jnp.float32
  assert s.reward.shape == s.done.shape == (NUM_ENVS,)
  assert s.info["steps"].dtype == jnp.int32 and s.info["rng"].shape == (NUM_ENVS, 2)
  assert set(s.metrics) == {"success", "distance", "steps"}
  obs = np.asarray(s.obs)
  np.testing.assert_array_equal(obs[:, OBS_QPOS], np.asarray(s.pipeline_state.qpos))
  np.testing.assert_array_equal(obs[:, OBS_QVEL], 0.0)
  np.testing.assert_array_equal(obs[:, OBS_TARGET], np.asarray(s.info["target"]))
  np.testing.assert_array_equal(obs[:, OBS_TARGET], np.asarray(s.pipeline_state.mocap_pos[:, 0]))
  model, data = sim.env.mj_model, mujoco.MjData(sim.env.mj_model)
  for i in range(NUM_ENVS):  # (qpos, target) rebuilds the scene; obs fingertip = its site
    pose_scene(model, data, obs[i, OBS_QPOS], obs[i, OBS_TARGET])
    np.testing.assert_allclose(obs[i, OBS_FINGERTIP], data.site("fingertip").xpos, atol=1e-5)
    np.testing.assert_allclose(data.body("target").xpos, obs[i, OBS_TARGET], atol=1e-6)
    tip_to_wrist_cam = np.linalg.norm(data.cam("wrist").xpos - data.site("fingertip").xpos)
    assert 0.05 < tip_to_wrist_cam < 0.2  # the wrist camera rides on the hand


def test_initial_joints_and_targets(sim):
  obs = np.asarray(sim.state0.obs)
  q, tip, target = obs[:, OBS_QPOS], obs[:, OBS_FINGERTIP], obs[:, OBS_TARGET]
  assert np.all(np.abs(q - HOME_QPOS) <= INIT_NOISE + 1e-6)
  assert np.all((target >= TARGET_LOW) & (target <= TARGET_HIGH))
  assert np.all(np.linalg.norm(tip - target, axis=1) >= MIN_START_DIST)
  assert not np.allclose(q[0], q[1]) and not np.allclose(target[0], target[1])


def test_target_sampler_stays_in_zone_and_away_from_fingertip(sim):
  keys = jax.random.split(jax.random.PRNGKey(1), 512)
  tip = jnp.asarray([0.45, 0.0, 0.55], jnp.float32)  # inside the zone: the hard case
  targets = np.asarray(jax.jit(jax.vmap(sim.env.sample_target, (0, None)))(keys, tip))
  assert np.all((targets >= TARGET_LOW) & (targets <= TARGET_HIGH))
  assert np.all(np.linalg.norm(targets - np.asarray(tip), axis=1) >= MIN_START_DIST)
  assert targets.std(axis=0).min() > 0.08  # spread over the zone, not a fixed point


def test_vmapped_reset_matches_single_and_is_deterministic(sim):
  again = sim.reset(sim.keys)
  for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(sim.state0)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  one = sim.reset_one(sim.keys[1])
  np.testing.assert_array_equal(np.asarray(one.obs), np.asarray(sim.state0.obs[1]))
  other = sim.reset(jax.random.split(jax.random.PRNGKey(7), NUM_ENVS))
  assert not np.allclose(np.asarray(other.obs), np.asarray(sim.state0.obs))


def test_step_deterministic_and_action_clipped(sim):
  s = sim.state0
  ones = jnp.ones((NUM_ENVS, 7), jnp.float32)
  a = sim.step(s, ones)
  b = sim.step(s, ones)
  c = sim.step(s, 5.0 * ones)
  np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))
  np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(c.obs))
  np.testing.assert_array_equal(np.asarray(a.pipeline_state.ctrl),
                                np.asarray(c.pipeline_state.ctrl))
  expected = np.clip(np.asarray(s.obs[:, OBS_QPOS]) + ACTION_SCALE, JOINT_LOWER, JOINT_UPPER)
  np.testing.assert_allclose(np.asarray(a.pipeline_state.ctrl), expected, atol=1e-6)
  # stiff servo: one control step already moves every joint most of the way (docs/ENV.md)
  moved = np.asarray(a.obs[:, OBS_QPOS] - s.obs[:, OBS_QPOS])
  np.testing.assert_allclose(moved, expected - np.asarray(s.obs[:, OBS_QPOS]), atol=0.01)
  assert np.all(np.asarray(a.info["steps"]) == 1) and not np.any(np.asarray(a.done))


def test_joint_targets_clipped_to_limits(sim):
  s = sim.state0
  q = np.stack([JOINT_UPPER - 0.02, JOINT_LOWER + 0.02]).astype(np.float32)
  ps = s.pipeline_state.replace(qpos=jnp.asarray(q))
  action = jnp.asarray(np.stack([np.ones(7), -np.ones(7)]), jnp.float32)
  out = sim.step(s.replace(pipeline_state=ps), action)
  ctrl = np.asarray(out.pipeline_state.ctrl)
  np.testing.assert_allclose(ctrl[0], JOINT_UPPER.astype(np.float32), atol=1e-6)
  np.testing.assert_allclose(ctrl[1], JOINT_LOWER.astype(np.float32), atol=1e-6)
  qn = np.asarray(out.obs[:, OBS_QPOS])
  assert np.all(qn[0] <= JOINT_UPPER + 2e-3) and np.all(qn[1] >= JOINT_LOWER - 2e-3)


def test_mjx_step_matches_mujoco_c(sim):
  s = sim.state0
  action = jnp.asarray(np.linspace(-1, 1, 14).reshape(2, 7), jnp.float32)
  out = sim.step(s, action)
  model = sim.env.mj_model
  for i in range(NUM_ENVS):
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(s.obs[i, OBS_QPOS])
    data.ctrl[:] = np.asarray(out.pipeline_state.ctrl[i])
    mujoco.mj_step(model, data)
    np.testing.assert_allclose(np.asarray(out.obs[i, OBS_QPOS]), data.qpos, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.obs[i, OBS_QVEL]), data.qvel, atol=2e-3)


def test_reward_formula(sim):
  out = sim.step(sim.state0, jnp.zeros((NUM_ENVS, 7), jnp.float32))
  obs = np.asarray(out.obs)
  dist = np.linalg.norm(obs[:, OBS_FINGERTIP] - obs[:, OBS_TARGET], axis=1)
  np.testing.assert_allclose(np.asarray(out.metrics["distance"]), dist, atol=1e-5)
  np.testing.assert_allclose(np.asarray(out.reward), -dist + (dist < SUCCESS_DIST), atol=1e-5)
  np.testing.assert_allclose(float(reward_fn(jnp.float32(0.01), jnp.bool_(True))), 0.99)


def test_success_terminates_and_auto_reset_draws_fresh_episode(sim):
  s = sim.state0
  tips = np.asarray(s.obs[:, OBS_FINGERTIP])
  targets = np.asarray(s.obs[:, OBS_TARGET]).copy()
  targets[0] = tips[0] + np.array([0.0, 0.0, 0.01])  # env 0: target at the fingertip
  s = _with_target(s, targets)
  out = sim.step(s, jnp.zeros((NUM_ENVS, 7), jnp.float32))
  np.testing.assert_array_equal(np.asarray(out.done), [1.0, 0.0])
  np.testing.assert_array_equal(np.asarray(out.metrics["success"]), [1.0, 0.0])
  np.testing.assert_array_equal(np.asarray(out.info["truncation"]), [0.0, 0.0])
  assert float(out.reward[0]) > 0.9  # -distance + 1
  # slot 0 already holds a fresh episode: new target, new joints, consistent everywhere
  new_target = np.asarray(out.info["target"][0])
  assert np.linalg.norm(new_target - targets[0]) > 1e-3
  np.testing.assert_array_equal(np.asarray(out.obs[0, OBS_TARGET]), new_target)
  np.testing.assert_array_equal(np.asarray(out.pipeline_state.mocap_pos[0, 0]), new_target)
  np.testing.assert_array_equal(np.asarray(out.obs[0, OBS_QPOS]),
                                np.asarray(out.pipeline_state.qpos[0]))
  assert np.all((new_target >= TARGET_LOW) & (new_target <= TARGET_HIGH))
  assert not np.array_equal(np.asarray(out.info["rng"][0]), np.asarray(s.info["rng"][0]))
  # slot 1 untouched by the reset
  np.testing.assert_array_equal(np.asarray(out.info["target"][1]), targets[1])
  # the transition's step count stays for the evaluator, then restarts in the next step
  np.testing.assert_array_equal(np.asarray(out.info["steps"]), [1, 1])
  nxt = sim.step(out, jnp.zeros((NUM_ENVS, 7), jnp.float32))
  np.testing.assert_array_equal(np.asarray(nxt.info["steps"]), [1, 2])
  np.testing.assert_array_equal(np.asarray(nxt.done), [0.0, 0.0])


def test_truncation_at_max_steps_and_targets_stay_fresh(sim):
  s = _with(sim.state0, steps=[MAX_STEPS - 1, MAX_STEPS - 2])
  zeros = jnp.zeros((NUM_ENVS, 7), jnp.float32)
  out = sim.step(s, zeros)
  np.testing.assert_array_equal(np.asarray(out.info["steps"]), [MAX_STEPS, MAX_STEPS - 1])
  np.testing.assert_array_equal(np.asarray(out.done), [1.0, 0.0])
  np.testing.assert_array_equal(np.asarray(out.info["truncation"]), [1.0, 0.0])
  np.testing.assert_array_equal(np.asarray(out.metrics["steps"]), [MAX_STEPS, MAX_STEPS - 1])
  # force a second and third timeout of slot 0: every episode gets a different target
  seen = [np.asarray(s.info["target"][0]), np.asarray(out.info["target"][0])]
  for _ in range(2):  # slot 0 at the last step of its new episode
    forced = _with(out, steps=[MAX_STEPS - 1, 0]).replace(done=jnp.zeros_like(out.done))
    out = sim.step(forced, zeros)
    assert float(out.info["truncation"][0]) == 1.0
    seen.append(np.asarray(out.info["target"][0]))
  dists = [np.linalg.norm(a - b) for i, a in enumerate(seen) for b in seen[i + 1:]]
  assert min(dists) > 1e-3


def test_wrap_for_brax_training_rejects_mismatched_episode_length(sim):
  with pytest.raises(ValueError, match="episode_length=100"):
    wrap_for_brax_training(sim.env, episode_length=100)


def test_servo_tracks_a_joint_step_within_one_or_two_control_steps(sim):
  """C MuJoCo (fast): a 0.1 rad target step on each joint, from home."""
  model, substeps = sim.env.mj_model, sim.env.n_substeps
  for joint in range(7):
    data = mujoco.MjData(model)
    data.qpos[:] = HOME_QPOS
    goal = HOME_QPOS.copy()
    goal[joint] += 0.1
    data.ctrl[:] = goal
    errors = []
    for _ in range(3):
      mujoco.mj_step(model, data, nstep=substeps)
      errors.append(np.abs(data.qpos - goal).max() / 0.1)
    assert errors[0] < 0.05 and errors[1] < 0.05 and errors[2] < 0.01, (joint, errors)


class _Counter(Env):
  """Tiny pure-jnp env (fast to compile): x += action, reward = action, done once x >= 3."""

  observation_size, action_size, backend = 1, 1, "none"

  def reset(self, rng):
    zero = jnp.zeros(())
    return State(pipeline_state=None, obs=jnp.zeros(1), reward=zero, done=zero,
                 info={"steps": jnp.zeros((), jnp.int32)})

  def step(self, state, action):
    obs = state.obs + action
    return state.replace(obs=obs, reward=action[0], done=(obs[0] >= 3).astype(jnp.float32),
                         info={"steps": state.info["steps"] + 1})


def test_repeat_action_sums_rewards_and_stops_at_episode_end():
  env = RepeatAction(_Counter(), repeat=4)
  step = jax.jit(env.step)
  s = step(env.reset(jax.random.PRNGKey(0)), jnp.ones(1))
  assert (float(s.obs[0]), float(s.reward), int(s.info["steps"]), float(s.done)) == (3, 3, 3, 1)
  with pytest.raises(ValueError, match="action_repeat"):
    RepeatAction(_Counter(), repeat=0)
