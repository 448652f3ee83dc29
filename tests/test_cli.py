"""The entry points' shared behaviour: config overrides checked first, one-line
errors, --print_config, and a workdir that is checked before anything is written."""

import json
import os
import subprocess
import sys

import pytest

from configs import common, synthetic_demo, vfi
from mono_vifi_jax import checkpoint as ckpt_lib
from mono_vifi_jax import cli, run
from mono_vifi_jax.data.errors import DataError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VFI_BASE = vfi.get_config("synthetic")  # the demo's teacher recipe, as train.py passes it


def test_a_misspelled_field_names_the_closest_real_ones():
  config = synthetic_demo.get_config()
  with pytest.raises(
      cli.UsageError, match=r"no field 'learning_rate'; the closest are --config\.optim\.lr"):
    cli.check_overrides(config, ["--config.learning_rate=1e-3"])
  with pytest.raises(cli.UsageError, match=r"closest are --config\.data\.store_dir"):
    cli.check_overrides(config, ["--config.data.stor_dir", "x"])
  cli.check_overrides(config,
                      ["--config.optim.lr=1e-3", "--config.data.store_dir=x", "--workdir=w"])


def test_every_base_field_has_a_meaning():
  config = common.base_config()
  fields = cli.config_fields(config)
  assert {n for n in fields if not n.startswith("phases.")} | {"phases"} == set(common.FIELD_HELP)
  text = cli.describe_config(config, common.FIELD_HELP)
  assert "optim.lr = 0.0001" in text and "AdamW learning rate" in text
  assert "data.store_dir = ''" in text
  assert "phases.main.objective = 'mono_vifi'" in text and "the run's stages" in text


def test_input_errors_are_one_line(capsys):
  def bad():
    raise ValueError("height=90 is not a multiple of 32")
  with pytest.raises(SystemExit) as e:
    cli.main_with_clean_errors(bad)
  assert e.value.code == 1
  assert capsys.readouterr().err == "error: height=90 is not a multiple of 32\n"


def test_train_script_usage_errors_are_one_line(tmp_path):
  for args, want in ((["--config.learning_rate=1e-3"], "--config.optim.lr"),
                     (["--config", "configs/missing.py"], "no config file 'configs/missing.py'")):
    out = subprocess.run([sys.executable, "experiments/train.py", *args,
                          f"--workdir={tmp_path / 'w'}"], cwd=ROOT, capture_output=True, text=True,
                         timeout=300, check=False)
    assert out.returncode == 1, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and want in lines[0], out.stderr
    assert not (tmp_path / "w").exists()
  out = subprocess.run(
      [sys.executable, "experiments/train.py", "--print_config", "--config.optim.lr=3e-4"],
      cwd=ROOT,
      capture_output=True,
      text=True,
      timeout=300,
      check=True)
  assert "optim.lr = 0.0003" in out.stdout and "# AdamW learning rate" in out.stdout


def _demo(tmp_path):
  c = synthetic_demo.get_config()
  c.data.data_dir = str(tmp_path / "data")
  return c


def test_a_changed_config_is_refused_before_the_teacher_is_touched(tmp_path):
  """The demo pre-trains its teacher first; a refused resume must not reach it."""
  with pytest.raises(ValueError, match="teacher.pretrain needs the teacher's pre-training config"):
    run.teacher_config(_demo(tmp_path), str(tmp_path / "run"))
  wd = tmp_path / "run"
  config, vfi_config = run.teacher_config(_demo(tmp_path), str(wd), VFI_BASE)
  assert config.teacher.weights == str(wd / "vfi" / "vfi_weights") and vfi_config is not None
  # The from-scratch teacher keeps its triplets in the video's order; the official one reverses.
  assert not vfi_config.data.time_reversal and VFI_BASE.data.time_reversal
  ckpt_lib.save_config(str(wd), config.to_dict())
  ckpt_lib.save_config(str(wd / "vfi"), vfi_config.to_dict(), root=str(wd))
  run.check_workdir(_demo(tmp_path), str(wd), VFI_BASE)  # the same config passes
  changed = _demo(tmp_path)
  changed.loss.use_affine = False
  with pytest.raises(ValueError, match="loss.use_affine: True -> False"):
    run.main(changed, str(wd), vfi_base=VFI_BASE)
  assert sorted(os.listdir(wd)) == ["config.json", "vfi"]
  assert os.listdir(wd / "vfi") == ["config.json"]


