"""Rollouts: seeded determinism, chunk invariance, stochastic vs mean actions, episode boundaries.

These use a kinematic stand-in env (pure jnp, compiles in a second) with the
FrankaReach interface and obs layout; the real ``FrankaReach`` runs in
``test_dataset.py::test_collect_demos_end_to_end`` (one MJX compile for the suite).
"""

from __future__ import annotations

import types

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

from mjx_octo.rollout import collect_rollouts

SCALE, SUCCESS = 0.1, 0.05
LO = np.array([-2.9, -1.76, -2.9, -3.07, -2.9, -0.02, -2.9], np.float32)
HI = np.array([2.9, 1.76, 2.9, -0.07, 2.9, 3.75, 2.9], np.float32)
HOME = np.array([0, 0, 0, -1.57, 0, 1.57, -0.785], np.float32)
JAC = np.array([[0.3, -0.2, 0.1, 0.25, -0.1, 0.05, 0.02],
                [0.1, 0.3, -0.2, 0.05, 0.2, -0.1, 0.03],
                [-0.2, 0.1, 0.3, -0.1, 0.05, 0.2, -0.04]], np.float32)
TIP0 = np.array([0.5, 0.0, 0.4], np.float32)


class KinematicReach:
  """Stand-in env: fingertip = TIP0 + JAC (qpos - HOME); joints go exactly to their targets.

  Terminates on success, so episode lengths vary. Targets far from TIP0 are out of
  reach within a short horizon, so some episodes fail.
  """

  mj_model = types.SimpleNamespace(jnt_range=np.stack([LO, HI], 1))

  def _obs(self, qpos, target):
    tip = jnp.asarray(TIP0) + jnp.asarray(JAC) @ (qpos - jnp.asarray(HOME))
    dist = jnp.linalg.norm(tip - target)
    obs = jnp.concatenate([qpos, jnp.zeros(7), tip, target]).astype(jnp.float32)
    return obs, dist

  def reset(self, rng):
    target = jnp.asarray(TIP0) + jax.random.uniform(rng, (3,), minval=-0.3, maxval=0.3)
    qpos = jnp.asarray(HOME)
    obs, dist = self._obs(qpos, target)
    return State(pipeline_state={"qpos": qpos, "target": target}, obs=obs,
                 reward=jnp.float32(0), done=jnp.float32(0),
                 metrics={"distance": dist, "success": (dist < SUCCESS).astype(jnp.float32)})

  def step(self, state, action):
    p = state.pipeline_state
    qpos = jnp.clip(p["qpos"] + SCALE * jnp.clip(action, -1, 1), jnp.asarray(LO), jnp.asarray(HI))
    obs, dist = self._obs(qpos, p["target"])
    succ = (dist < SUCCESS).astype(jnp.float32)
    return State(pipeline_state={"qpos": qpos, "target": p["target"]}, obs=obs, reward=-dist,
                 done=succ, metrics={"distance": dist, "success": succ})


@flax.struct.dataclass
class GradientPolicy:
  """Stand-in teacher: tanh(gain * J^T (target - tip)), plus Gaussian noise unless deterministic."""
  gain: jax.Array
  noise: float = flax.struct.field(pytree_node=False, default=0.5)

  def act(self, obs, key, deterministic=True):
    mean = jnp.tanh(self.gain * (jnp.asarray(JAC).T @ (obs[17:20] - obs[14:17])))
    sample = jnp.clip(mean + self.noise * jax.random.normal(key, mean.shape), -1, 1)
    return jnp.where(deterministic, mean, sample)


ENV, POLICY = KinematicReach(), GradientPolicy(gain=jnp.float32(8.0))
KW = dict(num_steps=12, action_scale=SCALE)


def _roll(n=8, seed=0, **kw):
  return collect_rollouts(ENV, POLICY, n, seed, **{**KW, **kw})  # one compile, cached per env


def _same(a, b, atol: float = 0.0) -> bool:
  """Discrete fields equal; float fields equal (``atol=0``) or within ``atol``."""
  exact = all(np.array_equal(getattr(a, k), getattr(b, k))
              for k in ("target", "valid", "length", "episode_success"))
  close = all(np.allclose(getattr(a, k), getattr(b, k), rtol=0, atol=atol)
              for k in ("qpos", "action", "teacher_action"))
  return exact and close


# The policy runs inside the rollout's scan and again here, compiled apart, so float32 rounding
# may differ in the last bits (seen in CI: 5e-9 on a 1.3e-3 action); a label taken from the
# executed, noisy action would be off by ~0.3.
F32 = dict(rtol=1e-5, atol=1e-6)


def test_seeded_rollouts_repeat_and_ignore_chunking():
  a, b = _roll(seed=3), _roll(seed=3)
  assert _same(a, b)
  assert not np.array_equal(a.target, _roll(seed=4).target)
  # chunks of 3 (padded last chunk) give the same episodes as one chunk of 8, up to
  # float rounding (XLA may vectorise another batch size differently)
  assert _same(a, _roll(seed=3, chunk_size=3), atol=1e-5)


