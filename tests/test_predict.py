"""Predictor, the evaluators, experiments/predict.py and evaluate.py end to end on random weights.

Network size 64×192 and batch 2 everywhere, so each predict function compiles
once for the whole file (with XLA's optimisations off: compile time dominates).
"""

import json
import os

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import experiment_scripts
from mono_vifi_jax import cli, pretrained_io, visualize
from mono_vifi_jax.data import kitti
from mono_vifi_jax.data import synthetic
from mono_vifi_jax.data.errors import DataError
from mono_vifi_jax.evaluation import predictor as predictor_lib
from mono_vifi_jax.evaluation import evaluators, protocols, sources, streaming
from mono_vifi_jax.evaluation.predictor import CheckpointError, Predictor
from mono_vifi_jax.mono_vifi import EMBT, Networks

H, W = 64, 192
BATCH = 2
NETWORKS = ("encoder", "depth", "depth_mf", "fusion_module", "vfi")


predict_script = experiment_scripts.load("predict")
evaluate_script = experiment_scripts.load("evaluate")


@pytest.fixture(scope="module", autouse=True)
def fast_compiles():
  old = jax.config.read("jax_disable_most_optimizations")
  jax.config.update("jax_disable_most_optimizations", True)
  yield
  jax.config.update("jax_disable_most_optimizations", old)


def _random_variables(seed=0):
  """Random weights with the real shapes (no jitted init: its compile takes a minute)."""
  # The predictor's own (cached) shape templates; the test checks them against
  # Networks.init below.
  shapes = predictor_lib.network_templates(Networks.resnet18("small"), NETWORKS)
  rng = np.random.default_rng(seed)

  def fill(path, s):
    leaf = path[-1].key
    if leaf == "var":
      return (1.0 + rng.random(s.shape)).astype(np.float32)
    if leaf == "scale":
      return np.ones(s.shape, np.float32)
    return (0.05 * rng.standard_normal(s.shape)).astype(np.float32)

  variables = jax.tree_util.tree_map_with_path(fill, shapes)
  return {k: variables[k] for k in NETWORKS}


@pytest.fixture(scope="module")
def variables():
  return _random_variables()


@pytest.fixture(scope="module")
def weights_dir(tmp_path_factory, variables):
  d = tmp_path_factory.mktemp("weights") / "random"
  pretrained_io.save_pretrained(d, variables, {"height": H, "width": W, "backbone": "resnet18"})
  return d


@pytest.fixture(scope="module")
def predictor(weights_dir):
  return Predictor(weights_dir, model="both", batch_size=BATCH)


def _frames(rng, n, h=375, w=1242):
  return rng.integers(0, 256, (n, 3, h, w, 3), dtype=np.uint8)


# ----------------------------------------------------------------------------
# Predictor
# ----------------------------------------------------------------------------

def test_templates_match_network_init():
  nets = Networks.resnet18("small")
  init = jax.eval_shape(lambda k: nets.init(k, H, W), jax.random.PRNGKey(0))
  ours = predictor_lib.network_templates(nets, NETWORKS)
  for name in NETWORKS:
    assert predictor_lib._flat(ours[name]) == predictor_lib._flat(init[name]), name


