"""Depth metrics, torch.median's lower median, median scaling and the accumulator."""

import json
import math

import numpy as np
import pytest

from mono_vifi_jax.evaluation import metrics
from torch_ref import torch


def _torch_errors(gt, pred, log10=False):
  """The reference formulas written with torch primitives (float32)."""
  g, p = torch.from_numpy(gt), torch.from_numpy(pred)
  thresh = torch.max(g / p, p / g)
  log = torch.log10 if log10 else torch.log
  return {
      "abs_rel": torch.mean(torch.abs(g - p) / g).item(),
      "sq_rel": torch.mean((g - p) ** 2 / g).item(),
      "rmse": torch.sqrt(((g - p) ** 2).mean()).item(),
      "rmse_log": torch.sqrt(((log(g) - log(p)) ** 2).mean()).item(),
      "a1": (thresh < 1.25).float().mean().item(),
      "a2": (thresh < 1.25 ** 2).float().mean().item(),
      "a3": (thresh < 1.25 ** 3).float().mean().item(),
  }


def test_errors_hand_computed():
  gt = np.array([1.0, 2.0, 4.0])
  pred = np.array([2.0, 2.0, 2.0])
  e = metrics.compute_depth_errors(gt, pred)
  assert e["abs_rel"] == pytest.approx((1 + 0 + 0.5) / 3)
  assert e["sq_rel"] == pytest.approx((1 + 0 + 1) / 3)
  assert e["rmse"] == pytest.approx(math.sqrt(5 / 3))
  assert e["rmse_log"] == pytest.approx(math.log(2) * math.sqrt(2 / 3))
  # max(g/p, p/g) = 2, 1, 2: only the middle pixel is within every threshold.
  assert (e["a1"], e["a2"], e["a3"]) == pytest.approx((1 / 3, 1 / 3, 1 / 3))


def test_accuracy_thresholds_hand_computed():
  gt = np.ones(4)
  pred = np.array([1.0, 1.2, 1.5, 1.9])  # ratios below 1.25, 1.5625, 1.953125
  e = metrics.compute_depth_errors(gt, pred)
  assert (e["a1"], e["a2"], e["a3"]) == (0.5, 0.75, 1.0)
  # The threshold is symmetric: under-estimates by the same ratio count alike.
  e_inv = metrics.compute_depth_errors(gt, 1.0 / pred)
  assert (e_inv["a1"], e_inv["a2"], e_inv["a3"]) == (0.5, 0.75, 1.0)


def test_log10_variant():
  gt = np.array([1.0, 10.0, 100.0])
  pred = np.array([10.0, 10.0, 10.0])
  e = metrics.compute_depth_errors(gt, pred, log10=True)
  assert e["rmse_log"] == pytest.approx(math.sqrt(2 / 3))  # log10 differences -1, 0, 1
  e_ln = metrics.compute_depth_errors(gt, pred)
  assert e_ln["rmse_log"] == pytest.approx(e["rmse_log"] * math.log(10))
  for k in ("abs_rel", "sq_rel", "rmse", "a1", "a2", "a3"):
    assert e[k] == e_ln[k]


@pytest.mark.parametrize("log10", [False, True])
def test_errors_match_torch_formulas(rng, log10):
  gt = rng.uniform(1.0, 80.0, 5000).astype(np.float32)
  pred = (gt * rng.lognormal(0.0, 0.3, gt.shape)).astype(np.float32)
  ours = metrics.compute_depth_errors(gt, pred, log10=log10)
  ref = _torch_errors(gt, pred, log10=log10)
  for k in metrics.METRIC_NAMES:
    assert ours[k] == pytest.approx(ref[k], rel=2e-5, abs=1e-6), k


def test_lower_median():
  assert metrics.lower_median([1, 2, 3, 4]) == 2
  assert metrics.lower_median([4, 3, 2, 1, 10, 0]) == 2
  assert metrics.lower_median([3, 1, 2]) == 2
  assert metrics.lower_median(np.array([[5.0]])) == 5.0
  assert np.median([1, 2, 3, 4]) == 2.5  # why a dedicated function is needed


