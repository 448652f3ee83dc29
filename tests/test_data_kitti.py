"""Tests of the KITTI raw reader, its frame store and the Eigen GT export."""

import pathlib

import numpy as np
import pytest
from PIL import Image

from mono_vifi_jax import intrinsics
from mono_vifi_jax.data import batching, frame_store, kitti
from mono_vifi_jax.data.errors import DataError

DRIVE = "2011_09_26/2011_09_26_drive_0001_sync"
NH, NW = 24, 80  # native frames (KITTI is 375x1242)


def _listing(root):
  return sorted((str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns)
                for p in pathlib.Path(root).rglob("*"))


@pytest.fixture
def raw(tmp_path):
  """A KITTI raw tree: one drive, cameras 2 and 3, frames 0..5, random content."""
  root = tmp_path / "kitti_raw"
  rng = np.random.default_rng(0)
  for cam in (2, 3):
    d = root / DRIVE / f"image_0{cam}" / "data"
    d.mkdir(parents=True)
    for i in range(6):
      Image.fromarray(rng.integers(0, 256, (NH, NW, 3), dtype=np.uint8)).save(d / f"{i:010d}.png")
  return root


def _split(tmp_path, name, lines):
  path = tmp_path / name
  path.write_text("".join(line + "\n" for line in lines))
  return path


def test_build_and_read(tmp_path, raw):
  train = _split(tmp_path, "train.txt", [f"{DRIVE} {i} {s}" for i in (1, 2, 4) for s in "lr"])
  before = _listing(raw)
  store = kitti.build_kitti(raw, tmp_path / "store", {"train": train})
  assert _listing(raw) == before  # nothing written into the user's data
  sp = frame_store.open_split(store, "train")
  # Frames 0..5 of both cameras, each stored once, although triplets overlap.
  assert len(sp.source) == 12 and len(sp) == 6 and not sp.has_depth
  lines = kitti.read_split_file(train)
  for t, line in enumerate(lines):
    for offset, fi in zip((-1, 0, 1), sp.triplets[t]):
      ex = sp.source[int(fi)]
      assert ex["sequence"].decode() == f"{DRIVE}/image_0{line.camera}"
      assert int(ex["frame_index"]) == line.frame + offset
      png = kitti.image_path(raw, line.folder, line.frame + offset, line.camera)
      np.testing.assert_array_equal(ex["image"], np.asarray(Image.open(png).convert("RGB")))
      np.testing.assert_array_equal(ex["K"], kitti.KITTI_K_NORM)
      assert ex["depth"].shape == (0, 0)
  # The official 640x192 pixel intrinsics (docs/conventions.md §8).
  np.testing.assert_allclose(intrinsics.to_pixels(kitti.KITTI_K_NORM, 192, 640),
                             [[371.2, 0, 320], [0, 368.64, 96], [0, 0, 1]], rtol=1e-7)
  # Building again reuses the store.
  assert kitti.build_kitti(raw, tmp_path / "store", {"train": train}) == store


def test_test_split_with_gt_and_missing_neighbours(tmp_path, raw):
  test = _split(tmp_path, "test.txt", [f"{DRIVE} 0 l", f"{DRIVE} 3 r", f"{DRIVE} 5 l"])
  rng = np.random.default_rng(1)
  gts = [rng.random((NH, NW), np.float32), rng.random((NH - 2, NW), np.float32),
         rng.random((NH, NW - 4), np.float32)]
  data = np.empty(3, object)
  for i, g in enumerate(gts):
    data[i] = g
  np.savez_compressed(tmp_path / "gt_depths.npz", data=data)
  loaded = kitti.load_gt_depths(tmp_path / "gt_depths.npz")
  for a, b in zip(loaded, gts):
    np.testing.assert_array_equal(a, b)

  store = kitti.build_kitti(raw, tmp_path / "store", {"test": test},
                            gt_depths={"test": tmp_path / "gt_depths.npz"})
  sp = frame_store.open_split(store, "test")
  assert sp.depth_shape == [NH, NW]
  # Frame 0 has no −1 and frame 5 no +1: both neighbours become the centre (docs/conventions.md §8).
  assert len(set(sp.triplets[0].tolist())) == 1 and len(set(sp.triplets[2].tolist())) == 1
  assert len(set(sp.triplets[1].tolist())) == 3
  for t in range(3):
    np.testing.assert_array_equal(sp.source[int(sp.triplets[t][1])]["depth"], gts[t])
  batches = list(batching.eval_batches(sp, height=32, width=64, global_batch_size=2))
  b = batches[0]
  assert b["depth"].shape == (2, NH, NW)
  np.testing.assert_array_equal(b["depth_hw"], [[NH, NW], [NH - 2, NW]])
  np.testing.assert_array_equal(b["depth"][1, :NH - 2], gts[1])
  assert not b["depth"][1, NH - 2:].any()
  np.testing.assert_array_equal(b["frames"][0, 0], b["frames"][0, 2])
  np.testing.assert_array_equal(batches[1]["_mask"], [True, False])

  with pytest.raises(DataError, match="missing neighbour"):
    kitti.build_kitti(raw, tmp_path / "store2", {"test": test}, missing_neighbour="error")


def test_gt_count_must_match_lines(tmp_path, raw):
  test = _split(tmp_path, "test.txt", [f"{DRIVE} 1 l", f"{DRIVE} 2 l"])
  np.savez_compressed(tmp_path / "gt.npz", data=np.zeros((3, NH, NW), np.float32))
  with pytest.raises(DataError, match="3 depth maps for the 2 lines"):
    kitti.build_kitti(raw, tmp_path / "store", {"test": test}, gt_depths={"test": tmp_path / "gt.npz"})


