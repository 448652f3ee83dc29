"""The training loop: logs, checkpoints, and exact resume after an interruption."""

import json
import os
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest

from configs import synthetic_demo
from mono_vifi_jax import checkpoint as ckpt_lib
from mono_vifi_jax import export_weights, metric_writer, mono_vifi, pretrained_io, run, trainer
from mono_vifi_jax import training

WORKER = os.path.join(os.path.dirname(__file__), "resume_worker.py")


def _tiny_config(tmp_data, total_steps):
  c = synthetic_demo.get_config()
  c.data.synthetic_config = "tiny"
  c.data.data_dir = str(tmp_data)
  c.data.height, c.data.width = 32, 64
  c.data.batch_size = 2
  c.optim.total_steps = total_steps
  c.phases.main.start = 1  # step 1 on the monocular objective (phase warmup), then Mono-ViFI
  c.phases.warmup.lr = 3e-4
  c.optim.lr = 1e-4
  c.teacher.pretrain = False
  c.teacher.allow_random = True
  c.log_every = 1
  c.checkpoint_every = 1
  c.keep_checkpoints = 1  # ~250 MB each (ResNet18s, IFRNet-S, AdamW moments)
  c.data.num_workers = 1
  return c


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
  return tmp_path_factory.mktemp("synthetic")


def _worker(workdir, data_dir, total_steps, kill_after=None):
  args = [sys.executable, WORKER, str(workdir), str(data_dir), str(total_steps)]
  if kill_after is not None:
    args.append(str(kill_after))
  return subprocess.run(args, capture_output=True, text=True, timeout=1500, check=False)


def _states_equal(a, b):
  with np.load(a) as x, np.load(b) as y:
    assert sorted(x.files) == sorted(y.files)
    differ = [k for k in x.files if not np.array_equal(x[k], y[k])]
  assert not differ, f"{len(differ)} leaves differ, e.g. {differ[:3]}"


@pytest.mark.slow
def test_a_run_killed_between_checkpoints_resumes_bit_for_bit(tmp_path, data_dir):
  """Four steps straight, or killed (SIGKILL) after step 3 and run again from
  checkpoint 2, each in its own process: the same logged rows and the same final
  state, bit for bit. The resume also crosses from the monocular warm-up
  (steps 1-2) to the Mono-ViFI objective."""
  straight = _worker(tmp_path / "a", data_dir, 4)
  assert straight.returncode == 0, straight.stderr[-3000:]
  killed = _worker(tmp_path / "b", data_dir, 4, kill_after=3)
  assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
  assert ckpt_lib.Checkpointer(str(tmp_path / "b")).latest_step() == 2
  assert [r["step"] for r in metric_writer.read_jsonl(str(tmp_path / "b" / "metrics.jsonl"))] \
      == [1, 2, 3]
  resumed = _worker(tmp_path / "b", data_dir, 4)
  assert resumed.returncode == 0, resumed.stderr[-3000:]
  assert "starting at step 2" in resumed.stdout + resumed.stderr

  _states_equal(tmp_path / "a" / "final_state.npz", tmp_path / "b" / "final_state.npz")
  rows = metric_writer.read_jsonl(str(tmp_path / "b" / "metrics.jsonl"))
  want = metric_writer.read_jsonl(str(tmp_path / "a" / "metrics.jsonl"))
  assert [r["step"] for r in rows] == [1, 2, 3, 4]  # step 3 logged once, after the resume
  timing = ("steps_per_sec",)
  assert [{k: v for k, v in r.items() if k not in timing} for r in rows] == \
      [{k: v for k, v in r.items() if k not in timing} for r in want]

  for name in ("loss", "loss_base", "loss_dc", "base/sf_0", "sadc/pt", "svdc/nt", "grad_norm",
               "learning_rate"):
    assert np.isfinite(rows[-1][name]), name
  # Steps 1-2 were the warm-up: the real target's terms only, at phases.warmup.lr.
  assert "base/sf_0" in rows[0] and "base/mf_0" not in rows[0] and "sadc/0" not in rows[0]
  np.testing.assert_allclose([r["learning_rate"] for r in rows], [3e-4, 3e-4, 1e-4, 1e-4],
                             rtol=1e-6)
  # Step 3 began with the multi-frame model copied from the single-frame one (the
  # demo's phases.main.init), so single and multi-frame depth agreed.
  assert max(rows[2][f"svdc/{x}"] for x in ("0", "nt", "pt")) < 1e-9
  assert os.listdir(tmp_path / "b" / "tensorboard")
  with open(tmp_path / "b" / "config.json") as f:
    assert json.load(f)["data"]["height"] == 32

  # The checkpoint as a weights directory (what evaluate.py and predict.py load).
  out = export_weights.export(str(tmp_path / "b"), str(tmp_path / "weights"))
  networks, meta = pretrained_io.load_pretrained(out)
  assert (meta["step"], meta["height"], meta["width"], meta["backbone"]) == (4, 32, 64, "resnet18")
  with np.load(tmp_path / "b" / "final_state.npz") as final:
    for name in ("encoder", "depth_mf", "pose"):
      flat = jax.tree_util.tree_flatten_with_path(networks[name]["params"])[0]
      for path, leaf in flat:
        np.testing.assert_array_equal(leaf,
                                      final[f".params['{name}']" + jax.tree_util.keystr(path)])
  with pytest.raises(FileNotFoundError, match=r"no checkpoint of step 2 \(kept: 4\)"):
    export_weights.export(str(tmp_path / "b"), str(tmp_path / "w1"), step=2)
  with pytest.raises(FileNotFoundError, match="not a training workdir"):
    export_weights.export(str(tmp_path), str(tmp_path / "w2"))


