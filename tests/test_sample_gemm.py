"""$MJX_OCTO_SAMPLE_GEMM: the sampling programs (OctoModel.sample_actions and the eval policy's
step) compile with the named XLA option set, each set its own program. The GPU options do
nothing on this CPU, so the actions must be the same bits; a made-up option set shows the
options reach XLA's compile."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from mjx_octo import compilation
from mjx_octo.compilation import SAMPLE_GEMM_ENV

from test_compilation import _micro_octo
from test_finetune_e2e import FakeModule

BOGUS = {"xla_mjx_octo_no_such_option": True}


def test_the_option_set_comes_from_the_environment(monkeypatch):
  monkeypatch.delenv(SAMPLE_GEMM_ENV, raising=False)
  assert compilation.sample_gemm() == "default"
  assert compilation.gemm_compiler_options("default") is None
  monkeypatch.setenv(SAMPLE_GEMM_ENV, " cublaslt ")
  assert compilation.sample_gemm() == "cublaslt"
  assert compilation.gemm_compiler_options("cublaslt") == {
      "xla_gpu_enable_triton_gemm": False, "xla_gpu_enable_cublaslt": True}
  monkeypatch.setenv(SAMPLE_GEMM_ENV, "cublas")
  with pytest.raises(ValueError, match=r"\$MJX_OCTO_SAMPLE_GEMM='cublas': expected one of "
                                       r"\['cublaslt', 'default'\]"):
    compilation.sample_gemm()


@pytest.fixture(scope="module")
def micro_model():
  from mjx_octo.octo import OctoModel
  cfg, batch = _micro_octo()
  return OctoModel.from_config(cfg, batch, rng=jax.random.PRNGKey(0)), batch


def test_sample_actions_compiles_once_per_option_set(micro_model, monkeypatch):
  from mjx_octo.octo import octo_model

  model, batch = micro_model
  obs, tasks = batch["observation"], batch["task"]
  key = jax.random.PRNGKey(3)
  asked = []  # the option sets the model's programs were jitted with
  real = octo_model.gemm_compiler_options
  monkeypatch.setattr(octo_model, "gemm_compiler_options",
                      lambda name: asked.append(name) or real(name))
  monkeypatch.delenv(SAMPLE_GEMM_ENV, raising=False)
  plain = np.asarray(model.sample_actions(obs, tasks, rng=key))
  monkeypatch.setenv(SAMPLE_GEMM_ENV, "cublaslt")
  folded = np.asarray(model.sample_actions(obs, tasks, rng=key))
  np.testing.assert_array_equal(folded, plain)
  sets = sorted(k[2] for k in model._cache if k[0] == "sample_actions")
  assert sets == ["cublaslt", "default"]
  model.sample_actions(obs, tasks, rng=key)  # the same set again: no new program
  assert sorted(k[2] for k in model._cache if k[0] == "sample_actions") == sets
  assert asked == ["default", "cublaslt"]  # once each (the default's may be an earlier test's)


def test_the_eval_policy_step_compiles_with_the_option_set(monkeypatch):
  from mjx_octo.finetune import policy as policy_mod
  from mjx_octo.finetune.policy import OctoPolicy

  shapes = {"image_primary": (4, 4, 3), "image_wrist": (2, 2, 3)}
  frames = {"state": np.zeros((2, 20), np.float32),
            "image_primary": np.arange(96, dtype=np.uint8).reshape(2, 4, 4, 3),
            "image_wrist": np.zeros((2, 2, 2, 3), np.uint8)}

  def act(gemm):
    if gemm is None:
      monkeypatch.delenv(SAMPLE_GEMM_ENV, raising=False)
    else:
      monkeypatch.setenv(SAMPLE_GEMM_ENV, gemm)
    pol = OctoPolicy(FakeModule(), {}, {}, np.zeros(7), np.full(7, 1e-3), window=2,
                     action_horizon=4, action_dim=7, image_shapes=shapes)
    return np.asarray(pol.act(pol.init_carry(2), frames, jax.random.PRNGKey(0))[1])

  module_programs = lambda: {k[-1] for k in policy_mod._PROGRAMS}
  np.testing.assert_array_equal(act("cublaslt"), act(None))
  assert {"default", "cublaslt"} <= module_programs()
  monkeypatch.setitem(compilation.SAMPLE_GEMM_OPTIONS, "bogus", BOGUS)
  with pytest.raises(Exception, match="xla_mjx_octo_no_such_option"):
    act("bogus")
