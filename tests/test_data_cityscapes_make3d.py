"""Tests of the Cityscapes and Make3D readers."""

import json
import pathlib

import numpy as np
import pytest
from PIL import Image, ImageFile
from scipy.io import savemat

from mono_vifi_jax.data import batching, cityscapes, frame_store, make3d
from mono_vifi_jax.data.errors import DataError

RAW_W, RAW_H = 128, 64          # raw Cityscapes frames (really 2048x1024)
TRAIN_SIZE = (64, 32)           # training resize (really 1024x512) → crop to 24 rows
CAM = {"fx": 140.5, "fy": 141.25, "u0": 63.3, "v0": 30.9}


def _listing(root):
  return sorted((str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns)
                for p in pathlib.Path(root).rglob("*"))


def _write_city(root, split, seq, frames, camera_frames, seed=0):
  rng = np.random.default_rng(seed)
  d = root / "leftImg8bit_sequence" / split / "ulm"
  d.mkdir(parents=True, exist_ok=True)
  for f in frames:
    img = rng.integers(0, 256, (RAW_H, RAW_W, 3), dtype=np.uint8)
    Image.fromarray(img).save(d / f"ulm_{seq}_{f:06d}_leftImg8bit.png")
  c = root / "camera" / split / "ulm"
  c.mkdir(parents=True, exist_ok=True)
  for f in camera_frames:
    (c / f"ulm_{seq}_{f:06d}_camera.json").write_text(json.dumps({"intrinsic": CAM, "extrinsic": {}}))


@pytest.fixture
def city(tmp_path):
  root = tmp_path / "cityscapes"
  _write_city(root, "train", "000001", range(17, 22), [19])
  _write_city(root, "test", "000007", range(17, 22), [19], seed=1)
  _write_city(root, "test", "000008", [19], [19], seed=2)  # no neighbours
  return root


def test_cityscapes_train_preprocessing(tmp_path, city):
  split = tmp_path / "train_files.txt"
  split.write_text("ulm ulm_000001_000019\n")
  before = _listing(city)
  store = cityscapes.build_cityscapes(city, tmp_path / "store", train_files=split,
                                      train_size=TRAIN_SIZE)
  assert _listing(city) == before  # nothing written into the user's data
  sp = frame_store.open_split(store, "train")
  assert len(sp.source) == 3 and sp.triplets.tolist() == [[0, 1, 2]]
  for fi, frame in zip(sp.triplets[0], (17, 19, 21)):
    ex = sp.source[int(fi)]
    raw = Image.open(city / "leftImg8bit_sequence/train/ulm" / f"ulm_000001_{frame:06d}_leftImg8bit.png")
    want = raw.convert("RGB").resize(TRAIN_SIZE, Image.LANCZOS).crop((0, 0, 64, 24))
    np.testing.assert_array_equal(ex["image"], np.asarray(want))
    assert int(ex["frame_index"]) == frame
    # fx·(64/128) = 70.25 → /64; cx 31.65 → /64; fy·(32/64) = 70.625 → /24; cy 15.45 → /24.
    want_k = np.array([[70.25 / 64, 0, 31.65 / 64], [0, 70.625 / 24, 15.45 / 24], [0, 0, 1]])
    np.testing.assert_allclose(ex["K"], want_k, rtol=1e-6)
  # collect_train finds the same single sample (only 19 has both ±2 neighbours).
  store2 = cityscapes.build_cityscapes(city, tmp_path / "store2", collect_train=True,
                                       train_size=TRAIN_SIZE)
  sp2 = frame_store.open_split(store2, "train")
  assert sp2.triplets.tolist() == [[0, 1, 2]]
  np.testing.assert_array_equal(sp2.source[1]["image"], sp.source[1]["image"])


def test_cityscapes_test_split_and_gt(tmp_path, city):
  split = tmp_path / "test_files.txt"
  split.write_text("ulm ulm_000007_000019\nulm ulm_000008_000019\n")
  gt_dir = tmp_path / "gt_depths"
  gt_dir.mkdir()
  gts = [np.random.default_rng(i).random((RAW_H, RAW_W)).astype(np.float32) for i in range(2)]
  for i, g in enumerate(gts):
    np.save(gt_dir / f"{i:03d}_depth.npy", g)
  store = cityscapes.build_cityscapes(city, tmp_path / "store", test_files=split, gt_depth_dir=gt_dir)
  sp = frame_store.open_split(store, "test")
  assert sp.depth_shape == [RAW_H, RAW_W]
  c0 = sp.triplets[0]
  assert [int(sp.source[int(i)]["frame_index"]) for i in c0] == [17, 19, 21]
  assert len(set(sp.triplets[1].tolist())) == 1  # no neighbours: centre copies
  ex = sp.source[int(c0[1])]
  raw = Image.open(city / "leftImg8bit_sequence/test/ulm/ulm_000007_000019_leftImg8bit.png")
  np.testing.assert_array_equal(ex["image"], np.asarray(raw.convert("RGB"))[:48])
  np.testing.assert_allclose(ex["K"], [[140.5 / 128, 0, 63.3 / 128], [0, 141.25 / 48, 30.9 / 48],
                                       [0, 0, 1]], rtol=1e-6)
  np.testing.assert_array_equal(ex["depth"], gts[0])
  b = next(batching.eval_batches(sp, height=32, width=96, global_batch_size=2))
  np.testing.assert_array_equal(b["depth"], np.stack(gts))