def test_initial_pose_translation_is_applied_and_checked(data_dir):
  c = _tiny_config(data_dir, 1)
  assert tuple(c.model.init_pose_translation) == (0.0, 0.0, -0.02)  # the demo's prior
  nets = trainer.build_networks(c)
  variables = trainer.initial_variables(c, nets, jax.random.PRNGKey(0))
  last = variables["pose"]["params"]["net.3"]
  np.testing.assert_array_equal(last["kernel"], 0.0)
  np.testing.assert_allclose(last["bias"].reshape(2, 6), [[0, 0, 0, 0, 0, -2.0]] * 2, rtol=1e-6)
  c.model.init_pose_keep_kernel = True
  kept = trainer.initial_variables(c, nets, jax.random.PRNGKey(0))["pose"]["params"]["net.3"]
  fresh = nets.init(jax.random.PRNGKey(0), c.data.height, c.data.width)["pose"]["params"]["net.3"]
  np.testing.assert_array_equal(kept["kernel"], fresh["kernel"])
  np.testing.assert_array_equal(kept["bias"], last["bias"])
  c.model.init_pose_translation = (0.0, -0.02)
  with pytest.raises(
      ValueError, match=r"config.model.init_pose_translation must be empty or \(tx, ty, tz\)"):
    trainer.initial_variables(c, nets, jax.random.PRNGKey(0))


def test_benchmarks_of_the_config_are_scored_for_the_training_log(data_dir):
  """config.evals.benchmarks: evaluators opened before training, scored into log scalars."""
  c = _tiny_config(data_dir, 1)
  trainer.open_dataset(c, str(data_dir), "test")  # builds the tiny world (once)
  c.evals.benchmarks = f"synthetic={data_dir}"
  benchmarks = run.benchmark_evaluators(c)
  assert list(benchmarks) == ["synthetic"]
  nets = trainer.build_networks(c)
  variables = trainer.initial_variables(c, nets, jax.random.PRNGKey(0))
  logged = run.evaluate_benchmarks(benchmarks, run.eval_variables(
      {k: v for k, v in variables.items() if k != "vfi"}, c, variables["vfi"]), c)
  for model in ("single", "multi"):
    assert 0 < logged[f"synthetic/{model}/abs_rel"] < 10, logged
  assert "synthetic/dynamic/single/abs_rel" in logged
  c.evals.benchmarks = "kitti_eigen"
  with pytest.raises(ValueError, match="kitti_eigen"):
    run.benchmark_evaluators(c)