def test_a_finished_run_is_left_as_it_is(tmp_path, capsys):
  wd = tmp_path / "run"
  config, _ = run.teacher_config(_demo(tmp_path), str(wd), VFI_BASE)
  ckpt_lib.save_config(str(wd), config.to_dict())
  os.makedirs(wd / "weights")
  summary = {"single-frame (trained)": {"metrics": {k: 0.5 for k in run.metrics_lib.METRIC_NAMES}}}
  with open(wd / "results.json", "w") as f:
    json.dump(summary, f)
  before = {p: os.stat(wd / p).st_mtime_ns for p in os.listdir(wd)}
  assert run.main(_demo(tmp_path), str(wd), vfi_base=VFI_BASE) == summary
  out = capsys.readouterr().out
  assert "this run is complete" in out and "--reevaluate" in out and "0.500" in out
  assert f"trained weights: {wd / 'weights'}" in out
  assert {p: os.stat(wd / p).st_mtime_ns for p in os.listdir(wd)} == before
  longer = _demo(tmp_path)
  longer.optim.total_steps = 600  # a longer run is not finished
  assert run.finished_run(longer, str(wd)) is None


def test_a_bad_size_is_one_line_before_anything_runs(tmp_path):
  out = subprocess.run([sys.executable, "experiments/train.py", "--config.data.height=90",
                        f"--workdir={tmp_path / 'w'}"], cwd=ROOT, capture_output=True, text=True,
                       timeout=600, check=False)
  assert out.returncode == 1
  assert out.stderr.strip().splitlines()[-1].startswith("error: height=90"), out.stderr
  assert "Traceback" not in out.stderr and not (tmp_path / "w").exists()


