"""Torch-compatible layers against torch.nn on random inputs and weights."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mono_vifi_jax import weights
from mono_vifi_jax.models import layers as L
from torch_ref import F, max_rel_err, to_nchw, to_nhwc, torch


def _convert_and_apply(module, torch_module, x, **kw):
  variables = module.init(jax.random.PRNGKey(0), x, **kw)
  variables = weights.torch_to_flax(torch_module.state_dict(), variables)
  return variables


@pytest.mark.parametrize("cfg", [
    dict(k=3, s=1, p=1, d=1, g=1), dict(k=7, s=2, p=3, d=1, g=1), dict(k=3, s=2, p=1, d=1, g=1),
    dict(k=3, s=1, p=2, d=2, g=6), dict(k=1, s=1, p=0, d=1, g=1), dict(k=3, s=2, p=1, d=1, g=3)])
def test_conv2d(rng, cfg):
  x = rng.standard_normal((2, 9, 14, 6)).astype(np.float32)
  t = torch.nn.Conv2d(6, 12, cfg["k"], cfg["s"], cfg["p"], cfg["d"], cfg["g"])
  m = L.Conv2d(12, cfg["k"], cfg["s"], cfg["p"], cfg["d"], cfg["g"])
  v = _convert_and_apply(m, t, x)
  assert max_rel_err(m.apply(v, x), to_nhwc(t(to_nchw(x)))) < 1e-5


def test_conv3x3_reflect(rng):
  x = rng.standard_normal((2, 5, 7, 3)).astype(np.float32)
  conv = torch.nn.Conv2d(3, 4, 3)
  ref = conv(F.pad(to_nchw(x), (1, 1, 1, 1), mode="reflect"))
  m = L.Conv3x3(4)
  v = m.init(jax.random.PRNGKey(0), x)
  v = weights.torch_to_flax({"conv." + k: w for k, w in conv.state_dict().items()}, v)
  assert max_rel_err(m.apply(v, x), to_nhwc(ref)) < 1e-5


@pytest.mark.parametrize("in_hw", [(3, 5), (6, 10)])
def test_conv_transpose_k4_s2_p1(rng, in_hw):
  x = rng.standard_normal((2, *in_hw, 5)).astype(np.float32)
  t = torch.nn.ConvTranspose2d(5, 7, 4, 2, 1)
  m = L.ConvTranspose2d(7)
  v = _convert_and_apply(m, t, x)
  out = m.apply(v, x)
  assert out.shape == (2, 2 * in_hw[0], 2 * in_hw[1], 7)
  assert max_rel_err(out, to_nhwc(t(to_nchw(x)))) < 1e-5


@pytest.mark.parametrize("cfg", [dict(k=3, s=2, p=1), dict(k=4, s=2, p=0), dict(k=2, s=2, p=0)])
def test_conv_transpose_general_path(rng, cfg):
  """Settings other than k4 s2 p1 take the dilated-convolution path."""
  x = rng.standard_normal((2, 4, 6, 5)).astype(np.float32)
  t = torch.nn.ConvTranspose2d(5, 3, cfg["k"], cfg["s"], cfg["p"])
  m = L.ConvTranspose2d(3, cfg["k"], cfg["s"], cfg["p"])
  v = _convert_and_apply(m, t, x)
  want = to_nhwc(t(to_nchw(x)))
  out = m.apply(v, x)
  assert out.shape == want.shape
  assert max_rel_err(out, want) < 1e-5


def test_subpixel_transpose_conv_equals_dilated_form_and_gradients(rng):
  """The sub-pixel k4 s2 p1 path equals the dilated convolution, values and VJPs."""
  x = jnp.asarray(rng.standard_normal((2, 5, 7, 4)), jnp.float32)
  kern = jnp.asarray(rng.standard_normal((4, 4, 4, 3)), jnp.float32)

  def dilated(x, k):
    return jax.lax.conv_general_dilated(
        x, jnp.flip(k, (0, 1)), (1, 1), ((2, 2), (2, 2)), lhs_dilation=(2, 2),
        dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=jax.lax.Precision.HIGHEST)

  want, vjp_want = jax.vjp(dilated, x, kern)
  got, vjp_got = jax.vjp(L.subpixel_transpose_conv, x, kern)
  assert got.shape == (2, 10, 14, 3)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  cot = jnp.asarray(rng.standard_normal(want.shape), jnp.float32)
  for g, w in zip(vjp_got(cot), vjp_want(cot)):
    np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-4)


class _BN(nn.Module):
  @nn.compact
  def __call__(self, x, *, train):
    return L.BatchNorm(use_running_average=not train, name="bn")(x)


def test_batchnorm_train_and_eval(rng):
  x = (3.0 * rng.standard_normal((3, 4, 5, 6)) + 1.0).astype(np.float32)
  t = torch.nn.BatchNorm2d(6)
  with torch.no_grad():
    t.weight.uniform_(0.5, 1.5)
    t.bias.uniform_(-1, 1)
    t.running_mean.uniform_(-1, 1)
    t.running_var.uniform_(0.5, 2)
  m = _BN()
  v = m.init(jax.random.PRNGKey(0), x, train=False)
  v = weights.torch_to_flax({"bn." + k: w for k, w in t.state_dict().items()}, v)
  t.eval()
  assert max_rel_err(m.apply(v, x, train=False), to_nhwc(t(to_nchw(x)))) < 1e-5
  t.train()
  ref = to_nhwc(t(to_nchw(x)))
  out, updates = m.apply(v, x, train=True, mutable=["batch_stats"])
  assert max_rel_err(out, ref) < 1e-5
  stats = updates["batch_stats"]["bn"]
  # The running variance is updated with the *unbiased* batch variance.
  np.testing.assert_allclose(stats["mean"], t.running_mean.numpy(), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(stats["var"], t.running_var.numpy(), rtol=1e-5, atol=1e-6)


def test_prelu_per_channel(rng):
  x = rng.standard_normal((2, 3, 4, 5)).astype(np.float32)
  t = torch.nn.PReLU(5)
  with torch.no_grad():
    t.weight.uniform_(0, 1)
  m = L.PReLU()
  v = m.init(jax.random.PRNGKey(0), x)
  # A bare PReLU sits at the root, so its only leaf maps to the key "weight".
  v = weights.torch_to_flax(t.state_dict(), v)
  assert max_rel_err(m.apply(v, x), to_nhwc(t(to_nchw(x)))) < 1e-6


def test_pools(rng):
  x = rng.standard_normal((2, 7, 10, 3)).astype(np.float32)
  ref = torch.nn.MaxPool2d(3, 2, 1)(to_nchw(x))
  np.testing.assert_allclose(L.max_pool_3x3_s2(x), to_nhwc(ref), atol=1e-6)
  ref = torch.nn.AvgPool2d(3, 2, 1, count_include_pad=True)(to_nchw(x))
  np.testing.assert_allclose(L.avg_pool_3x3_s2(x), to_nhwc(ref), atol=1e-6)


@pytest.mark.parametrize("hw", [(8, 12), (7, 10)])
def test_max_pool_gradient_is_torch_exact(rng, hw):
  """First-maximum routing and output-order sums, ties included (ReLU zeros, repeats)."""
  x = np.maximum(rng.standard_normal((2, *hw, 3)), 0.0).astype(np.float32)
  x[0, 2:5, 2:5, 0] = 1.5  # a plateau: ties inside and across windows
  g = rng.standard_normal((2, (hw[0] + 1) // 2, (hw[1] + 1) // 2, 3)).astype(np.float32)
  xt = to_nchw(x).contiguous().requires_grad_()
  F.max_pool2d(xt, 3, 2, 1).backward(to_nchw(g))
  got = jax.vjp(L.max_pool_3x3_s2, jnp.asarray(x))[1](jnp.asarray(g))[0]
  np.testing.assert_array_equal(np.asarray(got), to_nhwc(xt.grad))


def test_torch_default_init_bounds():
  m = L.Conv2d(8, 3)
  v = m.init(jax.random.PRNGKey(0), jnp.ones((1, 5, 5, 4)))
  bound = 1 / np.sqrt(4 * 9)
  assert float(jnp.max(jnp.abs(v["params"]["kernel"]))) <= bound
  assert float(jnp.max(jnp.abs(v["params"]["kernel"]))) > 0.5 * bound


def test_max_pool_gradient_survives_xla_recomputation(rng):
  """The stem (conv, training-mode BatchNorm, ReLU, max-pool), vmapped, under ``jit(grad)``.

  XLA may recompute the pool's input in two fusions that round differently. A
  backward pass that finds the maximum by comparing that recomputed input with
  the output then misses maxima and drops their gradients (68% of the largest
  kernel gradient here); routing by the index recorded in the forward pass
  gives the eager result.
  """
  x = jnp.asarray(rng.random((3, 2, 64, 192, 3), dtype=np.float32))
  kernel = jnp.asarray(0.1 * rng.standard_normal((7, 7, 3, 64), dtype=np.float32))
  cot = jnp.asarray(rng.standard_normal((3, 2, 16, 48, 64), dtype=np.float32))

  def stem(k, xi):
    y = jax.lax.conv_general_dilated(xi, k, (2, 2), ((3, 3), (3, 3)),
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    mean = y.mean((0, 1, 2))
    var = jnp.mean(jnp.square(y - mean), (0, 1, 2))
    return L.max_pool_3x3_s2(jax.nn.relu((y - mean) * jax.lax.rsqrt(var + 1e-5) * 1.3 + 0.1))

  loss = lambda k: jnp.sum(jax.vmap(lambda xi: stem(k, xi))(x) * cot)
  eager = jax.grad(loss)(kernel)
  jitted = jax.jit(jax.grad(loss))(kernel)
  assert max_rel_err(jitted, eager) < 1e-5


class _Materialized(nn.Module):
  @nn.compact
  def __call__(self, x):
    y = nn.relu(L.Conv2d(3, 1, name="conv")(x) + x)
    return L.materialize(y, self)


def test_materialize_is_the_identity_and_survives_xla(rng):
  """Exactly ``x`` and exactly its gradient; the division it relies on is not simplified away."""
  x = jnp.asarray(rng.standard_normal((2, 5, 6, 3)) * 1e3, jnp.float32)
  module = _Materialized()
  variables = module.init(jax.random.PRNGKey(0), x)
  plain = lambda v, x: nn.relu(L.Conv2d(3, 1).apply({"params": v["params"]["conv"]}, x) + x)
  np.testing.assert_array_equal(jax.jit(module.apply)(variables, x), jax.jit(plain)(variables, x))
  g = lambda f: jax.jit(jax.grad(lambda v, x: jnp.sum(jnp.sin(f(v, x))), argnums=(0, 1)))(variables, x)
  for a, b in zip(jax.tree_util.tree_leaves(g(module.apply)), jax.tree_util.tree_leaves(g(plain))):
    np.testing.assert_array_equal(a, b)
  hlo = jax.jit(module.apply).lower(variables, x).compile().as_text()
  assert "divide" in hlo
