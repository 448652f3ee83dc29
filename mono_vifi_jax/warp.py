"""Bilinear sampling, flow warping and resizing, with PyTorch's exact semantics.

Conventions used throughout this module:

* Images are NHWC, ``[B, H, W, C]``, float.
* Pixel coordinates put the *centre* of pixel ``(row i, column j)`` at
  ``(x, y) = (j, i)``. The last axis of every coordinate array is ``(x, y)``:
  x is the column (horizontal), y the row (vertical).
* ``padding_mode="border"`` clamps the sample *position* to
  ``[0, W - 1] x [0, H - 1]`` before interpolating (as ``grid_sample`` does), so
  an out-of-range sample repeats the edge. ``padding_mode="zeros"`` treats every
  tap outside the image as 0.
* ``align_corners`` only matters where coordinates are *normalised* to
  ``[-1, 1]`` (``grid_sample``) or where sizes change (``resize_bilinear``); it
  has the meaning it has in PyTorch.

Everything is a pure function of arrays: jit-, vmap- and grad-friendly.
"""

import functools
import math
from typing import Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

PADDING_MODES = ("border", "zeros")


def _gather(img: Array, ix: Array, iy: Array) -> Array:
  """img[b, iy, ix, :] for integer index maps of shape [B, h, w]."""
  b, hh, ww, c = img.shape
  flat = img.reshape(b, hh * ww, c)
  idx = (iy * ww + ix).reshape(b, -1, 1)
  out = jnp.take_along_axis(flat, idx, axis=1)
  return out.reshape(ix.shape + (c,))


def bilinear_sample(img: Array, xy: Array, padding_mode: str = "border") -> Array:
  """Samples ``img`` bilinearly at pixel coordinates.

  Args:
    img: ``[B, H, W, C]`` image.
    xy: ``[B, h, w, 2]`` sample positions in pixels, ``(x, y)`` order, with the
      centre of pixel ``(i, j)`` at ``(j, i)``.
    padding_mode: ``"border"`` (clamp the position to the image) or ``"zeros"``
      (taps outside the image read 0).

  Returns:
    ``[B, h, w, C]`` samples, in the dtype of ``img``.
  """
  if padding_mode not in PADDING_MODES:
    raise ValueError(f"padding_mode must be one of {PADDING_MODES}, got {padding_mode!r}")
  _, hh, ww, _ = img.shape
  ct = jnp.promote_types(xy.dtype, jnp.float32)  # float32, or float64 under x64.
  x = xy[..., 0].astype(ct)
  y = xy[..., 1].astype(ct)
  if padding_mode == "border":
    x = jnp.clip(x, 0.0, ww - 1.0)
    y = jnp.clip(y, 0.0, hh - 1.0)
  x0 = jnp.floor(x)
  y0 = jnp.floor(y)
  wx1 = x - x0
  wy1 = y - y0
  wx0 = 1.0 - wx1
  wy0 = 1.0 - wy1
  x0i = x0.astype(jnp.int32)
  y0i = y0.astype(jnp.int32)
  out = 0.0
  for dx, wx in ((0, wx0), (1, wx1)):
    for dy, wy in ((0, wy0), (1, wy1)):
      xi = x0i + dx
      yi = y0i + dy
      valid = (xi >= 0) & (xi <= ww - 1) & (yi >= 0) & (yi <= hh - 1)
      tap = _gather(img, jnp.clip(xi, 0, ww - 1), jnp.clip(yi, 0, hh - 1))
      weight = jnp.where(valid, wx * wy, 0.0)
      out = out + tap * weight[..., None].astype(img.dtype)
  return out.astype(img.dtype)


def normalized_to_pixel(grid: Array, height: int, width: int, align_corners: bool) -> Array:
  """Maps ``grid_sample`` coordinates in ``[-1, 1]`` to pixel coordinates.

  ``align_corners=True``: -1 and 1 are the centres of the corner pixels.
  ``align_corners=False``: -1 and 1 are the outer edges of the corner pixels.
  """
  ct = jnp.promote_types(grid.dtype, jnp.float32)
  size = jnp.array([width, height], ct)
  g = grid.astype(ct)
  if align_corners:
    return (g + 1.0) * 0.5 * (size - 1.0)
  return ((g + 1.0) * size - 1.0) * 0.5


