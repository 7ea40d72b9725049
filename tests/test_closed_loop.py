"""The closed-loop runner: episode bookkeeping (on a tiny stand-in env), identical episodes per
seed across policies (on the real FrankaReach), and the image path with the real renderer."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_octo.evaluation.closed_loop import ClosedLoopRunner, run_closed_loop
from mjx_octo.evaluation.policies import RandomPolicy


class ToyReach:
  """Stand-in with the contract's obs layout: the fingertip is joints 0..2, no physics."""

  def reset(self, key):
    from brax.envs.base import State
    k1, k2 = jax.random.split(key)
    q = jax.random.uniform(k1, (7,), minval=-0.1, maxval=0.1)
    target = jax.random.uniform(k2, (3,), minval=0.2, maxval=0.4)
    return State(pipeline_state=None, obs=self._obs(q, jnp.zeros(7), target),
                 reward=jnp.zeros(()), done=jnp.zeros(()), metrics={}, info={"target": target})

  def _obs(self, q, qd, target):
    return jnp.concatenate([q, qd, q[:3], target]).astype(jnp.float32)

  def step(self, state, action):
    q = state.obs[:7] + 0.1 * jnp.clip(action, -1, 1)
    d = jnp.linalg.norm(q[:3] - state.info["target"])
    return state.replace(obs=self._obs(q, action, state.info["target"]), reward=-d,
                         done=(d < 0.05).astype(jnp.float32))


class Greedy:
  """Moves the fingertip straight at the target; ``scale`` < 1 slows it down."""
  needs_images = False

  def __init__(self, scale: float = 1.0, name: str = "greedy"):
    self.scale, self.name = scale, name

  def init_carry(self, num_envs):
    return jnp.zeros((), jnp.int32)  # counts calls: checks the carry is threaded through

  def act(self, carry, obs, key):
    s = obs["state"]
    a = jnp.zeros((s.shape[0], 7)).at[:, :3].set(
        self.scale * jnp.clip((s[:, 17:20] - s[:, 14:17]) / 0.1, -1, 1))
    return carry + 1, a


class ImageGreedy(Greedy):
  needs_images = True

  def __init__(self, *a, **k):
    super().__init__(*a, **k)
    self.seen = []

  def act(self, carry, obs, key):
    n = obs["state"].shape[0]
    assert obs["image_primary"].shape == (n, 256, 256, 3) and obs["image_primary"].dtype == np.uint8
    assert obs["image_wrist"].shape == (n, 128, 128, 3) and obs["image_wrist"].dtype == np.uint8
    self.seen.append(np.asarray(obs["image_primary"][:, ::64, ::64]).copy())
    return super().act(carry, obs, key)


class FakeRenderer:
  """Paints joint 0 into the red channel; records the batch size of each call."""

  def __init__(self):
    self.batches = []

  def render(self, qpos, target):
    b = qpos.shape[0]
    self.batches.append(b)
    o = np.zeros((b, 256, 256, 3), np.uint8)
    o[..., 0] = (np.clip(np.abs(qpos[:, 0]), 0, 1) * 255).astype(np.uint8)[:, None, None]
    return o, np.zeros((b, 128, 128, 3), np.uint8)


@pytest.fixture(scope="module")
def toy():
  return ToyReach()


def test_bookkeeping_and_freeze(toy):
  r = run_closed_loop(Greedy(), 4, seed=0, env=toy, max_steps=30, progress=False)
  assert r.success.all() and (r.steps > 0).all() and (r.steps < 30).all()
  assert r.num_steps_run == r.steps.max()  # stopped early: all envs done
  assert (r.final_distance < 0.05).all() and (r.min_distance <= r.final_distance + 1e-7).all()
  np.testing.assert_allclose(r.start_distance, np.linalg.norm(r.init_qpos[:, :3] - r.target, axis=1),
                             rtol=1e-5)
  # Frozen after done: the trajectory stops changing at each env's own step count.
  for i in range(4):
    n = r.steps[i]
    assert np.abs(r.qpos_traj[n:, i] - r.qpos_traj[n, i]).max() == 0
    assert np.abs(r.qpos_traj[n, i] - r.qpos_traj[n - 1, i]).max() > 0
    assert r.dist_traj[n, i] == pytest.approx(r.final_distance[i], abs=1e-6)
  recs = r.records()
  assert [x.episode for x in recs] == [0, 1, 2, 3] and recs[0].seed == 0


