"""Tests of the host input pipeline: data.frame_store, .samples, .batching, .augment."""

import colorsys

import numpy as np
import pytest
from PIL import Image, ImageEnhance

from mono_vifi_jax import intrinsics
from mono_vifi_jax.data import affine_params, augment, batching, folder, frame_store, samples
from mono_vifi_jax.data.errors import DataError

H, W = 32, 64           # network input
NH, NW = 40, 100        # native frames


def _frames(n, seed=0):
  rng = np.random.default_rng(seed)
  base = rng.integers(0, 256, (NH, NW, 3), dtype=np.uint8)
  # A smooth-ish moving pattern plus noise, so frames differ and jitter is visible.
  out = []
  for i in range(n):
    img = np.roll(base, 3 * i, axis=1).astype(np.int32)
    img = (img // 2 + 40 * i) % 256
    out.append(img.astype(np.uint8))
  return out


def _memory_split(n_frames=8, depth=False, k=None):
  K = np.array([[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]], np.float32) if k is None else k
  source = []
  for i, img in enumerate(_frames(n_frames)):
    ex = {"image": img, "K": K, "sequence": b"s", "frame_index": np.int64(i)}
    if depth:
      ex["depth"] = np.arange(NH * NW, dtype=np.float32).reshape(NH, NW) + i
    source.append(ex)
  triplets = np.array([(i - 1, i, i + 1) for i in range(1, n_frames - 1)], np.int64)
  return frame_store.FrameSplit(source, triplets, "mem", (NH, NW) if depth else None)


@pytest.fixture(scope="module")
def split():
  return _memory_split()


def _pipe(split, **kw):
  kw.setdefault("height", H)
  kw.setdefault("width", W)
  kw.setdefault("global_batch_size", 2)
  kw.setdefault("seed", 7)
  kw.setdefault("num_workers", 2)
  return batching.TrainPipeline(split, **kw)


def _equal_batches(a, b):
  assert a.keys() == b.keys()
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_batch_keys_shapes_dtypes(split):
  with _pipe(split) as p:
    b = p.batch(0)
  f32, i32 = np.float32, np.int32
  want = {
      "frames": ((2, 3, H, W, 3), f32), "frames_aug": ((2, 3, H, W, 3), f32),
      "frames_affine": ((2, 3, H, W, 3), f32), "frame_affine_aug": ((2, H, W, 3), f32),
      "K": ((2, 3, 3), f32), "inv_K": ((2, 4, 4), f32), "Rc": ((2, 3, 3), f32),
      "ratio": ((2,), f32), "angle": ((2,), f32), "box": ((2, 4), i32),
      "crop_offset": ((2, 2), i32), "valid_mask_rec": ((2, H, W, 1), f32),
      "valid_mask_cons": ((2, H, W, 1), f32), "flip": ((2,), np.bool_),
      "color_aug": ((2,), np.bool_), "index": ((2,), i32),
  }
  assert set(b) == set(want)
  for k, (shape, dtype) in want.items():
    assert b[k].shape == shape and b[k].dtype == dtype, k
  assert 0.0 <= b["frames"].min() and b["frames"].max() <= 1.0
  # K at H×W from the normalised KITTI K.
  np.testing.assert_allclose(b["K"][0], [[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1]],
                             rtol=1e-6)
  # inv_K is numpy's pinv of the 4×4 K, as the reference dataset computes it.
  k4 = np.eye(4, dtype=f32)
  k4[:3, :3] = b["K"][0]
  np.testing.assert_array_equal(b["inv_K"][0], np.linalg.pinv(k4))
  assert np.all((b["ratio"] >= 1.2) & (b["ratio"] < 2.0))
  assert np.all(np.abs(b["angle"]) <= 5.0)


def _replay(split, t, seed, epoch, shared=False):
  """Recomputes one sample from the documented draw order, with PIL directly."""
  rng = np.random.default_rng([seed, epoch, t])
  do_color, do_flip = rng.random() > 0.5, rng.random() > 0.5
  params = affine_params.sample_affine_params(rng, 1, H, W)
  p = {k: v[0] for k, v in params.items()}
  natives = []
  for i in split.triplets[t]:
    img = split.source[i]["image"]
    natives.append(Image.fromarray(np.ascontiguousarray(img[:, ::-1]) if do_flip else img))
  frames = [n.resize((W, H), Image.LANCZOS) for n in natives]
  views = [n.resize((int(p["wr"]), int(p["hr"])), Image.LANCZOS)
           .rotate(float(p["angle"]), resample=Image.BILINEAR)
           .crop((int(p["w0"]), int(p["h0"]), int(p["w0"]) + W, int(p["h0"]) + H)) for n in natives]
  jit = frames + [views[1]]
  if do_color:
    if shared:
      d = augment.sample_color_jitter(rng)
      draws = [d] * 4
    else:
      draws = [augment.sample_color_jitter(rng) for _ in range(4)]
    jit = [augment.apply_color_jitter(im, d) for im, d in zip(jit, draws)]
  f = lambda im: np.asarray(im, np.float32) / 255
  return do_color, do_flip, params, [f(x) for x in frames], [f(x) for x in views], [f(x) for x in jit]


@pytest.mark.parametrize("shared", [False, True])
def test_sample_matches_documented_recipe(split, shared):
  seed, epoch = 3, 1
  # Find one sample with colour aug and one with flip among the triplets.
  seen = set()
  for t in range(len(split)):
    s = samples.train_sample(split, t, seed=seed, epoch=epoch, height=H, width=W,
                             shared_color_jitter=shared)
    do_color, do_flip, params, frames, views, jit = _replay(split, t, seed, epoch, shared)
    assert bool(s["color_aug"]) == do_color and bool(s["flip"]) == do_flip
    seen.add((do_color, do_flip))
    np.testing.assert_array_equal(s["frames"], np.stack(frames))
    np.testing.assert_array_equal(s["frames_affine"], np.stack(views))
    np.testing.assert_array_equal(s["frames_aug"], np.stack(jit[:3]))
    np.testing.assert_array_equal(s["frame_affine_aug"], jit[3])
    ent = affine_params.host_affine_entries(params, s["K"][None], H, W)
    for k, v in ent.items():
      np.testing.assert_array_equal(s[k], v[0], err_msg=k)
    np.testing.assert_array_equal(s["crop_offset"], [params["w0"][0], params["h0"][0]])
    if do_color and not shared:
      # Independent draws per image (docs/conventions.md §4): the three frames get different jitter.
      d0 = s["frames_aug"][0] - s["frames"][0]
      d1 = s["frames_aug"][1] - s["frames"][1]
      assert not np.allclose(d0, d1)
  assert (True, True) in seen or (True, False) in seen
  assert any(f for _, f in seen)


def test_sample_is_made_from_its_draws(split):
  # train_sample = sample_from_draws(draw_sample(the sample's generator)); changing a draw
  # changes just what it controls.
  seed, epoch, t = 2, 0, 1
  draws = samples.draw_sample(np.random.default_rng([seed, epoch, t]))
  s = samples.train_sample(split, t, seed=seed, epoch=epoch, height=H, width=W)
  _equal_batches(batching.collate([s]), batching.collate([
      samples.sample_from_draws(split, t, draws, height=H, width=W)]))
  jitter = augment.ColorJitterParams((3, 2, 1, 0), 1.1, 0.9, 1.2, 0.05)
  mine = samples.SampleDraws(color_aug=True, flip=not draws.flip,
                             affine_uniforms=np.array([0.5, 0.25, 0.75, 0.1]), jitters=[jitter] * 4)
  m = samples.sample_from_draws(split, t, mine, height=H, width=W)
  native = np.asarray(split.source[int(split.triplets[t][1])]["image"])
  flipped = Image.fromarray(native[:, ::-1] if mine.flip else native)
  want = augment.apply_color_jitter(flipped.resize((W, H), Image.LANCZOS), jitter)
  np.testing.assert_array_equal(m["frames_aug"][1], np.asarray(want, np.float32) / 255)
  ratio = 1.2 + 0.8 * 0.5
  assert m["ratio"] == np.float32(ratio) and m["angle"] == np.float32(-5.0 + 10.0 * 0.1)
  with pytest.raises(ValueError, match="3 ColorJitter draws for 4"):
    samples.sample_from_draws(split, t, samples.SampleDraws(True, False, mine.affine_uniforms,
                                                            [jitter] * 3), height=H, width=W)
  no_affine = samples.sample_from_draws(split, t, samples.SampleDraws(False, False, None, ()),
                                        height=H, width=W)
  assert "Rc" not in no_affine and "frames_affine" not in no_affine


def test_flip_then_resize(split):
  # A flipped sample's frames are the resize of the mirrored native frame.
  for t in range(len(split)):
    s = samples.train_sample(split, t, seed=1, epoch=0, height=H, width=W, use_affine=False)
    if s["flip"]:
      native = split.source[split.triplets[t][1]]["image"]
      want = np.asarray(Image.fromarray(native).transpose(Image.FLIP_LEFT_RIGHT)
                        .resize((W, H), Image.LANCZOS), np.float32) / 255
      np.testing.assert_array_equal(s["frames"][1], want)
      assert "frames_affine" not in s and "Rc" not in s
      return
  pytest.fail("no flipped sample")


def test_virtual_frames_are_flipped_and_resized_with_the_frames(split):
  """``frames_virtual`` takes the path of ``frames``: a source that returns the triplet's own
  outer frames gives ``frames[[0, 2]]``, flipped or not; nothing else changes."""
  outer = lambda records: [records[0]["image"], records[2]["image"]]
  flips = set()
  for t in range(len(split)):
    plain = samples.train_sample(split, t, seed=1, epoch=0, height=H, width=W)
    s = samples.train_sample(split, t, seed=1, epoch=0, height=H, width=W, virtual_frames=outer)
    np.testing.assert_array_equal(s.pop("frames_virtual"), s["frames"][[0, 2]])
    _equal_batches(s, plain)
    flips.add(bool(s["flip"]))
  assert flips == {False, True}
  with _pipe(split, virtual_frames=outer) as p:
    b = p.batch(0)
  assert b["frames_virtual"].shape == (2, 2, H, W, 3)


def test_determinism_and_seed(split):
  with _pipe(split) as a, _pipe(split) as b, _pipe(split, seed=8) as c:
    _equal_batches(a.batch(5), b.batch(5))
    assert not np.array_equal(a.batch(5)["frames_aug"], c.batch(5)["frames_aug"])


def test_resume_position(split):
  with _pipe(split, prefetch=3) as running:
    batches = list(running.iterate(num_steps=7))  # 3 steps per epoch: crosses 2 epochs.
  assert running.steps_per_epoch == 3
  for k in (0, 4, 6):
    with _pipe(split, prefetch=0, num_workers=1) as fresh:
      _equal_batches(next(iter(fresh.iterate(start_step=k))), batches[k])


def test_epoch_order_and_drop_remainder(split):
  with _pipe(split, global_batch_size=4) as p:
    assert p.steps_per_epoch == len(split) // 4 == 1
    perm = np.random.default_rng(7 + 2).permutation(len(split))
    np.testing.assert_array_equal(p.local_indices(2), perm[:4])
    seen = np.concatenate([p.local_indices(s) for s in range(p.steps_per_epoch)])
    assert len(set(seen.tolist())) == len(seen)


def test_host_sharding(split):
  with _pipe(split, global_batch_size=4) as one:
    full = one.batch(1)
    shards = []
    for pi in range(2):
      with _pipe(split, global_batch_size=4, process_index=pi, process_count=2) as host:
        assert host.local_batch_size == 2
        shards.append(host.batch(1))
  for k in full:
    np.testing.assert_array_equal(np.concatenate([s[k] for s in shards]), full[k], err_msg=k)


def test_worker_count_does_not_change_batches(split):
  with _pipe(split, num_workers=1) as a, _pipe(split, num_workers=4) as b:
    for x, y in zip(a.iterate(num_steps=3), b.iterate(num_steps=3)):
      _equal_batches(x, y)


def test_depth_input_and_native():
  sp = _memory_split(depth=True)
  with _pipe(sp, use_affine=False) as p:
    b = p.batch(0)
  with _pipe(sp, use_affine=False, depth_size="native") as p:
    bn = p.batch(0)
  assert b["depth"].shape == (2, H, W) and bn["depth"].shape == (2, NH, NW)
  np.testing.assert_array_equal(bn["depth_hw"], [[NH, NW]] * 2)
  for j in range(2):
    t = b["index"][j]
    gt = sp.source[sp.triplets[t][1]]["depth"]
    gt = gt[:, ::-1] if b["flip"][j] else gt
    np.testing.assert_array_equal(bn["depth"][j], gt)
    want = np.asarray(Image.fromarray(np.ascontiguousarray(gt), "F").resize((W, H), Image.NEAREST))
    np.testing.assert_array_equal(b["depth"][j], want)


def test_eval_batches_pad_and_shard():
  sp = _memory_split(n_frames=7, depth=True)  # 5 samples
  out = list(batching.eval_batches(sp, height=H, width=W, global_batch_size=4))
  assert len(out) == 2
  np.testing.assert_array_equal(out[1]["_mask"], [True, False, False, False])
  np.testing.assert_array_equal(out[0]["index"], [0, 1, 2, 3])
  b = out[0]
  assert b["frames"].shape == (4, 3, H, W, 3) and b["depth"].shape == (4, NH, NW)
  native = sp.source[sp.triplets[2][0]]["image"]
  np.testing.assert_array_equal(
      b["frames"][2, 0], np.asarray(Image.fromarray(native).resize((W, H), Image.LANCZOS)) / np.float32(255))
  hosts = [list(batching.eval_batches(sp, height=H, width=W, global_batch_size=4,
                                      process_index=i, process_count=2)) for i in range(2)]
  for s in range(2):
    for k in out[s]:
      np.testing.assert_array_equal(np.concatenate([h[s][k] for h in hosts]), out[s][k])


# -- colour jitter ------------------------------------------------------------

def test_color_jitter_ops():
  img = Image.fromarray(_frames(1)[0])
  # Factors of 1 are exact identities in PIL; the hue op is an HSV round trip even at 0
  # (torchvision applies it whatever the factor), so it is checked separately.
  ident = augment.ColorJitterParams((0, 1, 2, 3), 1.0, 1.0, 1.0, 0.0)
  np.testing.assert_array_equal(np.asarray(augment.apply_color_jitter(img, ident)),
                                np.asarray(img.convert("HSV").convert("RGB")))
  p = augment.ColorJitterParams((3, 0, 2, 1), 1.1, 0.9, 1.2, 0.05)
  want = augment.adjust_hue(img, 0.05)
  want = ImageEnhance.Contrast(ImageEnhance.Color(ImageEnhance.Brightness(want).enhance(1.1))
                               .enhance(1.2)).enhance(0.9)
  np.testing.assert_array_equal(np.asarray(augment.apply_color_jitter(img, p)), np.asarray(want))


@pytest.mark.parametrize("hue,shift", [(0.1, 25), (-0.1, 231), (0.05, 12), (-0.004, 0)])
def test_adjust_hue_wraps_like_torchvision(hue, shift):
  red = Image.new("RGB", (2, 1), (255, 0, 0))
  out = np.asarray(augment.adjust_hue(red, hue))[0, 0].astype(float)
  want = np.array(colorsys.hsv_to_rgb(shift / 255.0, 1.0, 1.0)) * 255
  np.testing.assert_allclose(out, want, atol=1.0)


def test_sample_color_jitter_ranges():
  rng = np.random.default_rng(0)
  draws = [augment.sample_color_jitter(rng) for _ in range(200)]
  assert all(sorted(d.order) == [0, 1, 2, 3] for d in draws)
  assert len({d.order for d in draws}) > 10
  for name, (lo, hi) in (("brightness", augment.BRIGHTNESS), ("contrast", augment.CONTRAST),
                         ("saturation", augment.SATURATION), ("hue", augment.HUE)):
    vals = np.array([getattr(d, name) for d in draws])
    assert vals.min() >= lo and vals.max() <= hi and vals.std() > 0.05 * (hi - lo)


# -- the same batches from a TFDS store --------------------------------------

def test_tfds_store_reads_like_memory(tmp_path):
  root = tmp_path / "raw"
  (root / "seq" / "image").mkdir(parents=True)
  for i, img in enumerate(_frames(6)):
    Image.fromarray(img).save(root / "seq" / "image" / f"{i:04d}.png")
  # Values whose normalisation rounds to the float32 of the in-memory K exactly.
  np.savetxt(root / "seq" / "intrinsics.txt", [[58, 0, 50], [0, 48, 20], [0, 0, 1]])
  store = folder.build_folder(root, tmp_path / "store")
  sp = frame_store.open_split(store, "train")
  mem = _memory_split(n_frames=6, k=np.array([[0.58, 0, 0.5], [0, 1.2, 0.5], [0, 0, 1]], np.float32))
  np.testing.assert_array_equal(sp.triplets, mem.triplets)
  with _pipe(sp) as a, _pipe(mem) as b:
    for x, y in zip(a.iterate(num_steps=2), b.iterate(num_steps=2)):
      _equal_batches(x, y)


def test_triplets_from_sequences():
  seq = ["a", "a", "a", "a", "b", "b", "b", "c"]
  idx = [0, 1, 2, 3, 0, 1, 3, 0]  # b skips frame 2
  np.testing.assert_array_equal(frame_store.triplets_from_sequences(seq, idx),
                                [[0, 1, 2], [1, 2, 3]])


def test_with_strides_spans_the_gaps_within_each_sequence():
  # Two sequences: frames 0-5 and 10-14 (the stride-1 triplets never cross them).
  trip = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 5], [10, 11, 12], [11, 12, 13],
                   [12, 13, 14]], np.int64)
  sp = frame_store.FrameSplit(list(range(15)), trip, "two")
  assert frame_store.with_strides(sp, (1,)) is sp
  two = frame_store.with_strides(sp, (2, 1))  # stride 1 first, whatever the order given
  np.testing.assert_array_equal(two.triplets[:len(trip)], trip)
  np.testing.assert_array_equal(two.triplets[len(trip):], [[0, 2, 4], [1, 3, 5], [10, 12, 14]])
  assert two.source is sp.source and "strides (1, 2)" in two.name
  np.testing.assert_array_equal(frame_store.with_strides(sp, (2,)).triplets,
                                [[0, 2, 4], [1, 3, 5], [10, 12, 14]])
  with pytest.raises(DataError, match="no triplet spans 3 frames"):
    frame_store.with_strides(sp, (3,))
  for bad in [(), (0,), (1, 1)]:
    with pytest.raises(DataError, match="distinct positive"):
      frame_store.with_strides(sp, bad)


