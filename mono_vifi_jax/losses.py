"""Self-supervised depth losses: photometric (SSIM + L1), auto-masked minimum
reprojection, edge-aware smoothness and the scale-invariant log depth loss.

All images are NHWC ``[B, H, W, C]`` with values in [0, 1]; disparities and depths
are ``[B, H, W, 1]``. Scalars are float32 for float32 inputs. The formulas, their
epsilons and their reduction orders follow the official Mono-ViFI ``train.py`` and
``layers.py`` (monodepth2 lineage), so values agree with PyTorch to float32
rounding.
"""

from typing import Optional, Sequence

import jax
import jax.numpy as jnp
from jax import lax

from mono_vifi_jax import geometry, warp

Array = jax.Array

SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2
SSIM_WEIGHT = 0.85  # photometric error = 0.85 * SSIM term + 0.15 * L1
TIE_BREAK_SCALE = 1e-5  # std of the noise added to the identity (auto-mask) errors
MEAN_DISP_EPS = 1e-7
LOG_EPS = 1e-7
COUNT_EPS = 1e-8
SMOOTHNESS_WEIGHT = 1e-3
GROUND_BAND = 0.25  # bottom share of the rows whose median point height estimates the camera's
GROUND_MARGIN_DEG = 2.0  # the bound holds on rays at least this far below the horizon


def _float(x) -> Array:
  x = jnp.asarray(x)
  return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


def _drop_channel(x: Array) -> Array:
  """``[B, H, W, 1] -> [B, H, W]``; ``[B, H, W]`` passes through."""
  return x[..., 0] if x.ndim == 4 else x


def _avg_pool3x3(x: Array) -> Array:
  """3x3, stride 1, VALID mean over (H, W) of ``[..., H + 2, W + 2, C]``.

  PyTorch's ``AvgPool2d(3, 1)``: the nine taps summed by ``reduce_window``,
  then divided by 9. (Summing nine shifted slices instead gives the same
  values but a backward pass of nine pads that XLA's CPU fusions recompute,
  5× slower.)
  """
  window = (1,) * (x.ndim - 3) + (3, 3, 1)
  return lax.reduce_window(x, 0.0, lax.add, window, (1,) * x.ndim, "VALID") / 9.0


