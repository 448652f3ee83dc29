"""The benchmark protocols: from a predicted disparity and a GT depth map to metrics.

Every protocol is a set of UPPER_CASE constants (crop fractions, depth caps) and
one pure NumPy function ``eval_<name>(pred_disp, gt, ...)``. ``pred_disp`` is
the depth decoder's **sigmoid disparity** at the network size ``[h, w]`` (a
trailing or leading singleton axis is accepted), after any flip
post-processing; ``gt`` is the ground-truth depth ``[H, W]`` in metres at its
native size, 0 (or anything outside the protocol's range) where unknown.

What each protocol does (docs/conventions.md §9), in order:

===============  ==========================================================================
protocol         steps
===============  ==========================================================================
kitti_eigen      scaled disparity (``disp_to_depth``, depth range 0.1–100) resized to
                 ``[H, W]`` bilinear (``align_corners=True`` as ``evaluate_depth.py``;
                 ``train.py`` uses False), inverted; mask ``1e-3 < gt < 80`` AND the Garg
                 crop (rows ``[int(0.40810811 H), int(0.99189189 H))``, columns
                 ``[int(0.03594771 W), int(0.96405229 W))``); median scaling; clamp the
                 prediction to ``[1e-3, 80]``; metrics with ln.
kitti_benchmark  as kitti_eigen but the mask is ``gt > 0`` only: no crop, no < 80 test
                 (the prediction is still clamped to ``[1e-3, 80]``).
cityscapes       GT cut to its top ``round(0.75 H)`` rows; the scaled disparity resized
                 to that (``align_corners=True``) and inverted; both cropped to rows
                 ``256:`` and columns ``192:1856`` (the numbers of the 768×2048 cut GT,
                 scaled proportionally for other sizes); mask ``1e-3 < gt < 80``;
                 median scaling; clamp ``[1e-3, 80]``.
make3d           depth ``1 / scaled disparity`` at the network size, resized with
                 PyTorch's legacy NEAREST (``floor(dst · in / out)``) to the GT grid
                 (21×305); mask ``0 < gt < 70``; median scaling; prediction ``> 70`` set
                 to 70 (no lower clamp); ``rmse_log`` uses log10.
folder           synthetic test split and any folder with GT (not in the paper): as
                 kitti_benchmark's resize, with the KITTI-like mask ``1e-3 < gt < 80``
                 and no crop; median scaling; clamp ``[1e-3, 80]``. The synthetic
                 world's backdrop (depth 90) falls outside the mask, like KITTI's sky.
===============  ==========================================================================

Options shared by all protocols:

* ``region``: boolean ``[H, W]`` mask at the GT's native size (e.g. dynamic or
  static pixels, the paper's Table 4). Metrics are restricted to
  ``protocol mask AND region``; the official code has no such protocol. By
  default (``ratio_from="region"``) the median ratio is also computed on those
  pixels, as if the region were part of the validity mask; ``"full"`` takes
  the ratio from the whole protocol mask and applies it to the region.
* ``scale``: a fixed factor instead of median scaling (stereo models: 5.4).

Each function returns ``{metric: value, "ratio": float or None, "num_valid":
int}``, or None when no pixel is valid (possible with a region mask).
"""

import math
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from mono_vifi_jax import warp
from mono_vifi_jax.evaluation import metrics

# Depth range of the network output (``disp_to_depth``'s defaults).
NETWORK_MIN_DEPTH = 0.1
NETWORK_MAX_DEPTH = 100.0

KITTI_MIN_DEPTH = 1e-3
KITTI_MAX_DEPTH = 80.0
# Garg et al.'s crop as fractions of the GT size: (top, bottom, left, right).
GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)

CITYSCAPES_KEEP_FRACTION = 0.75  # top part of the GT kept (the ego car is below)
# Crop of the cut GT: rows CROP_TOP:, columns CROP_LEFT:CROP_RIGHT, at CUT_SIZE.
CITYSCAPES_CUT_SIZE = (768, 2048)
CITYSCAPES_CROP_TOP = 256
CITYSCAPES_CROP_LEFT = 192
CITYSCAPES_CROP_RIGHT = 1856

MAKE3D_GT_SHAPE = (21, 305)
MAKE3D_MAX_DEPTH = 70.0

# Flip post-processing: the left 5 % of the width comes from the flipped image
# only, blending linearly into the plain mean by 10 %.
POST_PROCESS_EDGE = 0.05
POST_PROCESS_SLOPE = 20.0

