"""The host half of Mono-ViFI's affine augmentation: parameters, the rectification Rc, masks.

The augmented view of a frame is "resize ×ratio, rotate by +angle, crop H×W at
(w0, h0)" (``data.samples`` renders it with PIL). This module draws its
parameters and computes, in numpy, everything else a batch carries for it; the
device half (warps of network outputs, rectified poses, the SADC loss) is
``mono_vifi_jax.affine``. Conventions are the official code's
(docs/conventions.md §12):

* Images are NHWC ``[B, H, W, C]``; masks are ``[B, H, W, 1]``.
* Pixel ``(row i, column j)`` has its centre at ``(x, y) = (j, i)``; ``(x, y)``
  order everywhere, y pointing down.
* Angles are in **degrees** at every API, positive = counter-clockwise on screen
  (PIL's and torchvision's ``rotate`` agree on this), rotating about the image
  centre without expanding the canvas.
* ``ratio`` >= 1 is the zoom factor. A zoomed view sees the scene ``ratio`` times
  closer in the network's eyes, so its depth is ``depth / ratio``.
* ``box = (x0, y0, w, h)`` (ints) is the region of the (rotated) H×W frame that
  the augmented view shows: ``x0 = round(w0 / ratio)``, ``w = round(W / ratio)``
  etc., with Python's round-half-to-even.

Arithmetic is float64 where the reference uses Python floats and float32 where
it stores tensors. Functions: ``affine_params_from_uniforms``,
``sample_affine_params``, ``rectification_matrix``, ``valid_mask_rec``,
``valid_mask_cons``, ``host_affine_entries`` (all of them for one batch). Nothing
here imports JAX (``sample_affine_params`` given a JAX key excepted).
"""

import math
from typing import Any, Dict, Optional, Sequence

import numpy as np

from mono_vifi_jax import box_resize, intrinsics

RATIO_RANGE = (1.2, 2.0)
MAX_ANGLE_DEG = 5.0


# ----------------------------------------------------------------------------
# Parameters
# ----------------------------------------------------------------------------

def affine_params_from_uniforms(u: np.ndarray, height: int, width: int,
                                ratio_range: Sequence[float] = RATIO_RANGE,
                                max_angle: float = MAX_ANGLE_DEG) -> Dict[str, np.ndarray]:
  """Affine parameters from four U[0, 1) draws per sample (host, numpy).

  The arithmetic is the reference's, in float64 like its Python floats:
  ``ratio = lo + (hi − lo)·u0``; ``hr = int(H·ratio)``, ``wr = int(W·ratio)``;
  ``w0 = int((wr − W)·u1)``; ``h0 = int((hr − H)·u2)``;
  ``angle = −max_angle + 2·max_angle·u3``. The reference draws them in this
  order with Python's ``random``, so feeding ``random.Random(seed).random()``
  values here replays its stream exactly.

  Args:
    u: ``[B, 4]`` uniforms in [0, 1): columns (ratio, w0, h0, angle).
    height, width: network input size H, W.
    ratio_range: ``(lo, hi)`` of the zoom factor.
    max_angle: the angle is uniform in ``[-max_angle, max_angle)`` degrees.

  Returns:
    dict of numpy arrays, all ``[B]`` unless stated: ``ratio`` (float64),
    ``hr``, ``wr`` (int64, size of the zoomed frame), ``w0``, ``h0`` (int64,
    crop offset in the zoomed frame), ``angle`` (float64, degrees), ``box``
    ``[B, 4]`` int64 ``(x0, y0, w, h)`` in the H×W frame. The reference stores
    ``ratio`` and ``angle`` as float32 tensors; the device functions take those
    float32 copies, the host ones (Rc, masks) the float64 values.
  """
  u = np.asarray(u, np.float64)
  if u.ndim != 2 or u.shape[1] != 4:
    raise ValueError(f"u must be [B, 4], got {u.shape}")
  lo, hi = float(ratio_range[0]), float(ratio_range[1])
  ratio = lo + (hi - lo) * u[:, 0]
  hr = np.floor(height * ratio).astype(np.int64)  # int() of a positive float.
  wr = np.floor(width * ratio).astype(np.int64)
  w0 = np.floor((wr - width) * u[:, 1]).astype(np.int64)
  h0 = np.floor((hr - height) * u[:, 2]).astype(np.int64)
  angle = -float(max_angle) + (2.0 * float(max_angle)) * u[:, 3]
  # np.rint rounds half to even, like Python 3's round().
  box = np.stack([np.rint(w0 / ratio), np.rint(h0 / ratio),
                  np.rint(width / ratio), np.rint(height / ratio)], axis=1).astype(np.int64)
  return {"ratio": ratio, "hr": hr, "wr": wr, "w0": w0, "h0": h0, "angle": angle, "box": box}