def test_resume_refuses_a_different_config(tmp_path):
  config = lambda h, n, lr=0.0: {"data": {"height": h}, "optim": {"total_steps": n},
                                 "phases": {"warmup": {"lr": lr, "start": 0}}}
  ckpt_lib.save_config(str(tmp_path), config(32, 2))
  ckpt_lib.save_config(str(tmp_path), config(32, 5, lr=1e-3))  # may change
  with pytest.raises(ValueError, match=r"data\.height: 32 -> 64"):
    ckpt_lib.save_config(str(tmp_path), config(64, 5, lr=1e-3))
  with pytest.raises(ValueError, match=r"phases\.warmup\.start: 0 -> 3"):
    ckpt_lib.save_config(str(tmp_path), {**config(32, 5, lr=1e-3),
                                         "phases": {"warmup": {"lr": 1e-3, "start": 3}}})
  with open(tmp_path / "config.json") as f:
    assert json.load(f) == config(32, 5, lr=1e-3)  # the refused configs wrote nothing


def test_a_workdir_older_than_a_field_resumes_while_it_holds_the_old_value(tmp_path):
  old = {"loss": {"lamda": 0.2}, "phases": {"warmup": {"start": 0}, "main": {"start": 4}}}
  ckpt_lib.save_config(str(tmp_path), old)
  same = {"loss": {"lamda": 0.2, "virtual_pose": "network", "ground_weight": 0.0},
          "model": {"init_pose_keep_kernel": False},
          "phases": {"warmup": {"start": 0, "strides": (1,)}, "main": {"start": 4, "strides": [1]}}}
  assert ckpt_lib.config_changes(str(tmp_path), same) == {}
  with pytest.raises(ValueError, match=r"loss\.virtual_pose: None -> 'interpolated'"):
    ckpt_lib.config_changes(str(tmp_path), {**same, "loss": {"lamda": 0.2,
                                                             "virtual_pose": "interpolated"}})
  with pytest.raises(ValueError, match=r"loss\.ground_weight: None -> 0\.1"):
    ckpt_lib.config_changes(str(tmp_path), {**same, "loss": {"lamda": 0.2, "ground_weight": 0.1}})
  with pytest.raises(ValueError, match=r"phases\.main\.strides: None -> \[1, 2\]"):
    ckpt_lib.config_changes(str(tmp_path), {**same, "phases": {
        "warmup": {"start": 0}, "main": {"start": 4, "strides": (1, 2)}}})


def test_resume_overrides_are_recorded_and_paths_are_relative(tmp_path):
  """lr and seed may change on resume (the NaN stop's advice), each change recorded;
  paths inside the workdir are stored relative to it, so a moved workdir resumes."""
  wd = tmp_path / "run"
  def config(root, lr=1e-4, seed=1):
    return {"optim": {"lr": lr}, "seed": seed,
            "teacher": {"weights": str(root / "vfi" / "vfi_weights")},
            "model": {"init_weights": "/elsewhere/weights"}}
  ckpt_lib.save_config(str(wd), config(wd))
  with open(wd / "config.json") as f:
    saved = json.load(f)
  assert saved["teacher"]["weights"] == os.path.join("vfi", "vfi_weights")
  assert saved["model"]["init_weights"] == "/elsewhere/weights"  # outside: kept absolute
  ckpt_lib.save_config(str(wd), config(wd, lr=1e-5, seed=2), step=40)
  history = metric_writer.read_jsonl(str(wd / ckpt_lib.HISTORY_FILE))
  assert history == [{"step": 40, "changes": {"optim.lr": [1e-4, 1e-5], "seed": [1, 2]}}]
  moved = tmp_path / "moved"
  os.rename(wd, moved)
  assert ckpt_lib.config_changes(str(moved), config(moved, lr=1e-5, seed=2)) == {}


