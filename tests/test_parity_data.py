"""parity_data.py's recording, matching and table (no official checkout needed)."""

import os
import random
import sys

import numpy as np
import pytest

from mono_vifi_jax.data import augment, frame_store, samples

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                "experiments"))
import parity_data  # noqa: E402  pylint: disable=wrong-import-position

H, W = 32, 64


def _split():
  rng = np.random.default_rng(0)
  k = np.array([[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]], np.float32)
  source = [{"image": rng.integers(0, 256, (40, 100, 3), dtype=np.uint8), "K": k,
             "sequence": b"s", "frame_index": np.int64(i)} for i in range(3)]
  # The second triplet is a missing-neighbour one: three copies of the centre frame.
  return frame_store.FrameSplit(source, np.array([(0, 1, 2), (1, 1, 1)], np.int64), "mem", None)


def test_a_folder_that_is_not_a_checkout_is_named(tmp_path):
  with pytest.raises(SystemExit, match=str(tmp_path)):
    parity_data.main(["--official_repo", str(tmp_path)])


def test_recording_random_replays_python_random():
  rec, ref = parity_data.RecordingRandom(5), random.Random(5)
  got = [rec.random(), rec.uniform(1.2, 2.0), rec.uniform(-5, 5)]
  assert got == [ref.random(), ref.uniform(1.2, 2.0), ref.uniform(-5, 5)]
  assert rec.uniforms[1] * 0.8 + 1.2 == got[1]


def _official_item(sample):
  """Our sample laid out as the official loader's dict (NCHW per sample)."""
  chw = lambda x: np.asarray(x, np.float32).transpose(2, 0, 1)
  item = {}
  for i, k in enumerate((-1, 0, 1)):
    item[("color", k, 0)] = chw(sample["frames"][i])
    item[("color_aug", k, 0)] = chw(sample["frames_aug"][i])
    item[("color_affine", k, 0)] = chw(sample["frames_affine"][i])
  item[("color_affine_aug", 0, 0)] = chw(sample["frame_affine_aug"])
  return item


@pytest.mark.parametrize("t", [0, 1])
def test_jitter_draws_are_found_by_the_images_they_made(t):
  # Three identical frames (t = 1) are told apart by their jittered outputs.
  split = _split()
  jitters = [augment.ColorJitterParams(order, b, 1.0, 1.0, 0.0) for order, b in
             [((0, 1, 2, 3), 0.85), ((1, 0, 2, 3), 1.15), ((3, 2, 1, 0), 0.9), ((0, 1, 2, 3), 1.1)]]
  draws = samples.SampleDraws(True, True, np.array([0.3, 0.6, 0.2, 0.7]), tuple(jitters))
  sample = samples.sample_from_draws(split, t, draws, height=H, width=W)
  item = _official_item(sample)
  u8 = lambda x: np.rint(np.asarray(x) * 255).astype(np.uint8)
  images = list(sample["frames"]) + [sample["frames_affine"][1]]
  augmented = list(sample["frames_aug"]) + [sample["frame_affine_aug"]]
  calls = [(u8(a), u8(b), p) for a, b, p in zip(images, augmented, jitters)][::-1]  # any order
  rec = parity_data.RecordingRandom(0)
  rec.uniforms[:] = [0.9, 0.8, 0.3, 0.6, 0.2, 0.7]  # colour, flip, ratio, w0, h0, angle
  got = parity_data.draws_from_record(rec, calls, item, use_affine=True)
  assert got.color_aug and got.flip and tuple(got.jitters) == tuple(jitters)
  np.testing.assert_array_equal(got.affine_uniforms, draws.affine_uniforms)
  with pytest.raises(AssertionError, match="ColorJitter ran"):
    rec.uniforms[0] = 0.1
    parity_data.draws_from_record(rec, calls, item, use_affine=True)


def test_table_goals():
  table = parity_data.Table()
  table.add("kitti", "frames", np.full(3, 1.0 / 255), np.zeros(3))
  table.add("kitti", "box", np.array([1, 2]), np.array([1, 2]))
  assert table.ok and "| kitti | frames | 1 grey levels |" in table.render()
  table.add("kitti", "Rc", np.float32(1.0) + np.float32(2 ** -23), np.float32(1.0))
  assert not table.ok and "FAIL" in table.render()
  with pytest.raises(AssertionError, match="shape"):
    table.add("kitti", "K", np.zeros((3, 3)), np.zeros((4, 4)))
