"""Metric scale of a relative depth map from the camera's known height above the ground.

Self-supervised monocular depth is known only up to a scale. When the camera's
height above a flat ground is known (KITTI: 1.65 m; the synthetic world:
``SceneConfig.camera_height`` = 1.65 m), each frame's scale follows from the
ground plane: back-project the lower image region, fit a near-horizontal plane
robustly (RANSAC, then a least-squares refit on its inliers), and divide the
known height by the camera's distance to that plane.

Conventions (NumPy, host side):

* ``depth``: ``[H, W]`` z-depth (the camera-frame z of each pixel's point, not
  ray length) in any unit, e.g. the network's ``disp_to_depth`` units (0.1–100).
  A pixel is valid when its depth is finite and > 0 (and below ``max_depth``
  when given); everything else is ignored.
* ``K``: ``[3, 3]`` pixel intrinsics **at the depth map's size**; pixel (row i,
  column j) sees the ray through ``(u, v) = (j, i)``, as ``mono_vifi_jax.warp``.
* Camera axes: x right, y down, z forward. A pixel's point is
  ``X = depth · K⁻¹ [u, v, 1]ᵀ``; the ground lies below the camera, at +y.
* A plane is ``n · X = d`` with a unit normal ``n`` oriented down (``n_y > 0``),
  so ``d`` is the signed camera-to-plane distance: ``d > 0`` for a plane below
  the camera. Its tilt is the angle between ``n`` and the camera's +y axis.
* ``scale = camera_height / d`` in metres per depth unit: ``depth · scale`` is
  metric depth.
* Residual tolerances are relative: ``inlier_tolerance`` is a fraction of the
  median height ``y`` of the region's points below the camera (≈ ``d`` for a
  ground-dominated region), so the fit does not depend on the depth's unit. A
  relative depth error ``e`` moves a ground point off its plane by ``e · d``, so
  the tolerance reads as a relative depth error.

Every failure (too few valid points, no near-horizontal plane, too few inliers,
a plane that is too tilted or not below the camera after the refit) gives
``ok=False``, ``scale=NaN`` and a one-line ``reason``, never a silent number.
"""

import dataclasses
import math
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np

# Defaults of ``scale_from_camera_height``.
BOTTOM_FRACTION = 0.35    # lower 35 % of the rows
CENTER_FRACTION = 1.0     # all columns
# Residual ≤ 10 % of the median point height: a relative depth error of 10 %, about the
# Abs Rel of good KITTI models (a learned ground is rarely within 5 %).
INLIER_TOLERANCE = 0.1
MAX_TILT_DEG = 15.0       # plane normal within 15° of the camera's y axis
MIN_INLIER_FRACTION = 0.3
MIN_POINTS = 100
NUM_ITERATIONS = 200
MAX_POINTS = 20_000       # RANSAC scores a random subset of at most this many points
REFINE_ITERATIONS = 2     # least-squares refits, each on the inliers of the last plane


@dataclasses.dataclass(frozen=True)
class PlaneFit:
  """A near-horizontal plane ``n · X = d`` fitted to 3-D points.

  Attributes:
    ok: whether a plane was found that passes every check.
    reason: why not (empty when ``ok``).
    normal: unit normal ``(n_x, n_y, n_z)`` with ``n_y > 0`` (NaN when none).
    distance: ``d``, the signed camera-to-plane distance in the points' unit.
    tilt_deg: angle between ``normal`` and the camera's +y axis, degrees.
    inliers: bool ``[N]``, the points within the threshold of the final plane.
    rms_residual: RMS of ``n · X − d`` over the inliers, in the points' unit.
  """
  ok: bool
  reason: str
  normal: Tuple[float, float, float]
  distance: float
  tilt_deg: float
  inliers: np.ndarray
  rms_residual: float

  @property
  def num_inliers(self) -> int:
    return int(np.count_nonzero(self.inliers))

  @property
  def inlier_fraction(self) -> float:
    return self.num_inliers / self.inliers.size if self.inliers.size else 0.0


