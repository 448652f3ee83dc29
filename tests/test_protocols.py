"""Benchmark protocols: resizes vs PyTorch, exactly which pixels count, scaling, post-processing."""

import numpy as np
import pytest

from mono_vifi_jax import warp
from mono_vifi_jax.evaluation import metrics, protocols
from torch_ref import F, torch

KITTI_SHAPE = (375, 1242)
NET = (64, 192)


def _torch_scaled(disp):
  return 1 / 100 + (1 / 0.1 - 1 / 100) * torch.from_numpy(disp)


def _torch_score(gt, pred, lo, hi, log10=False, lower_clamp=True):
  ratio = torch.median(gt) / torch.median(pred)
  pred = pred * ratio
  if lower_clamp:
    pred = torch.clamp(pred, lo, hi)
  else:
    pred[pred > hi] = hi
  thresh = torch.max(gt / pred, pred / gt)
  log = torch.log10 if log10 else torch.log
  return {"abs_rel": torch.mean(torch.abs(gt - pred) / gt).item(),
          "sq_rel": torch.mean((gt - pred) ** 2 / gt).item(),
          "rmse": torch.sqrt(((gt - pred) ** 2).mean()).item(),
          "rmse_log": torch.sqrt(((log(gt) - log(pred)) ** 2).mean()).item(),
          "a1": (thresh < 1.25).float().mean().item(),
          "a2": (thresh < 1.25 ** 2).float().mean().item(),
          "a3": (thresh < 1.25 ** 3).float().mean().item(),
          "ratio": ratio.item(), "num_valid": int(gt.numel())}


def _torch_kitti(disp, gt_np, split, align_corners=True):
  """evaluate_depth.py's test_kitti for one image, from torch primitives."""
  gt = torch.from_numpy(gt_np)
  h, w = gt.shape
  d = F.interpolate(_torch_scaled(disp)[None, None], (h, w), mode="bilinear",
                    align_corners=align_corners)
  pred = 1 / d[0, 0]
  if split == "eigen":
    mask = (gt > 1e-3) & (gt < 80)
    crop = torch.zeros_like(mask)
    crop[int(0.40810811 * h):int(0.99189189 * h), int(0.03594771 * w):int(0.96405229 * w)] = 1
    mask = mask & crop
  else:
    mask = gt > 0
  return _torch_score(gt[mask], pred[mask], 1e-3, 80)


def _assert_result(ours, ref):
  assert ours["num_valid"] == ref["num_valid"]
  assert ours["ratio"] == pytest.approx(ref["ratio"], rel=1e-6)
  for k in metrics.METRIC_NAMES:
    assert ours[k] == pytest.approx(ref[k], rel=2e-5, abs=1e-6), k


def _sparse_kitti_gt(rng, fraction=0.05):
  gt = np.zeros(KITTI_SHAPE, np.float32)
  hit = rng.random(KITTI_SHAPE) < fraction
  gt[hit] = rng.uniform(0.5, 95.0, hit.sum())
  return gt


# ----------------------------------------------------------------------------
# Host resizes
# ----------------------------------------------------------------------------

