"""The device half of Mono-ViFI's affine (zoom-crop-rotate) augmentation: warps, poses, SADC.

The augmented view of a frame is "resize ×ratio, rotate by +angle, crop H×W at
(w0, h0)". Its parameters, the rectification Rc and the validity masks are
computed on the host by ``mono_vifi_jax.data.affine_params`` and arrive in the
batch (``ratio``, ``angle``, ``box``, ``Rc``, ``valid_mask_cons``; see
``data.samples``); this module applies them to network inputs and outputs.
Everything follows the official code's conventions (docs/conventions.md §12):

* Images are NHWC ``[B, H, W, C]``; depth and masks are ``[B, H, W, 1]``.
* Pixel ``(row i, column j)`` has its centre at ``(x, y) = (j, i)``; ``(x, y)``
  order everywhere, y pointing down.
* Angles are in **degrees** at every API, positive = counter-clockwise on screen
  (PIL's and torchvision's ``rotate`` agree on this), rotating about the image
  centre without expanding the canvas.
* ``ratio`` >= 1 is the zoom factor. A zoomed view sees the scene ``ratio`` times
  closer in the network's eyes, so its depth is ``depth / ratio``.
* ``box = (x0, y0, w, h)`` (ints) is the region of the (rotated) H×W frame that
  the augmented view shows.
* Resizes are ``F.interpolate(mode="bilinear", align_corners=False)`` without
  antialiasing (``box_resize``); rotations of tensors are torchvision's
  (bilinear, zero fill; ``warp.rotate``).

Functions (jnp, pure, jit/vmap/grad-friendly, float32, every shape static so
per-sample boxes may be traced values): ``rectify_pose``, ``affine_image``,
``restore_depth``, ``sadc_loss``.
"""

from typing import Callable, Optional

import jax
import jax.numpy as jnp

from mono_vifi_jax import box_resize, warp

Array = jax.Array


# ----------------------------------------------------------------------------
# Poses
# ----------------------------------------------------------------------------

def rectify_pose(T: Array, Rc: Array) -> Array:
  """Conjugates relative poses into the augmented camera (device).

  ``T'[:3, :3] = Rc·R·Rc⁻¹`` and ``T'[:3, 3] = Rc·t`` for T = [[R, t], [0, 1]].
  **Row 3 of T' is all zeros**, as in the reference (docs/conventions.md §7): harmless for a
  projection P = K·T' whose K has a zero fourth column, but T' must not be
  inverted or composed as a homogeneous transform.

  Args:
    T: ``[B, 4, 4]`` poses (target → source, monodepth2 convention).
    Rc: ``[B, 3, 3]`` from ``data.affine_params.rectification_matrix``.

  Returns:
    ``[B, 4, 4]`` float32.
  """
  T = jnp.asarray(T, jnp.float32)
  Rc = jnp.asarray(Rc, jnp.float32)
  rot = Rc @ (T[:, :3, :3] @ jnp.linalg.inv(Rc))
  trans = Rc @ T[:, :3, 3:4]
  out = jnp.zeros(T.shape[:-2] + (4, 4), jnp.float32)
  return out.at[:, :3, :3].set(rot).at[:, :3, 3:4].set(trans)


# ----------------------------------------------------------------------------
# Device-side warps and the SADC loss
# ----------------------------------------------------------------------------

def affine_image(img: Array, angle_deg: Array, box: Array) -> Array:
  """The reference's GPU ``affine_transform`` (device), used for synthetic frames.

  Per sample: torchvision rotate by +angle (bilinear, zero fill), crop rows
  y0:y0+h and columns x0:x0+w, resize bilinearly (align_corners=False) back to
  H×W. The crop and resize are one fixed-size gather.

  Args:
    img: ``[B, H, W, C]``.
    angle_deg: ``[B]`` float32 degrees.
    box: ``[B, 4]`` int ``(x0, y0, w, h)``.

  Returns:
    ``[B, H, W, C]``.
  """
  return box_resize.crop_resize(jnp, warp.rotate(img, angle_deg), box)


