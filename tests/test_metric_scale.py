"""Metric scale from the camera height: plane fit, the synthetic world's exact depth, the scripts.

No network runs here: the scripts' ``Predictor`` is replaced by an oracle that
returns the disparity of the synthetic ground truth (times a known factor), so
``experiments/evaluate.py`` and ``experiments/predict.py`` run end to end in
seconds at 64×192.
"""

import json
import math

import numpy as np
import pytest
from PIL import Image

import experiment_scripts
from mono_vifi_jax.data import synthetic
from mono_vifi_jax.evaluation import evaluators, metric_scale, protocols

H, W = 64, 192
CAMERA_HEIGHT = synthetic.SceneConfig().camera_height  # 1.65 m


def _plane_points(rng, normal, distance, n, noise):
  """n points on ``normal · X = distance`` spread like a road ahead (x in ±6, z in 3..25)."""
  normal = np.asarray(normal, np.float64) / np.linalg.norm(normal)
  x = rng.uniform(-6, 6, n)
  z = rng.uniform(3, 25, n)
  y = (distance - normal[0] * x - normal[2] * z) / normal[1]
  pts = np.stack([x, y, z], 1)
  return pts + noise * rng.standard_normal(pts.shape)


# ----------------------------------------------------------------------------
# Library
# ----------------------------------------------------------------------------

def test_backprojection_conventions():
  K = np.array([[100.0, 0, 90], [0, 80.0, 30], [0, 0, 1]])
  depth = np.full((60, 180), 4.0)
  depth[59, 0] = np.nan  # invalid: dropped
  depth[58, 179] = 0.0
  mask = metric_scale.ground_region_mask(60, 180, bottom_fraction=0.1, center_fraction=1.0)
  assert mask.sum() == 6 * 180 and mask[54:].all() and not mask[:54].any()
  pts = metric_scale.backproject(depth, K, mask)
  assert pts.shape == (6 * 180 - 2, 3)
  # Pixel (row 54, column 0) is (u, v) = (0, 54): x = (0 − 90)·4/100, y = (54 − 30)·4/80.
  np.testing.assert_allclose(pts[0], [-3.6, 1.2, 4.0])
  centre = metric_scale.ground_region_mask(60, 180, bottom_fraction=0.5, center_fraction=0.5)
  assert centre[30:, 45:135].all() and centre.sum() == 30 * 90
  with pytest.raises(ValueError, match="bottom_fraction must be in \\(0, 1\\], got 0"):
    metric_scale.ground_region_mask(60, 180, bottom_fraction=0)
  with pytest.raises(ValueError, match="K must be finite pinhole intrinsics"):
    metric_scale.backproject(depth, np.full((3, 3), np.nan))
  with pytest.raises(ValueError, match="camera_height must be a finite height > 0 .* got -1"):
    metric_scale.scale_from_camera_height(depth, K, -1.0)