@dataclasses.dataclass(frozen=True)
class MetricScale:
  """The metric scale of one depth map and the quality of its ground-plane fit.

  Attributes:
    scale: metres per depth unit (``camera_height / distance``); NaN when not ok.
    ok: whether the ground plane was found.
    reason: why not (empty when ``ok``).
    camera_height: the known height, metres.
    num_points: valid points of the ground region.
    num_inliers: points within the tolerance of the fitted plane.
    inlier_fraction: ``num_inliers / num_points``.
    rms_residual: RMS point-to-plane residual of the inliers, in the depth's unit.
    normal: the plane's unit normal (camera axes, ``n_y > 0``).
    distance: fitted camera-to-plane distance, in the depth's unit.
    tilt_deg: angle between the normal and the camera's +y axis, degrees.
  """
  scale: float
  ok: bool
  reason: str
  camera_height: float
  num_points: int
  num_inliers: int
  inlier_fraction: float
  rms_residual: float
  normal: Tuple[float, float, float]
  distance: float
  tilt_deg: float

  def to_dict(self) -> Dict[str, Any]:
    """A JSON-ready dict (tuples as lists; NaN stays NaN, ``metrics.dump_json`` nulls it)."""
    out = dataclasses.asdict(self)
    out["normal"] = list(self.normal)
    return out


_NAN3 = (math.nan, math.nan, math.nan)


def _failed_plane(reason: str, num_points: int) -> PlaneFit:
  return PlaneFit(False, reason, _NAN3, math.nan, math.nan, np.zeros(num_points, bool), math.nan)


def _check_fraction(value: float, what: str) -> None:
  if not (0.0 < value <= 1.0):
    raise ValueError(f"{what} must be in (0, 1], got {value}")


# ----------------------------------------------------------------------------
# Back-projection
# ----------------------------------------------------------------------------

def ground_region_mask(height: int, width: int, bottom_fraction: float = BOTTOM_FRACTION,
                       center_fraction: float = CENTER_FRACTION) -> np.ndarray:
  """Boolean ``[height, width]`` mask of the region where the ground is expected.

  Args:
    height, width: the depth map's size.
    bottom_fraction: fraction of the rows kept, from the bottom (``ceil``).
    center_fraction: fraction of the columns kept, centred (``ceil``); 1 = all.

  Returns:
    True on the lowest ``ceil(bottom_fraction · height)`` rows within the
    central ``ceil(center_fraction · width)`` columns.
  """
  _check_fraction(bottom_fraction, "bottom_fraction")
  _check_fraction(center_fraction, "center_fraction")
  rows = int(math.ceil(bottom_fraction * height))
  cols = int(math.ceil(center_fraction * width))
  left = (width - cols) // 2
  mask = np.zeros((height, width), bool)
  mask[height - rows:, left:left + cols] = True
  return mask


def _check_intrinsics(K) -> np.ndarray:
  K = np.asarray(K, np.float64)
  if K.shape != (3, 3):
    raise ValueError(f"K must be [3, 3] pixel intrinsics, got shape {K.shape}")
  if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
    raise ValueError(f"K must be finite pinhole intrinsics with fx, fy > 0, got {K.tolist()} "
                     "(a split without intrinsics?)")
  return K


def backproject(depth, K, mask=None, max_depth: Optional[float] = None) -> np.ndarray:
  """3-D camera-frame points of the valid pixels of a depth map.

  Args:
    depth: ``[H, W]`` z-depth, any unit (see the module docstring).
    K: ``[3, 3]`` pixel intrinsics at ``[H, W]``.
    mask: optional bool ``[H, W]``, the pixels to use.
    max_depth: optional upper bound; deeper pixels (sky, far clip) are dropped.

  Returns:
    float64 ``[N, 3]`` points ``(x, y, z)`` (x right, y down, z forward) of the
    pixels with finite depth > 0 (and < ``max_depth``) inside ``mask``, in
    row-major pixel order.
  """
  depth = np.asarray(depth)
  if depth.ndim != 2:
    raise ValueError(f"depth must be an [H, W] map, got shape {depth.shape}")
  K = _check_intrinsics(K)
  valid = np.isfinite(depth) & (depth > 0)
  if max_depth is not None:
    valid &= depth < max_depth
  if mask is not None:
    mask = np.asarray(mask, bool)
    if mask.shape != depth.shape:
      raise ValueError(f"mask has shape {mask.shape}, expected the depth's {depth.shape}")
    valid &= mask
  v, u = np.nonzero(valid)
  z = depth[v, u].astype(np.float64)
  rays = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]).astype(np.float64))  # [3, N]
  return (rays * z).T


