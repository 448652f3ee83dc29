"""The evaluation library's sources and evaluators, and experiments/evaluate.py's flags.

No network runs here: a stand-in predictor derives a disparity from each centre
frame, so every test takes well under a second (the real networks are scored
end to end in test_predict.py).
"""

import json

from absl import flags
import numpy as np
import pytest
from PIL import Image

import experiment_scripts
from mono_vifi_jax import cli
from mono_vifi_jax.data import folder
from mono_vifi_jax.data.errors import DataError
from mono_vifi_jax.evaluation import evaluators, metrics, protocols, sources

H, W = 64, 192


class _FramePredictor:
  """A stand-in ``Predictor``: a disparity in (0.1, 0.6) from the centre frame's brightness."""

  def __init__(self, model="both", height=H, width=W, batch_size=2):
    self.height, self.width, self.batch_size = height, width, batch_size
    self.vfi_size, self.metadata = "small", {}
    self.outputs = {"single": ("disp",), "multi": ("disp_mf",), "both": ("disp", "disp_mf")}[model]
    self.calls = 0

  def predict(self, frames):
    self.calls += 1
    centre = np.asarray(frames, np.float32)[:, 1]
    if centre.max() > 1.0:
      centre = centre / 255.0
    assert centre.shape[1:3] == (self.height, self.width)
    disp = (0.1 + 0.5 * centre.mean(-1)).astype(np.float32)
    return {k: disp if k == "disp" else 0.9 * disp + 0.02 for k in self.outputs}


def _folder_store(tmp_path, splits=None):
  """Three 4-frame sequences of 24×40 frames, each with depth; test split ``c``."""
  rng = np.random.default_rng(0)
  for seq in ("a", "b", "c"):
    (tmp_path / "videos" / seq / "image").mkdir(parents=True)
    (tmp_path / "videos" / seq / "depth").mkdir()
    for i in range(4):
      Image.fromarray(rng.integers(0, 256, (24, 40, 3), dtype=np.uint8)).save(
          tmp_path / "videos" / seq / "image" / f"{i}.png")
      np.save(tmp_path / "videos" / seq / "depth" / f"{i}.npy",
              rng.uniform(1.0, 60.0, (24, 40)).astype(np.float32))
    np.savetxt(tmp_path / "videos" / seq / "intrinsics.txt", [[20, 0, 20], [0, 24, 12], [0, 0, 1]])
  return folder.build_folder(tmp_path / "videos", tmp_path / "store",
                             splits=splits or {"train": ["a", "b"], "test": ["c"]})


def _json(results):
  return {k: acc.to_json() for k, acc in results.items()}


# ----------------------------------------------------------------------------
# sources
# ----------------------------------------------------------------------------

def test_sequence_triplets_use_the_centre_at_the_ends():
  assert sources.sequence_triplets(4) == [(0, 0, 0), (0, 1, 2), (1, 2, 3), (3, 3, 3)]
  assert sources.sequence_triplets(1) == [(0, 0, 0)]


def test_rendered_synthetic_samples():
  samples = list(sources.synthetic_rendered(1, 3, H, W))
  assert [s["name"] for s in samples] == ["1000000_0000", "1000000_0001", "1000000_0002"]
  s = samples[0]
  assert s["frames"].shape == (3, H, W, 3) and s["frames"].dtype == np.uint8
  np.testing.assert_array_equal(s["frames"][0], s["frames"][1])  # the first frame: no previous
  assert s["depth"].shape == (H, W) and s["depth"].dtype == np.float32
  assert set(s["regions"]) == {"static", "dynamic"}
  np.testing.assert_array_equal(s["regions"]["static"], ~s["regions"]["dynamic"])


def test_a_store_is_scored_on_its_test_split_by_default(tmp_path):
  rng = np.random.default_rng(0)
  for seq in ("a", "b", "c"):
    (tmp_path / "videos" / seq / "image").mkdir(parents=True)
    for i in range(3):
      Image.fromarray(rng.integers(0, 256, (16, 24, 3), dtype=np.uint8)).save(
          tmp_path / "videos" / seq / "image" / f"{i}.png")
    np.savetxt(tmp_path / "videos" / seq / "intrinsics.txt", [[20, 0, 12], [0, 20, 8], [0, 0, 1]])
  two = folder.build_folder(tmp_path / "videos", tmp_path / "two",
                            splits={"train": ["a", "b"], "test": ["c"]})
  assert sources.default_split(two) == "test"
  one = folder.build_folder(tmp_path / "videos", tmp_path / "one")
  assert sources.default_split(one) == "train"
  other = folder.build_folder(tmp_path / "videos", tmp_path / "other",
                              splits={"train": ["a"], "val": ["b"]})
  with pytest.raises(DataError, match="none is 'test'"):
    sources.default_split(other)
  # No GT in these stores: the evaluator refuses them when built, before any prediction.
  with pytest.raises(DataError, match="has no ground-truth depth"):
    evaluators.FolderEvaluator(two)