def test_plane_fit_recovers_a_known_plane_with_outliers(rng):
  normal = np.array([0.03, 1.0, -0.06])
  normal /= np.linalg.norm(normal)
  ground = _plane_points(rng, normal, 1.3, 1400, noise=0.01)
  outliers = np.stack([rng.uniform(-6, 6, 600), rng.uniform(-2, 1.2, 600),
                       rng.uniform(3, 25, 600)], 1)  # e.g. cars and kerbs above the ground
  points = np.concatenate([ground, outliers])[rng.permutation(2000)]
  fit = metric_scale.fit_ground_plane(points, 0.05, rng=np.random.default_rng(1))
  assert fit.ok, fit.reason
  assert np.degrees(np.arccos(np.dot(fit.normal, normal))) < 0.3
  assert fit.distance == pytest.approx(1.3, rel=3e-3)
  assert fit.tilt_deg == pytest.approx(np.degrees(np.arccos(normal[1])), abs=0.3)
  assert 0.69 < fit.inlier_fraction < 0.75  # the ground's 70 % plus the odd outlier near it
  assert fit.rms_residual == pytest.approx(0.01, rel=0.2)
  # Seeded: the same stream gives the same plane.
  again = metric_scale.fit_ground_plane(points, 0.05, rng=np.random.default_rng(1))
  assert again.normal == fit.normal and again.distance == fit.distance

  # The least-squares plane of exact points is exact; n_y > 0 whichever side.
  n, d = metric_scale.least_squares_plane(_plane_points(rng, -normal, -2.0, 50, noise=0.0))
  np.testing.assert_allclose(n, normal, atol=1e-12)
  assert d == pytest.approx(2.0)

  # A 30° slope is no ground at the default 15°; at 40° it is.
  steep = _plane_points(rng, [0.0, math.cos(math.radians(30)), -math.sin(math.radians(30))],
                        1.5, 500, noise=0.0)
  bad = metric_scale.fit_ground_plane(steep, 0.05)
  assert not bad.ok and "tilts more than 15 deg" in bad.reason
  assert metric_scale.fit_ground_plane(steep, 0.05, max_tilt_deg=40).tilt_deg == \
      pytest.approx(30, abs=1e-6)
  # A plane above the camera (a ceiling) is not the ground.
  ceiling = _plane_points(rng, [0.0, 1.0, 0.0], -2.0, 500, noise=0.0)
  up = metric_scale.fit_ground_plane(ceiling, 0.05)
  assert not up.ok and "above the camera" in up.reason


@pytest.mark.parametrize("seed,t,s", [(1_000_000, 0, 0.05), (1_000_000, 37, 3.7),
                                      (1_000_003, 12, 40.0)])
def test_exact_synthetic_depth_gives_the_metric_scale(seed, t, s):
  frame = synthetic.render_frame(synthetic.make_scene(seed), t, H, W)
  fit = metric_scale.scale_from_camera_height(frame["depth"] * s, frame["K"], CAMERA_HEIGHT)
  assert fit.ok, fit.reason
  assert fit.scale * s == pytest.approx(1.0, rel=0.02)  # metric depth = the exact depth
  # Tighter: against the frame's true height (the camera bounces by up to 2 cm); what is
  # left comes from points of objects within the tolerance of the road (wheels, car bottoms).
  true_height = -float(frame["pose"][1, 3])
  assert fit.scale * s == pytest.approx(CAMERA_HEIGHT / true_height, rel=6e-3)
  assert fit.distance == pytest.approx(true_height * s, rel=6e-3)
  assert fit.tilt_deg < 2.0 and fit.inlier_fraction >= metric_scale.MIN_INLIER_FRACTION
  assert fit.rms_residual < 0.02 * fit.distance  # the tolerance is 10 %


def test_frames_without_ground_fail_with_a_reason():
  K = synthetic.intrinsics(H, W)[0]
  wall = metric_scale.scale_from_camera_height(np.full((H, W), 7.0, np.float32), K, CAMERA_HEIGHT)
  assert not wall.ok and math.isnan(wall.scale)
  assert wall.reason.startswith("no near-horizontal plane below the camera")
  for invalid in (np.zeros((H, W)), np.full((H, W), np.nan)):
    fit = metric_scale.scale_from_camera_height(invalid, K, CAMERA_HEIGHT)
    assert not fit.ok and math.isnan(fit.scale) and fit.num_points == 0
    assert fit.reason.startswith("too few valid points: 0 in the ground region")
  # Random depths: planes exist but none holds enough points.
  noise = np.random.default_rng(3).uniform(1, 30, (H, W))
  fit = metric_scale.scale_from_camera_height(noise, K, CAMERA_HEIGHT)
  assert not fit.ok and fit.reason.startswith("no plane with enough inliers")
  assert fit.inlier_fraction < metric_scale.MIN_INLIER_FRACTION
  blob = fit.to_dict()
  assert blob["ok"] is False and blob["reason"] == fit.reason and len(blob["normal"]) == 3


