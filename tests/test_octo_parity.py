"""Parity with the official octo outputs recorded in shared/octo_reference/tiny_reference.npz.

Loads ``tiny_ckpt`` (written by the official code) and checks, for the language task and the
goal-image task (a padded timestep and a missing wrist camera in batch element 1): every token
group's transformer output and mask, the attention mask, every recorded intermediate, the
denoiser's pred_eps, and the full sampler fed the recorded noise. Tolerances are the README's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_octo.octo import OctoModel

from octo_ref import model, nest, npz  # noqa: F401 (model, npz: fixtures)

ATOL = RTOL = 1e-4
SAMPLE_TOL = 5e-4
SCENARIOS = ("lang", "goal")
GROUPS = ("task_language", "obs_primary", "obs_wrist", "obs_task_language", "readout_action",
          "task", "obs")


def close(ours, ref, atol=ATOL, rtol=RTOL, what=""):
  np.testing.assert_allclose(np.asarray(ours, np.float64), np.asarray(ref, np.float64), atol=atol,
                             rtol=rtol, err_msg=what)


def flat_intermediates(tree, prefix=()) -> dict[str, np.ndarray]:
  """capture_intermediates tree -> {"a.b.c": output}; TokenGroup outputs give .tokens/.mask."""
  out = {}
  for k, v in tree.items():
    if k == "__call__":
      val = v[0]
      name = ".".join(prefix)
      if hasattr(val, "tokens"):
        out[name + ".tokens"], out[name + ".mask"] = val.tokens, val.mask
      elif isinstance(val, (jax.Array, np.ndarray)):
        out[name] = val
    elif isinstance(v, dict):
      out.update(flat_intermediates(v, prefix + (k,)))
  return out


@pytest.fixture(scope="module")
def inputs(npz):
  obs = nest(npz, "inputs.observation")
  return {sc: (obs, nest(npz, f"inputs.task_{sc}")) for sc in SCENARIOS}


@pytest.fixture(scope="module")
def captured(model, inputs):
  """Per scenario: (transformer outputs, intermediates incl. sown mask / input tokens)."""
  run = jax.jit(lambda p, o, t: model.module.apply(
      {"params": p}, o, t, o["timestep_pad_mask"], train=False, method="octo_transformer",
      capture_intermediates=True, mutable=["intermediates"]))
  out = {}
  for sc, (obs, tasks) in inputs.items():
    res, state = run(model.params, obs, tasks)
    out[sc] = (res, state["intermediates"])
  return out


@pytest.mark.parametrize("sc", SCENARIOS)
def test_token_groups(model, inputs, npz, sc):
  obs, tasks = inputs[sc]
  out = model.run_transformer(obs, tasks)
  for g in GROUPS:
    # goal's task_language rows see no valid key: uniform weights from the finfo.min fill
    close(out[g].tokens, npz[f"{sc}.out.{g}.tokens"], what=f"{sc} {g} tokens")
    np.testing.assert_array_equal(np.asarray(out[g].mask, bool), npz[f"{sc}.out.{g}.mask"],
                                  err_msg=f"{sc} {g} mask")


@pytest.mark.parametrize("sc", SCENARIOS)
def test_attention_mask_and_input_tokens(captured, npz, sc):
  inter = captured[sc][1]["octo_transformer"]["BlockTransformer_0"]
  np.testing.assert_array_equal(np.asarray(inter["attention_mask"][0]), npz[f"{sc}.attention_mask"])
  close(inter["input_tokens"][0], npz[f"{sc}.transformer_input_tokens"], what="input tokens")


@pytest.mark.parametrize("sc", SCENARIOS)
def test_every_recorded_intermediate(captured, npz, sc):
  ours = flat_intermediates(captured[sc][1])
  prefix = f"{sc}.inter."
  keys = [k for k in npz.files if k.startswith(prefix)]
  assert len(keys) >= 20
  missing = [k for k in keys if k[len(prefix):] not in ours]
  assert not missing, f"no intermediate for {missing}"
  for k in keys:
    ref, val = npz[k], ours[k[len(prefix):]]
    if ref.dtype == bool:
      np.testing.assert_array_equal(np.asarray(val, bool), ref, err_msg=k)
    else:
      close(val, ref, what=k)


@pytest.mark.parametrize("sc", SCENARIOS)
def test_precomputed_language_is_exact(model, inputs, sc):
  obs, tasks = inputs[sc]
  enc = model.encode_tasks(tasks)
  assert enc["language_instruction"].shape == (2, 16, 32)
  a, b = model.run_transformer(obs, tasks), model.run_transformer(obs, enc)
  for g in GROUPS:
    np.testing.assert_allclose(np.asarray(a[g].tokens), np.asarray(b[g].tokens), atol=1e-5)


@pytest.mark.parametrize("sc", SCENARIOS)
def test_pred_eps_and_head_intermediates(model, captured, npz, sc):
  outputs = captured[sc][0]
  head = model.module.heads["action"]
  pred, state = model.module.apply(
      {"params": model.params},
      method=lambda m: m.heads["action"](outputs, time=jnp.asarray(npz[f"{sc}.head.time"]),
                                         noisy_actions=jnp.asarray(npz[f"{sc}.head.noisy_actions"]),
                                         train=False),
      capture_intermediates=True, mutable=["intermediates"])
  close(pred, npz[f"{sc}.head.pred_eps"], what="pred_eps")
  emb = model.module.apply({"params": model.params},
                           method=lambda m: m.heads["action"].embed(outputs))
  close(emb, npz[f"{sc}.head.embeddings"], what="embeddings")
  ours = flat_intermediates(state["intermediates"])
  prefix = f"{sc}.head.inter."
  for k in [k for k in npz.files if k.startswith(prefix)]:
    close(ours[k[len(prefix):]], npz[k], what=k)
  assert head.diffusion_steps == 20


def test_schedule(model, npz):
  head = model.module.bind({"params": model.params}).heads["action"]
  for name in ("betas", "alphas", "alpha_hats"):
    close(getattr(head, name), npz[f"diffusion.{name}"], atol=1e-6, rtol=1e-6, what=name)
  np.testing.assert_array_equal(np.arange(19, -1, -1), npz["diffusion.step_times"])


@pytest.mark.parametrize("sc", SCENARIOS)
def test_sampling_with_recorded_noise(model, inputs, npz, sc):
  obs, tasks = inputs[sc]
  noise = (npz["diffusion.noise_init"], npz["diffusion.z"])
  actions = model.sample_actions(obs, tasks, noise=noise)
  assert actions.shape == (2, 4, 7)
  close(actions, npz[f"{sc}.sample_actions.normalized"], SAMPLE_TOL, SAMPLE_TOL, "normalized")
  stats = model.dataset_statistics["tiny_synthetic_dataset"]["action"]
  un = model.sample_actions(obs, tasks, noise=noise, unnormalization_statistics=stats)
  close(un, npz[f"{sc}.sample_actions.unnormalized"], SAMPLE_TOL, SAMPLE_TOL, "unnormalized")

  outputs = model.run_transformer(obs, tasks)
  _, trace = jax.jit(lambda p, o, n: model.module.apply(
      {"params": p}, method=lambda m: m.heads["action"].predict_action(
          o, noise=n, return_trace=True)))(model.params, outputs, noise)
  close(trace["x"], npz[f"{sc}.sample_trace.x"][..., -1, :], SAMPLE_TOL, SAMPLE_TOL, "trace x")
  close(trace["eps"], npz[f"{sc}.sample_trace.eps"][..., -1, :], SAMPLE_TOL, SAMPLE_TOL,
        "trace eps")


def test_prng_draw_order_matches_official(octo_reference, inputs, npz):
  """JAX >= 0.5 defaults to partitionable threefry; the reference used the old stream."""
  if not hasattr(jax, "threefry_partitionable"):
    pytest.skip("this JAX has no jax.threefry_partitionable switch")
  with jax.threefry_partitionable(False):
    model = OctoModel.load_pretrained(octo_reference / "tiny_ckpt")  # fresh jit cache
    for sc in SCENARIOS:
      obs, tasks = inputs[sc]
      actions = model.sample_actions(obs, tasks, rng=jax.random.PRNGKey(0))
      close(actions, npz[f"{sc}.sample_actions.normalized"], SAMPLE_TOL, SAMPLE_TOL, sc)