def test_predictor_round_trip_at_kitti_size(predictor, variables, rng):
  assert (predictor.height, predictor.width, predictor.vfi_size) == (H, W, "small")
  frames = _frames(rng, 3)  # 3 samples at batch 2: the last batch is padded
  out = predictor.predict(frames)
  assert set(out) == {"disp", "disp_mf"}
  for v in out.values():
    assert v.shape == (3, H, W) and v.dtype == np.float32
    assert np.all((v > 0) & (v < 1))
  # Padding does not leak into results: a sample alone gives the same output.
  alone = predictor.predict(frames[2:])
  np.testing.assert_allclose(alone["disp"][0], out["disp"][2], atol=1e-6)
  np.testing.assert_allclose(alone["disp_mf"][0], out["disp_mf"][2], atol=1e-6)
  # The same weights as a dict give the same predictions.
  from_dict = Predictor(variables, model="both", height=H, width=W, batch_size=BATCH)
  np.testing.assert_array_equal(from_dict.predict(frames)["disp"], out["disp"])

  # Independent composition of the networks on the same (LANCZOS-resized) input.
  nets = Networks.resnet18("small")
  x = np.stack([[predictor.prepare(f) for f in s] for s in frames[:BATCH]])
  assert x.shape == (BATCH, 3, H, W, 3)

  @jax.jit
  def reference(v, x):
    prev, centre, nxt = x[:, 0], x[:, 1], x[:, 2]
    enc = lambda img: nets.encoder.apply(v["encoder"], img, train=False)
    f_p, f_c, f_n = enc(prev), enc(centre), enc(nxt)
    flow_p, flow_n, mask = nets.vfi.apply(v["vfi"], prev, nxt, jnp.full((BATCH, 1, 1, 1), EMBT),
                                          method=nets.vfi.flows)
    fused = nets.fusion_module.apply(v["fusion_module"], f_p, f_c, f_n, flow_p, flow_n, mask)
    return (nets.depth.apply(v["depth"], f_c)[..., 0],
            nets.depth_mf.apply(v["depth_mf"], fused)[..., 0])

  ref_sf, ref_mf = reference(variables, jnp.asarray(x))
  np.testing.assert_allclose(out["disp"][:BATCH], ref_sf, atol=2e-5)
  np.testing.assert_allclose(out["disp_mf"][:BATCH], ref_mf, atol=2e-5)


def test_post_process_blends_the_flipped_prediction(variables, rng):
  frames = _frames(rng, 2, H, W)[:, 1]  # single frames at the network size
  plain = Predictor(variables, model="single", height=H, width=W, batch_size=BATCH)
  post = Predictor(variables, model="single", height=H, width=W, batch_size=BATCH,
                   post_process=True)
  d = plain.predict_single(frames)
  d_flip = plain.predict_single(frames[:, :, ::-1])[:, :, ::-1]
  np.testing.assert_allclose(post.predict_single(frames),
                             protocols.post_process_disparity(d, d_flip), atol=2e-5)


def test_output_resize_is_bilinear_without_align_corners(rng):
  disp = rng.random((2, H, W)).astype(np.float32)
  out = predictor_lib.to_size(disp, (375, 1242))
  assert out.shape == (2, 375, 1242)
  np.testing.assert_allclose(out, protocols.resize_bilinear(disp, (375, 1242), False))