def test_a_folder_store_gets_a_teacher(tmp_path):
  """configs/folder.py with pretrain_vfi: the teacher trains on the store's train split, at
  the depth size with derived crops; a store without a 'val' split skips the PSNR evaluation."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  from PIL import Image  # pylint: disable=import-outside-toplevel
  from configs import folder as folder_config  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax import vfi_training  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax.data import folder  # pylint: disable=import-outside-toplevel
  rng = np.random.default_rng(0)
  videos = tmp_path / "videos" / "seq" / "image"
  videos.mkdir(parents=True)
  for i in range(4):
    Image.fromarray(rng.integers(0, 256, (24, 40, 3), dtype=np.uint8)).save(videos / f"{i:03d}.png")
  np.savetxt(tmp_path / "videos" / "seq" / "intrinsics.txt", [[20, 0, 20], [0, 24, 12], [0, 0, 1]])
  store = folder.build_folder(tmp_path / "videos", tmp_path / "stores")
  c = folder_config.get_config("scratch")
  c.data.height, c.data.width = 64, 96
  with pytest.raises(ValueError, match=r"needs --config\.data\.store_dir="):
    run.teacher_config(c, str(tmp_path / "run"), VFI_BASE)
  c.data.store_dir = str(store)
  _, vfi_config = run.teacher_config(c, str(tmp_path / "run"), VFI_BASE)
  assert (vfi_config.data.name, vfi_config.data.data_dir,
          vfi_config.data.train_split) == ("folder", str(store), "train")
  assert (vfi_config.data.height, vfi_config.data.width, vfi_config.data.crop_height,
          vfi_config.data.crop_width) == (64, 96, 48, 64)
  assert vfi_config.data.eval_split == ""
  train, evaluation = vfi_training.open_splits(vfi_config, str(tmp_path / "run" / "vfi"))
  assert len(train) == 2 and evaluation is None
  # No test split: the depth run will end without an evaluation, and says why.
  assert run.test_set_evaluator(c, str(tmp_path / "run")) is None
  # An opened split with depth is read as it is (the store is not opened again).
  from mono_vifi_jax.data import frame_store  # pylint: disable=import-outside-toplevel
  k = np.array([[0.5, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]], np.float32)
  source = [{"image": rng.integers(0, 256, (24, 40, 3), dtype=np.uint8), "K": k,
             "depth": np.full((24, 40), 5.0, np.float32), "sequence": b"s",
             "frame_index": np.int64(i)} for i in range(4)]
  held_out = frame_store.FrameSplit(source, np.array([(0, 1, 2), (1, 2, 3)]), "test", (24, 40))
  evaluator = run.TestSetEvaluator(c, str(tmp_path / "run"), split=held_out)
  assert evaluator.frames.shape == (2, 3, 64, 96, 3) and len(evaluator.gts) == 2


def test_test_set_scores_static_and_moving_pixels_where_the_split_marks_them(tmp_path):
  """Records with a ``dynamic`` mask give region tables, scaled by the whole image's median."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  from configs import folder as folder_config  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax.data import frame_store  # pylint: disable=import-outside-toplevel
  c = folder_config.get_config("scratch")
  c.data.height, c.data.width = 64, 96
  k = np.array([[0.5, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]], np.float32)
  depth = np.full((24, 40), 5.0, np.float32)
  depth[:, 30:] = 20.0  # a car: 4x as far as the rest
  dynamic = np.zeros((24, 40), bool)
  dynamic[:, 30:] = True
  rng = np.random.default_rng(0)
  source = [{"image": rng.integers(0, 256, (24, 40, 3), dtype=np.uint8), "K": k, "depth": depth,
             "dynamic": dynamic, "sequence": b"s", "frame_index": np.int64(i)} for i in range(4)]
  triplets = np.array([(0, 1, 2), (1, 2, 3)])
  evaluator = run.TestSetEvaluator(c, str(tmp_path / "run"),
                                   split=frame_store.FrameSplit(source, triplets, "test", (24, 40)))
  assert [m.sum() for m in evaluator.regions["dynamic"]] == [240, 240]
  constant = np.full((2, 64, 96), 0.5, np.float32)
  whole = evaluator.score(constant).means()["abs_rel"]
  static = evaluator.score(constant, "static").means()["abs_rel"]
  moving = evaluator.score(constant, "dynamic").means()["abs_rel"]
  # Median-scaled on all pixels a constant depth is 5 m: right on the static pixels, off by 3/4
  # on the car's, a quarter of the image.
  assert whole == pytest.approx(0.25 * 0.75, rel=1e-5)
  assert static == pytest.approx(0.0, abs=1e-6) and moving == pytest.approx(0.75, rel=1e-5)
  # Without masks there are no region tables; masks not at the GT's size are an error.
  records = [{k: v for k, v in r.items() if k != "dynamic"} for r in source]
  plain = run.TestSetEvaluator(c, str(tmp_path / "run"),
                               split=frame_store.FrameSplit(records, triplets, "test", (24, 40)))
  assert plain.regions is None
  with pytest.raises(ValueError, match="no 'static' masks"):
    plain.score(constant, "static")
  records = [{**r, "dynamic": np.zeros((12, 20), bool)} for r in source]
  with pytest.raises(DataError, match=r"test sample 0.*'dynamic' mask is \(12, 20\) but its depth "
                     r"is \(24, 40\)"):
    run.TestSetEvaluator(c, str(tmp_path / "run"),
                         split=frame_store.FrameSplit(records, triplets, "test", (24, 40)))