def test_store_samples(tmp_path):
  split, gts = sources.open_store(_folder_store(tmp_path), None)
  assert gts is None and len(split) == 2  # the test sequence's two interior frames
  samples = list(sources.store_samples(split, None, H, W, batch_size=3))
  assert [s["name"] for s in samples] == ["00000", "00001"]
  s = samples[0]
  assert s["frames"].shape == (3, H, W, 3) and s["frames"].dtype == np.float32
  assert 0.0 <= s["frames"].min() and s["frames"].max() <= 1.0
  assert s["depth"].shape == (24, 40)  # native GT
  np.testing.assert_allclose(s["K"], [[20 * W / 40, 0, 20 * W / 40], [0, 24 * H / 24, 12 * H / 24],
                                      [0, 0, 1]], rtol=1e-6)


def test_store_samples_carry_the_records_moving_pixels_as_regions():
  """A store whose records have ``dynamic`` masks yields ``regions``, cropped from the padding."""
  from mono_vifi_jax.data import frame_store  # pylint: disable=import-outside-toplevel
  rng = np.random.default_rng(0)
  k = np.array([[0.5, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]], np.float32)
  records = []
  for i in range(4):
    hd, wd = (24, 40) if i % 2 else (20, 36)  # GT sizes differ: padded to the largest in batches
    dyn = np.zeros((hd, wd), bool)
    dyn[:, i:i + 5] = True
    records.append({"image": rng.integers(0, 256, (hd, wd, 3), dtype=np.uint8), "K": k,
                    "depth": np.full((hd, wd), 5.0, np.float32), "dynamic": dyn})
  split = frame_store.FrameSplit(records, np.array([(0, 1, 2), (1, 2, 3)]), "test", (24, 40))
  out = list(sources.store_samples(split, None, 32, 64, batch_size=2))
  for s, centre in zip(out, (1, 2)):
    np.testing.assert_array_equal(s["regions"]["dynamic"], records[centre]["dynamic"])
    np.testing.assert_array_equal(s["regions"]["static"], ~records[centre]["dynamic"])
  # A replacing ground truth of another size has no regions; one of the same size keeps them.
  other = list(sources.store_samples(split, [np.ones((8, 8), np.float32)] * 2, 32, 64, 2))
  assert all("regions" not in s for s in other)
  same = list(sources.store_samples(split, [np.ones((24, 40)), np.ones((20, 36))], 32, 64, 2))
  assert all("regions" in s for s in same)

# ----------------------------------------------------------------------------
# Registry and spec strings
# ----------------------------------------------------------------------------

def test_registry():
  assert evaluators.BENCHMARKS == ("synthetic", "kitti_eigen", "kitti_benchmark", "cityscapes",
                                   "make3d", "folder")
  assert {n: c.default_split for n, c in evaluators.EVALUATORS.items()} == {
      "synthetic": "test", "kitti_eigen": "eigen", "kitti_benchmark": "eigen_benchmark",
      "cityscapes": "test", "make3d": "test", "folder": None}
  for name, cls in evaluators.EVALUATORS.items():
    assert cls.name == name and protocols.get_protocol(cls.protocol)
    assert cls.needs_data_dir == (name != "synthetic")
  assert evaluators.get_evaluator("make3d") is evaluators.Make3DEvaluator
  with pytest.raises(ValueError, match="unknown benchmark 'kitti'; the benchmarks are synthetic, "):
    evaluators.get_evaluator("kitti")
  with pytest.raises(ValueError, match="'folder' is empty or taken"):
    evaluators.register(evaluators.FolderEvaluator)
  with pytest.raises(ValueError, match="cityscapes: needs a data directory"):
    evaluators.make_evaluator("cityscapes")


def test_parse_spec(tmp_path):
  a, b = tmp_path / "kitti", tmp_path / "cs"
  a.mkdir()
  b.mkdir()
  assert evaluators.parse_spec(f"kitti_eigen={a}, cityscapes = {b},synthetic") == [
      ("kitti_eigen", str(a)), ("cityscapes", str(b)), ("synthetic", None)]
  assert evaluators.parse_spec("") == evaluators.parse_spec("  ") == []
  assert evaluators.parse_spec(f"synthetic={a}") == [("synthetic", str(a))]  # a TFDS build
  assert evaluators.parse_spec("make3d=/nope", check_dirs=False) == [("make3d", "/nope")]
  entries = [("kitti_eigen", str(a)), ("synthetic", None)]
  assert evaluators.parse_spec(evaluators.format_spec(entries)) == entries