def test_wrong_architecture_is_one_clear_message(tmp_path, variables):
  bad = dict(variables)
  depth = jax.tree_util.tree_map(lambda a: a, variables["depth"])
  kernel = depth["params"]["decoder.10"]["conv"]["kernel"]
  depth["params"]["decoder.10"]["conv"]["kernel"] = np.zeros(kernel.shape[:-1] + (2,), np.float32)
  bad["depth"] = depth
  with pytest.raises(CheckpointError, match=r"network 'depth' does not fit .*decoder\.10/conv/"
                                            r"kernel has shape \(3, 3, 16, 2\), expected "
                                            r"\(3, 3, 16, 1\)"):
    Predictor(bad, model="single", height=H, width=W)

  partial = tmp_path / "single_only"
  pretrained_io.save_pretrained(partial, {k: variables[k] for k in ("encoder", "depth")},
                                {"height": H, "width": W})
  with pytest.raises(CheckpointError, match=f"{partial}/variables: has no network 'vfi'"):
    Predictor(partial, model="both")
  assert Predictor(partial, model="single").outputs == ("disp",)

  with pytest.raises(CheckpointError, match="network 'vfi' does not fit IFRNet-large"):
    Predictor(variables, model="multi", height=H, width=W, vfi_size="large")
  no_fusion = {k: v for k, v in variables.items() if k != "fusion_module"}
  with pytest.raises(CheckpointError, match="has no network 'fusion_module'"):
    Predictor(no_fusion, model="multi", height=H, width=W)
  # A separate encoder_mf (convert --separate_encoder_mf) is checked and used.
  bad_mf = dict(variables, encoder_mf=variables["depth"])
  with pytest.raises(CheckpointError, match="network 'encoder_mf' does not fit"):
    Predictor(bad_mf, model="both", height=H, width=W)
  good_mf = dict(variables, encoder_mf=variables["encoder"])
  assert "encoder_mf" in Predictor(good_mf, model="multi", height=H, width=W).variables
  assert "encoder_mf" not in Predictor(good_mf, model="single", height=H, width=W).variables
  # convert writes backbone None for VFI-only dirs and "resnet18" for depth.
  meta = {"height": H, "width": W, "backbone": None}
  assert Predictor(variables, model="single", metadata=meta).height == H
  with pytest.raises(CheckpointError, match="unknown backbone 'vgg'"):
    Predictor(variables, model="single", metadata={**meta, "backbone": "vgg"})
  # ResNet18 weights under another backbone's name do not fit it: each array is named.
  with pytest.raises(CheckpointError, match="network 'encoder' does not fit Mono-ViFI dhrnet"):
    Predictor(variables, model="single", metadata={**meta, "backbone": "DHRNet"})
  state = predictor_lib.variables_from_state(
      {k: variables[k]["params"] for k in ("encoder", "depth")},
      {"encoder": variables["encoder"]["batch_stats"]}, variables["vfi"])
  assert set(state) == {"encoder", "depth", "vfi"} and "batch_stats" in state["encoder"]
  assert Predictor(state, model="single", height=H, width=W).outputs == ("disp",)
  with pytest.raises(FileNotFoundError, match="not a weights directory .*mono_vifi_jax.convert"):
    Predictor(tmp_path / "nothing")
  # A training checkpoint (or its workdir) points at the export tool instead.
  os.makedirs(tmp_path / "run" / "checkpoints" / "10")
  with pytest.raises(FileNotFoundError, match=r"training checkpoint: export its weights with "
                     r"`python -m mono_vifi_jax.export_weights --workdir .*run --output DIR`"):
    Predictor(tmp_path / "run" / "checkpoints" / "10")
  with pytest.raises(FileNotFoundError, match=r"training workdir: use .*run/weights"):
    Predictor(tmp_path / "run")
  with pytest.raises(ValueError, match="network size is unknown"):
    Predictor(variables, model="single")
  with pytest.raises(ValueError, match="multiples of 32"):
    Predictor(variables, model="single", height=60, width=W)


# ----------------------------------------------------------------------------
# experiments/predict.py
# ----------------------------------------------------------------------------

def _write_folder(path, rng, n=3, h=50, w=90):
  path.mkdir()
  for i in range(n):
    Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(path / f"{i:03d}.png")
  return path


