"""Depth error metrics, median scaling and a per-split accumulator (NumPy, host).

Everything here runs on the host on flat arrays of *valid* pixels: the
protocols (``evaluation.protocols``) decide which pixels count, then call
``compute_depth_errors``. Depths are metres (or any common unit); ``gt`` and
``pred`` must be strictly positive.

Conventions that differ from NumPy defaults (docs/conventions.md §9):

* ``lower_median`` is ``torch.median``: the *lower* of the two middle elements
  for an even count (``[1, 2, 3, 4] -> 2``), never their mean.
* The scale-ratio spread is ``std(ratios / median(ratios))`` with Bessel's
  correction (``torch.std`` is unbiased).
* The metrics are computed in float64 from the float32 inputs; the reference
  accumulates in float32, a difference of ~1e-7 relative.
"""

import json
import math
from typing import Any, Dict, Iterable, List, Mapping, Optional, Tuple

import numpy as np

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
# The three accuracy thresholds a_k: max(g/p, p/g) < DELTA ** k.
DELTA = 1.25


def lower_median(x) -> float:
  """``torch.median`` of all elements: the lower middle value for even counts.

  Args:
    x: array of any shape with at least one element.

  Returns:
    the element of rank ``(n - 1) // 2`` in ascending order, as a float.
  """
  flat = np.asarray(x).ravel()
  if flat.size == 0:
    raise ValueError("lower_median of an empty array (no valid ground-truth pixels?)")
  k = (flat.size - 1) // 2
  return float(np.partition(flat, k)[k])


def compute_depth_errors(gt, pred, log10: bool = False) -> Dict[str, float]:
  """The seven standard depth metrics over corresponding valid pixels.

  ``abs_rel = mean(|g - p| / g)``, ``sq_rel = mean((g - p)^2 / g)``,
  ``rmse = sqrt(mean((g - p)^2))``, ``rmse_log = sqrt(mean((log g - log p)^2))``
  and ``a_k = mean(max(g/p, p/g) < 1.25^k)`` for k = 1, 2, 3.

  Args:
    gt: ground-truth depths, any shape, all > 0.
    pred: predicted depths, same shape, all > 0.
    log10: use log10 in ``rmse_log`` (the Make3D table's column); natural
      log otherwise (KITTI, Cityscapes).

  Returns:
    ``{name: float}`` for ``METRIC_NAMES``.
  """
  g = np.asarray(gt, np.float64).ravel()
  p = np.asarray(pred, np.float64).ravel()
  if g.shape != p.shape:
    raise ValueError(f"gt and pred must have the same number of pixels, got {g.size} and {p.size}")
  if g.size == 0:
    raise ValueError("no valid pixels to evaluate")
  thresh = np.maximum(g / p, p / g)
  log = np.log10 if log10 else np.log
  diff = g - p
  return {
      "abs_rel": float(np.mean(np.abs(diff) / g)),
      "sq_rel": float(np.mean(diff ** 2 / g)),
      "rmse": float(np.sqrt(np.mean(diff ** 2))),
      "rmse_log": float(np.sqrt(np.mean((log(g) - log(p)) ** 2))),
      "a1": float(np.mean(thresh < DELTA)),
      "a2": float(np.mean(thresh < DELTA ** 2)),
      "a3": float(np.mean(thresh < DELTA ** 3)),
  }


def median_ratio(gt, pred) -> float:
  """``lower_median(gt) / lower_median(pred)``, in float32 as the reference."""
  return float(np.float32(lower_median(gt)) / np.float32(lower_median(pred)))


def median_scale(gt, pred) -> Tuple[np.ndarray, float]:
  """Scales ``pred`` so that its (lower) median equals that of ``gt``.

  Returns:
    ``(pred * ratio, ratio)`` with ``pred`` cast to float32.
  """
  ratio = median_ratio(gt, pred)
  return np.asarray(pred, np.float32) * np.float32(ratio), ratio


