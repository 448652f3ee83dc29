"""Tests of the procedural driving world and its TFDS builder."""

import sys

import numpy as np
import pytest

from mono_vifi_jax.data import synthetic

H, W = 48, 160
# Photometric checks use a larger size: at 48x160 about half the pixels touch
# an object boundary, where any bilinear warp mixes surfaces.
WARP_H, WARP_W = 96, 320


def _bilinear(img, x, y):
  """Samples img [H, W, C] at pixel coords x, y [h, w]; border clamp."""
  hh, ww = img.shape[:2]
  x, y = np.clip(x, 0, ww - 1), np.clip(y, 0, hh - 1)
  x0 = np.minimum(np.floor(x).astype(int), ww - 2)
  y0 = np.minimum(np.floor(y).astype(int), hh - 2)
  fx, fy = (x - x0)[..., None], (y - y0)[..., None]
  top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
  bottom = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
  return top * (1 - fy) + bottom * fy


def _backproject(frame):
  """Camera-frame points [H, W, 3] of every pixel from its depth."""
  hh, ww = frame["depth"].shape
  v, u = np.mgrid[0:hh, 0:ww].astype(np.float64)
  pix = np.stack([u, v, np.ones_like(u)], -1)
  return (pix @ np.linalg.inv(frame["K"].astype(np.float64)).T) * frame["depth"][..., None]


def _to_world(frame, points):
  pose = frame["pose"].astype(np.float64)
  return points @ pose[:3, :3].T + pose[:3, 3]


def _project(frame, world):
  """World points -> (x, y, z) pixel coords and z-depth in `frame`."""
  pose = frame["pose"].astype(np.float64)
  cam = (world - pose[:3, 3]) @ pose[:3, :3]
  p = cam @ frame["K"].astype(np.float64).T
  return p[..., 0] / p[..., 2], p[..., 1] / p[..., 2], cam[..., 2]


def _warp_errors(f0, f1, world0):
  """Mean L1 error of frame f1 warped onto f0 through world points, and of no
  warp, over pixels of f0 that are static, inside f1 and not occluded there."""
  hh, ww = f0["depth"].shape
  x, y, z = _project(f1, world0)
  inside = (x >= 0) & (x <= ww - 1) & (y >= 0) & (y <= hh - 1) & (z > 0)
  visible = np.abs(_bilinear(f1["depth"][..., None], x, y)[..., 0] / z - 1) < 0.02
  i0, i1 = f0["image"] / 255.0, f1["image"] / 255.0
  warp = np.abs(_bilinear(i1, x, y) - i0).mean(-1)
  ident = np.abs(i1 - i0).mean(-1)
  return warp, ident, inside, visible


def test_intrinsics_kitti_like():
  k, k_norm = synthetic.intrinsics(192, 640)
  np.testing.assert_allclose(k, [[371.2, 0, 320], [0, 371.2, 96], [0, 0, 1]], rtol=1e-6)
  np.testing.assert_allclose(k_norm[:2, :3], [[0.58, 0, 0.5], [0, 0.58 * 640 / 192, 0.5]],
                             rtol=1e-6)
  np.testing.assert_array_equal(k_norm[2:], [[0, 0, 1, 0], [0, 0, 0, 1]])
  scaled = k_norm[:3, :3] * np.array([[640], [192], [1]], np.float32)
  np.testing.assert_allclose(scaled, k, rtol=1e-6)


def test_sequence_shapes_dtypes_and_determinism():
  seq = synthetic.render_sequence(3, 3, H, W)
  again = synthetic.render_sequence(3, 3, H, W)
  other = synthetic.render_sequence(4, 3, H, W)
  expected = {"image": ((3, H, W, 3), np.uint8), "depth": ((3, H, W), np.float32),
              "K": ((3, 3, 3), np.float32), "K_norm": ((3, 4, 4), np.float32),
              "pose": ((3, 4, 4), np.float32), "dynamic": ((3, H, W), np.bool_),
              "backdrop": ((3, H, W), np.bool_), "object_id": ((3, H, W), np.int32),
              "frame_index": ((3,), np.int32)}
  assert set(seq) == set(expected)
  for key, (shape, dtype) in expected.items():
    assert seq[key].shape == shape and seq[key].dtype == dtype, key
    np.testing.assert_array_equal(seq[key], again[key], err_msg=key)
  assert np.mean(seq["image"] != other["image"]) > 0.5
  depth = seq["depth"]
  assert np.all(np.isfinite(depth)) and depth.min() > 0 and depth.max() <= 100.0
  assert np.all(depth[seq["backdrop"]] == synthetic.BACKDROP_DEPTH)
  assert np.all(depth[~seq["backdrop"]] < synthetic.BACKDROP_DEPTH)
  assert np.all(seq["dynamic"][seq["backdrop"]])
  np.testing.assert_array_equal(seq["frame_index"], [0, 1, 2])
  rot = seq["pose"][:, :3, :3].astype(np.float64)
  np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape),
                             atol=1e-6)
  np.testing.assert_allclose(seq["pose"][:, 3], np.broadcast_to([0, 0, 0, 1], (3, 4)))
  # KITTI-like motion: ~1.65 m above the road, ~1 m forward per frame.
  centers = seq["pose"][:, :3, 3]
  assert np.all(np.abs(centers[:, 1] + 1.65) < 0.05)
  assert np.all((np.diff(centers[:, 2]) > 0.6) & (np.diff(centers[:, 2]) < 1.4))
  # Images have usable contrast.
  assert seq["image"].std() > 30