def test_a_strided_split_reads_the_frames_two_apart(split):
  two = frame_store.with_strides(split, (2,))
  with _pipe(two, use_affine=False) as pipe:
    t = int(pipe.local_indices(0)[0])
  prev, centre, nxt = (int(v) for v in two.triplets[t])
  assert (centre - prev, nxt - centre) == (2, 2)
  frames = frame_store.read_triplet(two, t)
  for got, want in zip(frames, (prev, centre, nxt)):
    np.testing.assert_array_equal(got["image"], split.source[want]["image"])


def test_reads_synthetic_store(tmp_path):
  from mono_vifi_jax.data import synthetic, synthetic_tfds  # pylint: disable=import-outside-toplevel
  builder = synthetic_tfds.prepare(str(tmp_path), "tiny")
  sp = frame_store.open_split(builder.data_dir, "train")
  ds = builder.as_data_source("train")
  n = len(ds)
  assert len(sp.source) == n and sp.has_depth
  for t, (a, c, b) in enumerate(sp.triplets):
    assert ds[int(a)]["sequence_id"] == ds[int(c)]["sequence_id"] == ds[int(b)]["sequence_id"]
    assert ds[int(a)]["frame_index"] + 1 == ds[int(c)]["frame_index"] == ds[int(b)]["frame_index"] - 1
  ex = ds[int(sp.triplets[0][1])]
  img_h, img_w = ex["image"].shape[:2]
  # Pixel K at the store size from the normalised K the pipeline reads.
  np.testing.assert_allclose(intrinsics.to_pixels(sp.source[int(sp.triplets[0][1])]["K"],
                                                       img_h, img_w), ex["K"], rtol=1e-6)
  with _pipe(sp) as p:
    b = p.batch(0)
  assert b["depth"].shape == (2, H, W) and b["frames"].shape == (2, 3, H, W, 3)

  # The exact frames between a triplet's records: the world rendered at the mid times.
  between = synthetic_tfds.VirtualFrames("city")
  records = frame_store.read_triplet(sp, 0)
  seed, idx = int(records[1]["sequence_id"]), int(records[1]["frame_index"])
  scene = synthetic.make_scene(seed)
  for got, time in zip(between(records), (idx - 0.5, idx + 0.5)):
    np.testing.assert_array_equal(got, synthetic.render_frame(scene, time, img_h, img_w)["image"])
  between.check(records[1])
  with pytest.raises(DataError, match="not the 'alley' world's frame"):
    synthetic_tfds.VirtualFrames("alley").check(records[1])
  other = dict(records[2], sequence_id=np.int64(seed + 1))
  with pytest.raises(DataError, match="one triplet spans several sequences"):
    between(records[:2] + [other])
  with pytest.raises(DataError, match="no sequence_id / frame_index"):
    between(frame_store.read_triplet(_memory_split(), 0))


