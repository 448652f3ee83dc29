"""Camera geometry for view synthesis: depth, poses, intrinsics, (back)projection.

Conventions:

* Images, depths and point maps are NHWC: depth ``[B, H, W, 1]`` (or
  ``[B, H, W]``), points ``[B, H, W, 3]`` in camera coordinates (x right, y down,
  z forward), images ``[B, H, W, C]``.
* Pixel coordinates are ``(x, y) = (column, row)`` with the centre of pixel
  ``(i, j)`` at ``(j, i)``: the integer grid, as ``BackprojectDepth`` builds it.
* Transforms are 4x4 homogeneous matrices acting on column vectors, ``[..., 4, 4]``.
  ``T_tgt_to_src`` maps target-camera points into the source camera.
* Intrinsics ``K`` are 4x4 (``[3, 3] = 1``, zero last column/row otherwise), the
  layout the data pipeline produces; 3x3 is accepted where noted.
* Angles are radians (axis-angle vectors: direction = axis, norm = angle).

Every matrix product runs at ``Precision.HIGHEST``: on GPUs the default float32
dot may use TF32, whose ~1e-3 relative error would move pixels by a whole pixel
at KITTI resolution.

Float inputs keep their dtype (float32 in training; float64 works for gradient
checks under ``jax.enable_x64``); integer inputs are promoted to float32.
"""

import jax
import jax.numpy as jnp

from mono_vifi_jax import warp

Array = jax.Array

MIN_DEPTH = 0.1
MAX_DEPTH = 100.0
AXIS_EPS = 1e-7  # added to the angle before dividing the axis-angle vector by it
PROJECT_EPS = 1e-7  # added to the projected depth before the perspective division

_HIGHEST = jax.lax.Precision.HIGHEST


def _float(x) -> Array:
  x = jnp.asarray(x)
  return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


def _matmul(a: Array, b: Array) -> Array:
  return jnp.matmul(a, b, precision=_HIGHEST)


def disp_to_depth(disp: Array, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH):
  """Maps the decoder's sigmoid output to a bounded disparity and its depth.

  ``scaled = 1/max_depth + (1/min_depth - 1/max_depth) * disp`` and
  ``depth = 1 / scaled``, so ``disp`` in [0, 1] covers depths in
  [min_depth, max_depth] (metres up to the unknown monocular scale).

  Args:
    disp: sigmoid disparity of any shape, e.g. ``[B, H, W, 1]``.
    min_depth: depth reached at ``disp = 1``.
    max_depth: depth reached at ``disp = 0``.

  Returns:
    ``(scaled_disp, depth)``, both shaped like ``disp``.
  """
  disp = _float(disp)
  min_disp = 1.0 / max_depth
  max_disp = 1.0 / min_depth
  scaled_disp = min_disp + (max_disp - min_disp) * disp
  return scaled_disp, 1.0 / scaled_disp


def _safe_norm(v: Array) -> Array:
  """Euclidean norm over the last axis (kept), with gradient 0 at the origin.

  ``jnp.linalg.norm`` differentiates to NaN at 0; PyTorch's norm backward
  returns 0 there. The double ``where`` keeps both the value and every
  derivative order finite and matches PyTorch.
  """
  sq = jnp.sum(v * v, axis=-1, keepdims=True)
  nonzero = sq > 0
  return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def rot_from_axisangle(vec: Array) -> Array:
  """Rodrigues' formula: axis-angle vectors to 4x4 rotation matrices.

  ``theta = |vec|``, ``axis = vec / (theta + 1e-7)`` (so the zero vector gives the
  identity), then ``R = c I + s [axis]_x + (1 - c) axis axis^T`` with
  ``c = cos(theta)``, ``s = sin(theta)``, written into the top-left 3x3 of a 4x4
  whose ``[3, 3]`` is 1. The products are formed in the same order as the
  official code. At exactly zero rotation the gradient w.r.t. ``vec`` is 0 (as in
  PyTorch, whose norm has gradient 0 at 0), not the analytic skew matrix.

  Args:
    vec: ``[..., 3]`` axis-angle vectors, radians.

  Returns:
    ``[..., 4, 4]`` rotation matrices (rotating column vectors).
  """
  vec = _float(vec)
  angle = _safe_norm(vec)
  axis = vec / (angle + AXIS_EPS)
  ca = jnp.cos(angle)[..., 0]
  sa = jnp.sin(angle)[..., 0]
  cc = 1.0 - ca
  x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
  xs, ys, zs = x * sa, y * sa, z * sa
  xc, yc, zc = x * cc, y * cc, z * cc
  xyc, yzc, zxc = x * yc, y * zc, z * xc
  zero = jnp.zeros_like(x)
  one = jnp.ones_like(x)
  rows = [
      [x * xc + ca, xyc - zs, zxc + ys, zero],
      [xyc + zs, y * yc + ca, yzc - xs, zero],
      [zxc - ys, yzc + xs, z * zc + ca, zero],
      [zero, zero, zero, one],
  ]
  return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def translation_matrix(t: Array) -> Array:
  """``[..., 3]`` translations to ``[..., 4, 4]`` matrices ``[[I, t], [0, 1]]``."""
  t = _float(t)
  eye = jnp.eye(4, dtype=t.dtype)
  return jnp.broadcast_to(eye, t.shape[:-1] + (4, 4)).at[..., :3, 3].set(t)