@pytest.mark.parametrize("spec, match", [
    ("kitti=/x", r"entry 1 'kitti=/x': unknown benchmark 'kitti'; the benchmarks are synthetic, "
                 "kitti_eigen, kitti_benchmark, cityscapes, make3d, folder"),
    ("synthetic,cityscapes", r"entry 2 'cityscapes': cityscapes reads a frame store; write "
                             "cityscapes=STORE_DIR"),
    ("synthetic,make3d=", r"entry 2 'make3d=': no directory after '='"),
    ("folder=/no/such/dir", r"entry 1 'folder=/no/such/dir': no directory '/no/such/dir'"),
    ("synthetic,,folder=/x", r"entry 2 is empty"),
    ("synthetic,synthetic", r"entry 2 'synthetic': synthetic is listed twice"),
])
def test_parse_spec_errors_name_the_entry(spec, match):
  with pytest.raises(ValueError, match=match):
    evaluators.parse_spec(spec)


def test_build_evaluators(tmp_path):
  store = _folder_store(tmp_path)
  evals = evaluators.build_evaluators(f"folder={store},synthetic", H, W, max_images=1,
                                      per_benchmark={"synthetic": {"num_sequences": 2,
                                                                   "num_frames": 3}})
  assert list(evals) == ["folder", "synthetic"]
  fold, syn = evals["folder"], evals["synthetic"]
  assert isinstance(fold, evaluators.FolderEvaluator) and fold.frame_split.name == "1.0.0:test"
  assert (fold.num_samples, fold.total, syn.num_samples, syn.total) == (2, 1, 6, 1)
  assert fold.describe(H, W) == " folder: 2 samples of 1.0.0:test"
  assert syn.describe(H, W).startswith(" synthetic: rendering 2 test sequences of 3 frames at 64x192")
  assert (fold.height, fold.width, syn.max_images) == (H, W, 1)
  with pytest.raises(DataError, match=r"no split 'val' \(has \['test', 'train'\]\)"):
    evaluators.build_evaluators(f"folder={store}", H, W, splits={"folder": "val"})
  with pytest.raises(ValueError, match=r"splits given for \['kitti_eigen'\], which the evaluation "
                     "spec 'synthetic' does not list"):
    evaluators.build_evaluators("synthetic", H, W, splits={"kitti_eigen": "eigen"})
  with pytest.raises(ValueError, match="synthetic: camera_height must be a height > 0"):
    evaluators.build_evaluators("synthetic", H, W, camera_height=0.0)
  with pytest.raises(ValueError, match="synthetic: has its own ground truth"):
    evaluators.build_evaluators("synthetic", H, W, gt_files={"synthetic": "gt.npz"})


# ----------------------------------------------------------------------------
# Evaluators
# ----------------------------------------------------------------------------

def test_synthetic_evaluator_twice_gives_the_same_tables(monkeypatch):
  renders = []
  real = sources.synthetic_rendered
  monkeypatch.setattr(sources, "synthetic_rendered",
                      lambda *a, **kw: renders.append(a) or real(*a, **kw))
  ev = evaluators.SyntheticEvaluator(num_sequences=1, num_frames=3, height=H, width=W,
                                     camera_height=1.65)
  pred = _FramePredictor()
  first = ev.evaluate(pred, progress=False)
  second = ev.evaluate(pred, progress=False)
  assert len(renders) == 1  # small enough to cache: rendered once
  assert list(first) == ["synthetic/single", "synthetic/static/single",
                         "synthetic/dynamic/single", "synthetic/metric/single",
                         "synthetic/multi", "synthetic/static/multi", "synthetic/dynamic/multi",
                         "synthetic/metric/multi"]
  assert _json(first) == _json(second)
  assert first["synthetic/single"].name == "synthetic/single" and len(first["synthetic/single"]) == 3
  # The same numbers as the protocol on the pieces.
  for i, sample in enumerate(real(1, 3, H, W)):
    disp = pred.predict(sample["frames"][None])["disp"][0]
    ref = protocols.eval_folder(disp, sample["depth"])
    assert first["synthetic/single"].per_image[i]["abs_rel"] == pytest.approx(ref["abs_rel"])
  # A table per key and model, and a training log's scalars.
  summary = evaluators.summarize(first)
  assert list(summary) == ["synthetic", "synthetic/static", "synthetic/dynamic", "synthetic/metric"]
  assert set(summary["synthetic/metric"]["multi"]) >= {"scale", "fit_failures",
                                                       "median_abs_rel_same_images"}
  means = evaluators.flat_means(first)
  assert means["synthetic/multi/abs_rel"] == first["synthetic/multi"].means()["abs_rel"]
  assert len(means) == 8 * 7


