"""The IFRNet pre-training losses of Mono-ViFI (docs/conventions.md §5), NHWC, float32.

``vfi_loss`` = Charbonnier + census (ternary) loss on the reconstructed frame,
plus 0.01 × the geometry (feature census) loss at the three decoder levels.
Everything is computed on the **mean-shifted, unclamped** merge of IFRNet
(``outputs["merge"]``) against the ground-truth intermediate frame shifted by
the same per-sample mean (docs/conventions.md §5).

The census transforms take local differences ``patch − centre`` over a k×k
window with **zero padding** (the one-hot correlation of the reference), so
pixels near the border see differences to 0; a border mask of ``k // 2`` pixels
removes them from the loss, and the masked distance is averaged over **all**
pixels (masked ones count as zeros), as the reference does.
"""

from typing import Any, Dict, Mapping, Optional, Tuple

import jax
import jax.numpy as jnp

Array = jax.Array

CHARBONNIER_EPS = 1e-6
# ℓ = d / sqrt(CENSUS_SOFTNESS + d²) turns a local difference into a soft sign.
CENSUS_SOFTNESS = 0.81
# dist = Δ² / (DIST_SOFTNESS + Δ²): a robust, bounded distance between census codes.
DIST_SOFTNESS = 0.1
TERNARY_PATCH = 7
GEOMETRY_PATCH = 3
GEOMETRY_WEIGHT = 0.01
# Decoder levels whose predicted features meet the encoder features of imgt.
GEOMETRY_LEVELS = (1, 2, 3)


def charbonnier(x: Array, eps: float = CHARBONNIER_EPS) -> Array:
  """``mean(sqrt(x² + eps))`` over every element of ``x`` (any shape)."""
  x = x.astype(jnp.float32)
  return jnp.mean(jnp.sqrt(x * x + eps))


def _local_differences(x: Array, patch: int) -> Array:
  """``patch[..., k] − x`` for the ``patch²`` zero-padded neighbours of every pixel.

  Args:
    x: ``[B, H, W, C]``.
    patch: odd window size k.

  Returns:
    ``[B, H, W, C, k²]``; neighbour index ``k·row + col`` with (row, col) the
    offset ``(−k//2 … k//2)`` shifted to ``0 … k−1``, i.e. the reference's
    one-hot kernel order. Plain slicing, so no conv precision issues on
    accelerators.
  """
  r = patch // 2
  _, h, w, _ = x.shape
  padded = jnp.pad(x, ((0, 0), (r, r), (r, r), (0, 0)))
  shifted = [padded[:, i:i + h, j:j + w, :] for i in range(patch) for j in range(patch)]
  return jnp.stack(shifted, axis=-1) - x[..., None]


def _census(x: Array, patch: int) -> Array:
  """Soft census code ``d / sqrt(0.81 + d²)`` of the local differences: ``[B, H, W, C, k²]``."""
  d = _local_differences(x, patch)
  return d / jnp.sqrt(CENSUS_SOFTNESS + d * d)


def _border_mask(h: int, w: int, border: int) -> Array:
  """``[1, H, W]`` ones inside, zeros on a ``border``-pixel frame."""
  mask = jnp.zeros((h, w), jnp.float32).at[border:h - border, border:w - border].set(1.0)
  return mask[None]


def _census_distance(code_pred: Array, code_target: Array, border: int) -> Array:
  """Mean over code channels of Δ²/(0.1 + Δ²), border-masked, averaged over all B·H·W pixels."""
  diff = code_pred - code_target
  b, h, w = diff.shape[:3]
  dist = jnp.mean(jnp.reshape(diff * diff / (DIST_SOFTNESS + diff * diff), (b, h, w, -1)), axis=-1)
  return jnp.mean(dist * _border_mask(h, w, border))