RATIO_FROM = ("region", "full")
# Fixed scale of stereo-trained models (instead of median scaling).
STEREO_SCALE_FACTOR = 5.4

Result = Optional[Dict[str, Any]]


# ----------------------------------------------------------------------------
# Resizing and disparity conversion on the host (PyTorch semantics)
# ----------------------------------------------------------------------------
# The same rules as ``mono_vifi_jax.warp.resize_bilinear/resize_nearest``, in
# NumPy float32: evaluation runs on the host, GT sizes vary per image (KITTI
# drives differ) and a device round trip per image buys nothing.

def _as_map(x, what: str) -> np.ndarray:
  a = np.asarray(x)
  if a.ndim == 3 and 1 in (a.shape[0], a.shape[-1]):
    a = a[0] if a.shape[0] == 1 else a[..., 0]
  if a.ndim != 2:
    raise ValueError(f"{what} must be a [h, w] map, got shape {np.shape(x)}")
  return a


def resize_bilinear(x, size: Sequence[int], align_corners: bool) -> np.ndarray:
  """``F.interpolate(mode="bilinear")`` of ``[..., h, w]`` maps to ``size = (H, W)``, float32.

  ``src = dst · (in − 1) / (out − 1)`` with ``align_corners=True``,
  ``src = (dst + ½) · in / out − ½`` (clamped at 0) with False; no antialiasing.
  """
  x = np.asarray(x, np.float32)
  out_h, out_w = int(size[0]), int(size[1])
  in_h, in_w = x.shape[-2:]
  if (out_h, out_w) == (in_h, in_w):
    return x.copy()
  y0, y1, ly = warp.linear_taps(in_h, out_h, align_corners)
  x0, x1, lx = warp.linear_taps(in_w, out_w, align_corners)
  ly = ly[:, None]
  rows = np.take(x, y0, axis=-2) * (1 - ly) + np.take(x, y1, axis=-2) * ly
  return np.take(rows, x0, axis=-1) * (1 - lx) + np.take(rows, x1, axis=-1) * lx


def nearest_indices(in_size: int, out_size: int) -> np.ndarray:
  """PyTorch's legacy nearest source indices ``floor(dst · (in / out))`` in float32."""
  scale = np.float32(in_size) / np.float32(out_size)
  src = np.floor(np.arange(out_size, dtype=np.float32) * scale).astype(np.int64)
  return np.minimum(src, in_size - 1)


def resize_nearest(x, size: Sequence[int]) -> np.ndarray:
  """``F.interpolate(mode="nearest")`` of ``[..., h, w]`` maps to ``size = (H, W)``."""
  x = np.asarray(x)
  in_h, in_w = x.shape[-2:]
  rows = np.take(x, nearest_indices(in_h, int(size[0])), axis=-2)
  return np.take(rows, nearest_indices(in_w, int(size[1])), axis=-1)


def disp_to_depth(disp, min_depth: float = NETWORK_MIN_DEPTH,
                  max_depth: float = NETWORK_MAX_DEPTH) -> Tuple[np.ndarray, np.ndarray]:
  """NumPy ``geometry.disp_to_depth``: ``(scaled_disp, 1 / scaled_disp)``, float32."""
  min_disp = 1.0 / max_depth
  max_disp = 1.0 / min_depth
  scaled = np.float32(min_disp) + np.float32(max_disp - min_disp) * np.asarray(disp, np.float32)
  return scaled, np.float32(1.0) / scaled


# ----------------------------------------------------------------------------
# Flip post-processing
# ----------------------------------------------------------------------------

def post_process_weights(width: int) -> Tuple[np.ndarray, np.ndarray]:
  """``(m_l, m_r)`` ``[width]`` float32 blend weights of the flip post-processing.

  ``l = linspace(0, 1, W)``, ``m_l = 1 − clip(20 (l − 0.05), 0, 1)`` (1 on the
  left edge, 0 from 10 % of the width on) and ``m_r = m_l`` mirrored.
  """
  ramp = np.linspace(0.0, 1.0, width)
  m_l = 1.0 - np.clip(POST_PROCESS_SLOPE * (ramp - POST_PROCESS_EDGE), 0.0, 1.0)
  return m_l.astype(np.float32), m_l[::-1].astype(np.float32)