def test_world_does_not_depend_on_max_frames():
  short = synthetic.make_scene(5, synthetic.SceneConfig(max_frames=20))
  a = synthetic.render_frame(short, 12, H, W)
  b = synthetic.render_frame(synthetic.make_scene(5), 12, H, W)
  for key in a:
    if key != "object_id":  # Box indices depend on how many boxes were laid out.
      np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_any_resolution_and_time_range():
  scene = synthetic.make_scene(0)
  frame = synthetic.render_frame(scene, 2.5, 37, 101)  # Odd size, fractional time.
  assert frame["image"].shape == (37, 101, 3)
  with pytest.raises(ValueError):
    synthetic.render_frame(scene, scene.config.max_frames + 1, H, W)


def test_depth_is_exact_z_depth_on_the_road():
  """Back-projected road pixels lie on the world plane y = 0."""
  for seed in range(3):
    frame = synthetic.render_frame(synthetic.make_scene(seed), 0, H, W)
    world = _to_world(frame, _backproject(frame))
    ground = frame["object_id"] == synthetic.GROUND_ID
    assert ground[-1, W // 2]  # The road just ahead of the camera.
    assert ground.mean() > 0.1
    np.testing.assert_allclose(world[ground][:, 1], 0.0, atol=2e-4)
    # The depth is z-depth, not ray length: z of the back-projection is it.
    np.testing.assert_allclose(_backproject(frame)[..., 2], frame["depth"], rtol=1e-6)


@pytest.mark.parametrize("family,seed,t", [("city", 0, 0), ("city", 1, 5), ("city", 2, 17),
                                           ("open_road", 0, 3), ("alley", 1, 4),
                                           ("highway", 2, 6), ("van", 0, 8)])
def test_true_depth_and_pose_explain_static_pixels(family, seed, t):
  scene = synthetic.make_scene(seed, synthetic.FAMILIES[family])
  f0 = synthetic.render_frame(scene, t, WARP_H, WARP_W)
  f1 = synthetic.render_frame(scene, t + 1, WARP_H, WARP_W)
  world0 = _to_world(f0, _backproject(f0))
  warp, ident, inside, visible = _warp_errors(f0, f1, world0)
  valid = inside & ~f0["dynamic"]
  # The highway's frames are mostly sky and traffic.
  assert valid.mean() > (0.25 if family == "highway" else 0.4)
  # Geometry: the reprojected points land where frame t+1 sees the same depth.
  assert np.mean(visible[valid]) > 0.85
  valid &= visible
  ratio = warp[valid].mean() / ident[valid].mean()
  assert ident[valid].mean() > 0.03  # The camera really moves.
  # At 2 m/frame the footprints, and so how much fine texture is faded in (the
  # band-limiting is view-dependent), change the most between frames.
  assert ratio < (0.25 if family == "highway" else 0.2), ratio


def test_moving_cars_carry_their_texture():
  """Dynamic pixels move with their box's velocity, not with the camera."""
  scene = synthetic.make_scene(0)
  # At t = 3 an oncoming car is close (the first one passes within ~20 frames).
  f0 = synthetic.render_frame(scene, 3, WARP_H, WARP_W)
  f1 = synthetic.render_frame(scene, 4, WARP_H, WARP_W)
  ids = f0["object_id"]
  moving = f0["dynamic"] & ~f0["backdrop"]
  assert moving.sum() > 300
  assert np.all(scene.box_moving[ids[moving]])
  assert np.any(scene.box_velocity[ids[moving], 2] < 0)  # Oncoming.
  world0 = _to_world(f0, _backproject(f0))
  static_warp, ident, inside, _ = _warp_errors(f0, f1, world0)
  world0[moving] += scene.box_velocity[ids[moving]]
  warp, _, inside_moved, visible = _warp_errors(f0, f1, world0)
  sel = moving & inside_moved & visible
  assert sel.sum() > 300
  # Small boxes are mostly edges, where bilinear warps mix surfaces.
  assert warp[sel].mean() < 0.3 * static_warp[sel].mean()


def test_tfds_builder_generates_and_reads_back(tmp_path, capsys):
  from mono_vifi_jax.data import synthetic_tfds
  import tensorflow_datasets as tfds

  builder = synthetic_tfds.prepare(str(tmp_path), "tiny")
  assert str(tmp_path) in str(builder.data_dir)
  # Our own lines, not TFDS's "Downloading and preparing dataset Unknown size ...".
  out = capsys.readouterr().out
  assert "building the frame store mono_vifi_synthetic" in out and "Downloading" not in out
  synthetic_tfds.prepare(str(tmp_path), "tiny")
  assert capsys.readouterr().out == ""  # a built store is reused silently
  cfg = builder.builder_config
  train = tfds.data_source("mono_vifi_synthetic/tiny", split="train",
                           data_dir=str(tmp_path / synthetic_tfds.TFDS_SUBDIR))
  test = builder.as_data_source("test")
  assert len(train) == cfg.num_train_sequences * cfg.frames_per_sequence
  assert len(test) == cfg.num_test_sequences * cfg.frames_per_sequence
  # Records are ordered by (sequence, frame), so triplets can be formed by index.
  order = [(train[i]["sequence_id"], train[i]["frame_index"]) for i in range(len(train))]
  assert order == [(s, t) for s in cfg.seeds("train") for t in range(cfg.frames_per_sequence)]
  test_ids = {test[i]["sequence_id"] for i in range(len(test))}
  assert test_ids.isdisjoint(cfg.seeds("train"))
  for ds, i in ((train, 5), (test, 2)):
    example = ds[i]
    direct = synthetic.render_frame(synthetic.make_scene(example["sequence_id"]),
                                    example["frame_index"], cfg.height, cfg.width)
    for key in ("image", "depth", "K", "K_norm", "pose", "dynamic", "backdrop"):
      assert example[key].dtype == direct[key].dtype, key
      np.testing.assert_array_equal(example[key], direct[key], err_msg=key)
    assert example["num_frames"] == cfg.frames_per_sequence
  assert "tensorflow" not in sys.modules


@pytest.mark.parametrize("family,seed,t,t_to", [("city", 0, 3.5, 3.0), ("city", 0, 3.5, 4.0),
                                                ("highway", 2, 6.0, 7.0), ("van", 1, 0.5, 0.0)])
def test_render_flow_is_the_reprojection_of_every_pixel(family, seed, t, t_to):
  """Each pixel's point, moved with its box and projected into frame t_to; the backdrop by the
  rotation alone; and the flow explains the frame at t_to."""
  scene = synthetic.make_scene(seed, synthetic.FAMILIES[family])
  f0 = synthetic.render_frame(scene, t, WARP_H, WARP_W)
  f1 = synthetic.render_frame(scene, t_to, WARP_H, WARP_W)
  flow = synthetic.render_flow(scene, t, t_to, WARP_H, WARP_W)
  assert flow.shape == (WARP_H, WARP_W, 2) and flow.dtype == np.float32
  world0 = _to_world(f0, _backproject(f0))
  ids = f0["object_id"]
  on_box = ids >= 0
  world0[on_box] += (t_to - t) * scene.box_velocity[ids[on_box]]
  x, y, _ = _project(f1, world0)
  v, u = np.mgrid[0:WARP_H, 0:WARP_W]
  solid = ~f0["backdrop"]
  np.testing.assert_allclose(flow[..., 0][solid], (x - u)[solid], atol=2e-3)
  np.testing.assert_allclose(flow[..., 1][solid], (y - v)[solid], atol=2e-3)
  # The backdrop is at infinity: its directions turn with the camera.
  rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(f0["K"].astype(np.float64)).T
  dirs = rays @ f0["pose"][:3, :3].astype(np.float64).T
  xb, yb, _ = _project(f1, f1["pose"][:3, 3].astype(np.float64) + dirs)
  sky = f0["backdrop"]
  np.testing.assert_allclose(flow[..., 0][sky], (xb - u)[sky], atol=2e-3)
  np.testing.assert_allclose(flow[..., 1][sky], (yb - v)[sky], atol=2e-3)
  # Warped by its flow, frame t_to becomes frame t wherever the point is seen in both.
  i0, i1 = f0["image"] / 255.0, f1["image"] / 255.0
  xs, ys = u + flow[..., 0], v + flow[..., 1]
  inside = (xs >= 0) & (xs <= WARP_W - 1) & (ys >= 0) & (ys <= WARP_H - 1)
  warp = np.abs(_bilinear(i1, xs, ys) - i0).mean(-1)[inside]
  ident = np.abs(i1 - i0).mean(-1)[inside]
  assert warp.mean() < 0.4 * ident.mean(), (warp.mean(), ident.mean())


def test_render_flow_to_the_same_time_is_zero_and_checks_times():
  scene = synthetic.make_scene(0)
  np.testing.assert_allclose(synthetic.render_flow(scene, 2.5, 2.5, H, W), 0.0, atol=1e-4)
  with pytest.raises(ValueError, match="t_to=-1 is outside"):
    synthetic.render_flow(scene, 0, -1, H, W)