@pytest.mark.parametrize("line,match", [
    (f"{DRIVE} 1", "malformed line"),
    (f"{DRIVE} one l", "not an integer"),
    (f"{DRIVE} 1 x", "malformed line"),
])
def test_malformed_split_lines(tmp_path, raw, line, match):
  path = _split(tmp_path, "bad.txt", [f"{DRIVE} 1 l", line])
  with pytest.raises(DataError, match=match) as e:
    kitti.read_split_file(path)
  assert f"{path}:2" in str(e.value)


def test_missing_centre_frame(tmp_path, raw):
  path = _split(tmp_path, "train.txt", [f"{DRIVE} 1 l", f"{DRIVE} 9 l"])
  with pytest.raises(DataError, match="0000000009.png: missing frame named by .*train.txt:2"):
    kitti.build_kitti(raw, tmp_path / "store", {"train": path})
  assert not (tmp_path / "store" / "mono_vifi_kitti_raw" / "1.0.0").exists()


def test_corrupt_image(tmp_path, raw):
  png = kitti.image_path(raw, DRIVE, 2, 2)
  png.write_bytes(png.read_bytes()[:60])  # truncated
  path = _split(tmp_path, "train.txt", [f"{DRIVE} 1 l"])
  with pytest.raises(DataError, match="0000000002.png: cannot read the image"):
    kitti.build_kitti(raw, tmp_path / "store", {"train": path})


def test_data_dir_inside_raw_is_refused(tmp_path, raw):
  path = _split(tmp_path, "train.txt", [f"{DRIVE} 1 l"])
  with pytest.raises(DataError, match="inside the raw dataset folder"):
    kitti.build_kitti(raw, raw / "store", {"train": path})


# -- Eigen GT from velodyne ---------------------------------------------------

CAM2CAM = """calib_time: 09-Jan-2012 13:57:47
S_rect_02: 8.000000e+00 6.000000e+00
R_rect_00: 1 0 0 0 1 0 0 0 1
P_rect_02: 4 0 4 0 0 4 3 0 0 0 1 0
P_rect_03: 4 0 4 -4 0 4 3 0 0 0 1 0
"""
# Velodyne (forward, left, up) → camera (right, down, forward), no offset.
VELO2CAM = """calib_time: 15-Mar-2012 11:37:16
R: 0 -1 0 0 0 -1 1 0 0
T: 0 0 0
"""


def _velodyne(tmp_path, points):
  date = tmp_path / "raw" / "2011_09_26"
  date.mkdir(parents=True, exist_ok=True)
  (date / "calib_cam_to_cam.txt").write_text(CAM2CAM)
  (date / "calib_velo_to_cam.txt").write_text(VELO2CAM)
  velo = date / "2011_09_26_drive_0001_sync" / "velodyne_points" / "data"
  velo.mkdir(parents=True, exist_ok=True)
  pts = np.array([(x, y, z, 0.5) for x, y, z in points], np.float32)
  pts.tofile(velo / "0000000000.bin")
  return date, velo / "0000000000.bin"


def test_velodyne_depth_map(tmp_path):
  # Pixel (u, v) = (4·(−y)/x + 4, 4·(−z)/x + 3); stored at (round(u) − 1, round(v) − 1).
  points = [
      (2.0, 0.0, 0.0),     # A → row 2, col 3, depth 2
      (4.0, 0.0, 0.0),     # B → same pixel, depth 4: the duplicate keeps the minimum 2
      (-1.0, 0.0, 0.0),    # behind the camera: dropped
      (1.0, -10.0, 0.0),   # u = 44: outside the image, dropped
      (5.0, 3.75, 0.0),    # F → row 2, col 0, depth 5
      (3.0, -3.0, 0.75),   # E → row 1, col 7, depth 3
  ]
  date, bin_path = _velodyne(tmp_path, points)
  depth = kitti.velodyne_depth_map(date, bin_path, camera=2)
  want = np.zeros((6, 8), np.float32)
  want[2, 3] = 2.0
  want[1, 7] = 3.0
  # monodepth2's index row·(w−1) + col − 1 gives E and F the same key 13, so the group's
  # minimum (3) is written at the pixel of its first point, F.
  want[2, 0] = 3.0
  assert depth.dtype == np.float32 and depth.shape == (6, 8)
  np.testing.assert_array_equal(depth, want)

  # Camera 3 shifts u by −4/x (P_rect_03 has −f·b = −4): A lands at col 1.
  d3 = kitti.velodyne_depth_map(date, bin_path, camera=3)
  assert d3[2, 1] == 2.0


def test_export_gt_depth(tmp_path):
  date, _ = _velodyne(tmp_path, [(2.0, 0.0, 0.0)])
  split = _split(tmp_path, "test.txt", ["2011_09_26/2011_09_26_drive_0001_sync 0 r"] * 2)
  out = kitti.export_gt_depth(tmp_path / "raw", split, tmp_path / "gt" / "gt_depths.npz")
  maps = kitti.load_gt_depths(out)
  assert len(maps) == 2
  np.testing.assert_array_equal(maps[0], kitti.velodyne_depth_map(date, _velodyne(tmp_path, [(2.0, 0, 0)])[1]))
  with pytest.raises(DataError, match="inside the raw dataset folder"):
    kitti.export_gt_depth(tmp_path / "raw", split, tmp_path / "raw" / "gt.npz")
  (date / "calib_velo_to_cam.txt").write_text("R: 1 0 0\n")
  with pytest.raises(DataError, match="'R' is missing or does not have 9 numbers"):
    kitti.export_gt_depth(tmp_path / "raw", split, tmp_path / "gt" / "x.npz")