def grid_sample(img: Array, grid: Array, padding_mode: str = "border",
                align_corners: bool = True) -> Array:
  """``torch.nn.functional.grid_sample(mode="bilinear")`` in NHWC.

  Args:
    img: ``[B, H, W, C]``.
    grid: ``[B, h, w, 2]`` normalised ``(x, y)`` coordinates in ``[-1, 1]``.
    padding_mode: ``"border"`` or ``"zeros"``.
    align_corners: PyTorch's flag (see ``normalized_to_pixel``).

  Returns:
    ``[B, h, w, C]``.
  """
  _, hh, ww, _ = img.shape
  return bilinear_sample(img, normalized_to_pixel(grid, hh, ww, align_corners), padding_mode)


def pixel_grid(height: int, width: int) -> Array:
  """``[H, W, 2]`` array holding ``(x, y) = (j, i)`` at pixel ``(i, j)``."""
  ys, xs = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32),
                        jnp.arange(width, dtype=jnp.float32), indexing="ij")
  return jnp.stack([xs, ys], axis=-1)


def flow_warp(img: Array, flow: Array) -> Array:
  """Backward warp: ``out[i, j] = img at (j + flow_x[i, j], i + flow_y[i, j])``.

  This is IFRNet's ``warp`` (``grid_sample`` with bilinear, border padding and
  ``align_corners=True`` on a normalised base grid), written in pixels.

  Args:
    img: ``[B, H, W, C]``.
    flow: ``[B, H, W, 2]`` displacement in pixels, channel 0 horizontal (x),
      channel 1 vertical (y).

  Returns:
    ``[B, H, W, C]``.
  """
  _, hh, ww, _ = img.shape
  return bilinear_sample(img, pixel_grid(hh, ww) + flow, "border")


def linear_taps(in_size: int, out_size: int, align_corners: bool):
  """PyTorch's 1-D linear interpolation taps, on the host in float32.

  Returns:
    ``(i0, i1, lam)``: ``[out]`` int64 source indices and float32 weights, the
    output being ``(1 − lam)·x[i0] + lam·x[i1]``. Source positions follow
    ``src = dst · (in − 1) / (out − 1)`` with ``align_corners=True`` and
    ``src = (dst + ½) · in / out − ½``, clamped at 0, with False.
  """
  f32 = np.float32
  dst = np.arange(out_size, dtype=f32)
  if align_corners:
    scale = f32(in_size - 1) / f32(out_size - 1) if out_size > 1 else f32(0)
    src = dst * scale
  else:
    scale = f32(in_size) / f32(out_size)
    src = np.maximum((dst + f32(0.5)) * scale - f32(0.5), f32(0))  # PyTorch clamps at 0.
  i0 = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
  i1 = np.minimum(i0 + 1, in_size - 1)
  lam = (src - i0.astype(f32)).astype(f32)
  return i0, i1, lam


def _linear_matrix(in_size: int, out_size: int, align_corners: bool) -> np.ndarray:
  """``[out, in]`` float32 matrix of ``linear_taps``: row ``o`` holds ``1 − λ``
  at ``i0`` and ``λ`` at ``i1`` (summed where they coincide at the border)."""
  i0, i1, lam = linear_taps(in_size, out_size, align_corners)
  mat = np.zeros((out_size, in_size), np.float32)
  rows = np.arange(out_size)
  np.add.at(mat, (rows, i0), np.float32(1.0) - lam)
  np.add.at(mat, (rows, i1), lam)
  return mat


MAX_PHASES = 8  # longest polyphase stencil; other ratios use the dense matrix