def sample_affine_params(rng: Any, batch: int, height: int,
                         width: int, ratio_range: Sequence[float] = RATIO_RANGE,
                         max_angle: float = MAX_ANGLE_DEG) -> Dict[str, np.ndarray]:
  """Draws affine parameters for a batch (host, numpy).

  Args:
    rng: a ``np.random.Generator`` (float64 uniforms) or a JAX PRNG key
      (float32 uniforms from ``jax.random.uniform``, brought to the host).
      Either way the result is a deterministic function of the seed.
    batch: B.
    height, width: network input size H, W.
    ratio_range, max_angle: as in ``affine_params_from_uniforms``.

  Returns:
    the dict of ``affine_params_from_uniforms``.
  """
  if isinstance(rng, np.random.Generator):
    u = rng.random((batch, 4))
  else:
    # A JAX key: its caller has JAX loaded already; the data pipeline never gets here.
    import jax  # pylint: disable=import-outside-toplevel
    u = np.asarray(jax.device_get(jax.random.uniform(rng, (batch, 4), np.float32)), np.float64)
  return affine_params_from_uniforms(u, height, width, ratio_range, max_angle)


# ----------------------------------------------------------------------------
# Geometry
# ----------------------------------------------------------------------------

def rectification_matrix(K3: np.ndarray, ratio: np.ndarray, angle_deg: np.ndarray,
                         w0: np.ndarray, h0: np.ndarray, wr: np.ndarray, hr: np.ndarray,
                         inv_K: Optional[np.ndarray] = None) -> np.ndarray:
  """The rectification Rc that maps camera points into the augmented camera (host).

  With a = angle in radians, R = [[cos a, sin a, 0], [−sin a, cos a, 0],
  [0, 0, 1]], fs = 1/ratio and
  τ = R·(−fs·wr/2, −fs·hr/2, fs − 1)ᵀ + ((wr/2 − w0)·fs, (hr/2 − h0)·fs, 0)ᵀ:
  ``Rc = K⁻¹·R·K + [0 | 0 | K⁻¹·τ]`` (K⁻¹τ added to the third column).

  For X = Z·K⁻¹·(u, v, 1)ᵀ, ``K·Rc·X / (Rc·X)_z`` is the pixel
  ``R₂·(ratio·p − (wr/2, hr/2)) + (wr/2, hr/2) − (w0, h0)`` with
  R₂ = [[cos a, sin a], [−sin a, cos a]] (PIL's rotate(+angle) in y-down pixel
  coordinates, ignoring PIL's half-pixel offsets and the int() of hr, wr, as the
  reference does), and ``(Rc·X)_z = Z / ratio``.

  R, τ and the products are float32 as in the reference (trigonometry and the
  vectors in float64, then rounded), and every matrix product sums its terms
  in order, each rounded to float32 without fused multiply-adds
  (``_matmul32``), as PyTorch's CPU kernel does for these 3×3 products; a BLAS
  product (FMA) differs from it by 1 ulp in most matrices
  (``experiments/parity_data.py``).

  Args:
    K3: ``[B, 3, 3]`` (or ``[3, 3]``) pixel intrinsics at H×W.
    ratio, angle_deg: ``[B]`` float64 zoom factor and angle in degrees.
    w0, h0, wr, hr: ``[B]`` ints from ``sample_affine_params``.
    inv_K: optional ``[B, 3, 3]``/``[B, 4, 4]`` inverse intrinsics. By default
      the reference's: ``np.linalg.pinv`` in float32 of the 4×4 intrinsics
      ``[[K3, 0], [0, 1]]``, top-left 3×3 block.

  Returns:
    ``[B, 3, 3]`` float32 Rc.
  """
  ratio = np.asarray(ratio, np.float64).reshape(-1)
  b = ratio.shape[0]
  K3 = np.broadcast_to(np.asarray(K3, np.float32)[..., :3, :3], (b, 3, 3))
  if inv_K is None:
    inv_K = intrinsics.inverse_4x4(K3)
  inv_K3 = np.broadcast_to(np.asarray(inv_K, np.float32)[..., :3, :3], (b, 3, 3))
  a = np.pi / 180 * np.asarray(angle_deg, np.float64).reshape(-1)
  zero, one = np.zeros_like(a), np.ones_like(a)
  rot = np.stack([np.stack([np.cos(-a), np.sin(a), zero], -1),
                  np.stack([np.sin(-a), np.cos(-a), zero], -1),
                  np.stack([zero, zero, one], -1)], -2).astype(np.float32)
  fs = 1.0 / ratio
  wr = np.asarray(wr, np.float64).reshape(-1)
  hr = np.asarray(hr, np.float64).reshape(-1)
  w0 = np.asarray(w0, np.float64).reshape(-1)
  h0 = np.asarray(h0, np.float64).reshape(-1)
  v = np.stack([-fs * wr / 2, -fs * hr / 2, fs - 1], -1).astype(np.float32)
  off = np.stack([(wr / 2 - w0) * fs, (hr / 2 - h0) * fs, zero], -1).astype(np.float32)
  tau = _matmul32(rot, v[..., None])[..., 0] + off
  rc = _matmul32(_matmul32(inv_K3, rot), K3)
  rc[:, :, 2] += _matmul32(inv_K3, tau[..., None])[..., 0]
  return rc.astype(np.float32)