def test_demo_episodes_are_never_eval_episodes():
  """Demos of seed s come from their own reset stream: no eval seed replays them (eval seed 0
  once held exactly the default seed-0 demos' targets, so it scored training episodes)."""
  from mjx_octo.evaluation.closed_loop import ClosedLoopRunner
  from mjx_octo.rollout import DEMO_RESET_STREAM
  demos = _roll(n=8, seed=0).target[:, 0]  # (E, 3)
  base = jax.random.fold_in(jax.random.PRNGKey(0), DEMO_RESET_STREAM)
  keys = jax.vmap(lambda e: jax.random.fold_in(base, e))(jnp.arange(8))
  np.testing.assert_array_equal(demos, jax.vmap(ENV.reset)(keys).pipeline_state["target"])
  runner = ClosedLoopRunner(env=ENV, max_steps=12, success_dist=SUCCESS)
  for seed in range(4):
    evals = np.asarray(runner._reset(jax.random.PRNGKey(seed), 8)["target"])
    gaps = np.linalg.norm(evals[:, None] - demos[None], axis=-1)
    assert gaps.min() > 1e-3, f"eval seed {seed} shares a target with the seed-0 demos"


def test_deterministic_repeats_stochastic_varies():
  det1 = _roll(deterministic=True, action_seed=1)
  det2 = _roll(deterministic=True, action_seed=2)
  sto1 = _roll(action_seed=1)
  sto2 = _roll(action_seed=2)
  assert np.array_equal(det1.target[:, 0], sto1.target[:, 0])  # same starts throughout
  assert _same(det1, det2)  # the mean action ignores the noise key
  assert not np.allclose(sto1.teacher_action[:, 0], sto2.teacher_action[:, 0])
  assert not np.allclose(det1.teacher_action[:, 0], sto1.teacher_action[:, 0])
  # the deterministic action is the policy mean at each recorded state
  mean = jax.vmap(lambda o: POLICY.act(o, jax.random.PRNGKey(0), True))(det1.state[:, 0])
  np.testing.assert_allclose(det1.teacher_action[:, 0], mean, **F32)


def test_episode_boundaries_and_applied_action():
  r = _roll(n=16, seed=0)
  t = np.arange(r.num_steps)
  assert r.episode_success.any() and not r.episode_success.all(), "want both outcomes"
  np.testing.assert_array_equal(r.valid, t[None] < r.length[:, None])
  assert (r.length[~r.episode_success] == r.num_steps).all()
  for e in range(r.num_episodes):  # success ends the episode at its first success
    n = r.length[e]
    if r.episode_success[e]:
      after = r.qpos[e, n - 1] + r.action[e, n - 1]
      tip = TIP0 + JAC @ (after - HOME)
      assert np.linalg.norm(tip - r.target[e, 0]) < SUCCESS
    # success marks the action that reached the target: the last one of a successful episode
    np.testing.assert_array_equal(r.success[e, :n], (t[:n] == n - 1) & r.episode_success[e])
    # the recorded action is exactly the joint delta the env applied
    np.testing.assert_allclose(r.qpos[e, 1:n] - r.qpos[e, :n - 1], r.action[e, :n - 1], atol=1e-6)
    assert np.all(np.abs(r.action[e]) <= SCALE + 1e-6)
    assert (r.target[e] == r.target[e, 0]).all()

  frames, eps = r.flatten(keep_failures=False)
  kept = np.flatnonzero(r.episode_success)
  np.testing.assert_array_equal(eps["source_index"], kept)
  np.testing.assert_array_equal(eps["length"], r.length[kept])
  np.testing.assert_array_equal(eps["start"], np.r_[0, np.cumsum(r.length[kept])[:-1]])
  assert frames["qpos"].shape == (r.length[kept].sum(), 7)
  for i, e in enumerate(kept):
    s, n = eps["start"][i], eps["length"][i]
    np.testing.assert_array_equal(frames["qpos"][s:s + n], r.qpos[e, :n])
    np.testing.assert_array_equal(frames["step"][s:s + n], np.arange(n))
    assert (frames["episode_id"][s:s + n] == i).all()
  frames_all, eps_all = r.flatten(keep_failures=True)
  assert frames_all["action"].shape[0] == r.length.sum() and eps_all["start"].size == 16


def test_action_noise_perturbs_the_path_not_the_labels():
  """DART: the env executes noisy actions; each label is the teacher's action at the state seen."""
  clean = _roll(deterministic=True)
  noisy = _roll(deterministic=True, action_noise=0.3)
  assert noisy.action_noise == 0.3 and noisy.summary()["action_noise"] == 0.3
  np.testing.assert_array_equal(noisy.target, clean.target)  # same episodes
  np.testing.assert_array_equal(noisy.teacher_action[:, 0], clean.teacher_action[:, 0])
  assert not np.allclose(noisy.qpos[:, 1], clean.qpos[:, 1])  # the path moved off the mean's
  # labels are the (deterministic) teacher's at every recorded state, not the executed action
  mean = jax.vmap(lambda o: POLICY.act(o, jax.random.PRNGKey(0), True))
  for e in range(noisy.num_episodes):
    n = noisy.length[e]
    np.testing.assert_allclose(noisy.teacher_action[e, :n], mean(noisy.state[e, :n]), **F32)
    delta = np.clip(noisy.qpos[e, :n] + SCALE * noisy.teacher_action[e, :n], LO, HI) - noisy.qpos[e, :n]
    np.testing.assert_allclose(noisy.action[e, :n], delta, atol=1e-6)
    if n > 1:  # and the env did not apply them: the next frame is off the labelled delta
      assert not np.allclose(noisy.qpos[e, 1:n] - noisy.qpos[e, :n - 1], noisy.action[e, :n - 1],
                             atol=1e-3)
  assert _same(_roll(deterministic=True, action_noise=0.3), noisy)  # seeded
  with pytest.raises(ValueError, match="--action-noise"):
    _roll(action_noise=-0.1)