def ssim(x: Array, y: Array) -> Array:
  """Per-pixel, per-channel SSIM *dissimilarity* ``clip((1 - SSIM) / 2, 0, 1)``.

  Statistics are 3x3 means over reflection-padded images (monodepth2's SSIM),
  with ``C1 = 0.01^2`` and ``C2 = 0.03^2``; 0 means identical neighbourhoods.
  Agrees with PyTorch to ~3e-6 on textured images. In flat regions the float32
  variance ``E[x^2] - E[x]^2`` cancels and differences up to ~1e-5 appear, mainly
  because XLA compiles the pool's ``/ 9`` as ``* (1 / 9)`` (1 ulp).

  Args:
    x: ``[B, H, W, C]`` image (H, W >= 2 for the reflection padding).
    y: ``[B, H, W, C]`` image.

  Returns:
    ``[B, H, W, C]`` in [0, 1].
  """
  x = warp.reflect_pad(_float(x), 1, 1)  # ReflectionPad2d(1)
  y = warp.reflect_pad(_float(y), 1, 1)
  mu_x = _avg_pool3x3(x)
  mu_y = _avg_pool3x3(y)
  sigma_x = _avg_pool3x3(x ** 2) - mu_x ** 2
  sigma_y = _avg_pool3x3(y ** 2) - mu_y ** 2
  sigma_xy = _avg_pool3x3(x * y) - mu_x * mu_y
  num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
  den = (mu_x ** 2 + mu_y ** 2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
  return jnp.clip((1 - num / den) / 2, 0, 1)


def photometric_error(pred: Array, target: Array) -> Array:
  """``0.85 * mean_c SSIM(pred, target) + 0.15 * mean_c |target - pred|``.

  The official ``compute_reprojection_loss``.

  Args:
    pred: ``[B, H, W, C]`` synthesised (or source) image.
    target: ``[B, H, W, C]`` target image.

  Returns:
    ``[B, H, W, 1]`` per-pixel error.
  """
  pred = _float(pred)
  target = _float(target)
  l1 = jnp.mean(jnp.abs(target - pred), axis=-1, keepdims=True)
  ssim_term = jnp.mean(ssim(pred, target), axis=-1, keepdims=True)
  return SSIM_WEIGHT * ssim_term + (1 - SSIM_WEIGHT) * l1


def _tie_break_noise(key_or_noise, shape, dtype) -> Optional[Array]:
  """Standard-normal tie-break draw: from a PRNG key, or a given float array."""
  if key_or_noise is None:
    return None
  arr = jnp.asarray(key_or_noise)
  if jnp.issubdtype(arr.dtype, jnp.floating):
    if arr.shape != tuple(shape):
      raise ValueError(f"tie-break noise must have shape {tuple(shape)}, got {arr.shape}")
    return arr.astype(dtype)
  return jax.random.normal(key_or_noise, shape, dtype)


def min_reprojection_loss(target: Array, warped: Sequence[Array], sources: Sequence[Array],
                          key_or_noise=None, mask: Optional[Array] = None):
  """Auto-masked per-pixel minimum reprojection error (monodepth2 / Mono-ViFI).

  Per pixel, the minimum is taken over the channels
  ``[I_1, ..., I_S, R_1, ..., R_S]`` where ``I_s = photometric_error(sources[s],
  target) + 1e-5 * n_s`` (identity errors of the unwarped sources, plus tie-break
  noise ``n ~ N(0, 1)``) and ``R_s = photometric_error(warped[s], target)``. A pixel
  where an identity error wins is thereby auto-masked: its loss is the (pose
  independent) identity error. With two sources the channel order is
  ``[I_prev, I_next, R_prev, R_next]``. An optional mask multiplies the minimum,
  and the loss is the mean over all ``B * H * W`` pixels (masked pixels count as 0).

  Args:
    target: ``[B, H, W, C]`` target image.
    warped: S images ``[B, H, W, C]``, the sources reprojected into the target.
    sources: S images ``[B, H, W, C]``, the unwarped sources (same order).
    key_or_noise: a ``jax.random`` key to draw the tie-break noise from; or a float
      array ``[B, H, W, S]`` of standard-normal samples to use instead (scaled by
      1e-5 here), e.g. to replay a PyTorch draw; or None for no noise.
    mask: optional ``[B, H, W, 1]`` or ``[B, H, W]`` weight applied after the min.

  Returns:
    ``(loss, aux)``: the scalar loss and a dict with ``"min"`` ``[B, H, W, 1]`` (the
    masked per-pixel minimum), ``"argmin"`` ``[B, H, W]`` int32 (winning channel)
    and ``"automask"`` ``[B, H, W, 1]`` float (1 where a reprojection won).
  """
  if len(warped) != len(sources):
    raise ValueError(f"got {len(warped)} warped images but {len(sources)} sources")
  reproj = jnp.concatenate([photometric_error(w, target) for w in warped], axis=-1)
  ident = jnp.concatenate([photometric_error(s, target) for s in sources], axis=-1)
  noise = _tie_break_noise(key_or_noise, ident.shape, ident.dtype)
  if noise is not None:
    ident = ident + noise * TIE_BREAK_SCALE
  combined = jnp.concatenate([ident, reproj], axis=-1)
  per_pixel = jnp.min(combined, axis=-1)
  winner = jnp.argmin(combined, axis=-1).astype(jnp.int32)
  if mask is not None:
    per_pixel = per_pixel * _drop_channel(_float(mask))
  automask = (winner > ident.shape[-1] - 1).astype(per_pixel.dtype)
  aux = {"min": per_pixel[..., None], "argmin": winner, "automask": automask[..., None]}
  return jnp.mean(per_pixel), aux


def smoothness_loss(disp: Array, img: Array) -> Array:
  """Edge-aware first-order smoothness of a disparity map.

  ``mean(|d_x disp| * exp(-mean_c |d_x img|)) + mean(|d_y disp| * exp(-mean_c |d_y img|))``
  with forward differences; each term is meaned over its own shape
  (``[B, H, W - 1]`` and ``[B, H - 1, W]``) before the two are added.

  Args:
    disp: ``[B, H, W, 1]`` disparity.
    img: ``[B, H, W, C]`` guidance image.

  Returns:
    Scalar.
  """
  disp = _float(disp)
  img = _float(img)
  grad_disp_x = jnp.abs(disp[..., :, :-1, :] - disp[..., :, 1:, :])
  grad_disp_y = jnp.abs(disp[..., :-1, :, :] - disp[..., 1:, :, :])
  grad_img_x = jnp.mean(jnp.abs(img[..., :, :-1, :] - img[..., :, 1:, :]), axis=-1, keepdims=True)
  grad_img_y = jnp.mean(jnp.abs(img[..., :-1, :, :] - img[..., 1:, :, :]), axis=-1, keepdims=True)
  return (jnp.mean(grad_disp_x * jnp.exp(-grad_img_x))
          + jnp.mean(grad_disp_y * jnp.exp(-grad_img_y)))


def normalized_smoothness(disp: Array, img: Array) -> Array:
  """``smoothness_loss(disp / (mean_HW(disp) + 1e-7), img)``.

  Dividing by each sample's mean disparity makes the term invariant to the
  (unobservable) depth scale. ``disp`` is the raw sigmoid output, not the scaled
  disparity of ``disp_to_depth``.

  Args:
    disp: ``[B, H, W, 1]`` sigmoid disparity.
    img: ``[B, H, W, C]`` guidance image (the non-augmented target).

  Returns:
    Scalar.
  """
  disp = _float(disp)
  # Mean over H, then over W, as the reference reduces.
  mean_disp = jnp.mean(jnp.mean(disp, axis=-3, keepdims=True), axis=-2, keepdims=True)
  return smoothness_loss(disp / (mean_disp + MEAN_DISP_EPS), img)


def base_loss(disp: Array, target: Array, warped: Sequence[Array], sources: Sequence[Array],
              key_or_noise=None, mask: Optional[Array] = None,
              smoothness_weight: float = SMOOTHNESS_WEIGHT):
  """The official ``compute_losses_base``: min reprojection + weighted smoothness.

  Args:
    disp: ``[B, H, W, 1]`` sigmoid disparity of the target view.
    target: ``[B, H, W, C]`` target image (also the smoothness guidance).
    warped: S sources reprojected into the target, ``[B, H, W, C]`` each.
    sources: the S unwarped sources, ``[B, H, W, C]`` each.
    key_or_noise: tie-break noise key or array, see ``min_reprojection_loss``.
    mask: optional ``[B, H, W, 1]`` weight on the photometric minimum.
    smoothness_weight: weight of ``normalized_smoothness`` (1e-3 in every config).

  Returns:
    ``(loss, terms)`` with scalar ``terms["photometric"]``, ``terms["smoothness"]``
    (unweighted) and ``terms["automask_fraction"]`` (share of pixels where a
    reprojection beat the identity errors).
  """
  photo, aux = min_reprojection_loss(target, warped, sources, key_or_noise, mask)
  smooth = normalized_smoothness(disp, target)
  terms = {"photometric": photo, "smoothness": smooth,
           "automask_fraction": jnp.mean(aux["automask"])}
  return photo + smoothness_weight * smooth, terms


def si_log_loss(pred: Array, target: Array, mask: Optional[Array] = None,
                beta: float = 0.5) -> Array:
  """Scale-invariant log depth loss (the official ``compute_SI_log_depth_loss``).

  Per sample, with ``d = ln(pred + 1e-7) * m - ln(target + 1e-7) * m`` and
  ``n = sum(m) + 1e-8``: ``sum(d^2) / n - beta * sum(d)^2 / n^2``; then the mean
  over the batch. No square root and no stop-gradient: both arguments receive
  gradients. A constant ratio ``pred = s * target`` gives ``(1 - beta) ln(s)^2``.

  Args:
    pred: ``[B, H, W, 1]`` or ``[B, H, W]`` positive depth.
    target: same shape, positive depth.
    mask: optional weights of the same shape; defaults to ones.
    beta: weight of the scale-invariance term.

  Returns:
    Scalar.
  """
  pred = _drop_channel(_float(pred))
  target = _drop_channel(_float(target))
  mask = jnp.ones_like(pred) if mask is None else _drop_channel(_float(mask))
  log_diff = jnp.log(pred + LOG_EPS) * mask - jnp.log(target + LOG_EPS) * mask

  def hw_sum(x):  # sum over H, then W, as the reference reduces
    return jnp.sum(jnp.sum(x, axis=-2), axis=-1)

  count = hw_sum(mask) + COUNT_EPS
  per_sample = hw_sum(log_diff ** 2) / count - beta * hw_sum(log_diff) ** 2 / count ** 2
  return jnp.mean(per_sample)


def svdc_loss(depth_sf: Array, depth_mf: Array) -> Array:
  """Standard-view depth consistency (SVDC), the triplet loss's first term.

  ``si_log_loss(depth_sf, depth_mf)``: the single- and multi-frame depths of the
  same (standard) view pulled together, with gradients into both
  (docs/conventions.md §7). The two scale-aware terms (SADC, against the
  affine view's restored depth) are ``affine.sadc_loss``.

  Args:
    depth_sf, depth_mf: ``[B, H, W, 1]`` positive depths of one target.

  Returns:
    Scalar (batch mean).
  """
  return si_log_loss(depth_sf, depth_mf)


def ground_bound_loss(depth: Array, inv_k: Array, band: float = GROUND_BAND,
                      margin_deg: float = GROUND_MARGIN_DEG) -> Array:
  """Depth beyond the ground plane, below the horizon (not official).

  For a level camera (no pitch or roll) above a flat ground, a ray ``K⁻¹ [u, v, 1]``
  with downward slope ``r = (K⁻¹ [u, v, 1])_y > 0`` meets the ground ``y = h``
  (camera axes, y down; ``h`` the camera's height) at depth ``h / r``. Every point
  on or above the ground that the ray sees is at most that far, so a predicted
  point whose height below the camera ``y = depth · r`` exceeds ``h`` lies under
  the ground. This is the error of the static-scene objective on objects that move
  with the camera (their reprojections favour depth at infinity), and this loss
  pulls such points up to the ground: per image, the mean over the rays at least
  ``margin_deg`` below the horizon of ``max(0, ln y − ln h)``, then the batch mean.

  ``h`` is unknown in the network's scale; it is estimated per image as the median
  ``y`` of the bottom ``band`` of rows (mostly ground in driving footage), without
  gradient. The loss is invariant to the depth's scale.

  Args:
    depth: ``[B, H, W, 1]`` positive depth (not disparity).
    inv_k: ``[B, 4, 4]`` (or ``[B, 3, 3]``) inverse intrinsics in pixels at H×W.
    band: the share of the rows, from the bottom, that estimates ``h``.
    margin_deg: degrees below the horizon from which the bound applies.

  Returns:
    Scalar (batch mean).
  """
  depth = _drop_channel(_float(depth))
  _, hh, _ = depth.shape
  slope = geometry.backproject(jnp.ones_like(depth), inv_k)[..., 1]  # [B, H, W]
  height = depth * slope
  rows = max(1, int(round(band * hh)))
  camera_height = lax.stop_gradient(
      jnp.median(height[:, hh - rows:].reshape(height.shape[0], -1), axis=-1))
  below = (slope > jnp.tan(jnp.deg2rad(margin_deg))).astype(depth.dtype)
  excess = jax.nn.relu(jnp.log(jnp.maximum(height, LOG_EPS))
                       - jnp.log(jnp.maximum(camera_height, LOG_EPS))[:, None, None])
  per_image = jnp.sum(excess * below, axis=(1, 2)) / (jnp.sum(below, axis=(1, 2)) + COUNT_EPS)
  return jnp.mean(per_image)