def _matmul32(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """float32 ``a @ b`` (``[..., m, k] @ [..., k, n]``), summed in k order without FMA.

  Each product ``a_ik·b_kj`` is rounded to float32, then added to the running
  sum (rounded again): PyTorch's CPU result for small matrices, bit for bit.
  """
  a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
  acc = a[..., :, 0:1] * b[..., 0:1, :]
  for k in range(1, a.shape[-1]):
    acc = acc + a[..., :, k:k + 1] * b[..., k:k + 1, :]
  return acc


# ----------------------------------------------------------------------------
# torchvision's tensor rotate, in numpy
# ----------------------------------------------------------------------------

def _fma32(a, b, c):
  """float32 ``a·b + c`` with a single rounding, like a fused multiply-add."""
  return (np.asarray(a, np.float64) * np.asarray(b, np.float64) + c).astype(np.float32)


def _tv_rotate_np(img: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
  """torchvision tensor ``rotate`` (bilinear, zero fill) in numpy float32 (host).

  Mirrors torchvision's arithmetic: the inverse matrix from float64 trigonometry
  rounded to float32, a half-integer base grid, ``θᵀ / (W/2, H/2)``, then
  ``grid_sample(align_corners=False, padding_mode="zeros")``. Same geometry as
  ``warp.rotate``, kept in numpy so the data pipeline needs no device.

  Args:
    img: ``[B, H, W, C]``.
    angle_deg: ``[B]`` degrees, counter-clockwise.

  Returns:
    ``[B, H, W, C]`` float32.
  """
  img = np.asarray(img, np.float32)
  b, hh, ww, _ = img.shape
  f32 = np.float32
  rot = np.radians(-np.asarray(angle_deg, np.float64).reshape(-1))
  # torchvision's inverse matrix θ = [[cos r, sin r, 0], [−sin r, cos r, 0]],
  # r = radians(−angle); the grid is base·θᵀ/(W/2, H/2).
  c = np.cos(rot).astype(f32)[:, None, None]
  s = np.sin(rot).astype(f32)[:, None, None]
  half_w, half_h = f32(0.5 * ww), f32(0.5 * hh)
  xb = (np.arange(ww, dtype=f32) - f32(ww * 0.5) + f32(0.5))[None, None, :]
  yb = (np.arange(hh, dtype=f32) - f32(hh * 0.5) + f32(0.5))[None, :, None]
  gx = xb * (c / half_w) + yb * (s / half_w)
  gy = xb * (-s / half_h) + yb * (c / half_h)
  # grid_sample(align_corners=False, zeros) as PyTorch's vectorised CPU kernel
  # evaluates it on an FMA-capable x86 CPU, fused multiply-adds included
  # (emulated in float64, where a float32 product is exact): bit-exact there.
  ix = _fma32(gx + f32(1), f32(ww / 2), f32(-0.5))
  iy = _fma32(gy + f32(1), f32(hh / 2), f32(-0.5))
  ix0, iy0 = np.floor(ix), np.floor(iy)
  fx, fy = ix - ix0, iy - iy0
  wx = (f32(1) - fx, fx)
  wy = (f32(1) - fy, fy)
  bidx = np.arange(b)[:, None, None]
  out = None
  for dy in (0, 1):  # Corners in the kernel's order: nw, ne, sw, se.
    for dx in (0, 1):
      xi, yi = ix0 + dx, iy0 + dy
      ok = (xi >= 0) & (xi <= ww - 1) & (yi >= 0) & (yi <= hh - 1)
      xc = np.clip(xi, 0, ww - 1).astype(np.int64)
      yc = np.clip(yi, 0, hh - 1).astype(np.int64)
      tap = np.where(ok[..., None], img[bidx, yc, xc], f32(0))
      weight = (wy[dy] * wx[dx])[..., None]
      out = tap * weight if out is None else _fma32(tap, weight, out)
  return out


# ----------------------------------------------------------------------------
# Validity masks
# ----------------------------------------------------------------------------

def _pil_rotate_coefficients_scalar(angle: float, wr: int, hr: int):
  """PIL ``Image.rotate``'s affine coefficients for one image (Python floats)."""
  phi = -math.radians(angle % 360.0)
  a0, a1 = round(math.cos(phi), 15), round(math.sin(phi), 15)
  a3, a4 = round(-math.sin(phi), 15), round(math.cos(phi), 15)
  cx, cy = wr / 2, hr / 2
  a2 = a0 * -cx + a1 * -cy + 0.0 + cx
  a5 = a3 * -cx + a4 * -cy + 0.0 + cy
  return a0, a1, a2, a3, a4, a5


# Elementwise over the batch: Python's round(·, 15) and math.cos are what PIL
# uses, and np.round/np.cos can differ from them in the last bit. This is O(B)
# scalar work; all per-pixel work below is vectorised.
_pil_rotate_coefficients = np.frompyfunc(_pil_rotate_coefficients_scalar, 3, 6)


def valid_mask_rec(angle_deg: np.ndarray, w0: np.ndarray, h0: np.ndarray, wr: np.ndarray,
                   hr: np.ndarray, height: int, width: int) -> np.ndarray:
  """``valid_mask_rec``: where the zoomed-rotated-cropped view has image content (host).

  The reference rotates a white ``wr×hr`` PIL 'L' image by +angle with bilinear
  resampling, crops ``(w0, h0, w0 + W, h0 + H)``, divides by 255 and sets every
  value > 0 to 1. PIL's bilinear filter returns the (black) fill exactly when
  the source point ``(xs, ys)`` (edge-of-pixel coordinates) leaves
  ``[0, wr) × [0, hr)``, and clamps taps at the border otherwise, so a white
  image stays 255 wherever the point is inside. This evaluates that rule
  directly, vectorised over the batch, in PIL's float64 arithmetic.

  Args:
    angle_deg: ``[B]`` float64 degrees (the host value, not the float32 copy).
    w0, h0, wr, hr: ``[B]`` ints from ``sample_affine_params``.
    height, width: H, W.

  Returns:
    ``[B, H, W, 1]`` float32 in {0, 1}.
  """
  coeffs = _pil_rotate_coefficients(np.asarray(angle_deg, np.float64).reshape(-1),
                                    np.asarray(wr, np.int64).reshape(-1),
                                    np.asarray(hr, np.int64).reshape(-1))
  # Output pixel (x, y) of the wr×hr rotation reads the input at
  # (a0·(x+½) + a1·(y+½) + a2, a3·(x+½) + a4·(y+½) + a5), edge-of-pixel units.
  a0, a1, a2, a3, a4, a5 = (c.astype(np.float64)[:, None, None] for c in coeffs)
  w0 = np.asarray(w0, np.int64)[:, None, None]
  h0 = np.asarray(h0, np.int64)[:, None, None]
  wr = np.asarray(wr, np.float64)[:, None, None]
  hr = np.asarray(hr, np.float64)[:, None, None]
  x = (np.arange(width)[None, None, :] + w0) + 0.5
  y = (np.arange(height)[None, :, None] + h0) + 0.5
  xs = a0 * x + a1 * y + a2
  ys = a3 * x + a4 * y + a5
  inside = (xs >= 0.0) & (xs < wr) & (ys >= 0.0) & (ys < hr)
  return inside[..., None].astype(np.float32)


def valid_mask_cons(mask_rec: np.ndarray, angle_deg: np.ndarray, box: np.ndarray) -> np.ndarray:
  """``valid_mask_cons``: where the restored depth of the view is valid (host).

  mask_rec resized bilinearly (align_corners=False) to (h, w), pasted into
  zeros at (y0, x0), rotated by −angle with torchvision's tensor rotate
  (bilinear, zero fill), then every value > 0 set to 1 (so pixels that the
  rotation blends with zeros still count; docs/conventions.md §7).

  Args:
    mask_rec: ``[B, H, W, 1]`` from ``valid_mask_rec``.
    angle_deg: ``[B]`` float64 degrees (the reference uses the host value).
    box: ``[B, 4]`` ints ``(x0, y0, w, h)``.

  Returns:
    ``[B, H, W, 1]`` float32 in {0, 1}.
  """
  pasted = box_resize.resize_paste(np, np.asarray(mask_rec, np.float32), np.asarray(box))
  rotated = _tv_rotate_np(pasted, -np.asarray(angle_deg, np.float64))
  return (rotated > 0).astype(np.float32)


def host_affine_entries(params: Dict[str, np.ndarray], K3: np.ndarray, height: int,
                        width: int) -> Dict[str, np.ndarray]:
  """Everything the affine branch needs in a batch, from sampled params (host).

  Args:
    params: the dict of ``sample_affine_params``.
    K3: ``[B, 3, 3]`` or ``[3, 3]`` pixel intrinsics at H×W.
    height, width: H, W.

  Returns:
    dict with ``Rc`` [B, 3, 3] float32, ``ratio`` [B] float32, ``angle`` [B]
    float32 (degrees), ``box`` [B, 4] int32, ``valid_mask_rec`` and
    ``valid_mask_cons`` [B, H, W, 1] float32 — the float32 ratio/angle being
    what the reference's training step reads.
  """
  p = params
  rc = rectification_matrix(K3, p["ratio"], p["angle"], p["w0"], p["h0"], p["wr"], p["hr"])
  mask_rec = valid_mask_rec(p["angle"], p["w0"], p["h0"], p["wr"], p["hr"], height, width)
  return {
      "Rc": rc,
      "ratio": p["ratio"].astype(np.float32),
      "angle": p["angle"].astype(np.float32),
      "box": p["box"].astype(np.int32),
      "valid_mask_rec": mask_rec,
      "valid_mask_cons": valid_mask_cons(mask_rec, p["angle"], p["box"]),
  }