def transformation_from_parameters(axisangle: Array, translation: Array,
                                   invert: bool = False) -> Array:
  """Builds the 4x4 camera motion from the pose network's outputs.

  ``invert=False``: ``M = T(t) @ R(axisangle)`` (rotate, then translate).
  ``invert=True``: ``M = R^T @ T(-t)``, the exact inverse of the forward matrix.

  Args:
    axisangle: ``[..., 3]`` axis-angle rotation, radians.
    translation: ``[..., 3]`` translation.
    invert: return the inverse transform.

  Returns:
    ``[..., 4, 4]``.
  """
  rot = rot_from_axisangle(axisangle)
  t = _float(translation)
  if invert:
    return _matmul(jnp.swapaxes(rot, -1, -2), translation_matrix(-t))
  return _matmul(translation_matrix(t), rot)


def _as_4x4(m: Array) -> Array:
  """Pads ``[..., 3, 3]`` or ``[..., 3, 4]`` to ``[..., 4, 4]`` (last row e_4)."""
  rows, cols = m.shape[-2:]
  if (rows, cols) == (4, 4):
    return m
  out = jnp.broadcast_to(jnp.eye(4, dtype=m.dtype), m.shape[:-2] + (4, 4))
  return out.at[..., :rows, :cols].set(m)


