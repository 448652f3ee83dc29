"""Tests of the video-folder reader (mono_vifi_jax.data.folder)."""

import pathlib

import numpy as np
import pytest
from PIL import Image

from mono_vifi_jax.data import batching, folder, frame_store
from mono_vifi_jax.data.errors import DataError

NH, NW = 24, 40
K_PIX = [[20.0, 0, 20.0], [0, 24.0, 12.0], [0, 0, 1]]


def _listing(root):
  return sorted((str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns)
                for p in pathlib.Path(root).rglob("*"))


def _write_seq(root, name, n, ext=".png", depth=False, static=(), seed=0, K=K_PIX):
  rng = np.random.default_rng(seed)
  img_dir = root / name / "image"
  img_dir.mkdir(parents=True)
  imgs = []
  prev = None
  for i in range(n):
    img = prev if i in static else rng.integers(0, 256, (NH, NW, 3), dtype=np.uint8)
    prev = img
    Image.fromarray(img).save(img_dir / f"f{i:03d}{ext}", quality=95)
    imgs.append(img)
    if depth:
      (root / name / "depth").mkdir(exist_ok=True)
      np.save(root / name / "depth" / f"f{i:03d}.npy", rng.random((NH, NW)).astype(np.float32) * 80)
  if K is not None:
    np.savetxt(root / name / "intrinsics.txt", K)
  return imgs


def test_build_read_and_triplets(tmp_path):
  root = tmp_path / "videos"
  _write_seq(root, "a", 5, depth=True)
  _write_seq(root, "b", 4, ext=".jpg", depth=True, seed=1)
  before = _listing(root)
  store = folder.build_folder(root, tmp_path / "store")
  assert _listing(root) == before
  sp = frame_store.open_split(store, "train")
  assert len(sp.source) == 9 and len(sp) == 3 + 2 and sp.depth_shape == [NH, NW]
  K_norm = np.array(K_PIX, np.float32) / np.array([[NW], [NH], [1]], np.float32)
  for t, (seq, mid) in enumerate([("a", 1), ("a", 2), ("a", 3), ("b", 1), ("b", 2)]):
    for o, fi in zip((-1, 0, 1), sp.triplets[t]):
      ex = sp.source[int(fi)]
      assert ex["sequence"].decode() == seq and int(ex["frame_index"]) == mid + o
      ext = ".png" if seq == "a" else ".jpg"
      # JPEGs are stored as PNG of PIL's decode: identical pixels.
      want = np.asarray(Image.open(root / seq / "image" / f"f{mid + o:03d}{ext}").convert("RGB"))
      np.testing.assert_array_equal(ex["image"], want)
      np.testing.assert_array_equal(ex["K"], K_norm)
      np.testing.assert_array_equal(ex["depth"], np.load(root / seq / "depth" / f"f{mid + o:03d}.npy"))
  with batching.TrainPipeline(sp, height=32, width=64, global_batch_size=2, num_workers=2) as p:
    b = p.batch(0)
  assert b["depth"].shape == (2, 32, 64)


def test_stride_and_static_frames(tmp_path):
  root = tmp_path / "videos"
  _write_seq(root, "a", 7, static=(2, 3))  # frames 2 and 3 repeat frame 1
  sp = frame_store.open_split(folder.build_folder(root, tmp_path / "s1", static_threshold=0.01),
                              "train")
  kept = [int(sp.source[i]["frame_index"]) for i in range(len(sp.source))]
  assert kept == [0, 1, 4, 5, 6]
  np.testing.assert_array_equal(sp.triplets, [[0, 1, 2], [1, 2, 3], [2, 3, 4]])
  sp = frame_store.open_split(folder.build_folder(root, tmp_path / "s2", stride=2), "train")
  assert [int(sp.source[i]["frame_index"]) for i in range(len(sp.source))] == [0, 2, 4, 6]
  assert not sp.has_depth


def test_select_frames_rule():
  a = np.zeros((2, 2, 3), np.uint8)
  b = a + 3     # mean |diff| = 3/255 ≈ 0.0118 from a
  c = a + 5     # 2/255 from b, 5/255 from a
  assert folder.select_frames([a, b, c], 0.01) == [0, 1]          # c is close to b (kept)
  assert folder.select_frames([a, a + 1, c], 0.01) == [0, 2]      # compared to the last kept
  assert folder.select_frames([a, a, a], 0.0) == [0, 1, 2]


def test_missing_intrinsics(tmp_path):
  root = tmp_path / "videos"
  _write_seq(root, "a", 4)
  _write_seq(root, "b", 4, K=None)
  with pytest.raises(DataError, match=r"b/intrinsics.txt: intrinsics file not found"):
    folder.build_folder(root, tmp_path / "store")


@pytest.mark.parametrize("text,match", [("1 2 3\n4 5 6\n", "not 3x3"), ("a b c\n", "cannot parse"),
                                        ("1 0 0\n0 1 0\n0 0 2\n", "not a pinhole K")])
def test_bad_intrinsics(tmp_path, text, match):
  root = tmp_path / "videos"
  _write_seq(root, "a", 4)
  (root / "a" / "intrinsics.txt").write_text(text)
  with pytest.raises(DataError, match=match):
    folder.build_folder(root, tmp_path / "store")


def test_short_sequence(tmp_path):
  root = tmp_path / "videos"
  _write_seq(root, "a", 4)
  _write_seq(root, "short", 2)
  with pytest.raises(DataError, match=r"short: 2 usable frame\(s\) after stride 1"):
    folder.build_folder(root, tmp_path / "store")
  # Stride can make a sequence too short, too.
  with pytest.raises(DataError, match="a: 2 usable frame"):
    folder.build_folder(root, tmp_path / "store", stride=3, splits={"train": ["a"]})


def test_corrupt_image_and_bad_depth(tmp_path):
  root = tmp_path / "videos"
  _write_seq(root, "a", 4, depth=True)
  bad = root / "a" / "image" / "f002.png"
  good = bad.read_bytes()
  bad.write_bytes(good[:50])
  with pytest.raises(DataError, match="f002.png: cannot read the image"):
    folder.build_folder(root, tmp_path / "store")
  bad.write_bytes(good)
  np.save(root / "a" / "depth" / "f001.npy", np.zeros((NH, NW + 1), np.float32))
  with pytest.raises(DataError, match=r"f001.npy: depth of shape \(24, 41\)"):
    folder.build_folder(root, tmp_path / "store")
  (root / "a" / "depth" / "f001.npy").unlink()
  with pytest.raises(DataError, match="f001.npy: depth map missing"):
    folder.build_folder(root, tmp_path / "store")


def test_mixed_sizes_and_empty_root(tmp_path):
  root = tmp_path / "videos"
  _write_seq(root, "a", 4)
  Image.new("RGB", (NW + 2, NH)).save(root / "a" / "image" / "f004.png")
  with pytest.raises(DataError, match="f004.png: image of size"):
    folder.build_folder(root, tmp_path / "store")
  (tmp_path / "empty").mkdir()
  (tmp_path / "empty" / "readme.txt").write_text("x")
  with pytest.raises(DataError, match="no <sequence>/image/ folder"):
    folder.build_folder(tmp_path / "empty", tmp_path / "store")
  with pytest.raises(DataError, match="stride=0"):
    folder.build_folder(root, tmp_path / "store", stride=0)