def ground_points(depth, K, bottom_fraction: float = BOTTOM_FRACTION,
                  center_fraction: float = CENTER_FRACTION,
                  max_depth: Optional[float] = None) -> np.ndarray:
  """``backproject`` of the lower image region (``ground_region_mask``): ``[N, 3]``."""
  depth = np.asarray(depth)
  if depth.ndim != 2:
    raise ValueError(f"depth must be an [H, W] map, got shape {depth.shape}")
  mask = ground_region_mask(*depth.shape, bottom_fraction, center_fraction)
  return backproject(depth, K, mask, max_depth)


# ----------------------------------------------------------------------------
# Plane fit
# ----------------------------------------------------------------------------

def _tilt_deg(normal) -> float:
  return float(np.degrees(np.arccos(np.clip(abs(normal[1]), 0.0, 1.0))))


def least_squares_plane(points) -> Tuple[np.ndarray, float]:
  """Total-least-squares plane of ``[N, 3]`` points (N ≥ 3): ``(n, d)``, ``n_y ≥ 0``.

  ``n`` is the direction of least variance of the centred points (SVD) and
  ``d = n · centroid``, so ``n · X = d`` minimises the squared orthogonal
  residuals.
  """
  points = np.asarray(points, np.float64)
  if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
    raise ValueError(f"least_squares_plane needs [N >= 3, 3] points, got shape {points.shape}")
  centroid = points.mean(axis=0)
  _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
  n = vt[-1]
  if n[1] < 0:
    n = -n
  return n, float(n @ centroid)