def post_process_disparity(disp, disp_flipped):
  """Monodepth's blend of a prediction and the prediction of the flipped image.

  ``out = m_r · d + m_l · d_f + (1 − m_l − m_r) · (d + d_f) / 2``: the left edge
  (disoccluded in ``d``) comes from ``d_f``, the right edge from ``d``, the
  middle is their mean. The weights add up to one, so blending sigmoid or scaled
  disparities is the same.

  Args:
    disp: ``[..., h, w]`` disparity of the image (NumPy or JAX array).
    disp_flipped: ``[..., h, w]`` disparity of the horizontally flipped image,
      flipped back.

  Returns:
    ``[..., h, w]``, the array type of the inputs.
  """
  m_l, m_r = post_process_weights(disp.shape[-1])
  mean = 0.5 * (disp + disp_flipped)
  return m_r * disp + m_l * disp_flipped + (1.0 - m_l - m_r) * mean


# ----------------------------------------------------------------------------
# Masks and crops
# ----------------------------------------------------------------------------

def garg_crop_mask(height: int, width: int) -> np.ndarray:
  """Boolean ``[H, W]``: the Garg crop (153:371, 44:1197 at 375×1242)."""
  top, bottom, left, right = GARG_CROP
  mask = np.zeros((height, width), bool)
  mask[int(top * height):int(bottom * height), int(left * width):int(right * width)] = True
  return mask


def depth_range_mask(gt, min_depth: float, max_depth: float) -> np.ndarray:
  """``min_depth < gt < max_depth``."""
  gt = np.asarray(gt)
  return (gt > min_depth) & (gt < max_depth)


def kitti_eigen_mask(gt) -> np.ndarray:
  """Valid pixels of the Eigen raw GT: in (1e-3, 80) and inside the Garg crop."""
  gt = _as_map(gt, "gt")
  return depth_range_mask(gt, KITTI_MIN_DEPTH, KITTI_MAX_DEPTH) & garg_crop_mask(*gt.shape)


def kitti_benchmark_mask(gt) -> np.ndarray:
  """Valid pixels of the improved (benchmark) GT: ``gt > 0`` only."""
  return _as_map(gt, "gt") > 0


def cityscapes_cut_height(gt_height: int) -> int:
  """Rows of the GT kept before cropping: ``round(0.75 H)`` (768 of 1024)."""
  return int(round(gt_height * CITYSCAPES_KEEP_FRACTION))


def cityscapes_crop(cut_height: int, width: int) -> Tuple[slice, slice]:
  """Row and column slices of the evaluated window of the cut GT.

  ``256:`` and ``192:1856`` at the official 768×2048, scaled in proportion
  (rounded) for other sizes.
  """
  ref_h, ref_w = CITYSCAPES_CUT_SIZE
  top = int(round(CITYSCAPES_CROP_TOP * cut_height / ref_h))
  left = int(round(CITYSCAPES_CROP_LEFT * width / ref_w))
  right = int(round(CITYSCAPES_CROP_RIGHT * width / ref_w))
  return slice(top, None), slice(left, right)


# ----------------------------------------------------------------------------
# Scoring
# ----------------------------------------------------------------------------

def scale_and_clamp(gt, pred, *, scale: Optional[float] = None,
                    min_depth: Optional[float] = KITTI_MIN_DEPTH,
                    max_depth: float = KITTI_MAX_DEPTH,
                    ratio: Optional[float] = None) -> Tuple[np.ndarray, Optional[float]]:
  """``score``'s prediction as it is scored: scaled (by ``scale``, else ``ratio``, else the
  median ratio of the flat valid pixels) and clamped; returns ``(pred, ratio)``, ratio None
  with a fixed scale."""
  gt = np.asarray(gt, np.float32)
  pred = np.asarray(pred, np.float32)
  if scale is not None:
    pred = pred * np.float32(scale)
    ratio = None
  else:
    if ratio is None:
      ratio = metrics.median_ratio(gt, pred)
    pred = pred * np.float32(ratio)
  if min_depth is None:
    pred = np.minimum(pred, np.float32(max_depth))
  else:
    pred = np.clip(pred, np.float32(min_depth), np.float32(max_depth))
  return pred, ratio