def pooled_intrinsics(k: Array, inv_k: Array, factor: int):
  """The intrinsics of an image average-pooled by ``factor`` (``warp.average_pool``).

  Coarse pixel ``(x_c, y_c)`` covers fine pixels ``f·x_c … f·x_c + f − 1``, so its
  centre is at ``x_f = f·x_c + (f − 1)/2`` (likewise y), with the integer-centre
  convention of ``backproject``. With ``A`` that maps fine to coarse pixels
  (``x_c = x_f / f − (f − 1)/(2f)``), ``K_c = A K`` and ``K_c⁻¹ = K⁻¹ A⁻¹``.

  Args:
    k: ``[..., 4, 4]`` intrinsics in pixels of the fine image.
    inv_k: ``[..., 4, 4]`` their inverse.
    factor: the integer pooling factor (1: unchanged).

  Returns:
    ``(k_c, inv_k_c)``, ``[..., 4, 4]`` each.
  """
  if factor == 1:
    return k, inv_k
  f = float(factor)
  shift = (f - 1.0) / 2.0
  a = jnp.array([[1 / f, 0, -shift / f, 0], [0, 1 / f, -shift / f, 0],
                 [0, 0, 1, 0], [0, 0, 0, 1]], jnp.float32)
  a_inv = jnp.array([[f, 0, shift, 0], [0, f, shift, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
                    jnp.float32)
  k, inv_k = _float(k), _float(inv_k)
  return (jnp.matmul(a.astype(k.dtype), k, precision=_HIGHEST),
          jnp.matmul(inv_k, a_inv.astype(inv_k.dtype), precision=_HIGHEST))


def backproject(depth: Array, inv_k: Array) -> Array:
  """Lifts every pixel to a 3-D camera point: ``X = depth * K^-1 [u, v, 1]^T``.

  ``u`` is the column and ``v`` the row index (integer pixel centres).

  Args:
    depth: ``[B, H, W, 1]`` or ``[B, H, W]`` depth (not disparity).
    inv_k: ``[B, 4, 4]`` or ``[B, 3, 3]`` inverse intrinsics; only the top-left
      3x3 is used.

  Returns:
    ``[B, H, W, 3]`` camera points.
  """
  depth = _float(depth)
  if depth.ndim == 4:
    depth = depth[..., 0]
  _, hh, ww = depth.shape
  inv_k = _float(inv_k)[..., :3, :3]
  grid = warp.pixel_grid(hh, ww).astype(depth.dtype)
  pix = jnp.concatenate([grid, jnp.ones((hh, ww, 1), depth.dtype)], axis=-1)
  rays = jnp.einsum("bij,hwj->bhwi", inv_k, pix, precision=_HIGHEST)
  return depth[..., None] * rays


def project(points: Array, k: Array, t: Array, eps: float = PROJECT_EPS) -> Array:
  """Projects camera points through ``P = (K @ T)[:3, :]`` to pixel coordinates.

  ``c = P [X, 1]^T`` and ``pix = c[:2] / (c[2] + eps)``. The result is in pixels,
  ``(x, y)`` order, with the integer-centre convention of ``backproject``, so it
  can be fed straight to ``warp.bilinear_sample`` (``project_to_grid`` gives the
  official normalised form).

  ``T``'s last row is never used, because ``K``'s last column is zero apart from
  ``[3, 3]``; affine-conjugated poses whose last row is zero are therefore fine.

  Args:
    points: ``[B, H, W, 3]`` points in the frame ``T`` maps from.
    k: ``[B, 4, 4]`` (or ``[B, 3, 3]``) intrinsics in pixels.
    t: ``[B, 4, 4]`` (or ``[B, 3, 4]``) transform into the camera being projected to.
    eps: added to the depth before the perspective division.

  Returns:
    ``[B, H, W, 2]`` pixel coordinates ``(x, y)``.
  """
  points = _float(points)
  p = _matmul(_as_4x4(_float(k)), _as_4x4(_float(t)))[..., :3, :]
  homog = jnp.concatenate([points, jnp.ones_like(points[..., :1])], axis=-1)
  cam = jnp.einsum("bij,bhwj->bhwi", p, homog, precision=_HIGHEST)
  return cam[..., :2] / (cam[..., 2:3] + eps)


def pixel_to_grid(pix: Array) -> Array:
  """Pixel ``(x, y)`` to ``grid_sample(align_corners=True)`` coordinates.

  ``x / (W - 1)``, ``y / (H - 1)``, then ``(. - 0.5) * 2``, with ``H, W`` read from
  ``pix``'s shape ``[B, H, W, 2]`` (the target image, which the official code
  assumes has the source image's size).
  """
  hh, ww = pix.shape[-3], pix.shape[-2]
  size = jnp.array([ww - 1.0, hh - 1.0], pix.dtype)
  return (pix / size - 0.5) * 2.0


def project_to_grid(points: Array, k: Array, t: Array, eps: float = PROJECT_EPS) -> Array:
  """``Project3D`` exactly: ``project`` then ``pixel_to_grid``.

  ``warp.grid_sample(img, grid, "border", align_corners=True)`` of this grid equals
  ``warp.bilinear_sample(img, project(...), "border")`` up to rounding.

  Returns:
    ``[B, H, W, 2]`` normalised ``(x, y)`` in ``[-1, 1]`` for in-image points.
  """
  return pixel_to_grid(project(points, k, t, eps))


def reproject(img_src: Array, depth: Array, k: Array, inv_k: Array,
              t_tgt_to_src: Array) -> Array:
  """Synthesises the target view by sampling the source image (inverse warp).

  Backprojects the target depth, moves the points into the source camera,
  projects them and samples ``img_src`` bilinearly with border clamping: the
  official ``generate_images_pred`` (``grid_sample(border, align_corners=True)``
  on the normalised grid is the same as sampling at the pixel positions).

  Args:
    img_src: ``[B, H, W, C]`` source image.
    depth: ``[B, H, W, 1]`` or ``[B, H, W]`` target depth.
    k: ``[B, 4, 4]`` intrinsics in pixels.
    inv_k: ``[B, 4, 4]`` inverse intrinsics.
    t_tgt_to_src: ``[B, 4, 4]`` target-to-source camera transform.

  Returns:
    ``[B, H, W, C]`` source image warped into the target view.
  """
  pix = project(backproject(depth, inv_k), k, t_tgt_to_src)
  return warp.bilinear_sample(img_src, pix, "border")
