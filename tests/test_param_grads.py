"""The positional embeddings' gradients as dots with ones against autodiff: same outputs and
gradients, and the default."""

import chex
from flax import traverse_util
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_octo.octo.components import param_grads


def test_sum_rows_accumulates_in_f32():
  """Thousands of bf16 rows with a non-zero mean: a bf16 accumulator would be off by percents."""
  g = (1.0 + 0.5 * jax.random.normal(jax.random.PRNGKey(3), (4, 1024, 8))).astype(jnp.bfloat16)
  ours = param_grads.sum_rows(g)
  assert ours.dtype == jnp.float32
  exact = np.asarray(g, np.float64).reshape(-1, 8).sum(0)
  np.testing.assert_allclose(np.asarray(ours, np.float64), exact, rtol=1e-5)


def test_sum_rows_dot_has_a_matrix_operand():
  """XLA's GPU simplifier turns a dot with a vector operand into a plain sum (H100, 2026-12-24)."""
  g = jnp.ones((4, 1024, 8), jnp.bfloat16)
  eqns = jax.make_jaxpr(lambda g: param_grads.sum_rows(g))(g).jaxpr.eqns
  dots = [e for e in eqns if e.primitive.name == "dot_general"]
  assert len(dots) == 1 and param_grads.ONES_ROWS > 1
  assert dots[0].invars[0].aval.shape == (param_grads.ONES_ROWS, 4096)
  barriers = [e for e in eqns if e.primitive.name == "optimization_barrier"]
  assert len(barriers) == 2
  ones_barrier, rows_barrier = barriers
  # the ones reach the dot through a barrier, and the dot's rows reach the slice through one
  assert dots[0].invars[0] is ones_barrier.outvars[0]
  assert rows_barrier.invars[0] is dots[0].outvars[0]
  assert rows_barrier.outvars[0].aval.shape == (param_grads.ONES_ROWS, 8)
  assert any(rows_barrier.outvars[0] in e.invars for e in eqns if e is not rows_barrier)


@pytest.mark.parametrize("shape", [(4, 5, 16), (4, 3, 5, 16)])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_pos_embedding_gradient_is_the_batch_sum(monkeypatch, shape, dtype):
  emb = jax.random.normal(jax.random.PRNGKey(0), (1, *shape[1:]))
  probe = jax.random.normal(jax.random.PRNGKey(1), shape)

  def loss(e):
    return jnp.sum(param_grads.broadcast_pos_embedding(e, shape, dtype).astype(jnp.float32)
                   * probe)

  monkeypatch.setenv(param_grads.PARAM_GRADS_ENV, "autodiff")
  flax_out = param_grads.broadcast_pos_embedding(emb, shape, dtype)
  autodiff_jaxpr = jax.make_jaxpr(jax.grad(lambda e: loss(e)))(emb).jaxpr
  autodiff = jax.grad(lambda e: loss(e))(emb)
  monkeypatch.setenv(param_grads.PARAM_GRADS_ENV, "pos_dot")
  out = param_grads.broadcast_pos_embedding(emb, shape, dtype)
  assert out.dtype == dtype
  chex.assert_trees_all_equal(out, flax_out)
  ours = jax.grad(lambda e: loss(e))(emb)
  assert ours.dtype == jnp.float32 and ours.shape == emb.shape
  # the cotangent reaches the embedding in the tokens' dtype, so the exact sum is of that
  exact = np.asarray(probe.astype(dtype), np.float64).sum(0, keepdims=True)
  np.testing.assert_allclose(np.asarray(ours), exact, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(ours), np.asarray(autodiff), rtol=1e-5, atol=1e-5)
  dots = [e for e in jax.make_jaxpr(jax.grad(lambda e: loss(e)))(emb).jaxpr.eqns
          if e.primitive.name == "dot_general"]
  assert not [e for e in autodiff_jaxpr.eqns if e.primitive.name == "dot_general"]
  # the batch is the contracted axis: (ONES_ROWS, B) @ (B, everything else)
  assert [d.invars[0].aval.shape for d in dots] == [(param_grads.ONES_ROWS, shape[0])]
  assert dots[0].invars[1].aval.shape == (shape[0], int(np.prod(shape[1:])))


def test_octo_positional_embeddings_use_the_dot_by_default(monkeypatch):
  from mjx_octo.octo import OctoModel
  from test_compilation import _micro_octo

  monkeypatch.setenv(param_grads.PARAM_GRADS_ENV, "autodiff")
  cfg, batch = _micro_octo()
  model = OctoModel.from_config(cfg, batch, rng=jax.random.PRNGKey(0))
  batch = dict(batch, action=jnp.zeros_like(batch["action"]) + 0.3)
  pos_names = [k for k in flatten(model.params) if k.endswith("_pos_embedding")]
  assert len(pos_names) >= 3  # the task, each camera and the readout

  def grads():  # a fresh function each time: jax caches a trace by the function it traces
    return jax.grad(lambda p: model.loss_fn(p, batch, jax.random.PRNGKey(1), train=False)[0])(
        model.params)

  def jitted_grads():  # one compile, not ~45 s of op-by-op dispatch on a CPU; traced afresh
    return jax.jit(lambda: grads())()

  def dot_count():
    return str(jax.make_jaxpr(lambda: grads())()).count("dot_general")

  autodiff_dots, autodiff = dot_count(), jitted_grads()
  monkeypatch.delenv(param_grads.PARAM_GRADS_ENV)
  assert param_grads.param_grads_impl() == "pos_dot"
  assert dot_count() == autodiff_dots + len(pos_names)  # one dot per embedding
  ours = jitted_grads()
  chex.assert_trees_all_close(ours, autodiff, atol=1e-5, rtol=1e-4)
  assert all(float(jnp.abs(flatten(ours)[k]).max()) > 0 for k in pos_names)
  monkeypatch.setenv(param_grads.PARAM_GRADS_ENV, "pos_dot")  # named: the same program
  assert dot_count() == autodiff_dots + len(pos_names)


@pytest.mark.parametrize("value", ["apex", "all", "ones_dot"])
def test_unknown_way_is_a_clear_error(monkeypatch, value):
  monkeypatch.setenv(param_grads.PARAM_GRADS_ENV, value)
  with pytest.raises(ValueError, match=rf"MJX_OCTO_PARAM_GRADS='{value}'.*'pos_dot', 'autodiff'"):
    param_grads.broadcast_pos_embedding(jnp.zeros((1, 5, 16)), (4, 5, 16), jnp.float32)


def test_pos_embedding_of_the_wrong_shape_is_a_clear_error():
  with pytest.raises(ValueError, match=r"positional embedding of shape \(1, 1, 5, 16\).*"
                                       r"expected \(1, 3, 5, 16\)"):
    param_grads.broadcast_pos_embedding(jnp.zeros((1, 1, 5, 16)), (4, 3, 5, 16), jnp.float32)


def flatten(tree) -> dict:
  return traverse_util.flatten_dict(dict(tree), sep="/")