def test_step_cap_and_failure(toy):
  r = run_closed_loop(RandomPolicy(), 3, seed=1, env=toy, max_steps=7, progress=False)
  assert not r.success.any() and (r.steps == 7).all() and r.qpos_traj.shape == (8, 3, 7)
  s = r.stats()
  assert (s.successes, s.episodes, s.mean_steps) == (0, 3, None)


def test_same_episodes_for_every_policy_and_seed_dependence(toy):
  greedy = Greedy()  # one object: the second seed reuses its compiled episode
  a = run_closed_loop(greedy, 4, seed=3, env=toy, max_steps=5, progress=False)
  b = run_closed_loop(RandomPolicy(), 4, seed=3, env=toy, max_steps=5, progress=False)
  c = run_closed_loop(greedy, 4, seed=4, env=toy, max_steps=5, progress=False)
  big = run_closed_loop(greedy, 6, seed=3, env=toy, max_steps=5, progress=False)
  np.testing.assert_array_equal(a.target, b.target)
  np.testing.assert_array_equal(a.init_qpos, b.init_qpos)
  assert not np.allclose(a.target, c.target)
  np.testing.assert_array_equal(big.target[:4], a.target)  # episode i does not depend on N
  assert len({tuple(t) for t in a.target}) == 4  # envs within a seed differ


def test_image_path_matches_scan_and_renders_only_running_envs(toy):
  rend = FakeRenderer()
  pol = ImageGreedy(scale=0.5, name="img")
  img = run_closed_loop(pol, 4, seed=0, env=toy, renderer=rend, max_steps=30,
                        record_video_envs=2, progress=False)
  ref = ClosedLoopRunner(toy, max_steps=30).run(Greedy(scale=0.5), 4, seed=0, progress=False)
  np.testing.assert_array_equal(img.steps, ref.steps)
  np.testing.assert_allclose(img.qpos_traj, ref.qpos_traj, atol=1e-6)
  assert rend.batches[0] == 4 and rend.batches == sorted(rend.batches, reverse=True)
  assert rend.batches[-1] < 4  # finished envs were not re-rendered
  assert img.frames["overhead"].shape == (img.num_steps_run, 2, 256, 256, 3)
  with pytest.raises(ValueError, match="needs images"):
    run_closed_loop(ImageGreedy(), 2, seed=0, env=toy, max_steps=3, progress=False)


# --- the real renderer ------------------------------------------------------------------------
# On the stand-in env: its joint angles are valid Panda poses, and it costs no MJX compile. The
# real env's identical-episodes check runs in test_eval_sweep.py, which compiles it anyway.


def test_image_path_with_real_renderer(toy):
  br = pytest.importorskip("render.batch_renderer")
  pol = ImageGreedy(scale=0.2, name="img-real")
  with br.BatchRenderer(num_workers=1) as rend:
    img = run_closed_loop(pol, 2, seed=0, env=toy, renderer=rend, max_steps=4,
                          record_video_envs=1, progress=False)
    again = rend.render(img.qpos_traj[:1, 0], img.target[:1])
  assert img.num_steps_run == 4 and len(pol.seen) == 4 and (img.steps == 4).all()
  assert img.frames["overhead"].shape == (4, 1, 256, 256, 3)
  assert img.frames["wrist"].shape == (4, 1, 128, 128, 3)
  over = img.frames["overhead"][:, 0]
  assert over.std() > 1.0  # non-trivial pixels
  assert np.abs(over[-1].astype(int) - over[0]).max() > 0  # the arm moved between frames
  np.testing.assert_array_equal(again[0][0], over[0])  # re-rendering gives what the policy saw