def linear_stencil(in_size: int, out_size: int, align_corners: bool):
  """``linear_taps`` as a polyphase stencil of strided slices, where it is one.

  Write the output index as ``o = f·i + r`` (phase ``r < f``) and let the input
  advance by ``s`` per ``i``, with ``in/out = s/f`` in lowest terms. When every
  phase reads its taps at a fixed offset, ``i0[o] = clip(s·i + d_r)`` and
  ``i1[o] = clip(s·i + d_r + 1)`` for all ``i`` (``clip`` to ``[0, in − 1]``:
  PyTorch's clamping at the borders is then an edge padding of one sample;
  ``i1`` is free where ``λ = 0``),
  the resize is ``f`` blends of two strided slices of the edge-padded input,
  interleaved. This holds for every ratio with ``align_corners=False`` and for
  integer ratios with ``align_corners=True`` only in special cases.

  Returns:
    ``(f, s, [(d_r, lam_r) for r < f])`` with ``lam_r`` the ``[out / f]``
    float32 weights of phase ``r`` (exactly ``linear_taps``' λ), or None
    when the taps are not such a stencil or it would need more than
    ``MAX_PHASES`` phases.
  """
  g = math.gcd(in_size, out_size)
  s, f = in_size // g, out_size // g
  if f > MAX_PHASES:
    return None
  i0, i1, lam = linear_taps(in_size, out_size, align_corners)
  n = out_size // f
  i = np.arange(n)
  phases = []
  for r in range(f):
    o = f * i + r
    d = int(i0[o[n // 2]] - s * (n // 2))
    if d < -1 or s * (n - 1) + d + 1 > in_size:
      return None
    # A second tap of weight 0 (PyTorch's clamped first sample) may be read anywhere.
    if not (np.array_equal(np.clip(s * i + d, 0, in_size - 1), i0[o])
            and np.all((np.clip(s * i + d + 1, 0, in_size - 1) == i1[o]) | (lam[o] == 0))):
      return None
    phases.append((d, lam[o]))
  return f, s, phases


def _matrix_axis(x: Array, axis: int, mat: np.ndarray) -> Array:
  """``x`` times the ``[out, in]`` matrix ``mat`` along ``axis``, at full float32 precision."""
  y = jnp.einsum("...i,oi->...o", jnp.moveaxis(x, axis, -1), jnp.asarray(mat, x.dtype),
                 precision=jax.lax.Precision.HIGHEST)
  return jnp.moveaxis(y, -1, axis)


def _stencil_axis(x: Array, axis: int, out_size: int, stencil) -> Array:
  """``linear_stencil``'s strided-slice form along ``axis``."""
  f, s, phases = stencil
  n = out_size // f
  # xp[k + 1] = x[clip(k)]: the edge pad, written as the concatenation it is (ONNX
  # converters mis-shape ``jnp.pad``'s edge mode, whose lowering concatenates empty
  # pieces along the unpadded axes).
  last = x.shape[axis] - 1
  xp = jnp.concatenate([jax.lax.slice_in_dim(x, 0, 1, axis=axis), x,
                        jax.lax.slice_in_dim(x, last, last + 1, axis=axis)], axis=axis)
  shape = [1] * x.ndim
  shape[axis] = n
  outs = []
  for d, lam in phases:
    a = jax.lax.slice_in_dim(xp, d + 1, d + 1 + s * (n - 1) + 1, stride=s, axis=axis)
    b = jax.lax.slice_in_dim(xp, d + 2, d + 2 + s * (n - 1) + 1, stride=s, axis=axis)
    w1 = jnp.asarray(lam.reshape(shape), x.dtype)
    w0 = jnp.asarray((np.float32(1.0) - lam).reshape(shape), x.dtype)
    outs.append(w0 * a + w1 * b)
  if f == 1:
    return outs[0]
  y = jnp.stack(outs, axis=axis + 1)  # [..., n, f, ...] -> [..., n·f, ...]
  return y.reshape(x.shape[:axis] + (out_size,) + x.shape[axis + 1:])


def _resize_axis(x: Array, axis: int, out_size: int, align_corners: bool) -> Array:
  """1-D linear interpolation of ``x`` along ``axis`` to ``out_size`` samples.

  Forward: strided slices of the edge-padded input where the taps form a
  stencil (``linear_stencil``: every integer up- or down-sampling factor, and
  most other ratios, without align-corners), a few elementwise blends; else
  the product with the ``[out, in]`` interpolation matrix (``_linear_matrix``)
  at full float32 precision. Each output is ``(1 − λ)·x[i0] + λ·x[i1]`` in both
  forms. Backward: the product with the transposed matrix, which XLA's CPU
  backend runs faster than the transpose of the slices (pads with interior
  padding).
  """
  if out_size == x.shape[axis]:
    return x
  return _resize_axis_vjp(x, axis, x.shape[axis], out_size, align_corners)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3, 4))
def _resize_axis_vjp(x: Array, axis: int, in_size: int, out_size: int,
                     align_corners: bool) -> Array:
  stencil = linear_stencil(in_size, out_size, align_corners)
  if stencil is None:
    return _matrix_axis(x, axis, _linear_matrix(in_size, out_size, align_corners))
  return _stencil_axis(x, axis, out_size, stencil)


def _resize_axis_fwd(x, axis, in_size, out_size, align_corners):
  return _resize_axis_vjp(x, axis, in_size, out_size, align_corners), None


def _resize_axis_bwd(axis, in_size, out_size, align_corners, _, g):
  return (_matrix_axis(g, axis, _linear_matrix(in_size, out_size, align_corners).T),)


_resize_axis_vjp.defvjp(_resize_axis_fwd, _resize_axis_bwd)


def resize_bilinear(x: Array, size: Tuple[int, int], align_corners: bool = False) -> Array:
  """``F.interpolate(mode="bilinear", antialias=False)`` by output size, NHWC.

  Separable linear interpolation with PyTorch's source-index rule:
  ``src = (dst + 0.5) * in / out - 0.5`` (clamped at 0) for
  ``align_corners=False``, ``src = dst * (in - 1) / (out - 1)`` for ``True``.
  No antialiasing when downsampling (unlike ``jax.image.resize``'s default), so
  a ×0.5 resize with ``align_corners=False`` is the mean of each 2×2 block.

  The width is interpolated first, then the height, each output being
  ``(1 − λ)·a + λ·b``: PyTorch's CPU kernel sums in that order
  (``h0·(w0·x00 + w1·x01) + h1·(w0·x10 + w1·x11)``). Each axis is a
  polyphase stencil of strided slices where its ratio allows
  (``_resize_axis``), else a small dense matrix product.

  Args:
    x: ``[B, H, W, C]``.
    size: ``(out_h, out_w)``.
    align_corners: PyTorch's flag.

  Returns:
    ``[B, out_h, out_w, C]``.
  """
  out_h, out_w = int(size[0]), int(size[1])
  x = _resize_axis(x, 2, out_w, align_corners)
  return _resize_axis(x, 1, out_h, align_corners)


def _resize_bilinear_gather(x: Array, size: Tuple[int, int], align_corners: bool = False) -> Array:
  """``resize_bilinear`` by gathers (the two taps per output), for the tests."""
  out_h, out_w = int(size[0]), int(size[1])
  _, in_h, in_w, _ = x.shape
  if (out_h, out_w) == (in_h, in_w):
    return x
  y0, y1, ly = linear_taps(in_h, out_h, align_corners)
  x0, x1, lx = linear_taps(in_w, out_w, align_corners)
  ly = jnp.asarray(ly, x.dtype)[None, :, None, None]
  lx = jnp.asarray(lx, x.dtype)[None, None, :, None]
  rows = jnp.take(x, y0, axis=1) * (1 - ly) + jnp.take(x, y1, axis=1) * ly
  return jnp.take(rows, x0, axis=2) * (1 - lx) + jnp.take(rows, x1, axis=2) * lx


def average_pool(x: Array, factor: int) -> Array:
  """``[B, H, W, C] -> [B, H/f, W/f, C]``: the mean of each ``f × f`` block
  (``F.avg_pool2d(x, f)``; H and W must be multiples of ``f``)."""
  if factor == 1:
    return x
  b, h, w, c = x.shape
  if h % factor or w % factor:
    raise ValueError(f"average_pool: {h}x{w} is not a multiple of the factor {factor}")
  return jnp.mean(x.reshape(b, h // factor, factor, w // factor, factor, c), axis=(2, 4))


def upsample_nearest(x: Array, factor: int = 2) -> Array:
  """Nearest upsampling by an integer factor (``F.interpolate(scale_factor=s)``).

  For integer factors PyTorch's ``floor(dst / s)`` rule is exactly a repeat.
  """
  return jnp.repeat(jnp.repeat(x, factor, axis=1), factor, axis=2)


def _reflect_pad_axis(x: Array, pad: int, n: int, block: int) -> Array:
  """Reflection pad of ``pad`` blocks at each end of ``x``'s ``[M, n·block]`` flat rows."""
  if pad == 1 and n >= 2:
    # jnp.pad's slices and concatenations, in its order, without the flip of one block.
    x = jnp.concatenate([x[:, block:2 * block], x], axis=1)
    return jnp.concatenate([x, x[:, -2 * block:-block]], axis=1)
  x = jnp.pad(x.reshape(-1, n, block), ((0, 0), (pad, pad), (0, 0)), mode="reflect")
  return x.reshape(x.shape[0], -1)


def reflect_pad(x: Array, ph: int, pw: int) -> Array:
  """``nn.ReflectionPad2d((pw, pw, ph, ph))`` of ``[..., H, W, C]`` (numpy ``reflect``).

  The edge pixel is not repeated: row ``-1`` is row ``1``. The result is
  ``[..., H + 2·ph, W + 2·pw, C]``.

  It is ``jnp.pad(mode="reflect")``, one axis at a time, on flat views:

  * first H, on the ``[-1, H·W·C]`` view, in blocks of ``W·C``;
  * then W, on the ``[-1, W·C]`` view, in blocks of ``C``.

  These are the same slices and concatenations, in the same order, as
  ``jnp.pad`` over the NHWC array (a pad of one block needs no flip), so the
  values and the gradient are the same bit for bit. But XLA CPU compiles
  these rank-2 concatenations (rank 3 under ``vmap``) faster than those of the
  rank-4 or rank-5 array, and runs them as fast (docs/performance.md).
  """
  *lead, h, w, c = x.shape
  x = x.reshape(-1, h * w * c)
  if ph:
    x = _reflect_pad_axis(x, ph, h, w * c)
    h += 2 * ph
  if pw:
    x = _reflect_pad_axis(x.reshape(-1, w * c), pw, w, c)
    w += 2 * pw
  return x.reshape(*lead, h, w, c)


def resize_nearest(x: Array, size: Tuple[int, int]) -> Array:
  """PyTorch's legacy ``mode="nearest"`` resize: ``src = floor(dst * in / out)``.

  Differs from ``jax.image.resize(method="nearest")`` (half-pixel centres) when
  downsampling by a non-integer factor, e.g. Make3D's 21×305 ground-truth grid.
  """
  out_h, out_w = int(size[0]), int(size[1])
  _, in_h, in_w, _ = x.shape
  iy = jnp.minimum(jnp.floor(jnp.arange(out_h) * (in_h / out_h)).astype(jnp.int32), in_h - 1)
  ix = jnp.minimum(jnp.floor(jnp.arange(out_w) * (in_w / out_w)).astype(jnp.int32), in_w - 1)
  return jnp.take(jnp.take(x, iy, axis=1), ix, axis=2)


def rotate(img: Array, angle_deg: Array) -> Array:
  """``torchvision.transforms.functional.rotate`` on tensors (bilinear, zero fill).

  Rotates each image counter-clockwise (as seen on screen) by ``angle_deg`` about
  its centre without expanding the canvas. For output pixel ``(i, j)`` with
  ``x = j + 0.5 - W/2`` and ``y = i + 0.5 - H/2`` the input is sampled at
  ``(x cos a - y sin a + W/2 - 0.5, x sin a + y cos a + H/2 - 0.5)``, with taps
  outside the image reading 0.

  Args:
    img: ``[B, H, W, C]``.
    angle_deg: ``[B]`` angles in degrees.

  Returns:
    ``[B, H, W, C]``.
  """
  _, hh, ww, _ = img.shape
  a = jnp.deg2rad(jnp.asarray(angle_deg, jnp.float32)).reshape(-1, 1, 1)
  grid = pixel_grid(hh, ww)
  x = grid[None, ..., 0] + 0.5 - ww / 2
  y = grid[None, ..., 1] + 0.5 - hh / 2
  c, s = jnp.cos(a), jnp.sin(a)
  sx = x * c - y * s + ww / 2 - 0.5
  sy = x * s + y * c + hh / 2 - 0.5
  return bilinear_sample(img, jnp.stack([sx, sy], axis=-1), "zeros")


def check_size(size: Sequence[int], multiple: int = 32, what: str = "image size") -> None:
  """Raises ValueError unless both sides of ``size`` are multiples of ``multiple``."""
  h, w = int(size[0]), int(size[1])
  if h % multiple or w % multiple or h <= 0 or w <= 0:
    raise ValueError(f"{what} (height, width) = ({h}, {w}) must be positive multiples of "
                     f"{multiple}; choose e.g. ({max(multiple, h // multiple * multiple)}, "
                     f"{max(multiple, w // multiple * multiple)}).")