def fit_ground_plane(points, threshold: float, *, rng: Optional[np.random.Generator] = None,
                     max_tilt_deg: float = MAX_TILT_DEG,
                     min_inlier_fraction: float = MIN_INLIER_FRACTION,
                     num_iterations: int = NUM_ITERATIONS, max_points: int = MAX_POINTS,
                     refine_iterations: int = REFINE_ITERATIONS) -> PlaneFit:
  """Robust fit of a near-horizontal plane below the camera.

  RANSAC: ``num_iterations`` planes through 3 random points (of at most
  ``max_points`` of them), keeping only those tilted at most ``max_tilt_deg``
  from the camera's y axis and below the camera (``d > 0``); the one with the
  most points within ``threshold`` wins. Then ``refine_iterations``
  least-squares refits (``least_squares_plane``), each on the inliers (all
  points) of the previous plane. The refitted plane is checked again.

  Args:
    points: ``[N, 3]`` camera-frame points (x right, y down, z forward).
    threshold: inlier distance ``|n · X − d|``, in the points' unit (> 0).
    rng: the random stream (default: ``np.random.default_rng(0)``).
    max_tilt_deg: largest angle between the normal and +y, degrees.
    min_inlier_fraction: fewest inliers, as a fraction of N, to accept a plane.
    num_iterations: RANSAC samples.
    max_points: RANSAC scores a random subset of this many points at most.
    refine_iterations: least-squares refits after RANSAC (0 = none).

  Returns:
    a ``PlaneFit``; ``ok=False`` with a reason when no plane passes.
  """
  points = np.asarray(points, np.float64)
  if points.ndim != 2 or points.shape[1] != 3:
    raise ValueError(f"points must be [N, 3], got shape {points.shape}")
  if not (threshold > 0 and math.isfinite(threshold)):
    raise ValueError(f"threshold must be finite and > 0, got {threshold}")
  if not 0.0 < max_tilt_deg < 90.0:
    raise ValueError(f"max_tilt_deg must be in (0, 90), got {max_tilt_deg}")
  _check_fraction(min_inlier_fraction, "min_inlier_fraction")
  if num_iterations < 1:
    raise ValueError(f"num_iterations must be >= 1, got {num_iterations}")
  rng = np.random.default_rng(0) if rng is None else rng
  n_all = len(points)
  if n_all < 3:
    return _failed_plane(f"too few points for a plane: {n_all}", n_all)
  need = min_inlier_fraction * n_all
  cos_max = math.cos(math.radians(max_tilt_deg))

  sample = points
  if n_all > max_points:
    sample = points[rng.choice(n_all, max_points, replace=False)]
  idx = rng.integers(0, len(sample), (num_iterations, 3))
  p0, p1, p2 = sample[idx[:, 0]], sample[idx[:, 1]], sample[idx[:, 2]]
  normals = np.cross(p1 - p0, p2 - p0)
  length = np.linalg.norm(normals, axis=1)
  spread = np.max(np.linalg.norm(sample - np.median(sample, axis=0), axis=1))
  good = length > 1e-12 * max(spread, 1e-300) ** 2  # not three (nearly) collinear points
  normals = normals / np.where(good, length, 1.0)[:, None]
  normals *= np.where(normals[:, 1] < 0, -1.0, 1.0)[:, None]
  offsets = np.einsum("ij,ij->i", normals, p0)
  level = good & (normals[:, 1] >= cos_max)
  below = level & (offsets > 0)
  if not below.any():
    why = ("every sampled plane lies above the camera" if level.any() else
           f"every sampled plane tilts more than {max_tilt_deg:g} deg from the camera's y axis")
    return _failed_plane(f"no near-horizontal plane below the camera: {why}", n_all)
  normals, offsets = normals[below], offsets[below]
  counts = np.zeros(len(normals), np.int64)
  for start in range(0, len(normals), 64):  # bounded memory: [sample, 64] residuals
    res = np.abs(sample @ normals[start:start + 64].T - offsets[start:start + 64])
    counts[start:start + 64] = np.count_nonzero(res <= threshold, axis=0)
  best = int(np.argmax(counts))
  n, d = normals[best], float(offsets[best])

  inliers = np.abs(points @ n - d) <= threshold
  for _ in range(refine_iterations):
    if np.count_nonzero(inliers) < 3:
      break
    n, d = least_squares_plane(points[inliers])
    inliers = np.abs(points @ n - d) <= threshold
  count = int(np.count_nonzero(inliers))
  tilt = _tilt_deg(n)
  rms = float(np.sqrt(np.mean((points[inliers] @ n - d) ** 2))) if count else math.nan
  fit = PlaneFit(True, "", tuple(float(v) for v in n), d, tilt, inliers, rms)
  if count < need:
    reason = (f"no plane with enough inliers: the best near-horizontal plane has "
              f"{count}/{n_all} ({count / n_all:.0%}), need {min_inlier_fraction:.0%}")
  elif tilt > max_tilt_deg:
    reason = (f"plane too tilted: {tilt:.1f} deg from the camera's y axis after the refit, "
              f"max {max_tilt_deg:g}")
  elif d <= 0:
    reason = f"plane not below the camera: distance {d:.4g} after the refit"
  else:
    return fit
  return dataclasses.replace(fit, ok=False, reason=reason)


# ----------------------------------------------------------------------------
# Scale
# ----------------------------------------------------------------------------

