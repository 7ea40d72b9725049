"""$MJX_OCTO_SAMPLE_GEMM: the sampling programs (OctoModel.sample_actions and the eval policy's
step) compile with the named XLA option set, each set its own program. The GPU options do
nothing on this CPU, so the actions must be the same bits; a made-up option set shows the
options reach XLA's compile."""

from __future__ import annotations

import dataclasses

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
  monkeypatch.setattr(compilation.jax, "default_backend", lambda: "cpu")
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


def test_unset_means_the_folded_set_on_a_gpu_and_xla_s_own_elsewhere(monkeypatch):
  monkeypatch.delenv(SAMPLE_GEMM_ENV, raising=False)
  monkeypatch.setattr(compilation.jax, "default_backend", lambda: "gpu")
  assert compilation.sample_gemm() == compilation.GPU_SAMPLE_GEMM == "cublaslt"
  monkeypatch.setenv(SAMPLE_GEMM_ENV, "default")  # how a GPU run asks for XLA's own options
  assert compilation.sample_gemm() == "default"
  monkeypatch.setenv(SAMPLE_GEMM_ENV, " ")  # blank is unset
  assert compilation.sample_gemm() == "cublaslt"
  monkeypatch.setattr(compilation.jax, "default_backend", lambda: "cpu")
  assert compilation.sample_gemm() == "default"


def test_checking_the_variable_starts_no_backend(monkeypatch):
  """train.octo_ft checks it before jax.distributed.initialize, which refuses a started one."""
  def started():
    raise AssertionError("a JAX backend was asked for")
  monkeypatch.setattr(compilation.jax, "default_backend", started)
  monkeypatch.delenv(SAMPLE_GEMM_ENV, raising=False)
  assert compilation.sample_gemm_asked() is None
  monkeypatch.setenv(SAMPLE_GEMM_ENV, "cublaslt")
  assert compilation.sample_gemm_asked() == "cublaslt"
  monkeypatch.setenv(SAMPLE_GEMM_ENV, "bogus")
  with pytest.raises(ValueError, match=r"\$MJX_OCTO_SAMPLE_GEMM='bogus'"):
    compilation.sample_gemm_asked()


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
  assert asked == ["default", "cublaslt"]  # a program each, compiled once

  fresh = dataclasses.replace(model, _cache=type(model._cache)())  # the fixture's programs kept
  monkeypatch.setitem(compilation.SAMPLE_GEMM_OPTIONS, "bogus", BOGUS)
  monkeypatch.setenv(SAMPLE_GEMM_ENV, "bogus")
  with pytest.raises(Exception, match="xla_mjx_octo_no_such_option"):
    fresh.sample_actions(obs, tasks, rng=key)


def test_the_eval_policy_step_compiles_with_the_option_set(monkeypatch):
  from mjx_octo.finetune import policy as policy_mod
  from mjx_octo.finetune.policy import OctoPolicy

  shapes = {"image_primary": (4, 4, 3), "image_wrist": (2, 2, 3)}
  frames = {"state": np.zeros((2, 20), np.float32),
            "image_primary": np.arange(96, dtype=np.uint8).reshape(2, 4, 4, 3),
            "image_wrist": np.zeros((2, 2, 2, 3), np.uint8)}

  module = FakeModule()

  def policy(gemm):
    if gemm is None:
      monkeypatch.delenv(SAMPLE_GEMM_ENV, raising=False)
    else:
      monkeypatch.setenv(SAMPLE_GEMM_ENV, gemm)
    return OctoPolicy(module, {}, {}, np.zeros(7), np.full(7, 1e-3), window=2, action_horizon=4,
                      action_dim=7, image_shapes=shapes)

  def act(pol):
    return np.asarray(pol.act(pol.init_carry(2), frames, jax.random.PRNGKey(0))[1])

  plain, folded = policy(None), policy("cublaslt")
  assert folded._act is not plain._act and policy("cublaslt")._act is folded._act
  assert "sample_gemm" not in plain.info and folded.info["sample_gemm"] == "cublaslt"
  np.testing.assert_array_equal(act(folded), act(plain))
  monkeypatch.setitem(compilation.SAMPLE_GEMM_OPTIONS, "bogus", BOGUS)
  with pytest.raises(Exception, match="xla_mjx_octo_no_such_option"):
    act(policy("bogus"))
  for key in [k for k in policy_mod._PROGRAMS if k[-1] == "bogus"]:
    del policy_mod._PROGRAMS[key]  # no uncompilable program left for a later test


def test_a_bad_option_set_stops_the_entry_points_before_they_write(monkeypatch, tmp_path):
  from train import eval as eval_cli
  from train import octo_ft

  monkeypatch.setenv(SAMPLE_GEMM_ENV, "cublas")
  for name, main, args in (("train.eval", eval_cli.main, ["--policy", "random", "--seeds", "0"]),
                           ("train.octo_ft", octo_ft.main, [])):
    with pytest.raises(SystemExit, match=rf"{name}: \$MJX_OCTO_SAMPLE_GEMM='cublas'"):
      main([*args, "--out", str(tmp_path / name)])
    assert not (tmp_path / name).exists()