def ternary_loss(pred: Array, target: Array, patch: int = TERNARY_PATCH) -> Array:
  """Census loss of IFRNet on the grey image (plain RGB mean, not luminance).

  Args:
    pred: ``[B, H, W, 3]`` prediction (gradients flow through it).
    target: ``[B, H, W, 3]`` ground truth; its census code is stop-gradiented.
    patch: census window (7).

  Returns:
    scalar: ``mean_{B,H,W}(mask · mean_k Δ_k²/(0.1+Δ_k²))`` with a ``patch//2``
    border mask.
  """
  grey_pred = jnp.mean(pred.astype(jnp.float32), axis=-1, keepdims=True)
  grey_target = jnp.mean(target.astype(jnp.float32), axis=-1, keepdims=True)
  code_target = jax.lax.stop_gradient(_census(grey_target, patch))
  return _census_distance(_census(grey_pred, patch), code_target, patch // 2)


def geometry_loss(ft_pred: Array, ft_gt: Array, patch: int = GEOMETRY_PATCH) -> Array:
  """Feature census loss: the ternary transform per channel, 3×3, no stop-gradient.

  Args:
    ft_pred: ``[B, h, w, C]`` decoder features.
    ft_gt: ``[B, h, w, C]`` encoder features of the ground-truth frame
      (gradients flow into both).
    patch: window (3).

  Returns:
    scalar: distance averaged over the ``C·patch²`` code channels, then masked
    (``patch//2`` border) and averaged over all B·h·w pixels.
  """
  code_pred = _census(ft_pred.astype(jnp.float32), patch)
  code_gt = _census(ft_gt.astype(jnp.float32), patch)
  return _census_distance(code_pred, code_gt, patch // 2)


def flow_loss(flow: Array, flow_gt: Array) -> Array:
  """The mean end-point error, Charbonnier-smoothed: ``mean(sqrt(|flow − flow_gt|² + eps))``
  over pixels, for ``[..., H, W, 2]`` flows in pixels (not official: Mono-ViFI trains
  IFRNet without flow supervision)."""
  d = (flow - flow_gt).astype(jnp.float32)
  return jnp.mean(jnp.sqrt(jnp.sum(d * d, axis=-1) + CHARBONNIER_EPS))


def vfi_loss(outputs: Mapping[str, Any], imgt: Array, flows: Optional[Tuple[Array, Array]] = None,
             flow_weight: float = 0.0) -> Tuple[Array, Dict[str, Array]]:
  """The Mono-ViFI IFRNet training loss.

  Args:
    outputs: ``IFRNet(...)(img0, img1, embt, imgt)``: needs ``merge``
      ``[B, H, W, 3]`` (mean-shifted, unclamped), ``mean`` ``[B, 1, 1, 1]``,
      ``ft_1..ft_3`` and ``imgt_feats`` (encoder features ``(f1, f2, f3)`` of
      the shifted, resized ``imgt``; ``ft_k`` pairs with ``f_k``); with
      ``flows``, also ``flow0`` and ``flow1``.
    imgt: ``[B, H, W, 3]`` the true intermediate frame in [0, 1].
    flows: not official: the exact flows ``(flow0, flow1)`` ``[B, H, W, 2]`` from
      the middle frame to ``img0`` and ``img1`` (the synthetic world's), which
      supervise IFRNet's flows with ``flow_weight`` · ``flow_loss`` of each.
    flow_weight: that weight; 0 (the official loss) leaves ``flows`` unused.

  Returns:
    ``(loss, terms)``; terms: ``charbonnier``, ``ternary``, ``geometry``
    (the weighted sum, 0.01 · Σ_k), ``geometry_k`` (unweighted, per level),
    with flow supervision ``flow_epe`` (the mean of the two ``flow_loss``es,
    unweighted) and ``flow`` (weighted, ``flow_weight`` · 2 · ``flow_epe``), and
    ``loss``.
  """
  merge = outputs["merge"]
  target = imgt.astype(jnp.float32) - outputs["mean"]
  terms = {
      "charbonnier": charbonnier(merge - target),
      "ternary": ternary_loss(merge, target),
  }
  geo = 0.0
  for k in GEOMETRY_LEVELS:
    terms[f"geometry_{k}"] = geometry_loss(outputs[f"ft_{k}"], outputs["imgt_feats"][k - 1])
    geo = geo + terms[f"geometry_{k}"]
  terms["geometry"] = GEOMETRY_WEIGHT * geo
  loss = terms["charbonnier"] + terms["ternary"] + terms["geometry"]
  if flow_weight:
    if flows is None:
      raise ValueError("flow_weight > 0 needs the exact flows (flows=(flow0, flow1))")
    epe = [flow_loss(outputs[k], gt) for k, gt in zip(("flow0", "flow1"), flows)]
    terms["flow_epe"] = 0.5 * (epe[0] + epe[1])
    terms["flow"] = flow_weight * (epe[0] + epe[1])
    loss = loss + terms["flow"]
  terms["loss"] = loss
  return loss, terms