def test_lower_median_matches_torch(rng):
  for n in (1, 2, 7, 10, 1000):
    x = rng.standard_normal(n).astype(np.float32)
    assert metrics.lower_median(x) == torch.median(torch.from_numpy(x)).item()


def test_lower_median_empty():
  with pytest.raises(ValueError, match="empty"):
    metrics.lower_median([])


def test_median_scaling_is_scale_invariant(rng):
  gt = rng.uniform(2.0, 60.0, 999).astype(np.float32)
  pred = (gt * rng.lognormal(0.0, 0.2, gt.shape)).astype(np.float32)
  scaled, ratio = metrics.median_scale(gt, pred)
  scaled_2, ratio_2 = metrics.median_scale(gt, pred * np.float32(7.5))
  assert ratio == pytest.approx(ratio_2 * 7.5, rel=1e-6)
  np.testing.assert_allclose(scaled, scaled_2, rtol=1e-6)
  assert metrics.lower_median(scaled) == pytest.approx(metrics.lower_median(gt), rel=1e-6)


def test_ratio_stats_matches_torch():
  ratios = [1.0, 2.0, 3.0, 4.0]
  med, std = metrics.ratio_stats(ratios)
  t = torch.tensor(ratios)
  assert med == torch.median(t).item() == 2.0  # lower median
  assert std == pytest.approx(torch.std(t / torch.median(t)).item(), rel=1e-6)  # unbiased
  assert math.isnan(metrics.ratio_stats([3.0])[1])
  assert all(math.isnan(v) for v in metrics.ratio_stats([]))


def test_accumulator_table_and_json():
  acc = metrics.MetricAccumulator("kitti/single")
  e1 = metrics.compute_depth_errors([1.0, 2.0], [1.0, 2.0])
  e2 = metrics.compute_depth_errors([1.0, 2.0], [2.0, 4.0])
  acc.add({**e1, "ratio": 1.5, "num_valid": 2}, name="a")
  acc.add({**e2, "ratio": np.float32(2.5), "num_valid": 2}, name="b")
  acc.skip("c")
  table = acc.table()
  assert table["num_images"] == 2 and table["num_skipped"] == 1
  assert table["metrics"]["abs_rel"] == pytest.approx((0.0 + 1.0) / 2)
  assert table["metrics"]["a1"] == pytest.approx(0.5)
  assert table["ratio_median"] == 1.5  # lower median of two
  blob = acc.to_json()
  text = json.dumps(blob, allow_nan=False)  # strict JSON: no NaN
  back = json.loads(text)
  assert [e["name"] for e in back["per_image"]] == ["a", "b"]
  assert back["per_image"][1]["ratio"] == 2.5 and back["skipped"] == ["c"]
  one = metrics.MetricAccumulator()
  one.add({**e1, "ratio": 1.0})
  assert one.to_json()["ratio_std"] is None  # NaN std of one ratio becomes null
  with pytest.raises(ValueError, match="lacks the metrics"):
    one.add({"abs_rel": 0.1})


def test_format_table():
  means = {k: 0.1 * i for i, k in enumerate(metrics.METRIC_NAMES)}
  text = metrics.format_table(means, (1.2346, 0.0567), "title")
  lines = text.splitlines()
  assert lines[0] == "title"
  assert lines[1] == " Scaling ratios | med: 1.235 | std: 0.057"
  assert lines[2].split("|")[0].strip() == "abs_rel"
  assert lines[3].split("|")[3].strip() == "0.300"


def test_errors_reject_bad_input():
  with pytest.raises(ValueError, match="same number"):
    metrics.compute_depth_errors([1.0, 2.0], [1.0])
  with pytest.raises(ValueError, match="no valid pixels"):
    metrics.compute_depth_errors([], [])
