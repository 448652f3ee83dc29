"""Per-sample box crops and pastes with F.interpolate's arithmetic, for numpy or jax.numpy.

The affine augmentation (``data.affine_params`` on the host, ``affine`` on the
device) crops a per-sample box of an H×W image and resizes it back to H×W, or
resizes an image to a box and pastes it into zeros. The reference loops over
the batch with variable-size crops; here each "crop then resize" (or "resize
then paste") is one fixed-size gather whose source index follows
``F.interpolate(mode="bilinear", align_corners=False)``'s rule (no antialiasing)
on the per-sample crop size, which gives the same numbers without any
variable-size intermediate.

Every function takes the array module ``xp`` (``numpy`` or ``jax.numpy``) as its
first argument and imports neither JAX nor anything of the package, so host
code may use it without a device. Images are NHWC ``[B, H, W, C]``; ``box =
(x0, y0, w, h)`` (ints) is a region of the H×W frame, pixel ``(row i, column
j)`` having its centre at ``(x, y) = (j, i)``. With ``xp = jax.numpy`` the
functions are pure and jit/vmap-friendly, every shape static, so boxes may be
traced values.
"""

import numpy as np


def _size_ratio(xp, size, fixed: int, size_is_input: bool):
  """float32 ``size / fixed`` (or ``fixed / size``), correctly rounded.

  ``size`` is a per-sample ``[B, 1]`` int array in ``[1, fixed]``. PyTorch
  divides in float32; XLA's CPU float32 division is not always correctly
  rounded, so the device path reads the quotient from a table built on the host
  with numpy's IEEE division.
  """
  n = np.arange(fixed + 1, dtype=np.float32)
  with np.errstate(divide="ignore"):
    table = n / np.float32(fixed) if size_is_input else np.float32(fixed) / n
  idx = xp.clip(xp.asarray(size).astype(xp.int32), 0, fixed)
  return xp.asarray(table)[idx]


def _interp_taps(xp, dst, scale, in_size):
  """F.interpolate(bilinear, align_corners=False) taps along one axis.

  ``src = max(scale·(dst + 0.5) − 0.5, 0)`` in float32 with ``scale`` the
  float32 quotient in/out, ``i0 = min(floor(src), in − 1)``,
  ``i1 = min(i0 + 1, in − 1)``, ``λ = clip(src − i0, 0, 1)``. All arguments
  broadcast (per-sample sizes allowed).

  Returns:
    ``(i0, i1, λ)``, int32, int32, float32.
  """
  f32 = xp.float32
  src = scale * (xp.asarray(dst).astype(f32) + f32(0.5)) - f32(0.5)
  src = xp.maximum(src, f32(0.0))
  in_last = xp.asarray(in_size).astype(xp.int32) - 1
  i0 = xp.minimum(xp.floor(src).astype(xp.int32), in_last)
  i1 = xp.minimum(i0 + 1, in_last)
  lam = xp.clip(src - i0.astype(f32), f32(0.0), f32(1.0))
  return i0, i1, lam


def _separable_bilinear(xp, img, r0, r1, ly, c0, c1, lx):
  """Bilinear gather with per-sample row/column tap tables.

  Args:
    img: ``[B, H, W, C]``.
    r0, r1, ly: ``[B, h]`` source rows and the weight of ``r1``.
    c0, c1, lx: ``[B, w]`` source columns and the weight of ``c1``.

  Returns:
    ``[B, h, w, C]``, combined in PyTorch's CPU order
    ``((1−λx)·a + λx·b)·(1−λy) + ((1−λx)·c + λx·d)·λy``.
  """
  def rows(r):
    return xp.take_along_axis(img, r[:, :, None, None], axis=1)

  def cols(x, c):
    return xp.take_along_axis(x, c[:, None, :, None], axis=2)

  one = xp.float32(1.0)
  lx = lx[:, None, :, None].astype(img.dtype)
  ly = ly[:, :, None, None].astype(img.dtype)
  top, bot = rows(r0), rows(r1)
  top = cols(top, c0) * (one - lx) + cols(top, c1) * lx
  bot = cols(bot, c0) * (one - lx) + cols(bot, c1) * lx
  return top * (one - ly) + bot * ly


def _box_columns(box):
  return box[:, 0:1], box[:, 1:2], box[:, 2:3], box[:, 3:4]


def crop_resize(xp, img, box):
  """``F.interpolate(img[:, y0:y0+h, x0:x0+w], (H, W))`` per sample, as one gather.

  Args:
    xp: ``numpy`` or ``jax.numpy``.
    img: ``[B, H, W, C]``.
    box: ``[B, 4]`` int ``(x0, y0, w, h)``, inside the image.

  Returns:
    ``[B, H, W, C]``, dtype of ``img``.
  """
  _, hh, ww, _ = img.shape
  x0, y0, w, h = _box_columns(xp.asarray(box).astype(xp.int32))
  r0, r1, ly = _interp_taps(xp, xp.arange(hh, dtype=xp.int32)[None, :],
                            _size_ratio(xp, h, hh, size_is_input=True), h)
  c0, c1, lx = _interp_taps(xp, xp.arange(ww, dtype=xp.int32)[None, :],
                            _size_ratio(xp, w, ww, size_is_input=True), w)
  # Clamp into the image too, for safety: the reference's boxes always fit.
  r0, r1 = xp.clip(r0 + y0, 0, hh - 1), xp.clip(r1 + y0, 0, hh - 1)
  c0, c1 = xp.clip(c0 + x0, 0, ww - 1), xp.clip(c1 + x0, 0, ww - 1)
  return _separable_bilinear(xp, img, r0, r1, ly, c0, c1, lx)


def resize_paste(xp, img, box):
  """Per sample: resize ``img`` to (h, w) and paste it into zeros at (y0, x0).

  Equivalent to ``out = zeros; out[y0:y0+h, x0:x0+w] = F.interpolate(img, (h, w))``
  on a fixed ``[B, H, W, C]`` canvas: pixel (i, j) inside the box reads the
  resized image at (i − y0, j − x0), everything else is 0.

  Args:
    xp: ``numpy`` or ``jax.numpy``.
    img: ``[B, H, W, C]``.
    box: ``[B, 4]`` int ``(x0, y0, w, h)``, inside the image.

  Returns:
    ``[B, H, W, C]``, dtype of ``img``, zero outside the box.
  """
  _, hh, ww, _ = img.shape
  x0, y0, w, h = _box_columns(xp.asarray(box).astype(xp.int32))
  ii = xp.arange(hh, dtype=xp.int32)[None, :] - y0  # [B, H] row inside the box.
  jj = xp.arange(ww, dtype=xp.int32)[None, :] - x0
  in_rows = (ii >= 0) & (ii < h)
  in_cols = (jj >= 0) & (jj < w)
  r0, r1, ly = _interp_taps(xp, xp.clip(ii, 0, h - 1), _size_ratio(xp, h, hh, size_is_input=False),
                            hh)
  c0, c1, lx = _interp_taps(xp, xp.clip(jj, 0, w - 1), _size_ratio(xp, w, ww, size_is_input=False),
                            ww)
  out = _separable_bilinear(xp, img, r0, r1, ly, c0, c1, lx)
  inside = in_rows[:, :, None, None] & in_cols[:, None, :, None]
  return xp.where(inside, out, xp.zeros((), out.dtype))
