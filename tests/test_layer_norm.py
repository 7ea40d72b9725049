"""The hand-written-backward LayerNorm against flax's: same params, outputs and gradients."""

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_octo.octo.components import layer_norm
from mjx_octo.octo.components.transformer import Encoder1DBlock


def _loss_and_grads(module, params, x, w):
  def loss(p, x):
    return jnp.sum(module.apply(p, x).astype(jnp.float32) * w)
  return jax.value_and_grad(loss, argnums=(0, 1))(params, x)


@pytest.mark.parametrize("dtype, tol", [(jnp.float32, 1e-5), (jnp.bfloat16, 2e-2)])
def test_fused_layer_norm_matches_flax(dtype, tol):
  k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(0), 4)
  x = (3.0 + 2.0 * jax.random.normal(k1, (3, 5, 16))).astype(dtype)
  w = jax.random.normal(k2, (3, 5, 16))
  ref, ours = nn.LayerNorm(dtype=dtype), layer_norm.LayerNorm(dtype=dtype)
  params = ref.init(k3, x)
  chex.assert_trees_all_equal_shapes_and_dtypes(params, ours.init(k3, x))
  # non-trivial scale and bias, so their gradients and the input's depend on them
  params = jax.tree.map(lambda p: p + 0.3 * jax.random.normal(k4, p.shape), params)
  y_ref, y = ref.apply(params, x), ours.apply(params, x)
  assert y.dtype == y_ref.dtype == dtype
  chex.assert_trees_all_close(y.astype(jnp.float32), y_ref.astype(jnp.float32), atol=tol, rtol=tol)
  (l_ref, (gp_ref, gx_ref)), (l, (gp, gx)) = (_loss_and_grads(ref, params, x, w),
                                              _loss_and_grads(ours, params, x, w))
  np.testing.assert_allclose(l, l_ref, rtol=tol)
  chex.assert_trees_all_close(gp, gp_ref, atol=tol * 10, rtol=tol)
  chex.assert_trees_all_close(gx.astype(jnp.float32), gx_ref.astype(jnp.float32),
                              atol=tol, rtol=tol)
  assert float(jnp.abs(gx.astype(jnp.float32)).max()) > 1e-3  # the check is not on zeros


def test_block_uses_the_fused_layer_norm_only_when_asked(monkeypatch):
  block = Encoder1DBlock(mlp_dim=32, num_heads=2, dropout_rate=0.0, attention_dropout_rate=0.0)
  x = jax.random.normal(jax.random.PRNGKey(1), (2, 4, 16))
  params = block.init(jax.random.PRNGKey(2), x, None, None, True)

  def grads():  # a fresh function each time: jax caches a trace by the function it traces
    return jax.grad(lambda p: jnp.sum(block.apply(p, x, None, None, True) ** 2))(params)

  monkeypatch.delenv(layer_norm.LAYER_NORM_ENV, raising=False)
  flax_jaxpr = str(jax.make_jaxpr(lambda: grads())())
  monkeypatch.setenv(layer_norm.LAYER_NORM_ENV, "fused")
  fused_jaxpr = str(jax.make_jaxpr(lambda: grads())())
  assert fused_jaxpr != flax_jaxpr  # a different backward program, the same gradients (below)
  monkeypatch.setenv(layer_norm.LAYER_NORM_ENV, "fused")
  fused = grads()
  monkeypatch.setenv(layer_norm.LAYER_NORM_ENV, "flax")
  chex.assert_trees_all_close(fused, grads(), atol=1e-5, rtol=1e-5)
  monkeypatch.setenv(layer_norm.LAYER_NORM_ENV, "apex")
  with pytest.raises(ValueError, match="MJX_OCTO_LAYER_NORM='apex'"):
    grads()