def restore_depth(depth_a: Array, angle_deg: Array, box: Array, ratio: Array) -> Array:
  """Brings the augmented view's depth back to the original frame (device; SADC).

  Per sample: resize to (h, w) bilinearly (align_corners=False), paste into
  zeros at (y0, x0), rotate by −angle (torchvision, bilinear, zero fill) and
  multiply by ratio (the view saw depth / ratio).

  Args:
    depth_a: ``[B, H, W, 1]`` depth of the augmented view.
    angle_deg: ``[B]`` float32 degrees.
    box: ``[B, 4]`` int ``(x0, y0, w, h)``.
    ratio: ``[B]`` float32 zoom factors.

  Returns:
    ``[B, H, W, 1]``, zero outside the restored region.
  """
  pasted = box_resize.resize_paste(jnp, depth_a, box)
  rotated = warp.rotate(pasted, -jnp.asarray(angle_deg, jnp.float32))
  return rotated * jnp.asarray(ratio, rotated.dtype).reshape(-1, 1, 1, 1)


def interior_mask(mask_cons: Array, mask_rec: Array, angle_deg: Array, box: Array,
                  tol: float = 1e-3) -> Array:
  """``mask_cons`` without the pixels whose restored depth is blended with the zero fill.

  Not official (``loss.sadc_mask="interior"``, docs/conventions.md §11). The
  official ``valid_mask_cons`` counts every pixel that the restoration touches
  (Gotcha G17): along the pasted box's edges and the augmented view's rotated-in
  corners, the restored depth is a bilinear blend of the view's depth with
  zeros (weights down to ~0.002), so ``ln(restored)`` there is far below the
  depth it is compared with. This mask restores ``valid_mask_rec`` the way the
  depth is restored (``restore_depth`` with ratio 1) and keeps the pixels of
  ``mask_cons`` where that weight is at least ``1 − tol``: the restored depth
  there is made of valid view pixels only.

  Args:
    mask_cons: ``[B, H, W, 1]`` ``valid_mask_cons``.
    mask_rec: ``[B, H, W, 1]`` ``valid_mask_rec`` of the augmented view.
    angle_deg, box: as in ``restore_depth``.
    tol: the blend weight below 1 that is still counted as interior.

  Returns:
    ``[B, H, W, 1]`` float32 in {0, 1}, inside ``mask_cons``.
  """
  ones = jnp.ones(mask_rec.shape[:1], jnp.float32)
  weight = restore_depth(jnp.asarray(mask_rec, jnp.float32), angle_deg, box, ones)
  return jnp.asarray(mask_cons, jnp.float32) * (weight >= 1.0 - tol).astype(jnp.float32)


def sadc_loss(depth_a: Array, depth_sf: Array, depth_mf: Array, mask_cons: Array,
              angle_deg: Array, box: Array, ratio: Array,
              si_log_fn: Optional[Callable[..., Array]] = None) -> Array:
  """Scale-augmented depth consistency (device): ``compute_depth_consistency_loss_affine``.

  ``mean_b [SI(restored_b, depth_mf_b, mask_b) + SI(restored_b, depth_sf_b, mask_b)]``
  with ``restored = restore_depth(depth_a, ...)``. No stop-gradient (docs/conventions.md §7).

  Args:
    depth_a: ``[B, H, W, 1]`` single-frame depth of the augmented view.
    depth_sf: ``[B, H, W, 1]`` single-frame depth of the original view.
    depth_mf: ``[B, H, W, 1]`` multi-frame (fused) depth of the original view.
    mask_cons: ``[B, H, W, 1]`` ``valid_mask_cons``.
    angle_deg, box, ratio: as in ``restore_depth``.
    si_log_fn: ``f(pred, target, mask) -> scalar`` batch mean of the per-sample
      SI-log loss; defaults to ``mono_vifi_jax.losses.si_log_loss``.

  Returns:
    scalar.
  """
  if si_log_fn is None:
    # Imported here so this module does not depend on losses.py at import time.
    from mono_vifi_jax.losses import si_log_loss as si_log_fn  # pylint: disable=g-import-not-at-top
  restored = restore_depth(depth_a, angle_deg, box, ratio)
  # Each term is a batch mean, so their sum is the reference's Σ_b(...)/B.
  return si_log_fn(restored, depth_mf, mask_cons) + si_log_fn(restored, depth_sf, mask_cons)