def score(gt, pred, *, scale: Optional[float] = None, min_depth: Optional[float] = KITTI_MIN_DEPTH,
          max_depth: float = KITTI_MAX_DEPTH, log10: bool = False,
          ratio: Optional[float] = None) -> Dict[str, Any]:
  """Scales, clamps and scores valid pixels (flat arrays of equal length).

  Args:
    gt, pred: depths of the valid pixels.
    scale: fixed factor; None = median scaling (or ``ratio`` if given).
    min_depth: lower clamp of the prediction; None = no lower clamp (Make3D).
    max_depth: upper clamp.
    log10: log10 in ``rmse_log``.
    ratio: a precomputed median ratio (``ratio_from="full"``).

  Returns:
    the metrics plus ``ratio`` (None with a fixed scale) and ``num_valid``.
  """
  gt = np.asarray(gt, np.float32)
  pred, ratio = scale_and_clamp(gt, pred, scale=scale, min_depth=min_depth,
                                max_depth=max_depth, ratio=ratio)
  out = metrics.compute_depth_errors(gt, pred, log10=log10)
  out["ratio"] = ratio
  out["num_valid"] = int(gt.size)
  return out


def _score_masked(gt, pred, mask, region, *, ratio_from: str, scale, **kw) -> Result:
  if ratio_from not in RATIO_FROM:
    raise ValueError(f"ratio_from must be one of {RATIO_FROM}, got {ratio_from!r}")
  ratio = None
  if region is not None:
    region = _as_map(region, "region").astype(bool)
    if region.shape != mask.shape:
      raise ValueError(f"region mask has shape {region.shape}, expected the GT's {mask.shape}")
    if ratio_from == "full" and scale is None and mask.any():
      ratio = metrics.median_ratio(gt[mask], pred[mask])
    mask = mask & region
  if not mask.any():
    return None
  return score(gt[mask], pred[mask], scale=scale, ratio=ratio, **kw)


def _pred_depth_at(pred_disp, shape, align_corners: bool) -> np.ndarray:
  """Scaled disparity resized bilinearly to ``shape``, then inverted (KITTI, Cityscapes)."""
  scaled, _ = disp_to_depth(_as_map(pred_disp, "pred_disp"))
  return np.float32(1.0) / resize_bilinear(scaled, shape, align_corners)


def eval_kitti_eigen(pred_disp, gt, *, align_corners: bool = True, region=None,
                     scale: Optional[float] = None, ratio_from: str = "region") -> Result:
  """KITTI Eigen split with the raw velodyne GT (see the module docstring).

  Args:
    pred_disp: ``[h, w]`` sigmoid disparity at the network size.
    gt: ``[H, W]`` GT depth in metres (0 = no measurement), e.g. 375×1242.
    align_corners: of the bilinear resize to ``[H, W]`` (True: ``evaluate_depth.py``;
      False: ``train.py``'s evaluation).
    region: optional boolean ``[H, W]`` restriction (e.g. dynamic pixels).
    scale: fixed depth factor instead of median scaling.
    ratio_from: ``"region"`` or ``"full"``, where the median ratio comes from.

  Returns:
    ``{abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3, ratio, num_valid}``, or None
    when no pixel is valid. The other ``eval_*`` functions take the same arguments.
  """
  gt = _as_map(gt, "gt").astype(np.float32)
  pred = _pred_depth_at(pred_disp, gt.shape, align_corners)
  return _score_masked(gt, pred, kitti_eigen_mask(gt), region, ratio_from=ratio_from, scale=scale)


def eval_kitti_benchmark(pred_disp, gt, *, align_corners: bool = True, region=None,
                         scale: Optional[float] = None, ratio_from: str = "region") -> Result:
  """KITTI ``eigen_benchmark`` with the improved GT: ``gt > 0``, no crop, still clamped."""
  gt = _as_map(gt, "gt").astype(np.float32)
  pred = _pred_depth_at(pred_disp, gt.shape, align_corners)
  return _score_masked(gt, pred, kitti_benchmark_mask(gt), region, ratio_from=ratio_from,
                       scale=scale)


