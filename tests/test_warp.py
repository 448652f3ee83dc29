"""Sampling, warping and resizing against hand-computed values and PyTorch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from mono_vifi_jax import warp
from torch_ref import F, to_nchw, to_nhwc, torch


def test_bilinear_sample_hand_computed():
  img = jnp.arange(12.0).reshape(1, 3, 4, 1)  # value = 4·row + col
  xy = jnp.array([[[[1.5, 0.5], [0.0, 0.0], [3.0, 2.0], [-1.0, 1.0], [5.0, 1.0]]]])
  border = warp.bilinear_sample(img, xy, "border")[0, 0, :, 0]
  # Inside the image bilinear interpolation of a linear ramp is exact: 4y + x.
  np.testing.assert_allclose(border[:3], [3.5, 0.0, 11.0], atol=1e-6)
  # Border clamps the position: (-1, 1) -> (0, 1), (5, 1) -> (3, 1).
  np.testing.assert_allclose(border[3:], [4.0, 7.0], atol=1e-6)
  zeros = warp.bilinear_sample(img, xy, "zeros")[0, 0, :, 0]
  # x = -1 is a whole pixel outside: both taps read zero. x = 5 likewise.
  np.testing.assert_allclose(zeros, [3.5, 0.0, 11.0, 0.0, 0.0], atol=1e-6)
  # Half a pixel outside with zero padding blends with zero.
  half = warp.bilinear_sample(img, jnp.array([[[[-0.5, 0.0]]]]), "zeros")
  np.testing.assert_allclose(half[0, 0, 0, 0], 0.5 * 0.0 + 0.5 * 0.0, atol=1e-6)
  half = warp.bilinear_sample(img + 1.0, jnp.array([[[[-0.5, 0.0]]]]), "zeros")
  np.testing.assert_allclose(half[0, 0, 0, 0], 0.5, atol=1e-6)


@pytest.mark.parametrize("padding_mode", ["border", "zeros"])
@pytest.mark.parametrize("align_corners", [True, False])
def test_grid_sample_matches_torch(rng, padding_mode, align_corners):
  img = rng.standard_normal((2, 6, 9, 3)).astype(np.float32)
  grid = rng.uniform(-1.3, 1.3, (2, 5, 7, 2)).astype(np.float32)
  ref = F.grid_sample(to_nchw(img), torch.from_numpy(grid), mode="bilinear",
                      padding_mode=padding_mode, align_corners=align_corners)
  out = warp.grid_sample(img, grid, padding_mode, align_corners)
  np.testing.assert_allclose(out, to_nhwc(ref), atol=5e-6)


def test_flow_warp_matches_ifrnet_style_grid_sample(rng):
  b, h, w = 2, 8, 12
  img = rng.standard_normal((b, h, w, 3)).astype(np.float32)
  flow = rng.normal(0, 3, (b, h, w, 2)).astype(np.float32)
  # The reference builds a linspace(-1, 1) base grid and adds flow / ((size - 1) / 2).
  gx = torch.linspace(-1, 1, w).view(1, 1, w).expand(b, h, w)
  gy = torch.linspace(-1, 1, h).view(1, h, 1).expand(b, h, w)
  f = torch.from_numpy(flow)
  grid = torch.stack([gx + f[..., 0] / ((w - 1) / 2), gy + f[..., 1] / ((h - 1) / 2)], -1)
  ref = F.grid_sample(to_nchw(img), grid, mode="bilinear", padding_mode="border", align_corners=True)
  np.testing.assert_allclose(warp.flow_warp(img, flow), to_nhwc(ref), atol=1e-5)


def test_flow_warp_integer_shift_is_exact():
  img = jnp.arange(2 * 4 * 5 * 1, dtype=jnp.float32).reshape(2, 4, 5, 1)
  flow = jnp.zeros((2, 4, 5, 2)).at[..., 0].set(1.0)
  out = warp.flow_warp(img, flow)
  np.testing.assert_array_equal(out[:, :, :-1], img[:, :, 1:])
  np.testing.assert_array_equal(out[:, :, -1], img[:, :, -1])  # border repeats the edge.


@pytest.mark.parametrize("align_corners", [False, True])
@pytest.mark.parametrize("size", [(3, 4), (12, 18), (6, 18), (3, 9), (5, 7), (24, 36)])
def test_resize_bilinear_matches_torch(rng, align_corners, size):
  img = rng.standard_normal((2, 6, 9, 2)).astype(np.float32)
  ref = F.interpolate(to_nchw(img), size=size, mode="bilinear", align_corners=align_corners)
  np.testing.assert_allclose(warp.resize_bilinear(img, size, align_corners), to_nhwc(ref), atol=3e-6)


@pytest.mark.parametrize("align_corners", [False, True])
@pytest.mark.parametrize("shape,size", [((6, 9), (12, 18)), ((12, 40), (48, 160)), ((96, 320), (64, 192)),
                                        ((1, 5), (4, 9)), ((5, 7), (11, 3)), ((7, 9), (7, 20))])
def test_resize_matrices_equal_the_two_tap_gathers(rng, align_corners, shape, size):
  """The matrix-product resize sums the same two taps as the gather form."""
  img = rng.standard_normal((2, *shape, 3)).astype(np.float32)
  mat = warp._linear_matrix(shape[0], size[0], align_corners)
  assert mat.shape == (size[0], shape[0])
  np.testing.assert_allclose(mat.sum(1), 1.0, atol=1e-6)
  assert np.all(np.count_nonzero(mat, axis=1) <= 2)
  np.testing.assert_allclose(warp.resize_bilinear(img, size, align_corners),
                             warp._resize_bilinear_gather(img, size, align_corners), atol=1e-6)


@pytest.mark.parametrize("in_size,out_size,align_corners", [
    (20, 40, False), (40, 20, False), (640, 320, False), (192, 6, False), (12, 48, False),
    (64, 96, False), (192, 320, False), (7, 20, True), (9, 17, True), (5, 5, False)])
def test_stencil_resize_equals_the_matrix_product(rng, in_size, out_size, align_corners):
  """The polyphase form blends the same two taps with the same weights as the matrix."""
  x = jnp.asarray(rng.standard_normal((2, 3, in_size, 4)).astype(np.float32))
  mat = jnp.asarray(warp._linear_matrix(in_size, out_size, align_corners))
  want = jnp.einsum("nhic,oi->nhoc", x, mat, precision="highest")
  got = warp._resize_axis(x, 2, out_size, align_corners)
  np.testing.assert_allclose(got, want, atol=1e-6)
  # ... and so does its gradient (the transpose of the matrix).
  cot = jnp.asarray(rng.standard_normal(want.shape).astype(np.float32))
  g_want = jnp.einsum("nhoc,oi->nhic", cot, mat, precision="highest")
  g_got = jax.vjp(lambda v: warp._resize_axis(v, 2, out_size, align_corners), x)[1](cot)[0]
  np.testing.assert_allclose(g_got, g_want, atol=1e-5)


@pytest.mark.parametrize("shape,size,align_corners", [((6, 10), (12, 20), False),
                                                  ((12, 20), (6, 5), False),
                                                  ((5, 7), (9, 13), True)])
def test_check_grads_resize(rng, shape, size, align_corners):
  # Reverse mode only: the backward pass is a custom VJP (the transposed matrix).
  x = jnp.asarray(rng.standard_normal((2, *shape, 3)))
  with jax.enable_x64():
    check_grads(lambda v: warp.resize_bilinear(v, size, align_corners), (x.astype(jnp.float64),),
                order=1, modes=("rev",), eps=1e-4)


def test_integer_ratios_are_stencils():
  # Every resize of the train step (2x up, 1/2^k down) avoids the dense matrix.
  for in_size, out_size in [(20, 40), (320, 640), (640, 320), (640, 20), (192, 12), (96, 192)]:
    f, s, phases = warp.linear_stencil(in_size, out_size, False)
    assert (f, s) == ((out_size // in_size, 1) if out_size > in_size else (1, in_size // out_size))
    assert len(phases) == f
  # 2x up: phase 0 blends (i-1, i) with weights (0.25, 0.75), phase 1 (i, i+1) with (0.75, 0.25);
  # the first output is x[0] exactly (PyTorch clamps its source position at 0: weight 0).
  _, _, ((d0, lam0), (d1, lam1)) = warp.linear_stencil(8, 16, False)
  assert (d0, d1) == (-1, 0)
  np.testing.assert_array_equal(lam0, [0.0] + [0.75] * 7)
  np.testing.assert_array_equal(lam1, [0.25] * 8)
  assert warp.linear_stencil(9, 17, True) is None or warp.linear_stencil(9, 17, True)[0] <= 8
  assert warp.linear_stencil(7, 97, False) is None  # 97 phases: the matrix


def test_two_x_upsample_edges_are_exact(rng):
  x = jnp.asarray(rng.standard_normal((1, 5, 6, 2)).astype(np.float32))
  y = warp.resize_bilinear(x, (10, 12))
  np.testing.assert_array_equal(y[:, 0, 0], x[:, 0, 0])
  np.testing.assert_array_equal(y[:, -1, -1], x[:, -1, -1])


def test_half_resize_is_block_mean(rng):
  img = rng.standard_normal((1, 8, 6, 2)).astype(np.float32)
  block = img.reshape(1, 4, 2, 3, 2, 2).mean(axis=(2, 4))
  np.testing.assert_allclose(warp.resize_bilinear(img, (4, 3)), block, atol=1e-6)


def test_nearest(rng):
  img = rng.standard_normal((1, 10, 7, 1)).astype(np.float32)
  ref = F.interpolate(to_nchw(img), size=(3, 4), mode="nearest")
  np.testing.assert_array_equal(warp.resize_nearest(img, (3, 4)), to_nhwc(ref))
  # A 10 -> 3 resize picks rows 0, 3, 6 (floor rule, not half-pixel centres).
  np.testing.assert_array_equal(warp.resize_nearest(img, (3, 7))[0, :, 0, 0], img[0, [0, 3, 6], 0, 0])
  ref = F.interpolate(to_nchw(img), scale_factor=4, mode="nearest")
  np.testing.assert_array_equal(warp.upsample_nearest(img, 4), to_nhwc(ref))


def test_reflect_pad_hand_computed():
  x = jnp.arange(6.0).reshape(1, 2, 3, 1)  # rows [0 1 2], [3 4 5]
  out = warp.reflect_pad(x, 1, 1)[0, ..., 0]
  # The edge is not repeated: row -1 is row 1, column -1 is column 1.
  np.testing.assert_array_equal(out, [[4, 3, 4, 5, 4], [1, 0, 1, 2, 1], [4, 3, 4, 5, 4],
                                      [1, 0, 1, 2, 1]])


@pytest.mark.parametrize("shape,ph,pw", [((2, 3, 10, 5), 1, 1), ((3, 2, 6, 7, 4), 1, 1),
                                         ((1, 2, 2, 3), 1, 1), ((1, 5, 4, 2), 2, 0),
                                         ((2, 4, 6, 3), 0, 3), ((1, 4, 5, 2), 3, 2)])
def test_reflect_pad_is_jnp_pad_bit_for_bit(rng, shape, ph, pw):
  """The flat views change nothing: values and gradients equal ``jnp.pad``'s exactly."""
  x = jnp.asarray(rng.standard_normal(shape).astype(np.float32))
  pads = [(0, 0)] * (len(shape) - 3) + [(ph, ph), (pw, pw), (0, 0)]
  ref = jnp.pad(x, pads, mode="reflect")
  out = jax.jit(warp.reflect_pad, static_argnums=(1, 2))(x, ph, pw)
  np.testing.assert_array_equal(out, ref)
  g = jnp.asarray(rng.standard_normal(ref.shape).astype(np.float32))
  vjp = lambda f: jax.jit(lambda x: jax.vjp(f, x)[1](g)[0])(x)  # noqa: E731
  np.testing.assert_array_equal(vjp(lambda x: warp.reflect_pad(x, ph, pw)),
                                vjp(lambda x: jnp.pad(x, pads, mode="reflect")))
  if len(shape) == 4:
    torch_ref = torch.nn.ReflectionPad2d((pw, pw, ph, ph))(to_nchw(np.asarray(x)))
    np.testing.assert_array_equal(out, to_nhwc(torch_ref))