def test_cityscapes_bad_input(tmp_path, city):
  split = tmp_path / "train_files.txt"
  split.write_text("ulm ulm_000001_000020\n")  # needs frame 22
  with pytest.raises(DataError, match="ulm_000001_000022_leftImg8bit.png: missing frame"):
    cityscapes.build_cityscapes(city, tmp_path / "store", train_files=split, train_size=TRAIN_SIZE)
  split.write_text("ulm ulm_000001_000019\n")
  for p in (city / "camera" / "train" / "ulm").iterdir():
    p.unlink()
  with pytest.raises(DataError, match="missing intrinsics file"):
    cityscapes.build_cityscapes(city, tmp_path / "store", train_files=split, train_size=TRAIN_SIZE)
  split.write_text("ulm ulm-000001-000019\n")
  with pytest.raises(DataError, match="train_files.txt:1: malformed line"):
    cityscapes.build_cityscapes(city, tmp_path / "store", train_files=split)
  test = tmp_path / "test_files.txt"
  test.write_text("ulm ulm_000007_000019\n")
  with pytest.raises(DataError, match="000_depth.npy: ground truth"):
    cityscapes.build_cityscapes(city, tmp_path / "store", test_files=test, gt_depth_dir=tmp_path)
  (city / "camera/test/ulm/ulm_000007_000019_camera.json").write_text("{}")
  with pytest.raises(DataError, match="cannot read the intrinsics"):
    cityscapes.build_cityscapes(city, tmp_path / "store", test_files=test)


# -- Make3D -------------------------------------------------------------------

BOX = (0, 10, 40, 30)  # a small stand-in for (0, 710, 1704, 1562)


def _write_make3d(root, names):
  rng = np.random.default_rng(0)
  (root / "Test134").mkdir(parents=True)
  (root / "Gridlaserdata").mkdir()
  grids = {}
  for name in names:
    img = rng.integers(0, 256, (48, 40, 3), dtype=np.uint8)
    Image.fromarray(img).save(root / "Test134" / f"img-{name}.jpg", quality=90)
    grid = rng.random((55, 305, 4)) * 80
    savemat(root / "Gridlaserdata" / f"depth_sph_corr-{name}.mat", {"Position3DGrid": grid})
    grids[name] = grid
  return grids


def test_make3d(tmp_path):
  root = tmp_path / "make3d"
  names = ["060705-17.10.14-p-049t000", "060705-17.10.14-p-080t000"]
  grids = _write_make3d(root, names)
  lst = tmp_path / "test_files.txt"
  lst.write_text("\n".join(names[::-1]) + "\n")
  before = _listing(root)
  store = make3d.build_make3d(root, tmp_path / "store", test_files=lst, crop_box=BOX)
  assert _listing(root) == before
  sp = frame_store.open_split(store, "test")
  assert sp.triplets.tolist() == [[0, 0, 0], [1, 1, 1]] and sp.depth_shape == [21, 305]
  for i, name in enumerate(names[::-1]):
    ex = sp.source[i]
    want = Image.open(root / "Test134" / f"img-{name}.jpg").convert("RGB").crop(BOX)
    np.testing.assert_array_equal(ex["image"], np.asarray(want))
    np.testing.assert_array_equal(ex["depth"], grids[name][17:38, :, 3].astype(np.float32))
    assert np.isnan(ex["K"]).all()
  b = next(batching.eval_batches(sp, height=32, width=64, global_batch_size=2))
  assert b["depth"].shape == (2, 21, 305) and b["frames"].shape == (2, 3, 32, 64, 3)


def test_make3d_truncated_and_bad_input(tmp_path):
  root = tmp_path / "make3d"
  names = ["a", "b"]
  _write_make3d(root, names)
  jpg = root / "Test134" / "img-b.jpg"
  data = jpg.read_bytes()
  jpg.write_bytes(data[:len(data) // 2])
  # Truncated JPEGs decode as far as they go, as the official loader allows.
  store = make3d.build_make3d(root, tmp_path / "store", crop_box=BOX)
  assert len(frame_store.open_split(store, "test")) == 2
  assert not ImageFile.LOAD_TRUNCATED_IMAGES  # PIL's global flag is restored
  with pytest.raises(DataError, match="img-b.jpg: cannot read the image"):
    make3d.build_make3d(root, tmp_path / "store2", crop_box=BOX, allow_truncated=False)
  with pytest.raises(DataError, match=r"img-a.jpg: 40×48 is smaller than the crop box"):
    make3d.build_make3d(root, tmp_path / "store3")
  savemat(root / "Gridlaserdata" / "depth_sph_corr-a.mat", {"Other": np.zeros(3)})
  with pytest.raises(DataError, match="depth_sph_corr-a.mat: cannot read Position3DGrid"):
    make3d.build_make3d(root, tmp_path / "store4", crop_box=BOX)