def eval_cityscapes(pred_disp, gt, *, align_corners: bool = True, region=None,
                    scale: Optional[float] = None, ratio_from: str = "region") -> Result:
  """Cityscapes test (ManyDepth GT, 1024×2048): cut, resize, crop, mask, scale, clamp.

  ``region`` has the GT's full (uncut) shape and is cut and cropped with it.
  """
  gt = _as_map(gt, "gt").astype(np.float32)
  full_shape = gt.shape
  cut = cityscapes_cut_height(gt.shape[0])
  gt = gt[:cut]
  pred = _pred_depth_at(pred_disp, gt.shape, align_corners)
  rows, cols = cityscapes_crop(cut, gt.shape[1])
  gt, pred = gt[rows, cols], pred[rows, cols]
  if region is not None:
    region = _as_map(region, "region")
    if region.shape != full_shape:
      raise ValueError(f"region mask has shape {region.shape}, expected the GT's {full_shape}")
    region = region[:cut][rows, cols]
  mask = depth_range_mask(gt, KITTI_MIN_DEPTH, KITTI_MAX_DEPTH)
  return _score_masked(gt, pred, mask, region, ratio_from=ratio_from, scale=scale)


def eval_make3d(pred_disp, gt, *, region=None, scale: Optional[float] = None,
                ratio_from: str = "region") -> Result:
  """Make3D Test134 (21×305 laser GT): nearest resize of the depth, cap 70, log10."""
  gt = _as_map(gt, "gt").astype(np.float32)
  _, depth = disp_to_depth(_as_map(pred_disp, "pred_disp"))
  pred = resize_nearest(depth, gt.shape)
  mask = depth_range_mask(gt, 0.0, MAKE3D_MAX_DEPTH)
  return _score_masked(gt, pred, mask, region, ratio_from=ratio_from, scale=scale,
                       min_depth=None, max_depth=MAKE3D_MAX_DEPTH, log10=True)


def eval_folder(pred_disp, gt, *, align_corners: bool = True, region=None,
                scale: Optional[float] = None, ratio_from: str = "region") -> Result:
  """Synthetic test split / any folder with GT: mask ``1e-3 < gt < 80``, no crop."""
  gt, pred, mask = _folder_maps(pred_disp, gt, align_corners)
  return _score_masked(gt, pred, mask, region, ratio_from=ratio_from, scale=scale)


def _folder_maps(pred_disp, gt, align_corners: bool):
  """``eval_folder``'s ``(gt, pred depth, valid mask)``, all at the GT's size."""
  gt = _as_map(gt, "gt").astype(np.float32)
  pred = _pred_depth_at(pred_disp, gt.shape, align_corners)
  return gt, pred, depth_range_mask(gt, KITTI_MIN_DEPTH, KITTI_MAX_DEPTH)


PROTOCOLS: Dict[str, Callable[..., Result]] = {
    "kitti_eigen": eval_kitti_eigen,
    "kitti_benchmark": eval_kitti_benchmark,
    "cityscapes": eval_cityscapes,
    "make3d": eval_make3d,
    "synthetic": eval_folder,
    "folder": eval_folder,
}


def get_protocol(name: str) -> Callable[..., Result]:
  if name not in PROTOCOLS:
    raise ValueError(f"unknown protocol {name!r}; choose one of {sorted(PROTOCOLS)}")
  return PROTOCOLS[name]


def evaluate_split(protocol: str, pred_disps: Sequence, gts: Sequence,
                   regions: Optional[Sequence] = None, **kwargs) -> metrics.MetricAccumulator:
  """Runs one protocol over a whole split, image i against GT i.

  Args:
    protocol: a ``PROTOCOLS`` name.
    pred_disps: N sigmoid disparities ``[h, w]`` (or an ``[N, h, w]`` array).
    gts: N GT depth maps (a list: KITTI sizes differ), in the same order.
    regions: optional N region masks.
    **kwargs: protocol options (``align_corners``, ``scale``, ``ratio_from``).

  Returns:
    a ``MetricAccumulator`` (entry ``index`` = image number); images without a
    valid pixel are skipped and listed in its ``skipped`` attribute.
  """
  fn = get_protocol(protocol)
  if len(pred_disps) != len(gts):
    raise ValueError(f"{protocol}: {len(pred_disps)} predictions but {len(gts)} ground-truth maps; "
                     "they must correspond one to one, in split order")
  if regions is not None and len(regions) != len(gts):
    raise ValueError(f"{protocol}: {len(regions)} region masks for {len(gts)} ground-truth maps")
  acc = metrics.MetricAccumulator(protocol)
  for i, (disp, gt) in enumerate(zip(pred_disps, gts)):
    res = fn(disp, gt, region=None if regions is None else regions[i], **kwargs)
    if res is None:
      acc.skip(i)
    else:
      acc.add(res, index=i)
  return acc