def test_store_evaluator_twice_streaming_and_cached_agree(tmp_path):
  store = _folder_store(tmp_path)
  streaming = evaluators.FolderEvaluator(store, cache=False)  # size from the predictor
  cached = evaluators.FolderEvaluator(store, height=H, width=W, cache=True)
  pred = _FramePredictor(model="single")
  runs = [streaming.evaluate(pred, progress=False) for _ in range(2)]
  runs += [cached.evaluate(pred, progress=False) for _ in range(2)]
  assert list(runs[0]) == ["folder/single"] and len(runs[0]["folder/single"]) == 2
  for other in runs[1:]:
    assert _json(other) == _json(runs[0])
  assert streaming._cached is None and len(cached._cached) == 2  # pylint: disable=protected-access
  # The evaluator now reads at 64x192: a predictor of another size is refused.
  with pytest.raises(ValueError, match="reads samples at 64x192, the predictor runs at 96x320"):
    streaming.evaluate(_FramePredictor(height=96, width=320), progress=False)
  with pytest.raises(ValueError, match="the network size is unknown"):
    evaluators.FolderEvaluator(store).evaluate({"encoder": {}}, progress=False)


def test_pictures(tmp_path):
  ev = evaluators.SyntheticEvaluator(num_sequences=1, num_frames=3, height=H, width=W)
  ev.evaluate(_FramePredictor(model="multi"), num_vis=1, vis_dir=str(tmp_path / "vis"),
              progress=False)
  assert sorted(p.name for p in (tmp_path / "vis").iterdir()) == [
      f"synthetic_multi_1000000_0000_{k}.png" for k in ("disp", "error", "panel")]


# ----------------------------------------------------------------------------
# experiments/evaluate.py: flags
# ----------------------------------------------------------------------------

def test_help_lists_every_flag(capsys):
  script = experiment_scripts.load("evaluate")
  again = experiment_scripts.load("evaluate")  # a second copy defines its flags again
  fv = flags.FlagValues()
  again.define_flags(fv)
  names = list(fv.flag_values_dict())
  assert names == [  # the argparse version's, in its order
      "weights", "vfi_weights", "dataset", "data_dir", "split", "gt_file", "model", "vfi_size",
      "height", "width", "batch_size", "post_process", "align_corners", "scale", "ratio_from",
      "camera_height", "num_vis", "max_images", "output", "synthetic_sequences",
      "synthetic_frames", "synthetic_seed_offset", "synthetic_family"]
  with pytest.raises(SystemExit) as exit_info:
    script.main(["--help"])
  assert exit_info.value.code == 0
  out = capsys.readouterr().out
  for name in names:
    assert f"--{name}" in out or f"--[no]{name}" in out, name
  assert "Evaluates Mono-ViFI depth" in out


def test_flags_lists_and_errors(monkeypatch, tmp_path):
  script = experiment_scripts.load("evaluate")
  fv = cli.parse_flags(script.define_flags, ["--weights", "w", "--dataset", "kitti_eigen,folder",
                                             "--data_dir", "a,folder=b", "--noalign_corners",
                                             "--post_process"])
  assert fv.dataset == ["kitti_eigen", "folder"] and fv.data_dir == ["a", "folder=b"]
  assert not fv.align_corners and fv.post_process
  with pytest.raises(cli.UsageError, match="got \\['kitti_benchmark'\\]; list flags take "
                     "comma-separated values"):
    script.main(["--weights", "w", "--dataset", "kitti_eigen", "kitti_benchmark"])
  with pytest.raises(cli.UsageError, match="--weights is required"):
    script.main([])
  with pytest.raises(cli.UsageError, match="name each dataset once, of synthetic, kitti_eigen"):
    script.main(["--weights", "w", "--dataset", "kitti"])
  with pytest.raises(SystemExit, match="--data_dir given for \\['folder'\\], which are not in "):
    script.main(["--weights", "w", "--data_dir", "folder=x"])

  # The entry point runs the library's evaluator and writes what it returns.
  monkeypatch.setattr(script, "Predictor", lambda *a, **kw: _FramePredictor(kw["model"]))
  summary = script.main(["--weights", "w", "--model", "single", "--synthetic_sequences", "1",
                         "--synthetic_frames", "3", "--output", str(tmp_path)])
  ev = evaluators.SyntheticEvaluator(num_sequences=1, num_frames=3)
  direct = evaluators.summarize(ev.evaluate(_FramePredictor("single"), progress=False))
  metrics.dump_json(direct, str(tmp_path / "direct.json"))
  saved = json.loads((tmp_path / "results.json").read_text())
  assert saved["results"] == json.loads((tmp_path / "direct.json").read_text())
  assert list(summary["results"]) == list(direct)
  assert saved["settings"]["dataset"] == ["synthetic"] and saved["settings"]["height"] == H