def _write_video(path, rng, n=4, h=48, w=96):
  writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 5.0, (w, h))
  assert writer.isOpened()
  for _ in range(n):
    writer.write(rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
  writer.release()
  return path


def test_predict_script_on_a_folder(tmp_path, weights_dir, predictor, rng, capsys):
  del predictor  # only to share its compilation
  frames = _write_folder(tmp_path / "frames", rng)
  out = tmp_path / "out"
  res = predict_script.main(["--weights", str(weights_dir), "--input", str(frames), "--output",
                             str(out), "--batch_size", str(BATCH), "--scale", "2.0", "--ply",
                             "--intrinsics", "50,50,45,25"])
  assert res["frames"] == 3 and res["ends"] == ["000", "002"]
  assert "000: the first frame of the sequence; multi-frame depth uses the frame itself" in \
      capsys.readouterr().out
  for name in ("000", "001", "002"):
    for suffix in ("", "_mf"):
      depth = np.load(out / f"{name}{suffix}_depth.npy")
      assert depth.shape == (50, 90) and depth.dtype == np.float32
      assert np.all((depth >= 0.2 - 1e-5) & (depth <= 200.0 + 1e-3))  # 2 × [0.1, 100]
      assert np.asarray(Image.open(out / f"{name}{suffix}_disp.png")).shape == (50, 90, 3)
  cloud = visualize.read_ply(out / "001.ply")
  depth = np.load(out / "001_depth.npy")
  assert len(cloud) == 50 * 90
  np.testing.assert_allclose(cloud["z"].reshape(50, 90), depth, rtol=1e-6)
  # x = (u − cx) z / fx at pixel (row 0, column 0).
  assert cloud["x"][0] == pytest.approx((0 - 45) * depth[0, 0] / 50, rel=1e-5)
  with Image.open(out / "demo.gif") as gif:
    assert gif.n_frames == 3
  assert (out / "demo.mp4").is_file()


def test_predict_script_on_a_video_and_an_image(tmp_path, weights_dir, predictor, rng):
  del predictor
  video = _write_video(tmp_path / "clip.mp4", rng)
  out = tmp_path / "out_video"
  res = predict_script.main(["--weights", str(weights_dir), "--input", str(video), "--output",
                             str(out), "--batch_size", str(BATCH)])
  assert res["frames"] == 4 and res["ends"] == ["frame_000000", "frame_000003"]
  assert np.load(out / "frame_000002_mf_depth.npy").shape == (48, 96)
  with Image.open(out / "demo.gif") as gif:
    assert gif.n_frames == 4
  cap = cv2.VideoCapture(str(out / "demo.mp4"))
  assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 4
  cap.release()
  # --stream: frame by frame, the same files.
  streamed = tmp_path / "out_stream"
  res_s = predict_script.main(["--weights", str(weights_dir), "--input", str(video), "--output",
                               str(streamed), "--stream", "--no_video"])
  assert res_s["frames"] == 4 and res_s["ends"] == res["ends"]
  for i in range(4):
    for suffix in ("", "_mf"):
      name = f"frame_{i:06d}{suffix}_depth.npy"
      np.testing.assert_allclose(np.load(streamed / name), np.load(out / name), rtol=1e-4)

  image = tmp_path / "one.jpg"
  Image.fromarray(rng.integers(0, 256, (40, 70, 3), dtype=np.uint8)).save(image)
  res = predict_script.main(["--weights", str(weights_dir), "--input", str(image), "--output",
                             str(tmp_path / "out_image"), "--batch_size", str(BATCH)])
  assert res["ends"] == ["one"] and res["files"] == []  # no GIF for a single image
  assert np.load(tmp_path / "out_image" / "one_depth.npy").shape == (40, 70)


@pytest.mark.parametrize("post_process", [False, True])
def test_streaming_equals_the_triplet_predictor(variables, rng, post_process):
  p = Predictor(variables, model="both", height=H, width=W, batch_size=BATCH,
                post_process=post_process, metadata={"backbone": "resnet18"})
  frames = rng.integers(0, 256, (5, 50, 90, 3), dtype=np.uint8)
  # Each frame's triplet as predict.py forms it: the ends are their own neighbours.
  idx = [(0, 0, 0), (0, 1, 2), (1, 2, 3), (2, 3, 4), (4, 4, 4)]
  want = p.predict([frames[list(t)] for t in idx])
  outs = list(streaming.StreamingPredictor(p).run(iter(frames)))
  assert [o.index for o in outs] == list(range(5))
  assert [o.is_end for o in outs] == [True, False, False, False, True]
  for key in ("disp", "disp_mf"):
    np.testing.assert_allclose(np.stack([o.disps[key] for o in outs]), want[key], rtol=1e-4)
  # A lone frame, and a stream that is reused after finish().
  stream = streaming.StreamingPredictor(p)
  assert stream.push(frames[0]) == []
  (lone,) = stream.finish()
  np.testing.assert_allclose(lone.disps["disp_mf"], want["disp_mf"][0], rtol=1e-4)
  assert stream.push(frames[1]) == [] and len(stream.push(frames[2])) == 1


def test_with_neighbours_rule():
  items = [(str(i), i) for i in range(4)]
  got = [(i, f, p, n, end) for i, _, f, p, n, end in predict_script.with_neighbours(iter(items))]
  assert got == [(0, 0, 0, 0, True), (1, 1, 0, 2, False), (2, 2, 1, 3, False), (3, 3, 3, 3, True)]
  one = list(predict_script.with_neighbours(iter([("a", 7)])))
  assert one == [(0, "a", 7, 7, 7, True)]


def test_predict_script_bad_inputs(tmp_path, weights_dir, capsys):
  bad = tmp_path / "bad.png"
  bad.write_text("not an image")
  base = ["--weights", str(weights_dir), "--output", str(tmp_path / "o")]
  with pytest.raises(predict_script.InputError, match=r"bad\.png: cannot read the image"):
    predict_script.main(base + ["--input", str(bad)])
  folder = tmp_path / "folder"
  folder.mkdir()
  Image.new("RGB", (8, 8)).save(folder / "a.png")
  (folder / "b.png").write_bytes(b"\x89PNG broken")
  with pytest.raises(predict_script.InputError, match=r"b\.png: cannot read the image"):
    predict_script.main(base + ["--input", str(folder)])
  video = tmp_path / "broken.mp4"
  video.write_text("not a video")
  with pytest.raises(predict_script.InputError, match="cannot open the video"):
    predict_script.main(base + ["--input", str(video)])
  with pytest.raises(predict_script.InputError, match="no such file or folder"):
    predict_script.main(base + ["--input", str(tmp_path / "missing")])
  with pytest.raises(predict_script.InputError, match="--ply needs --intrinsics"):
    predict_script.main(base + ["--input", str(folder / "a.png"), "--ply"])
  with pytest.raises(predict_script.InputError, match="neither fx,fy,cx,cy nor an existing file"):
    predict_script.read_intrinsics("1,2,3")
  k_file = tmp_path / "K.txt"
  k_file.write_text("100 0 50\n0 100 20\n0 0 1\n")
  np.testing.assert_array_equal(predict_script.read_intrinsics(str(k_file)),
                                [[100, 0, 50], [0, 100, 20], [0, 0, 1]])
  k_file.write_text("100 0 50\n0 100 20\n")
  with pytest.raises(predict_script.InputError, match="6 numbers; a 3x3 K needs 9"):
    predict_script.read_intrinsics(str(k_file))
  # The command line reports one line and exits with 1.
  with pytest.raises(SystemExit) as exit_info:
    cli.run(predict_script.main, base + ["--input", str(bad)])
  assert exit_info.value.code == 1
  assert capsys.readouterr().err.startswith("error: ")


# ----------------------------------------------------------------------------
# experiments/evaluate.py and the evaluators
# ----------------------------------------------------------------------------

def test_evaluate_synthetic(tmp_path, weights_dir, predictor):
  out = tmp_path / "eval"
  summary = evaluate_script.main(["--weights", str(weights_dir), "--dataset", "synthetic",
                                  "--synthetic_sequences", "1", "--synthetic_frames", "3",
                                  "--batch_size", str(BATCH), "--num_vis", "1",
                                  "--output", str(out)])
  results = summary["results"]
  assert set(results) == {"synthetic", "synthetic/static", "synthetic/dynamic"}
  assert results["synthetic"]["single"]["num_images"] == 3
  blob = json.loads((out / "results.json").read_text())
  assert blob["results"]["synthetic"]["multi"]["metrics"].keys() == set(
      ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"))
  per_image = json.loads((out / "synthetic_multi.json").read_text())["per_image"]
  assert [e["name"] for e in per_image] == ["1000000_0000", "1000000_0001", "1000000_0002"]
  for kind in ("disp", "error", "panel"):
    assert (out / "vis" / f"synthetic_single_1000000_0000_{kind}.png").is_file()
  assert not (out / "vis" / "synthetic_single_1000000_0001_disp.png").exists()

  # The same numbers from the pieces: render, predict (ends: centre as both), score.
  seq = synthetic.render_sequence(1_000_000, 3, H, W)
  trip = np.stack([seq["image"][list(t)] for t in sources.sequence_triplets(3)])
  disp = predictor.predict(trip)
  for key, model in (("disp", "single"), ("disp_mf", "multi")):
    for i in range(3):
      ref = protocols.eval_folder(disp[key][i], seq["depth"][i])
      entry = json.loads((out / f"synthetic_{model}.json").read_text())["per_image"][i]
      assert entry["abs_rel"] == pytest.approx(ref["abs_rel"], rel=1e-5)
    dyn = protocols.eval_folder(disp[key][1], seq["depth"][1], region=seq["dynamic"][1])
    entry = json.loads((out / f"synthetic_dynamic_{model}.json").read_text())["per_image"][1]
    assert entry["num_valid"] == dyn["num_valid"]


def _kitti_store(tmp_path, rng, gt_count=3):
  drive = "2011_09_26/2011_09_26_drive_0001_sync"
  d = tmp_path / "raw" / drive / "image_02" / "data"
  d.mkdir(parents=True)
  for i in range(4):
    Image.fromarray(rng.integers(0, 256, (75, 248, 3), dtype=np.uint8)).save(d / f"{i:010d}.png")
  split = tmp_path / "test_files.txt"
  split.write_text("".join(f"{drive} {i} l\n" for i in (0, 1, 3)))
  data = np.empty(gt_count, object)
  for i in range(gt_count):
    g = np.zeros((75, 248), np.float32)
    g[30:74:3, 10:240:5] = rng.uniform(1.0, 90.0, g[30:74:3, 10:240:5].shape)
    data[i] = g
  np.savez(tmp_path / "gt_depths.npz", data=data)
  store = kitti.build_kitti(tmp_path / "raw", tmp_path / "store", {"eigen": split},
                            gt_depths={"eigen": tmp_path / "gt_depths.npz"})
  return store, [data[i] for i in range(gt_count)]


def test_evaluate_kitti_store(tmp_path, weights_dir, predictor, rng):
  store, gts = _kitti_store(tmp_path, rng)
  out = tmp_path / "eval"
  summary = evaluate_script.main(["--weights", str(weights_dir), "--dataset",
                                  "kitti_eigen,kitti_benchmark", "--data_dir",
                                  f"kitti_eigen={store},kitti_benchmark={store}", "--split",
                                  "kitti_benchmark=eigen", "--batch_size", str(BATCH),
                                  "--output", str(out)])
  eigen = summary["results"]["kitti_eigen"]["single"]
  bench = summary["results"]["kitti_benchmark"]["single"]
  assert eigen["num_images"] == bench["num_images"] == 3
  entries = json.loads((out / "kitti_eigen_single.json").read_text())["per_image"]
  bench_entries = json.loads((out / "kitti_benchmark_single.json").read_text())["per_image"]
  for e, b, g in zip(entries, bench_entries, gts):
    assert e["num_valid"] == protocols.kitti_eigen_mask(g).sum()
    assert b["num_valid"] == (g > 0).sum() > e["num_valid"]

  # A GT file that does not match the split, and a store that is not one.
  wrong = tmp_path / "wrong.npz"
  np.savez(wrong, data=np.zeros((2, 75, 248), np.float32))
  with pytest.raises(DataError, match="2 ground-truth maps for the 3 samples"):
    evaluate_script.main(["--weights", str(weights_dir), "--dataset", "kitti_eigen",
                          "--data_dir", str(store), "--gt_file", f"kitti_eigen={wrong}"])
  with pytest.raises(DataError, match="not a frame store"):
    evaluate_script.main(["--weights", str(weights_dir), "--dataset", "make3d",
                          "--data_dir", str(tmp_path)])
  with pytest.raises(SystemExit, match="--data_dir is needed for"):
    evaluate_script.main(["--weights", str(weights_dir), "--dataset", "cityscapes"])

  # The library's evaluator, given the variables (as training will) and called twice:
  # the script's numbers each time.
  ev = evaluators.make_evaluator("kitti_eigen", str(store), height=H, width=W, batch_size=BATCH)
  for _ in range(2):
    res = ev.evaluate(_random_variables(), metadata={"backbone": "resnet18"}, progress=False)
    assert list(res) == ["kitti_eigen/single", "kitti_eigen/multi"]
    assert res["kitti_eigen/single"].to_json()["per_image"] == entries
    assert res["kitti_eigen/multi"].means() == summary["results"]["kitti_eigen"]["multi"]["metrics"]


# ----------------------------------------------------------------------------
# visualize
# ----------------------------------------------------------------------------

def test_error_map_colours_use_a_fixed_scale():
  import matplotlib
  cmap = matplotlib.colormaps[visualize.ERROR_CMAP]
  gt = np.array([[10.0, 10.0, 10.0, 0.0]])
  pred = np.array([[10.0, 13.0, 20.0, 5.0]])  # Abs-Rel 0, 0.3 (= ERROR_VMAX), 1.0, no GT
  err = visualize.abs_rel_map(gt, pred)
  np.testing.assert_allclose(err[0, :3], [0.0, 0.3, 1.0])
  assert np.isnan(err[0, 3])
  rgb = visualize.colorize_error(err)
  lo = (np.asarray(cmap(0.0)[:3]) * 255 + 0.5).astype(np.uint8)
  hi = (np.asarray(cmap(1.0)[:3]) * 255 + 0.5).astype(np.uint8)
  np.testing.assert_array_equal(rgb[0, 0], lo)
  np.testing.assert_array_equal(rgb[0, 1], hi)
  np.testing.assert_array_equal(rgb[0, 2], hi)  # saturates: the scale does not follow the data
  np.testing.assert_array_equal(rgb[0, 3], visualize.INVALID_COLOR)


def test_titles_and_colour_bars():
  img = np.zeros((64, 192, 3), np.uint8)
  out = visualize.titled(img, "single-frame depth")
  strip = out[:-64]
  assert out.shape[1:] == (192, 3) and strip.shape[0] >= 12
  np.testing.assert_array_equal(out[-64:], img)
  assert strip.min() == 0 and strip.max() == 255  # black text on white
  bar = visualize.error_colorbar(192)
  import matplotlib  # pylint: disable=import-outside-toplevel
  cmap = matplotlib.colormaps[visualize.ERROR_CMAP]
  np.testing.assert_array_equal(bar[0, 0], (np.asarray(cmap(0.0)[:3]) * 255 + 0.5).astype(np.uint8))
  np.testing.assert_array_equal(bar[0, -1], (np.asarray(cmap(1.0)[:3]) * 255 + 0.5).astype(np.uint8))
  assert visualize.depth_colorbar(640).shape[1] == 640
  # A title too long for the panel is shrunk to fit, not cut.
  narrow = visualize.text_strip(40, "a very long title for a narrow panel")
  assert narrow.shape[:2] == (12, 40) and narrow.min() < 200 and narrow[:, -1].min() == 255


def test_disparity_colours_and_panels():
  disp = np.tile(np.linspace(0.0, 1.0, 101), (3, 1))
  rgb = visualize.colorize_disparity(disp)
  assert rgb.shape == (3, 101, 3) and rgb.dtype == np.uint8
  np.testing.assert_array_equal(rgb[0, 95], rgb[0, 100])  # magma saturates at the 95th pct
  assert not np.array_equal(rgb[0, 0], rgb[0, 95])
  depth_rgb = visualize.colorize_depth(1.0 / np.maximum(disp, 0.01))
  assert depth_rgb.shape == (3, 101, 3)
  panel = visualize.panels([np.zeros((10, 20, 3), np.uint8), np.zeros((5, 10, 3), np.uint8)])
  assert panel.shape == (10, 40, 3)  # the second image scaled to the first one's height
  stacked = visualize.panels([np.zeros((10, 20, 3)), np.ones((10, 40, 3))], axis=0, gap=2)
  assert stacked.shape == (10 + 2 + 5, 20, 3)


def test_plot_curves_and_ply(tmp_path):
  path = visualize.plot_curves(tmp_path / "loss.png", {"train": [(0, 1.0), (10, 0.5)],
                                                        "val": [(0, 1.2), (10, 0.7)]},
                               title="loss", log_y=True)
  with Image.open(path) as img:
    assert img.size == (700, 400)
  K = np.array([[2.0, 0, 1.0], [0, 2.0, 0.5], [0, 0, 1]])
  depth = np.array([[1.0, 2.0, 0.0], [4.0, 0.0, 8.0]])
  n = visualize.write_ply(tmp_path / "c.ply", depth, K, colors=np.full((2, 3, 3), 0.5),
                          max_depth=5.0)
  cloud = visualize.read_ply(tmp_path / "c.ply")
  assert n == len(cloud) == 3  # zeros and the point beyond 5 m are dropped
  # Pixel (row 1, column 0) at depth 4: x = (0 − 1)·4/2, y = (1 − 0.5)·4/2.
  np.testing.assert_allclose([cloud["x"][2], cloud["y"][2], cloud["z"][2]], [-2.0, 1.0, 4.0])
  assert set(cloud["red"]) == {128}