def test_metrics_of_re_run_steps_are_cut_on_resume(tmp_path):
  """A resume from step 3 cuts the rows of steps 4-5 that ran before the interruption,
  and tells TensorBoard to purge its events from step 4 on."""
  writer = metric_writer.MetricWriter(str(tmp_path), 5, 0)
  for step in range(1, 6):
    writer.write(step, {"loss": float(step)})
  writer.close()
  writer = metric_writer.MetricWriter(str(tmp_path), 5, 3)
  for step in (4, 5):
    writer.write(step, {"loss": 10.0 + step})
  writer.close()
  rows = metric_writer.read_jsonl(str(tmp_path / "metrics.jsonl"))
  assert [(r["step"], r["loss"]) for r in rows] == [(1, 1.0), (2, 2.0), (3, 3.0), (4, 14.0),
                                                   (5, 15.0)]
  starts = [step for path in sorted((tmp_path / "tensorboard").iterdir())
            for step, kind in _event_kinds(path) if kind == "session_start"]
  assert starts == [4]


def _event_kinds(path):
  """(step, kind) of every record of a TensorBoard event file (kind: session_start or other)."""
  import struct  # pylint: disable=import-outside-toplevel
  from tensorboardX.proto import event_pb2  # pylint: disable=import-outside-toplevel
  out = []
  with open(path, "rb") as f:
    data = f.read()
  i = 0
  while i < len(data):
    (length,) = struct.unpack("<Q", data[i:i + 8])
    event = event_pb2.Event.FromString(data[i + 12:i + 12 + length])
    i += 12 + length + 4
    is_start = event.HasField("session_log") and event.session_log.status == event.session_log.START
    out.append((event.step, "session_start" if is_start else "other"))
  return out


def test_non_finite_metric_is_named():
  with pytest.raises(metric_writer.NonFiniteError, match="step 7: loss_dc = nan"):
    metric_writer.check_finite({"loss": 1.0, "loss_dc": float("nan")}, 7)


def test_global_batch_keeps_every_key_the_objective_reads():
  from mono_vifi_jax.data import fake  # pylint: disable=import-outside-toplevel
  local = fake.random_batch(32, 64, 2)
  local["_mask"] = np.ones(2, bool)  # host-only bookkeeping is dropped
  sharding = training.batch_sharded(training.make_data_mesh())
  out = training.global_batch(local, sharding, keys=mono_vifi.BATCH_KEYS)
  assert set(out) == set(local) - {"_mask"}
  np.testing.assert_array_equal(np.asarray(out["inv_K"]), local["inv_K"])


def test_device_batches_are_copied_one_ahead_in_order():
  """on_devices hands out every batch in order, with the next one's copy already started."""
  sharding = training.batch_sharded(training.make_data_mesh())
  pulled = []

  def host_batches():
    for i in range(4):
      pulled.append(i)
      yield {"K": np.full((2, 3, 3), i, np.float32)}

  out = training.on_devices(host_batches(), sharding)
  first = next(out)
  assert pulled == [0, 1]  # batch 1 is on its way while batch 0 is used
  assert isinstance(first["K"], jax.Array) and float(first["K"][0, 0, 0]) == 0
  rest = [float(b["K"][0, 0, 0]) for b in out]
  assert rest == [1, 2, 3] and pulled == [0, 1, 2, 3]