def scale_from_camera_height(depth, K, camera_height: float, *,
                             bottom_fraction: float = BOTTOM_FRACTION,
                             center_fraction: float = CENTER_FRACTION,
                             inlier_tolerance: float = INLIER_TOLERANCE,
                             max_tilt_deg: float = MAX_TILT_DEG,
                             min_inlier_fraction: float = MIN_INLIER_FRACTION,
                             min_points: int = MIN_POINTS, num_iterations: int = NUM_ITERATIONS,
                             max_points: int = MAX_POINTS, max_depth: Optional[float] = None,
                             rng: Optional[np.random.Generator] = None) -> MetricScale:
  """Metric scale of a depth map from the camera's height above a flat ground.

  Back-projects the lower ``bottom_fraction`` of the rows (central
  ``center_fraction`` of the columns), fits the ground plane (``fit_ground_plane``
  with threshold ``inlier_tolerance ·`` the median ``y`` of the points below the
  camera) and returns ``camera_height / d``.

  Args:
    depth: ``[H, W]`` z-depth in any unit (e.g. the network's), > 0 where valid.
    K: ``[3, 3]`` pixel intrinsics at ``[H, W]``.
    camera_height: the camera's height above the ground, metres (> 0).
    bottom_fraction, center_fraction: the ground region (``ground_region_mask``).
    inlier_tolerance: inlier residual as a fraction of the median point height.
    max_tilt_deg, min_inlier_fraction, num_iterations, max_points: of the fit.
    min_points: fewest valid points in the region to attempt a fit.
    max_depth: optional; deeper pixels are not used (e.g. the far clip).
    rng: the RANSAC stream (default: ``np.random.default_rng(0)``, so a frame
      always gets the same answer).

  Returns:
    a ``MetricScale``; ``ok=False``, ``scale=NaN`` and a reason when no plane fits.
  """
  if not (camera_height > 0 and math.isfinite(camera_height)):
    raise ValueError(f"camera_height must be a finite height > 0 in metres, got {camera_height}")
  if not 0 < inlier_tolerance < 1:
    raise ValueError(f"inlier_tolerance must be in (0, 1), got {inlier_tolerance}")
  points = ground_points(depth, K, bottom_fraction, center_fraction, max_depth)
  n = len(points)

  def failed(reason: str, fit: Optional[PlaneFit] = None) -> MetricScale:
    if fit is None:
      return MetricScale(math.nan, False, reason, float(camera_height), n, 0, 0.0, math.nan,
                         _NAN3, math.nan, math.nan)
    return MetricScale(math.nan, False, reason, float(camera_height), n, fit.num_inliers,
                       fit.inlier_fraction, fit.rms_residual, fit.normal, fit.distance,
                       fit.tilt_deg)

  if n < min_points:
    return failed(f"too few valid points: {n} in the ground region (lowest "
                  f"{bottom_fraction:.0%} of the rows), need {min_points}")
  heights = points[:, 1][points[:, 1] > 0]
  if heights.size < min_points:
    return failed(f"too few points below the camera: {heights.size} of the region's {n}, "
                  f"need {min_points}")
  threshold = inlier_tolerance * float(np.median(heights))
  fit = fit_ground_plane(points, threshold, rng=rng, max_tilt_deg=max_tilt_deg,
                         min_inlier_fraction=min_inlier_fraction,
                         num_iterations=num_iterations, max_points=max_points)
  if not fit.ok:
    return failed(fit.reason, fit)
  return MetricScale(float(camera_height) / fit.distance, True, "", float(camera_height), n,
                     fit.num_inliers, fit.inlier_fraction, fit.rms_residual, fit.normal,
                     fit.distance, fit.tilt_deg)


def scale_statistics(scales: Sequence[float]) -> Dict[str, Any]:
  """Spread of per-frame scales (e.g. along a sequence), over the frames that fit.

  Args:
    scales: per-frame ``MetricScale.scale`` values; NaN (a failed fit) counts
      as a failure and is left out of the statistics.

  Returns:
    ``{"num_frames", "num_failed", "failed_fraction", "mean", "std", "cv",
    "median", "min", "max"}``: ``std`` is unbiased, ``cv = std / mean``; NaN
    where undefined (no fitted frame, or one for ``std``/``cv``).
  """
  all_values = np.asarray(list(scales), np.float64).ravel()
  values = all_values[np.isfinite(all_values)]
  total = all_values.size
  out: Dict[str, Any] = {"num_frames": total, "num_failed": total - values.size,
                         "failed_fraction": (total - values.size) / total if total else math.nan}
  if values.size == 0:
    out.update(mean=math.nan, std=math.nan, cv=math.nan, median=math.nan, min=math.nan,
               max=math.nan)
    return out
  mean = float(values.mean())
  std = float(values.std(ddof=1)) if values.size > 1 else math.nan
  out.update(mean=mean, std=std, cv=std / mean, median=float(np.median(values)),
             min=float(values.min()), max=float(values.max()))
  return out


def format_statistics(stats: Dict[str, Any], unit: str = "m/unit") -> str:
  """One line: ``mean | std | CV | failed n/N (p%)`` of ``scale_statistics``."""
  return (f"mean {stats['mean']:.4g} {unit} | std {stats['std']:.3g} | CV {stats['cv']:.1%} | "
          f"failed {stats['num_failed']}/{stats['num_frames']} ({stats['failed_fraction']:.1%})")