@pytest.mark.parametrize("align_corners", [True, False])
@pytest.mark.parametrize("size", [KITTI_SHAPE, (768, 2048), (32, 40), (21, 305)])
def test_resize_bilinear_matches_torch_and_warp(rng, align_corners, size):
  x = rng.uniform(0.01, 10.0, NET).astype(np.float32)
  ours = protocols.resize_bilinear(x, size, align_corners)
  ref = F.interpolate(torch.from_numpy(x)[None, None], size, mode="bilinear",
                      align_corners=align_corners)[0, 0].numpy()
  # PyTorch's CPU kernel rounds differently from the CUDA formula that this (and
  # warp) follows: a float32 ulp of the source coordinate (~1e-5 at x = 128)
  # times a pixel step of up to 10 gives up to ~1e-4.
  np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-4)
  jx = np.asarray(warp.resize_bilinear(x[None, ..., None], size, align_corners))[0, ..., 0]
  np.testing.assert_allclose(ours, jx, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("in_size,out_size", [((192, 640), (21, 305)), ((64, 192), (21, 305)),
                                              ((10, 10), (3, 3)), ((7, 9), (14, 27))])
def test_resize_nearest_matches_torch_floor_rule(rng, in_size, out_size):
  x = rng.standard_normal(in_size).astype(np.float32)
  ours = protocols.resize_nearest(x, out_size)
  ref = F.interpolate(torch.from_numpy(x)[None, None], out_size, mode="nearest")[0, 0].numpy()
  np.testing.assert_array_equal(ours, ref)
  np.testing.assert_array_equal(
      ours, np.asarray(warp.resize_nearest(x[None, ..., None], out_size))[0, ..., 0])


def test_nearest_indices_hand_computed():
  np.testing.assert_array_equal(protocols.nearest_indices(10, 3), [0, 3, 6])  # G7
  np.testing.assert_array_equal(protocols.nearest_indices(4, 8), [0, 0, 1, 1, 2, 2, 3, 3])


def test_disp_to_depth_range():
  scaled, depth = protocols.disp_to_depth(np.array([0.0, 1.0, 0.5], np.float32))
  np.testing.assert_allclose(scaled, [0.01, 10.0, 0.01 + 9.99 / 2], rtol=1e-6)
  np.testing.assert_allclose(depth, [100.0, 0.1, 1 / (0.01 + 9.99 / 2)], rtol=1e-6)


# ----------------------------------------------------------------------------
# KITTI
# ----------------------------------------------------------------------------

def test_garg_crop_at_kitti_size():
  mask = protocols.garg_crop_mask(*KITTI_SHAPE)
  rows, cols = np.nonzero(mask)
  assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (153, 371, 44, 1197)
  assert mask.sum() == (371 - 153) * (1197 - 44)


def test_kitti_eigen_counts_exactly_the_masked_pixels():
  gt = np.zeros(KITTI_SHAPE, np.float32)
  counted = {(153, 44): 10.0, (370, 1196): 20.0, (200, 600): 79.9, (300, 100): 1e-2}
  ignored = {(152, 600): 10.0, (371, 600): 10.0, (200, 43): 10.0, (200, 1197): 10.0,
             (250, 500): 80.0, (250, 501): 1e-3, (260, 700): 95.0}
  for (r, c), v in {**counted, **ignored}.items():
    gt[r, c] = v
  mask = protocols.kitti_eigen_mask(gt)
  assert set(zip(*np.nonzero(mask))) == set(counted)
  # A constant disparity gives a constant depth: after median scaling every
  # prediction is the lower median of the counted GT (10.0 of 0.01, 10, 20, 79.9).
  res = protocols.eval_kitti_eigen(np.full(NET, 0.3, np.float32), gt)
  g = np.array(sorted(counted.values()), np.float32)
  expected = metrics.compute_depth_errors(g, np.full(4, 10.0, np.float32))
  assert res["num_valid"] == 4
  for k in metrics.METRIC_NAMES:
    assert res[k] == pytest.approx(expected[k], rel=1e-5)


def test_kitti_benchmark_mask_has_no_crop_and_no_cap():
  gt = np.zeros(KITTI_SHAPE, np.float32)
  gt[0, 0], gt[374, 1241], gt[200, 600], gt[10, 10] = 5.0, 6.0, 95.0, 1e-4
  assert protocols.kitti_benchmark_mask(gt).sum() == 4
  res = protocols.eval_kitti_benchmark(np.full(NET, 0.3, np.float32), gt)
  assert res["num_valid"] == 4
  # Lower median of (1e-4, 5, 6, 95) is 5: predictions stay 5 (inside the clamp).
  expected = metrics.compute_depth_errors([1e-4, 5.0, 6.0, 95.0], [5.0] * 4)
  assert res["abs_rel"] == pytest.approx(expected["abs_rel"], rel=1e-5)


@pytest.mark.parametrize("split", ["eigen", "benchmark"])
@pytest.mark.parametrize("align_corners", [True, False])
def test_kitti_matches_torch_reference(rng, split, align_corners):
  gt = _sparse_kitti_gt(rng)
  disp = rng.uniform(0.001, 0.6, NET).astype(np.float32)
  fn = protocols.eval_kitti_eigen if split == "eigen" else protocols.eval_kitti_benchmark
  ours = fn(disp, gt, align_corners=align_corners)
  _assert_result(ours, _torch_kitti(disp, gt, "eigen" if split == "eigen" else "benchmark",
                                    align_corners))


def test_align_corners_changes_the_result(rng):
  gt = _sparse_kitti_gt(rng)
  disp = rng.uniform(0.001, 0.6, NET).astype(np.float32)
  a = protocols.eval_kitti_eigen(disp, gt, align_corners=True)
  b = protocols.eval_kitti_eigen(disp, gt, align_corners=False)
  assert a["abs_rel"] != b["abs_rel"]


def test_prediction_clamped_to_80():
  gt = np.zeros(KITTI_SHAPE, np.float32)
  gt[200:203, 600] = [10.0, 10.0, 70.0]
  disp = np.full(NET, 0.2, np.float32)
  disp[:, 90:] = 0.0005  # far side: depth about 9x the near side
  res = protocols.eval_kitti_benchmark(disp, gt)
  assert res["num_valid"] == 3


# ----------------------------------------------------------------------------
# Cityscapes
# ----------------------------------------------------------------------------

def test_cityscapes_counts_exactly_the_cropped_pixels(rng):
  gt = np.zeros((1024, 2048), np.float32)
  counted = {(256, 192): 8.0, (300, 1855): 12.0, (767, 1000): 30.0}
  ignored = {(255, 500): 8.0, (300, 191): 8.0, (300, 1856): 8.0, (768, 1000): 8.0,
             (900, 1000): 8.0, (400, 400): 85.0}
  for (r, c), v in {**counted, **ignored}.items():
    gt[r, c] = v
  assert protocols.cityscapes_cut_height(1024) == 768
  rows, cols = protocols.cityscapes_crop(768, 2048)
  assert (rows, cols) == (slice(256, None), slice(192, 1856))
  disp = rng.uniform(0.001, 0.6, (96, 256)).astype(np.float32)
  res = protocols.eval_cityscapes(disp, gt)
  assert res["num_valid"] == 3
  # Reference: cut, resize align_corners=True, crop, mask, scale, clamp.
  g = torch.from_numpy(gt[:768])
  d = F.interpolate(_torch_scaled(disp)[None, None], (768, 2048), mode="bilinear",
                    align_corners=True)
  pred = (1 / d[0, 0])[256:, 192:1856]
  g = g[256:, 192:1856]
  mask = (g > 1e-3) & (g < 80)
  _assert_result(res, _torch_score(g[mask], pred[mask], 1e-3, 80))


def test_cityscapes_crop_scales_with_gt_size():
  rows, cols = protocols.cityscapes_crop(384, 1024)
  assert (rows, cols) == (slice(128, None), slice(96, 928))


# ----------------------------------------------------------------------------
# Make3D
# ----------------------------------------------------------------------------

def test_make3d_matches_torch_reference(rng):
  gt = rng.uniform(1.0, 80.0, protocols.MAKE3D_GT_SHAPE).astype(np.float32)
  gt[0, :5] = [0.0, 70.0, 75.0, 69.9, -1.0]
  disp = rng.uniform(0.001, 0.3, (192, 640)).astype(np.float32)
  res = protocols.eval_make3d(disp, gt)
  mask = (gt > 0) & (gt < 70)
  assert res["num_valid"] == mask.sum()
  depth = 1 / _torch_scaled(disp)
  pred = F.interpolate(depth[None, None], protocols.MAKE3D_GT_SHAPE, mode="nearest")[0, 0]
  g = torch.from_numpy(gt)
  m = torch.from_numpy(mask)
  _assert_result(res, _torch_score(g[m], pred[m].clone(), None, 70.0, log10=True,
                                   lower_clamp=False))


def test_make3d_has_no_lower_clamp():
  gt = np.full(protocols.MAKE3D_GT_SHAPE, 0.0, np.float32)
  gt[0, 0], gt[0, 1], gt[0, 2] = 1e-4, 1.0, 1.0
  disp = np.full((192, 640), 0.5, np.float32)
  res = protocols.eval_make3d(disp, gt, scale=1e-6)  # tiny predictions stay tiny
  expected = metrics.compute_depth_errors(
      [1e-4, 1.0, 1.0], np.full(3, np.float32(1e-6) / (0.01 + 9.99 * 0.5)), log10=True)
  assert res["abs_rel"] == pytest.approx(expected["abs_rel"], rel=1e-5)
  assert res["rmse_log"] == pytest.approx(expected["rmse_log"], rel=1e-5)


# ----------------------------------------------------------------------------
# Folder / synthetic, scaling, regions
# ----------------------------------------------------------------------------

def test_folder_mask_is_kitti_range_without_crop():
  gt = np.zeros(NET, np.float32)
  gt[0, 0], gt[63, 191], gt[10, 10], gt[20, 20] = 5.0, 7.0, 90.0, 1e-3
  res = protocols.eval_folder(np.full(NET, 0.4, np.float32), gt)
  assert res["num_valid"] == 2  # corners count (no crop); 90 m backdrop and 1e-3 do not


def _disp_for_depth(depth):
  """The sigmoid disparity whose ``disp_to_depth`` is ``depth``."""
  return ((1.0 / depth - 0.01) / 9.99).astype(np.float32)


@pytest.mark.parametrize("protocol", ["kitti_eigen", "kitti_benchmark", "folder"])
def test_median_scaling_invariance(rng, protocol):
  gt = _sparse_kitti_gt(rng, 0.1)
  depth = rng.uniform(1.0, 40.0, NET).astype(np.float32)
  fn = protocols.get_protocol(protocol)
  a = fn(_disp_for_depth(depth), gt)
  b = fn(_disp_for_depth(depth * 2.0), gt)  # the same scene, twice as far
  assert a["ratio"] == pytest.approx(2.0 * b["ratio"], rel=1e-5)
  for k in metrics.METRIC_NAMES:
    assert a[k] == pytest.approx(b[k], rel=1e-4, abs=1e-6), k


def test_fixed_scale_disables_median_scaling():
  gt = np.zeros(NET, np.float32)
  gt[5, 5:8] = [2.0, 4.0, 8.0]
  depth = np.full(NET, 2.0, np.float32)
  res = protocols.eval_folder(_disp_for_depth(depth), gt, scale=2.0)
  assert res["ratio"] is None
  expected = metrics.compute_depth_errors([2.0, 4.0, 8.0], [4.0, 4.0, 4.0])
  assert res["abs_rel"] == pytest.approx(expected["abs_rel"], rel=1e-5)


def test_region_masks():
  gt = np.zeros(NET, np.float32)
  gt[10, :4] = [2.0, 4.0, 6.0, 8.0]
  depth = np.ones(NET, np.float32)
  depth[10, 2:4] = 3.0  # the "dynamic" pixels are predicted three times farther
  disp = _disp_for_depth(depth)
  dynamic = np.zeros(NET, bool)
  dynamic[10, 2:4] = True
  static = protocols.eval_folder(disp, gt, region=~dynamic)
  dyn = protocols.eval_folder(disp, gt, region=dynamic)
  assert static["num_valid"] == dyn["num_valid"] == 2
  # Ratio from the region: static pixels scale to their lower median 2.
  assert static["ratio"] == pytest.approx(2.0, rel=1e-5)
  assert dyn["ratio"] == pytest.approx(6.0 / 3.0, rel=1e-5)
  # Ratio from the whole mask (lower median of gt 4 / pred 1) applied to the region.
  full = protocols.eval_folder(disp, gt, region=dynamic, ratio_from="full")
  assert full["ratio"] == pytest.approx(4.0, rel=1e-5)
  expected = metrics.compute_depth_errors([6.0, 8.0], [12.0, 12.0])
  assert full["abs_rel"] == pytest.approx(expected["abs_rel"], rel=1e-5)
  # No valid pixel in the region: no result.
  empty = np.zeros(NET, bool)
  empty[0, 0] = True
  assert protocols.eval_folder(disp, gt, region=empty) is None
  with pytest.raises(ValueError, match="region mask has shape"):
    protocols.eval_folder(disp, gt, region=np.ones((3, 3), bool))
  with pytest.raises(ValueError, match="ratio_from"):
    protocols.eval_folder(disp, gt, region=dynamic, ratio_from="median")


def test_cityscapes_region_is_cut_with_the_gt():
  gt = np.zeros((1024, 2048), np.float32)
  gt[300, 500], gt[300, 600] = 10.0, 20.0
  region = np.zeros((1024, 2048), bool)
  region[300, 600] = True
  res = protocols.eval_cityscapes(np.full((96, 256), 0.3, np.float32), gt, region=region)
  assert res["num_valid"] == 1
  assert res["ratio"] == pytest.approx(20.0 * (0.01 + 9.99 * 0.3), rel=1e-5)


# ----------------------------------------------------------------------------
# Post-processing and splits
# ----------------------------------------------------------------------------

def test_post_process_weights_hand_computed():
  m_l, m_r = protocols.post_process_weights(21)  # l = 0, 0.05, 0.1, ...
  np.testing.assert_allclose(m_l[:3], [1.0, 1.0, 0.0])
  assert np.all(m_l[2:] == 0)
  np.testing.assert_array_equal(m_r, m_l[::-1])
  m_l, _ = protocols.post_process_weights(41)  # l = 0.075 lies half way down the ramp
  assert m_l[3] == pytest.approx(0.5)


def test_post_process_blend():
  w = 41
  d = np.full((2, 3, w), 2.0, np.float32)
  d_f = np.full((2, 3, w), 4.0, np.float32)
  out = protocols.post_process_disparity(d, d_f)
  np.testing.assert_allclose(out[..., 0], 4.0)   # left edge: the flipped prediction
  np.testing.assert_allclose(out[..., -1], 2.0)  # right edge: the plain one
  np.testing.assert_allclose(out[..., 20], 3.0)  # middle: their mean
  np.testing.assert_allclose(out[..., 3], 0.5 * 4.0 + 0.5 * 3.0)  # half way down the ramp
  # Against the reference's formula with torch (float64 masks, as np.linspace gives).
  rng = np.random.default_rng(1)
  a, b = rng.random((2, 5, w)).astype(np.float32), rng.random((2, 5, w)).astype(np.float32)
  l, _ = np.meshgrid(np.linspace(0, 1, w), np.linspace(0, 1, 5))
  l_mask = torch.tensor((1.0 - np.clip(20 * (l - 0.05), 0, 1))[None])
  r_mask = torch.tensor(l_mask.numpy()[:, :, ::-1].copy())
  ta, tb = torch.from_numpy(a), torch.from_numpy(b)
  ref = r_mask * ta + l_mask * tb + (1.0 - l_mask - r_mask) * 0.5 * (ta + tb)
  np.testing.assert_allclose(protocols.post_process_disparity(a, b), ref.numpy(), atol=1e-6)


def test_evaluate_split_and_count_mismatch(rng):
  gts = [_sparse_kitti_gt(rng) for _ in range(3)]
  disps = rng.uniform(0.01, 0.5, (3,) + NET).astype(np.float32)
  acc = protocols.evaluate_split("kitti_eigen", disps, gts)
  assert len(acc) == 3
  ref = protocols.eval_kitti_eigen(disps[1], gts[1])
  assert acc.per_image[1]["abs_rel"] == ref["abs_rel"]
  assert acc.table()["metrics"]["rmse"] == pytest.approx(
      np.mean([protocols.eval_kitti_eigen(d, g)["rmse"] for d, g in zip(disps, gts)]))
  with pytest.raises(ValueError, match="3 predictions but 2 ground-truth maps"):
    protocols.evaluate_split("kitti_eigen", disps, gts[:2])
  with pytest.raises(ValueError, match="unknown protocol"):
    protocols.evaluate_split("nyu", disps, gts)
  empty = [np.zeros(KITTI_SHAPE, np.float32)] * 3
  regions = [np.zeros(KITTI_SHAPE, bool)] * 3
  acc = protocols.evaluate_split("kitti_benchmark", disps, gts, regions=regions)
  assert len(acc) == 0 and acc.skipped == [0, 1, 2]
  with pytest.raises(ValueError, match="region masks"):
    protocols.evaluate_split("kitti_eigen", disps, empty, regions=regions[:1])


def test_bad_shapes():
  with pytest.raises(ValueError, match=r"pred_disp must be a \[h, w\] map"):
    protocols.eval_kitti_eigen(np.zeros((2, 4, 5)), np.zeros(KITTI_SHAPE))
  # Singleton channel axes are accepted.
  gt = np.zeros(NET, np.float32)
  gt[0, 0] = 5.0
  assert protocols.eval_folder(np.full(NET + (1,), 0.3), gt)["num_valid"] == 1


def _disp_of_depth(depth):
  """The sigmoid disparity whose network depth (``disp_to_depth``) is ``depth``."""
  return (1.0 / depth - 1.0 / protocols.NETWORK_MAX_DEPTH) / (
      1.0 / protocols.NETWORK_MIN_DEPTH - 1.0 / protocols.NETWORK_MAX_DEPTH)


def test_evaluate_by_depth_parts_sum_to_the_abs_rel_and_are_hand_computed():
  """Two 2x4 images at the network size (no resize): the bins split each image's error,
  scaled by its whole median; their contributions sum to the split's Abs Rel."""
  gt0 = np.array([[2.0, 4.0, 8.0, 16.0], [30.0, 50.0, 70.0, 90.0]], np.float32)  # 90: unscored
  gt1 = np.array([[3.0, 6.0, 12.0, 24.0], [6.0, 12.0, 24.0, 48.0]], np.float32)
  pred0 = np.array([[4.0, 4.0, 8.0, 16.0], [30.0, 25.0, 70.0, 5.0]], np.float32)  # ratio 1
  pred1 = gt1 / 2  # ratio 2: exact after scaling
  disps = [_disp_of_depth(p) for p in (pred0 / 10, pred1 / 10)]
  rows = protocols.evaluate_by_depth("synthetic", disps, [gt0, gt1], edges=(0, 5, 40, 80))
  whole = protocols.evaluate_split("synthetic", disps, [gt0, gt1]).means()["abs_rel"]
  assert sum(r["contribution"] for r in rows) == pytest.approx(whole, rel=1e-5)
  # Image 0 scores 7 pixels at ratio 30/30 = 1 (lower median of 2,4,8,16,30,50,70 is 16).
  near, mid, far = rows
  assert (near["from"], near["to"], far["to"]) == (0.0, 5.0, 80.0)
  # near: image 0's 2 m pixel (error 1.0) and 4 m pixel (0); image 1's 3 m pixel (0).
  assert near["abs_rel"] == pytest.approx(1.0 / 3, rel=1e-5)
  assert near["too_far"] == pytest.approx(1.0 / 3)
  assert near["share"] == pytest.approx((2 / 7 + 1 / 8) / 2)
  assert near["contribution"] == pytest.approx((1.0 / 7 + 0.0) / 2, rel=1e-5)
  # far (40-80 m): image 0's 50 (error 0.5) and 70 (0), image 1's 48 (0).
  assert far["abs_rel"] == pytest.approx(0.5 / 3, rel=1e-5)
  assert far["too_far"] == 0.0
  assert far["num_images"] == 2 and mid["num_images"] == 2
  with pytest.raises(ValueError, match="must increase"):
    protocols.evaluate_by_depth("synthetic", disps, [gt0, gt1], edges=(0, 5, 5))
  with pytest.raises(ValueError, match="uncropped"):
    protocols.evaluate_by_depth("kitti_eigen", disps, [gt0, gt1])


def test_near_limit_share_counts_the_saturated_pixels():
  depth = np.array([[0.1, 0.1005, 0.102, 1.0]], np.float32)
  assert protocols.near_limit_share(_disp_of_depth(depth)) == pytest.approx(0.5)
  assert protocols.near_limit_share(_disp_of_depth(depth), tolerance=0.05) == pytest.approx(0.75)
