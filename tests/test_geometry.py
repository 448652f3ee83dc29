"""Tests for mono_vifi_jax.geometry: hand-computed cases, a PyTorch reference built from
torch primitives (mirroring the official layers.py formulas, NCHW), and gradient checks."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from jax.test_util import check_grads

from mono_vifi_jax import geometry as geo
from mono_vifi_jax import warp

# KITTI's normalised intrinsics, as the official KITTI dataset class defines them.
K_KITTI = np.array([[0.58, 0, 0.5, 0], [0, 1.92, 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)


# ----------------------------------------------------------------------------- torch reference

def t_rot(vec):
  """[B, 1, 3] -> [B, 4, 4], Rodrigues with the official eps and entry order."""
  angle = torch.norm(vec, 2, 2, True)
  axis = vec / (angle + 1e-7)
  ca, sa = torch.cos(angle)[:, 0, 0], torch.sin(angle)[:, 0, 0]
  c = 1 - ca
  x, y, z = axis[:, 0, 0], axis[:, 0, 1], axis[:, 0, 2]
  rot = torch.zeros(vec.shape[0], 4, 4, dtype=vec.dtype)
  rot[:, 0, 0] = x * (x * c) + ca
  rot[:, 0, 1] = x * (y * c) - z * sa
  rot[:, 0, 2] = z * (x * c) + y * sa
  rot[:, 1, 0] = x * (y * c) + z * sa
  rot[:, 1, 1] = y * (y * c) + ca
  rot[:, 1, 2] = y * (z * c) - x * sa
  rot[:, 2, 0] = z * (x * c) - y * sa
  rot[:, 2, 1] = y * (z * c) + x * sa
  rot[:, 2, 2] = z * (z * c) + ca
  rot[:, 3, 3] = 1
  return rot


def t_transform(aa, t, invert):
  """aa, t: [B, 1, 3] -> [B, 4, 4]."""
  rot = t_rot(aa)
  t = t.clone()
  if invert:
    rot = rot.transpose(1, 2)
    t = -t
  tm = torch.eye(4, dtype=aa.dtype).repeat(aa.shape[0], 1, 1)
  tm[:, :3, 3] = t[:, 0]
  return rot @ tm if invert else tm @ rot


def t_backproject(depth, inv_k):
  """depth [B, 1, H, W] -> homogeneous camera points [B, 4, H*W]."""
  b, _, h, w = depth.shape
  ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                          torch.arange(w, dtype=torch.float32), indexing="ij")
  pix = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones(h * w)], 0)[None].repeat(b, 1, 1)
  cam = depth.view(b, 1, -1) * torch.matmul(inv_k[:, :3, :3], pix)
  return torch.cat([cam, torch.ones(b, 1, h * w)], 1)


def t_project_grid(points, k, t, h, w, eps=1e-7):
  """[B, 4, H*W] -> grid_sample grid [B, H, W, 2] (normalised by W - 1, H - 1)."""
  p = torch.matmul(k, t)[:, :3, :]
  cam = torch.matmul(p, points)
  pix = cam[:, :2, :] / (cam[:, 2, :].unsqueeze(1) + eps)
  pix = pix.view(points.shape[0], 2, h, w).permute(0, 2, 3, 1).clone()
  pix[..., 0] /= w - 1
  pix[..., 1] /= h - 1
  return (pix - 0.5) * 2


def t_reproject(img_nchw, depth_nchw, k, inv_k, t):
  h, w = depth_nchw.shape[2:]
  grid = t_project_grid(t_backproject(depth_nchw, inv_k), k, t, h, w)
  return F.grid_sample(img_nchw, grid, padding_mode="border", align_corners=True), grid


def _nhwc(x):
  return x.permute(0, 2, 3, 1).numpy()


def _random_setup(seed=0, b=2, h=16, w=24):
  rng = np.random.default_rng(seed)
  k = np.stack([K_KITTI] * b).copy()
  k[:, 0, :] *= w
  k[:, 1, :] *= h
  inv_k = np.linalg.pinv(k).astype(np.float32)
  depth = rng.uniform(2.0, 20.0, (b, h, w, 1)).astype(np.float32)
  img = rng.uniform(0.0, 1.0, (b, h, w, 3)).astype(np.float32)
  aa = (rng.standard_normal((b, 3)) * 0.02).astype(np.float32)
  trans = (rng.standard_normal((b, 3)) * 0.3).astype(np.float32)
  return k, inv_k, depth, img, aa, trans


# ----------------------------------------------------------------------------- hand-computed

def test_disp_to_depth():
  disp = jnp.array([0.0, 1.0, 0.5], jnp.float32)
  scaled, depth = geo.disp_to_depth(disp)
  np.testing.assert_allclose(scaled, [0.01, 10.0, 0.01 + 9.99 * 0.5], rtol=1e-6)
  np.testing.assert_allclose(depth, [100.0, 0.1, 1.0 / 5.005], rtol=1e-6)
  assert depth.dtype == jnp.float32


def test_rotation_90_degrees_about_z():
  rot = np.asarray(geo.rot_from_axisangle(jnp.array([0.0, 0.0, math.pi / 2], jnp.float32)))
  expected = np.array([[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)
  np.testing.assert_allclose(rot, expected, atol=1e-6)
  # x axis goes to y axis (counter-clockwise about +z, column vectors).
  np.testing.assert_allclose(rot[:3, :3] @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-6)


def test_rotation_about_x_hand_computed():
  a = 0.3
  rot = np.asarray(geo.rot_from_axisangle(jnp.array([[a, 0.0, 0.0]], jnp.float32)))[0]
  expected = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
  np.testing.assert_allclose(rot[:3, :3], expected, atol=1e-6)


def test_zero_rotation_is_identity_with_finite_torch_gradient():
  vec = jnp.zeros((2, 3), jnp.float32)
  np.testing.assert_array_equal(geo.rot_from_axisangle(vec), np.broadcast_to(np.eye(4), (2, 4, 4)))
  weights = np.random.default_rng(0).standard_normal((2, 4, 4)).astype(np.float32)
  grad = jax.grad(lambda v: jnp.sum(geo.rot_from_axisangle(v) * weights))(vec)
  assert np.isfinite(np.asarray(grad)).all()
  tv = torch.zeros(2, 1, 3, requires_grad=True)
  (t_rot(tv) * torch.from_numpy(weights)).sum().backward()
  np.testing.assert_allclose(grad, tv.grad[:, 0].numpy(), atol=1e-6)


def test_translation_and_identity_transform():
  t = jnp.array([[1.0, -2.0, 3.0]], jnp.float32)
  expected = np.eye(4, dtype=np.float32)
  expected[:3, 3] = [1, -2, 3]
  np.testing.assert_array_equal(geo.translation_matrix(t)[0], expected)
  ident = geo.transformation_from_parameters(jnp.zeros((1, 3)), jnp.zeros((1, 3)))
  np.testing.assert_array_equal(ident[0], np.eye(4))
  ident_inv = geo.transformation_from_parameters(jnp.zeros((1, 3)), jnp.zeros((1, 3)), invert=True)
  np.testing.assert_array_equal(ident_inv[0], np.eye(4))


def test_transform_order_and_inverse():
  aa = jnp.array([[0.0, 0.0, math.pi / 2]], jnp.float32)
  t = jnp.array([[1.0, 0.0, 0.0]], jnp.float32)
  fwd = np.asarray(geo.transformation_from_parameters(aa, t))[0]
  # T @ R: rotate (1, 0, 0) to (0, 1, 0), then translate by (1, 0, 0).
  np.testing.assert_allclose(fwd @ np.array([1.0, 0, 0, 1]), [1, 1, 0, 1], atol=1e-6)
  inv = np.asarray(geo.transformation_from_parameters(aa, t, invert=True))[0]
  np.testing.assert_allclose(inv @ fwd, np.eye(4), atol=1e-6)


def _toy_camera(h=4, w=5):
  """f = 10 px, principal point (2, 1.5), as [1, 4, 4] K and inverse."""
  k = np.array([[10, 0, 2, 0], [0, 10, 1.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)[None]
  return jnp.asarray(k), jnp.asarray(np.linalg.inv(k).astype(np.float32))


def test_backproject_hand_computed():
  k, inv_k = _toy_camera()
  depth = jnp.full((1, 4, 5, 1), 2.0, jnp.float32)
  pts = np.asarray(geo.backproject(depth, inv_k))
  assert pts.shape == (1, 4, 5, 3)
  # Pixel row v = 3, column u = 4: 2 * ((4 - 2) / 10, (3 - 1.5) / 10, 1).
  np.testing.assert_allclose(pts[0, 3, 4], [0.4, 0.3, 2.0], rtol=1e-6)
  np.testing.assert_allclose(pts[0, 0, 0], [-0.4, -0.3, 2.0], rtol=1e-6)
  np.testing.assert_allclose(geo.backproject(depth[..., 0], inv_k[:, :3, :3]), pts, rtol=0)


def test_project_hand_computed():
  k, _ = _toy_camera()
  pts = jnp.array([1.0, 0.5, 2.0], jnp.float32).reshape(1, 1, 1, 3)
  pix = np.asarray(geo.project(pts, k, jnp.eye(4)[None]))
  np.testing.assert_allclose(pix[0, 0, 0], [2 + 10 * 0.5, 1.5 + 10 * 0.25], rtol=1e-6)
  # A transform that translates by (0, 0, 2) halves the offsets from the principal point.
  t = geo.translation_matrix(jnp.array([[0.0, 0.0, 2.0]]))
  np.testing.assert_allclose(geo.project(pts, k, t)[0, 0, 0], [2 + 10 * 0.25, 1.5 + 10 * 0.125],
                             rtol=1e-6)
  # 3x3 K and 3x4 T, and a T whose last row is zero (affine-conjugated pose), agree.
  t_zero_row = t.at[:, 3, :].set(0.0)
  np.testing.assert_allclose(geo.project(pts, k[:, :3, :3], t[:, :3, :]), geo.project(pts, k, t))
  np.testing.assert_allclose(geo.project(pts, k, t_zero_row), geo.project(pts, k, t))


def test_plane_reprojected_by_known_translation():
  """A fronto-parallel plane at Z = 5 seen from a camera shifted by tx = 0.5: every pixel
  moves by fx * tx / Z = 1 px in x; with tz = 1 the offsets shrink by Z / (Z + tz)."""
  k, inv_k = _toy_camera()
  depth = jnp.full((1, 4, 5, 1), 5.0, jnp.float32)
  pts = geo.backproject(depth, inv_k)
  t_x = geo.transformation_from_parameters(jnp.zeros((1, 3)), jnp.array([[0.5, 0.0, 0.0]]))
  pix = np.asarray(geo.project(pts, k, t_x))
  grid = np.asarray(warp.pixel_grid(4, 5))
  np.testing.assert_allclose(pix[0], grid + np.array([1.0, 0.0]), atol=1e-5)
  t_z = geo.transformation_from_parameters(jnp.zeros((1, 3)), jnp.array([[0.0, 0.0, 1.0]]))
  pix_z = np.asarray(geo.project(pts, k, t_z))[0]
  # Pixel (u, v) = (4, 3): (2 + 2 * 5/6, 1.5 + 1.5 * 5/6).
  np.testing.assert_allclose(pix_z[3, 4], [2 + 2 * 5 / 6, 1.5 + 1.5 * 5 / 6], rtol=1e-6)
  # The warped image is the source shifted left by one column, the last column clamped.
  img = jnp.arange(20, dtype=jnp.float32).reshape(1, 4, 5, 1)
  warped = np.asarray(geo.reproject(img, depth, k, inv_k, t_x))
  expected = np.concatenate([np.asarray(img)[:, :, 1:], np.asarray(img)[:, :, -1:]], axis=2)
  np.testing.assert_allclose(warped, expected, atol=1e-4)


def test_grid_sample_of_grid_equals_pixel_sampling():
  k, inv_k, depth, img, aa, trans = _random_setup(3)
  t = geo.transformation_from_parameters(aa, trans)
  pts = geo.backproject(depth, inv_k)
  pix = geo.project(pts, k, t)
  grid = geo.project_to_grid(pts, k, t)
  h, w = depth.shape[1:3]
  np.testing.assert_allclose(warp.normalized_to_pixel(grid, h, w, True), pix, atol=1e-4)
  via_grid = warp.grid_sample(jnp.asarray(img), grid, "border", align_corners=True)
  via_pix = warp.bilinear_sample(jnp.asarray(img), pix, "border")
  assert np.abs(np.asarray(via_grid) - np.asarray(via_pix)).max() <= 1e-5


# ----------------------------------------------------------------------------- torch parity

def test_rotation_and_transform_match_torch():
  rng = np.random.default_rng(1)
  aa = (rng.standard_normal((6, 3)) * 0.5).astype(np.float32)
  aa[0] = 0.0
  trans = rng.standard_normal((6, 3)).astype(np.float32)
  rot_ref = t_rot(torch.from_numpy(aa)[:, None]).numpy()
  rot = np.asarray(geo.rot_from_axisangle(jnp.asarray(aa)))
  assert np.abs(rot - rot_ref).max() <= 1e-6
  np.testing.assert_allclose(rot[:, :3, :3] @ rot[:, :3, :3].transpose(0, 2, 1),
                             np.broadcast_to(np.eye(3), (6, 3, 3)), atol=1e-6)
  for invert in (False, True):
    ref = t_transform(torch.from_numpy(aa)[:, None], torch.from_numpy(trans)[:, None], invert)
    out = geo.transformation_from_parameters(jnp.asarray(aa), jnp.asarray(trans), invert=invert)
    assert np.abs(np.asarray(out) - ref.numpy()).max() <= 1e-6


def test_rotation_gradient_matches_torch():
  rng = np.random.default_rng(2)
  aa = (rng.standard_normal((4, 3)) * 0.3).astype(np.float32)
  weights = rng.standard_normal((4, 4, 4)).astype(np.float32)
  grad = jax.grad(lambda v: jnp.sum(geo.rot_from_axisangle(v) * weights))(jnp.asarray(aa))
  tv = torch.from_numpy(aa)[:, None].clone().requires_grad_(True)
  (t_rot(tv) * torch.from_numpy(weights)).sum().backward()
  np.testing.assert_allclose(grad, tv.grad[:, 0].numpy(), rtol=1e-5, atol=1e-6)


def test_reproject_matches_torch():
  k, inv_k, depth, img, aa, trans = _random_setup(0, b=2, h=16, w=24)
  t_ref = t_transform(torch.from_numpy(aa)[:, None], torch.from_numpy(trans)[:, None], False)
  t = geo.transformation_from_parameters(jnp.asarray(aa), jnp.asarray(trans))
  assert np.abs(np.asarray(t) - t_ref.numpy()).max() <= 1e-6
  depth_t = torch.from_numpy(depth).permute(0, 3, 1, 2)
  img_t = torch.from_numpy(img).permute(0, 3, 1, 2)
  warped_ref, grid_ref = t_reproject(img_t, depth_t, torch.from_numpy(k), torch.from_numpy(inv_k),
                                     t_ref)
  pts_ref = t_backproject(depth_t, torch.from_numpy(inv_k))[:, :3].reshape(2, 3, 16, 24)
  pts = geo.backproject(jnp.asarray(depth), jnp.asarray(inv_k))
  np.testing.assert_allclose(pts, _nhwc(pts_ref), rtol=1e-5, atol=1e-6)
  grid = geo.project_to_grid(pts, jnp.asarray(k), t)
  assert np.abs(np.asarray(grid) - grid_ref.numpy()).max() <= 1e-5
  # Some samples fall outside the image, so the border clamp is exercised too.
  assert (np.abs(grid_ref.numpy()) > 1).any()
  warped = geo.reproject(jnp.asarray(img), jnp.asarray(depth), jnp.asarray(k),
                         jnp.asarray(inv_k), t)
  assert warped.shape == img.shape and warped.dtype == jnp.float32
  assert np.abs(np.asarray(warped) - _nhwc(warped_ref)).max() <= 1e-5


# ----------------------------------------------------------------------------- gradients, jit, vmap

def test_check_grads_rotation():
  rng = np.random.default_rng(4)
  with jax.enable_x64(True):
    aa = jnp.asarray(rng.standard_normal((2, 3)) * 0.7)
    check_grads(jax.jit(geo.rot_from_axisangle), (aa,), order=2, modes=("fwd", "rev"), eps=1e-4)
    trans = jnp.asarray(rng.standard_normal((2, 3)))
    # The transform is a matrix product of the rotation with a translation: order 1 suffices.
    inverse = jax.jit(lambda a, t: geo.transformation_from_parameters(a, t, invert=True))
    check_grads(inverse, (aa, trans), order=1, modes=("fwd", "rev"), eps=1e-4)
    # Exactly zero rotation: every derivative order is finite (and, as in torch, zero).
    zero = jnp.zeros((3,))
    jac = jax.jit(jax.jacfwd(geo.rot_from_axisangle))(zero)
    hess = jax.jit(jax.jacfwd(jax.jacrev(geo.rot_from_axisangle)))(zero)
    assert np.isfinite(np.asarray(jac)).all() and np.isfinite(np.asarray(hess)).all()
    np.testing.assert_array_equal(jac, 0.0)


def test_check_grads_backproject_and_project():
  """One composite (backproject -> project -> normalised grid) covers the derivatives of
  all three functions w.r.t. depth, K^-1, K and T, at the cost of a single set of compiles."""
  k, inv_k, depth, _, aa, trans = _random_setup(5, b=2, h=3, w=4)
  with jax.enable_x64(True):
    k, inv_k, depth = (jnp.asarray(x, jnp.float64) for x in (k, inv_k, depth))
    t = geo.transformation_from_parameters(jnp.asarray(aa, jnp.float64),
                                           jnp.asarray(trans, jnp.float64))

    @jax.jit
    def fn(depth, inv_k, k, t):
      return geo.project_to_grid(geo.backproject(depth, inv_k), k, t)

    check_grads(fn, (depth, inv_k, k, t), order=2, modes=("fwd", "rev"), eps=1e-4)


def test_check_grads_reproject():
  """Gradients w.r.t. the source image, the depth and the pose parameters.

  The bilinear sampler is only piecewise smooth, so the setup puts every sample near the
  middle of a bilinear cell (a plane at Z ~ 5 shifted by ~half a pixel), far from cell
  edges under the finite-difference steps.
  """
  k, inv_k = _toy_camera()
  rng = np.random.default_rng(6)
  img = rng.uniform(0, 1, (1, 4, 5, 2))
  depth = 5.0 + rng.uniform(-0.05, 0.05, (1, 4, 5, 1))
  with jax.enable_x64(True):
    k64, inv_k64 = jnp.asarray(k, jnp.float64), jnp.asarray(inv_k, jnp.float64)
    img, depth = jnp.asarray(img), jnp.asarray(depth)
    aa = jnp.array([[0.004, -0.006, 0.005]])
    trans = jnp.array([[0.27, 0.24, 0.0]])

    @jax.jit
    def fn(img, depth, aa, trans):
      t = geo.transformation_from_parameters(aa, trans)
      return geo.reproject(img, depth, k64, inv_k64, t)

    pix = np.asarray(geo.project(geo.backproject(depth, inv_k64), k64,
                                 geo.transformation_from_parameters(aa, trans)))
    frac = pix - np.floor(pix)
    assert (frac > 0.4).all() and (frac < 0.6).all()
    # The last column samples beyond W - 1: the border clamp is exercised as well.
    assert (pix[..., 0] > 4).any()
    # warp.bilinear_sample forms sample positions in float32, hence eps and tolerances.
    check_grads(fn, (img, depth, aa, trans), order=2, modes=("fwd", "rev"), eps=3e-3,
                atol=1e-3, rtol=1e-3)


def test_jit_and_vmap():
  k, inv_k, depth, img, aa, trans = _random_setup(7, b=2, h=8, w=12)
  args = [jnp.asarray(x) for x in (img, depth, k, inv_k)]
  t = geo.transformation_from_parameters(jnp.asarray(aa), jnp.asarray(trans))
  eager = geo.reproject(*args, t)
  np.testing.assert_allclose(jax.jit(geo.reproject)(*args, t), eager, atol=1e-6)
  # vmap over an extra leading axis (e.g. the two source frames).
  stacked = [jnp.stack([x, x[::-1]]) for x in args + [t]]
  out = jax.vmap(geo.reproject)(*stacked)
  np.testing.assert_allclose(out[0], eager, atol=1e-6)
  np.testing.assert_allclose(out[1], geo.reproject(*[x[1] for x in stacked]), atol=1e-6)
  rots = jax.jit(jax.vmap(geo.rot_from_axisangle))(jnp.asarray(aa)[:, None])
  np.testing.assert_allclose(rots[:, 0], geo.rot_from_axisangle(jnp.asarray(aa)), atol=1e-7)


@pytest.mark.parametrize("invert", [False, True])
def test_transform_inverse_pair(invert):
  rng = np.random.default_rng(8)
  aa = jnp.asarray((rng.standard_normal((3, 3)) * 0.4).astype(np.float32))
  trans = jnp.asarray(rng.standard_normal((3, 3)).astype(np.float32))
  a = geo.transformation_from_parameters(aa, trans, invert=invert)
  b = geo.transformation_from_parameters(aa, trans, invert=not invert)
  np.testing.assert_allclose(jnp.matmul(a, b, precision="highest"),
                             np.broadcast_to(np.eye(4), (3, 4, 4)), atol=2e-6)


@pytest.mark.parametrize("factor", [2, 4])
def test_pooled_intrinsics_project_to_the_coarse_pixel_centres(factor):
  """A point seen at fine pixel x_f is at the coarse pixel whose block it falls in, at
  x_c = (x_f - (f - 1) / 2) / f; the pooled K and K^-1 stay inverse."""
  k = K_KITTI.copy()
  k[0] *= 64
  k[1] *= 32
  k = jnp.asarray(k)[None]
  inv_k = jnp.linalg.inv(k)
  k_c, inv_k_c = geo.pooled_intrinsics(k, inv_k, factor)
  np.testing.assert_allclose(np.asarray(k_c @ inv_k_c)[0], np.eye(4), atol=1e-6)
  points = jnp.asarray([[3.0, -1.0, 10.0], [0.5, 2.0, 4.0]], jnp.float32).reshape(1, 1, 2, 3)
  eye = jnp.eye(4)[None]
  fine = np.asarray(geo.project(points, k, eye))
  coarse = np.asarray(geo.project(points, k_c, eye))
  np.testing.assert_allclose(coarse, (fine - (factor - 1) / 2) / factor, rtol=1e-5, atol=1e-5)
  # The centre of coarse pixel (0, 0) backprojects onto the centre of fine block (0..f-1).
  ray_c = np.asarray(geo.backproject(jnp.ones((1, 1, 1)), inv_k_c))[0, 0, 0]
  ray_f = np.asarray(inv_k)[0, :3, :3] @ np.array([(factor - 1) / 2, (factor - 1) / 2, 1.0])
  np.testing.assert_allclose(ray_c, ray_f, rtol=1e-6, atol=1e-6)
  same = geo.pooled_intrinsics(k, inv_k, 1)
  assert same[0] is k and same[1] is inv_k