# Ground-truth depth bins (metres) of ``evaluate_by_depth``: they cover the protocols' valid range.
DEPTH_BINS = (0.0, 5.0, 10.0, 20.0, 40.0, KITTI_MAX_DEPTH)


def evaluate_by_depth(protocol: str, pred_disps: Sequence, gts: Sequence,
                      edges: Sequence[float] = DEPTH_BINS, **kwargs) -> List[Dict[str, Any]]:
  """Where a split's Abs Rel comes from: one entry per ground-truth depth bin.

  Bin ``[edges[b], edges[b + 1])`` is a region (``evaluate_split``) scored with each
  image's whole-mask median ratio (``ratio_from="full"``), so the bins are parts of the
  image's error, not each scaled on its own. Per image i, bin b has ``share = n_ib / n_i``
  of its ``n_i`` scored pixels and contributes ``share · abs_rel_ib``; an entry's
  ``share`` and ``contribution`` are those means over the split's images, and with edges
  that cover the protocol's GT range (the default) the contributions sum to the split's
  Abs Rel. ``abs_rel`` is the bin's Abs Rel over its pixels pooled across images, and
  ``too_far`` the share of them predicted farther than the GT after scaling: near 1 in
  the near bins and near 0 in the far ones of a model whose depth range is compressed.

  Args:
    protocol: a ``PROTOCOLS`` name whose GT depths are the region's reference
      (``synthetic``, ``folder``: GT at its native size; no crop).
    pred_disps: N sigmoid disparities at the network size.
    gts: N GT depth maps in metres.
    edges: increasing bin edges in metres.
    **kwargs: protocol options (``align_corners``).

  Returns:
    ``[{"from", "to", "share", "abs_rel", "too_far", "contribution", "num_images"}]``.
  """
  if protocol not in ("synthetic", "folder"):
    raise ValueError(f"evaluate_by_depth scores the synthetic and folder protocols (uncropped "
                     f"GT), got {protocol!r}")
  edges = [float(e) for e in edges]
  if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
    raise ValueError(f"depth bin edges must increase, got {edges}")
  align_corners = kwargs.pop("align_corners", True)
  if kwargs:
    raise ValueError(f"evaluate_by_depth: unknown options {sorted(kwargs)}")
  if len(pred_disps) != len(gts):
    raise ValueError(f"{protocol}: {len(pred_disps)} predictions but {len(gts)} ground-truth maps")
  nb = len(edges) - 1
  share, contrib = np.zeros((len(gts), nb)), np.zeros((len(gts), nb))
  err_sum, far_sum, count = np.zeros(nb), np.zeros(nb), np.zeros(nb)
  images = np.zeros(nb, np.int64)
  for i, (disp, gt) in enumerate(zip(pred_disps, gts)):
    gt, pred, mask = _folder_maps(disp, gt, align_corners)
    if not mask.any():
      continue
    gt, pred = gt[mask], pred[mask]
    scaled, _ = scale_and_clamp(gt, pred)  # as eval_folder scores it
    rel = np.abs(scaled - gt) / gt
    for b in range(nb):
      m = (gt >= edges[b]) & (gt < edges[b + 1])
      n = int(m.sum())
      if not n:
        continue
      share[i, b] = n / gt.size
      contrib[i, b] = share[i, b] * float(np.mean(rel[m]))
      err_sum[b] += float(np.sum(rel[m], dtype=np.float64))
      far_sum[b] += float(np.sum(scaled[m] > gt[m]))
      count[b] += n
      images[b] += 1
  return [{"from": edges[b], "to": edges[b + 1], "share": float(share[:, b].mean()),
           "abs_rel": float(err_sum[b] / count[b]) if count[b] else math.nan,
           "too_far": float(far_sum[b] / count[b]) if count[b] else math.nan,
           "contribution": float(contrib[:, b].mean()), "num_images": int(images[b])}
          for b in range(nb)]


def near_limit_share(pred_disps, tolerance: float = 0.01) -> float:
  """The share of network-size pixels whose depth (``disp_to_depth``, no scaling) is within
  ``tolerance`` (relative) of the network's smallest depth ``NETWORK_MIN_DEPTH``: the
  sigmoid saturated at the near end, where the depth can get no nearer and its gradient
  vanishes."""
  depth = disp_to_depth(np.asarray(pred_disps, np.float32))[1]
  return float(np.mean(depth <= np.float32(NETWORK_MIN_DEPTH * (1 + tolerance))))