# -- bad input ------------------------------------------------------------------

@pytest.mark.parametrize("hw", [(30, 64), (32, 100), (0, 64)])
def test_size_not_multiple_of_32(split, hw):
  bad = f"={hw[0] if hw[0] % 32 or hw[0] == 0 else hw[1]}"
  with pytest.raises(DataError, match=bad):
    _pipe(split, height=hw[0], width=hw[1])
  with pytest.raises(DataError, match=bad):  # raised by the call itself, before any next()
    batching.eval_batches(split, height=hw[0], width=hw[1], global_batch_size=2)


def test_bad_batch_and_sharding(split):
  with pytest.raises(DataError, match="global_batch_size=3"):
    _pipe(split, global_batch_size=3, process_count=2)
  with pytest.raises(DataError, match="fewer than one global batch"):
    _pipe(split, global_batch_size=64)
  with pytest.raises(DataError, match="process_index=2"):
    _pipe(split, process_index=2, process_count=2)
  with pytest.raises(DataError, match="depth_size"):
    _pipe(split, depth_size="full")


def test_affine_needs_intrinsics():
  sp = _memory_split(k=np.full((3, 3), np.nan, np.float32))
  with pytest.raises(DataError, match="intrinsics"):
    _pipe(sp)
  _pipe(sp, use_affine=False).close()


def test_unreadable_frame_is_reported_up_front(split):
  broken = frame_store.FrameSplit([{"image": np.zeros((4, 4), np.uint8), "K": np.eye(3)}] * 3,
                                  np.array([[0, 1, 2]]), "broken")
  with pytest.raises(DataError, match="broken frame 0"):
    _pipe(broken, global_batch_size=1)
  bad_triplets = frame_store.FrameSplit(split.source, np.array([[0, 1, 99]]), "bad")
  with pytest.raises(DataError, match="outside"):
    _pipe(bad_triplets, global_batch_size=1)