def test_scale_statistics():
  stats = metric_scale.scale_statistics([2.0, 4.0, np.nan, 3.0])
  assert stats["num_frames"] == 4 and stats["num_failed"] == 1
  assert stats["failed_fraction"] == 0.25
  assert stats["mean"] == 3.0 and stats["std"] == pytest.approx(1.0)
  assert stats["cv"] == pytest.approx(1 / 3)
  assert "CV 33.3% | failed 1/4 (25.0%)" in metric_scale.format_statistics(stats)
  empty = metric_scale.scale_statistics([np.nan])
  assert empty["num_failed"] == 1 and math.isnan(empty["mean"])


# ----------------------------------------------------------------------------
# The scripts, with an oracle instead of the network
# ----------------------------------------------------------------------------

DEPTH_FACTOR = 0.5  # the oracle's depth is the truth times this: the metric scale must be 2
NO_GROUND_FRAME = 1  # the oracle predicts a constant (wall-like) depth for this frame


def _disp_of_depth(depth):
  """The sigmoid disparity whose ``disp_to_depth`` is ``depth``."""
  lo, hi = 1 / protocols.NETWORK_MAX_DEPTH, 1 / protocols.NETWORK_MIN_DEPTH
  return np.clip((1.0 / depth - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)


class _Oracle:
  """A stand-in ``Predictor``: looks each centre frame up and returns its GT disparity."""

  batch_size = 2
  vfi_size = "small"
  metadata: dict = {}

  def __init__(self, table, model="both", **kw):
    del kw
    self.table = table
    self.height, self.width = H, W
    self.outputs = {"single": ("disp",), "multi": ("disp_mf",), "both": ("disp", "disp_mf")}[model]

  def prepare(self, image):
    return image

  def predict(self, frames):
    disp = np.stack([self.table[np.asarray(f[1]).tobytes()] for f in frames])
    return {key: disp for key in self.outputs}


@pytest.fixture(scope="module")
def sequence():
  seq = synthetic.render_sequence(1_000_000, 3, H, W)
  table = {}
  for i, (image, depth) in enumerate(zip(seq["image"], seq["depth"])):
    pred = np.full_like(depth, 10.0) if i == NO_GROUND_FRAME else depth * DEPTH_FACTOR
    table[image.tobytes()] = _disp_of_depth(pred)
  return seq, table


def test_evaluate_with_camera_height(sequence, monkeypatch, tmp_path, capsys):
  evaluate_script = experiment_scripts.load("evaluate")
  seq, table = sequence
  monkeypatch.setattr(evaluate_script, "Predictor", lambda *a, **kw: _Oracle(table, **kw))
  summary = evaluate_script.main(["--weights", "oracle", "--dataset", "synthetic",
                                  "--synthetic_sequences", "1", "--synthetic_frames", "3",
                                  "--camera_height", str(CAMERA_HEIGHT), "--output",
                                  str(tmp_path)])
  out = capsys.readouterr().out
  res = summary["results"]
  assert res["synthetic"]["single"]["num_images"] == 3
  for model in ("single", "multi"):
    metric = res["synthetic/metric"][model]
    assert metric["num_images"] == 2  # the wall-like frame is excluded
    assert [f["name"] for f in metric["fit_failures"]] == [f"1000000_{NO_GROUND_FRAME:04d}"]
    assert metric["scale"]["num_failed"] == 1 and metric["scale"]["num_frames"] == 3
    assert metric["scale"]["mean"] == pytest.approx(1 / DEPTH_FACTOR, rel=0.02)
    assert metric["metrics"]["abs_rel"] < 0.02
  assert "synthetic/metric | single-frame | 2 images each scaled by its own ground-plane fit" in out
  assert "(1 where the fit failed excluded)" in out
  assert "1000000_0001: ground-plane fit failed, frame excluded: no near-horizontal plane" in out
  assert "Abs Rel synthetic single-frame | median-scaled" in out
  # Per image: the metric table's scale is the library's on the network-size depth.
  entries = json.loads((tmp_path / "synthetic_metric_single.json").read_text())["per_image"]
  K = synthetic.intrinsics(H, W)[0]
  for e in entries:
    i = int(e["name"].split("_")[1])
    disp = table[seq["image"][i].tobytes()]
    fit, ref = evaluators.metric_result(protocols.eval_folder, disp, seq["depth"][i], K,
                                        CAMERA_HEIGHT)
    assert e["fit_scale"] == pytest.approx(fit.scale) and e["fit_ok"]
    assert e["abs_rel"] == pytest.approx(ref["abs_rel"])
    assert e["median_ratio"] == pytest.approx(1 / DEPTH_FACTOR, rel=1e-3)
  with pytest.raises(ValueError, match="--camera_height must be a height > 0 in metres, got 0"):
    evaluate_script.main(["--weights", "oracle", "--camera_height", "0"])


def test_predict_with_camera_height(sequence, monkeypatch, tmp_path, capsys):
  predict_script = experiment_scripts.load("predict")
  seq, table = sequence
  monkeypatch.setattr(predict_script, "Predictor", lambda *a, **kw: _Oracle(table, **kw))
  frames = tmp_path / "frames"
  frames.mkdir()
  for i, image in enumerate(seq["image"]):
    Image.fromarray(image).save(frames / f"{i:03d}.png")
  K = seq["K"][0]
  intr = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
  out = tmp_path / "out"
  res = predict_script.main(["--weights", "oracle", "--input", str(frames), "--output", str(out),
                             "--camera_height", str(CAMERA_HEIGHT), "--intrinsics", intr,
                             "--no_video"])
  printed = capsys.readouterr().out
  assert res["files"] == [str(out / "scales.json")]
  blob = json.loads((out / "scales.json").read_text())
  assert blob["camera_height"] == CAMERA_HEIGHT and len(blob["frames"]) == 6  # 3 frames × 2
  for rec in res["scales"]:
    i = int(rec["name"])
    depth = np.load(out / rec["output"])
    if i == NO_GROUND_FRAME:
      assert not rec["metric"] and math.isnan(rec["scale"])
      np.testing.assert_allclose(depth, 10.0, rtol=1e-5)  # saved unscaled, flagged
      continue
    assert rec["metric"] and rec["scale"] == pytest.approx(1 / DEPTH_FACTOR, rel=0.02)
    mask = seq["depth"][i] < 80
    np.testing.assert_allclose(np.median(depth[mask] / seq["depth"][i][mask]), 1.0, rtol=0.02)
  assert blob["summary"]["disp"]["num_failed"] == 1
  assert blob["frames"][NO_GROUND_FRAME * 2]["reason"].startswith("no near-horizontal plane")
  assert "001_depth.npy: ground-plane fit failed, saved unscaled" in printed
  assert "Metric scale of disp (camera height 1.65 m) | mean " in printed
  assert "000_depth.npy: scale " in printed and "| inliers " in printed
  # The library call it uses, on one frame.
  fit = predict_script.fit_frame_scale(table[seq["image"][0].tobytes()], (H, W), K, CAMERA_HEIGHT)
  assert fit.scale == pytest.approx(res["scales"][0]["scale"])

  base = ["--weights", "oracle", "--input", str(frames), "--output", str(tmp_path / "o"),
          "--camera_height", "1.65"]
  with pytest.raises(predict_script.InputError, match="--camera_height needs --intrinsics"):
    predict_script.main(base)
  with pytest.raises(predict_script.InputError, match="--scale 5.4 and --camera_height exclude"):
    predict_script.main(base + ["--intrinsics", intr, "--scale", "5.4"])