def test_rotate_matches_torch_affine_grid(rng):
  img = rng.standard_normal((3, 10, 16, 2)).astype(np.float32)
  angles = np.array([3.7, -4.2, 90.0], np.float32)
  # torchvision's tensor rotate = affine_grid with the inverse rotation (in
  # normalised coordinates scaled by the aspect) + grid_sample(zeros, ac=False).
  h, w = img.shape[1:3]
  thetas = []
  for a in np.deg2rad(angles.astype(np.float64)):
    c, s = np.cos(a), np.sin(a)
    thetas.append([[c, -s * h / w, 0.0], [s * w / h, c, 0.0]])
  grid = F.affine_grid(torch.tensor(thetas, dtype=torch.float32), (3, 2, h, w), align_corners=False)
  ref = F.grid_sample(to_nchw(img), grid, mode="bilinear", padding_mode="zeros", align_corners=False)
  np.testing.assert_allclose(warp.rotate(img, angles), to_nhwc(ref), atol=1e-5)


def test_rotate_by_90_degrees_is_counter_clockwise():
  img = jnp.zeros((1, 4, 4, 1)).at[0, 0, 3, 0].set(1.0)  # top-right corner
  out = warp.rotate(img, jnp.array([90.0]))
  # Counter-clockwise on screen: top-right goes to top-left.
  assert int(jnp.argmax(out[0, :, :, 0])) == 0
  np.testing.assert_allclose(out[0, 0, 0, 0], 1.0, atol=1e-5)