def ratio_stats(ratios: Iterable[float]) -> Tuple[float, float]:
  """``(median, std(ratios / median))`` of per-image scale ratios.

  The median is the lower median and the std is unbiased (``torch.std``), so
  one ratio gives a NaN std and no ratios give ``(nan, nan)``.
  """
  r = np.asarray(list(ratios), np.float64)
  if r.size == 0:
    return math.nan, math.nan
  med = lower_median(r)
  std = float(np.std(r / med, ddof=1)) if r.size > 1 else math.nan
  return med, std


def _json_float(v: Any) -> Any:
  """NaN and infinities are not JSON; store them as null."""
  if isinstance(v, (float, np.floating)):
    v = float(v)
    return v if math.isfinite(v) else None
  if isinstance(v, (np.integer,)):
    return int(v)
  if isinstance(v, Mapping):
    return {str(k): _json_float(x) for k, x in v.items()}
  if isinstance(v, (list, tuple)):
    return [_json_float(x) for x in v]
  return v


class MetricAccumulator:
  """Collects per-image results of one (dataset, model) evaluation.

  ``add`` takes the dict ``protocols`` return (``compute_depth_errors``' keys
  plus optional ``ratio``, ``num_valid``); ``table`` gives the mean of every
  metric over images (each image weighs the same, as the reference) and the
  median/std of the scale ratios.
  """

  def __init__(self, name: str = ""):
    self.name = name
    self.per_image: List[Dict[str, Any]] = []
    self.skipped: List[Any] = []  # images with no valid pixel (e.g. an empty region)

  def __len__(self) -> int:
    return len(self.per_image)

  def add(self, result: Mapping[str, Any], **info) -> None:
    """Records one image: its metrics (``METRIC_NAMES``), ``ratio`` and any ``info``."""
    missing = [k for k in METRIC_NAMES if k not in result]
    if missing:
      raise ValueError(f"result lacks the metrics {missing}")
    entry = {"index": len(self.per_image)}
    entry.update(info)
    entry.update({k: float(v) if isinstance(v, (float, np.floating)) else v
                  for k, v in result.items()})
    self.per_image.append(entry)

  def skip(self, what: Any) -> None:
    """Records an image that had no valid pixel (it does not enter the means)."""
    self.skipped.append(what)

  def ratios(self) -> List[float]:
    return [e["ratio"] for e in self.per_image if e.get("ratio") is not None]

  def means(self) -> Dict[str, float]:
    """Mean of each metric over the images (NaN when empty)."""
    if not self.per_image:
      return {k: math.nan for k in METRIC_NAMES}
    return {k: float(np.mean([e[k] for e in self.per_image])) for k in METRIC_NAMES}

  def table(self) -> Dict[str, Any]:
    """``{"metrics": {name: mean}, "ratio_median", "ratio_std", "num_images"}``."""
    med, std = ratio_stats(self.ratios())
    return {"metrics": self.means(), "ratio_median": med, "ratio_std": std,
            "num_images": len(self.per_image), "num_skipped": len(self.skipped)}

  def to_json(self) -> Dict[str, Any]:
    """The table and every per-image entry, JSON-safe (NaN -> null)."""
    return _json_float({"name": self.name, **self.table(), "skipped": self.skipped,
                        "per_image": self.per_image})


def format_table(means: Mapping[str, float], ratio: Optional[Tuple[float, float]] = None,
                 title: str = "") -> str:
  """The reference's printout: a header row of metric names and a row of means."""
  lines = []
  if title:
    lines.append(title)
  if ratio is not None:
    lines.append(f" Scaling ratios | med: {ratio[0]:0.3f} | std: {ratio[1]:0.3f}")
  lines.append(("{:>8} | " * len(METRIC_NAMES)).format(*METRIC_NAMES))
  lines.append(("{: 8.3f} | " * len(METRIC_NAMES)).format(*[means[k] for k in METRIC_NAMES]))
  return "\n".join(lines)


def dump_json(obj: Any, path: str) -> None:
  """Writes ``obj`` as indented JSON with NaN/inf replaced by null."""
  with open(path, "w") as f:
    json.dump(_json_float(obj), f, indent=2)