def test_each_phase_reads_the_triplets_of_its_strides():
  c = synthetic_demo.get_config()
  c.phases.warmup.strides = (2, 1)
  run_phases = trainer.phases(c)
  assert [p.strides for p in run_phases] == [(1, 2), (1,)]
  assert "(1, 2) frames apart" in run_phases[0].describe()

  class Pipe:  # stands in for a TrainPipeline: its batches name it and their step
    def __init__(self, name):
      self.name = name

    def iterate(self, start, num_steps):
      return iter([(self.name, s) for s in range(start, start + num_steps)])

  pipes = {(1, 2): Pipe("mixed"), (1,): Pipe("plain")}
  start = c.phases.main.start
  got = list(trainer.phase_batches(run_phases, pipes, start - 2, start + 2))
  assert got == [("mixed", start - 2), ("mixed", start - 1), ("plain", start), ("plain", start + 1)]
  c.phases.warmup.strides = (0, 1)
  with pytest.raises(ValueError, match="phases.warmup.strides"):
    trainer.phases(c)


def test_loss_options_pass_the_virtual_frames_and_refuse_an_unknown_one():
  c = synthetic_demo.get_config()
  assert trainer.loss_options(c)["objective_options"]["virtual_frames"] == "teacher"
  assert trainer.virtual_frame_source(c, None) is None
  c.loss.virtual_frames = "exact"
  assert trainer.loss_options(c)["objective_options"]["virtual_frames"] == "exact"
  c.data.name = "kitti"
  for mode in ("exact", "exact_targets", "exact_inputs"):
    c.loss.virtual_frames = mode
    with pytest.raises(ValueError, match="needs the built-in synthetic world"):
      trainer.virtual_frame_source(c, None)
  c.loss.virtual_frames = "oracle"
  with pytest.raises(ValueError, match="config.loss.virtual_frames must be one of"):
    trainer.loss_options(c)


def test_loss_options_pass_the_ground_weight_and_refuse_a_negative_one():
  c = synthetic_demo.get_config()
  assert trainer.loss_options(c)["objective_options"]["ground_weight"] == 0.0  # off
  c.loss.ground_weight = 0.1
  assert trainer.loss_options(c)["objective_options"]["ground_weight"] == 0.1
  c.loss.ground_weight = -0.1
  with pytest.raises(ValueError, match="config.loss.ground_weight must be >= 0"):
    trainer.loss_options(c)


def test_loss_options_pass_the_sadc_mask_and_refuse_an_unknown_one():
  c = synthetic_demo.get_config()
  assert trainer.loss_options(c)["objective_options"]["sadc_mask"] == "official"
  c.loss.sadc_mask = "interior"
  assert trainer.loss_options(c)["objective_options"]["sadc_mask"] == "interior"
  c.loss.sadc_mask = "strict"
  with pytest.raises(ValueError, match="config.loss.sadc_mask must be one of"):
    trainer.loss_options(c)


def test_loss_options_pass_the_virtual_pose_and_refuse_an_unknown_one():
  c = synthetic_demo.get_config()
  assert trainer.loss_options(c)["objective_options"]["virtual_pose"] == "network"  # official
  c.loss.virtual_pose = "interpolated"
  assert trainer.loss_options(c)["objective_options"]["virtual_pose"] == "interpolated"
  c.loss.virtual_pose = "exact"
  with pytest.raises(ValueError, match="config.loss.virtual_pose must be one of"):
    trainer.loss_options(c)


def test_loss_options_pass_the_photometric_levels_and_refuse_bad_ones():
  c = synthetic_demo.get_config()
  assert trainer.loss_options(c)["objective_options"]["photometric_levels"] == 1  # official
  c.loss.photometric_levels = 3
  assert trainer.loss_options(c)["objective_options"]["photometric_levels"] == 3
  for bad in (0, -1, True):
    c = synthetic_demo.get_config()
    c.loss.photometric_levels = bad
    with pytest.raises(ValueError, match="config.loss.photometric_levels must be an integer"):
      trainer.loss_options(c)
  c = synthetic_demo.get_config()
  c.loss.photometric_levels = 8  # pools 64x192 by 128
  with pytest.raises(ValueError, match="pools by 128, which does not divide the image size 64x192"):
    trainer.loss_options(c)