def test_gradients_of_sampling():
  key = jax.random.PRNGKey(0)
  img = jax.random.normal(key, (1, 5, 6, 2))
  # Keep positions away from integer knots, where bilinear is not differentiable.
  xy = jnp.array([[[[1.3, 2.6], [3.7, 0.2]], [[4.4, 3.1], [0.6, 1.8]]]])
  k1, k2 = jax.random.split(key)
  sign = jnp.where(jax.random.bernoulli(k1, 0.5, (1, 5, 6, 2)), 1.0, -1.0)
  flow = sign * jax.random.uniform(k2, (1, 5, 6, 2), minval=0.3, maxval=0.7)
  with jax.enable_x64(True):
    img64, xy64, flow64 = (jnp.asarray(a, jnp.float64) for a in (img, xy, flow))
    for mode in ("border", "zeros"):
      check_grads(lambda i, p: warp.bilinear_sample(i, p, mode), (img64, xy64), order=2,
                  modes=("fwd", "rev"), eps=1e-4)
    check_grads(warp.flow_warp, (img64, flow64), order=2, modes=("fwd", "rev"), eps=1e-4)
    check_grads(lambda i: warp.resize_bilinear(i, (7, 9)), (img64,), order=1, modes=("rev",))


def test_jit_and_vmap():
  img = jnp.ones((2, 4, 6, 3))
  flow = jnp.zeros((2, 4, 6, 2))
  out = jax.jit(warp.flow_warp)(img, flow)
  np.testing.assert_allclose(out, img)
  per_sample = jax.vmap(lambda i, f: warp.flow_warp(i[None], f[None])[0])(img, flow)
  np.testing.assert_allclose(per_sample, img)


def test_check_size():
  warp.check_size((192, 640))
  with pytest.raises(ValueError, match=r"\(190, 640\).*multiples of 32"):
    warp.check_size((190, 640))


def test_average_pool_is_torch_avg_pool2d_and_refuses_a_non_multiple(rng):
  x = rng.standard_normal((2, 8, 12, 3)).astype(np.float32)
  want = to_nhwc(F.avg_pool2d(to_nchw(x), 4))
  np.testing.assert_allclose(np.asarray(warp.average_pool(jnp.asarray(x), 4)), want, atol=1e-6)
  hand = np.arange(16, dtype=np.float32).reshape(1, 4, 4, 1)
  np.testing.assert_array_equal(np.asarray(warp.average_pool(jnp.asarray(hand), 2))[0, ..., 0],
                                [[2.5, 4.5], [10.5, 12.5]])
  assert warp.average_pool(jnp.asarray(x), 1) is not None
  with pytest.raises(ValueError, match="not a multiple of the factor 8"):
    warp.average_pool(jnp.asarray(x), 8)
