"""Tests of the synthetic world's families of variation and of their plumbing."""

import json
import os
import subprocess
import sys
import textwrap
import time

import cv2
import numpy as np
import pytest

import experiment_scripts
from mono_vifi_jax.data import synthetic

H, W = 48, 160
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAMILIES = tuple(synthetic.FAMILIES)

# Fingerprints of the default world at 48x160 (mean RGB, mean log depth, pixels on
# boxes), written down from the code before families existed; that code and
# today's render these frames bit for bit (checked on x86-64, NumPy 2.4). The
# tolerances admit another CPU's float rounding, not another world.
DEFAULT_FINGERPRINTS = {
    (0, 0.0): ((91.574, 91.292, 85.25), 2.70066, 5613),
    (0, 3.5): ((89.269, 90.445, 80.739), 2.76625, 5870),
    (0, 10.0): ((83.383, 81.199, 71.188), 2.76284, 5567),
    (7, 0.0): ((83.73, 78.565, 81.311), 2.80402, 5413),
    (7, 3.5): ((88.222, 81.546, 79.553), 2.84156, 5253),
    (7, 10.0): ((82.451, 73.89, 83.237), 2.85451, 5350),
}


@pytest.mark.parametrize("config", [None, synthetic.FAMILIES["city"]], ids=["default", "city"])
def test_the_default_world_renders_as_before_families(config):
  for seed in (0, 7):
    scene = synthetic.make_scene(seed, config)
    for t in (0.0, 3.5, 10.0):
      frame = synthetic.render_frame(scene, t, H, W)
      rgb, log_depth, on_boxes = DEFAULT_FINGERPRINTS[(seed, t)]
      np.testing.assert_allclose(frame["image"].astype(np.float64).mean((0, 1)), rgb, atol=2e-3)
      assert float(np.log(frame["depth"]).mean()) == pytest.approx(log_depth, abs=2e-5)
      assert abs(int((frame["object_id"] >= 0).sum()) - on_boxes) <= 2, (seed, t)


def test_the_registry_splits_families_into_tuning_and_held_out():
  assert synthetic.FAMILIES["city"] == synthetic.SceneConfig()
  assert len(FAMILIES) >= 7
  tuning, held_out = synthetic.TUNING_FAMILIES, synthetic.HELD_OUT_FAMILIES
  assert "city" in tuning and not set(tuning) & set(held_out)
  assert sorted(tuning + held_out) == sorted(FAMILIES)
  axes = {name: synthetic.axes(cfg) for name, cfg in synthetic.FAMILIES.items()}
  assert len({json.dumps(a, sort_keys=True) for a in axes.values()}) == len(FAMILIES)
  for axis in axes["city"]:  # Every axis varies, among the tuning families too.
    assert len({repr(a[axis]) for a in axes.values()}) >= 2, axis
  for axis in ("texture", "lighting", "camera_height", "speed", "field_of_view", "layout",
               "moving_objects"):
    assert len({repr(axes[n][axis]) for n in tuning}) >= 2, axis
  for h in held_out:
    for t in tuning:
      differ = [k for k in axes[h] if axes[h][k] != axes[t][k]]
      assert len(differ) >= 2, (h, t, differ)
    # Each held-out family has a value on some axis that no tuning family has.
    assert any(all(axes[h][k] != axes[t][k] for t in tuning) for k in axes[h]), h


def test_unknown_names_are_clear_errors():
  with pytest.raises(ValueError, match=r"unknown synthetic family 'nope'; the families are city, "):
    synthetic.family("nope")
  with pytest.raises(ValueError, match=r"layout='x' is unknown; known: street, open_road, alley"):
    synthetic.SceneConfig(layout="x")
  with pytest.raises(ValueError, match=r"texture='wood' is unknown"):
    synthetic.SceneConfig(texture="wood")
  with pytest.raises(ValueError, match="would be driven into"):
    synthetic.SceneConfig(ahead_speed=(0.9, 1.2))
  with pytest.raises(ValueError, match="set moving_every=0"):
    synthetic.SceneConfig(lane_x=0.0)
  with pytest.raises(ValueError, match="parking_width >= 1.9"):
    synthetic.SceneConfig(parking_width=0.5)


@pytest.fixture(scope="module")
def renders():
  """Two frames (t = 4 and 5) of world 1 of every family, and the same frames again."""
  out = {}
  for name in FAMILIES:
    scene = synthetic.make_scene(1, synthetic.FAMILIES[name])
    out[name] = (scene, [synthetic.render_frame(scene, t, H, W) for t in (4, 5)])
  return out


@pytest.mark.parametrize("name", FAMILIES)
def test_every_family_is_deterministic_and_plausible(name, renders):
  cfg = synthetic.FAMILIES[name]
  scene, (f0, f1) = renders[name]
  again = synthetic.render_frame(synthetic.make_scene(1, cfg), 4, H, W)
  for key in f0:
    np.testing.assert_array_equal(f0[key], again[key], err_msg=key)
  depth = f0["depth"]
  assert np.all(np.isfinite(depth)) and depth.min() > 0 and depth.max() <= synthetic.BACKDROP_DEPTH
  assert np.all(depth[f0["backdrop"]] == synthetic.BACKDROP_DEPTH)
  assert np.all(f0["dynamic"][f0["backdrop"]])
  stats = synthetic.frame_statistics(f0)
  assert stats["ground_below_horizon"] > 0.15, stats
  # Texture everywhere for photometric losses; weak but present in "plain".
  city = synthetic.frame_statistics(renders["city"][1][0])["texture"]
  if name == "plain":
    assert 1.0 < stats["texture"] < 0.6 * city, stats
  else:
    assert stats["image_std"] > 15 and stats["texture"] > 2.0, stats
  # The ground plane stays y = 0, the camera at its height, moving at its speed.
  inv_k = np.linalg.inv(f0["K"].astype(np.float64))
  v, u = np.mgrid[0:H, 0:W].astype(np.float64)
  cam = (np.stack([u, v, np.ones_like(u)], -1) @ inv_k.T) * depth[..., None].astype(np.float64)
  pose = f0["pose"].astype(np.float64)
  world = cam @ pose[:3, :3].T + pose[:3, 3]
  ground = f0["object_id"] == synthetic.GROUND_ID
  np.testing.assert_allclose(world[ground][:, 1], 0.0, atol=2e-4)
  assert abs(pose[1, 3] + cfg.camera_height) < 0.05
  step = f1["pose"][2, 3] - f0["pose"][2, 3]
  assert cfg.speed * (1 - cfg.speed_jitter) - 0.35 < step < cfg.speed * (1 + cfg.speed_jitter) + 0.35


@pytest.mark.parametrize("name", [n for n in FAMILIES if n != "city"])
def test_families_differ_from_the_city(name, renders):
  city = renders["city"][1][0]["image"].astype(np.float64)
  other = renders[name][1][0]["image"].astype(np.float64)
  assert np.abs(city - other).mean() > 15


def test_the_field_of_view_sets_the_intrinsics(renders):
  for name in ("highway", "van", "alley", "city"):
    focal = synthetic.FAMILIES[name].focal_norm
    frame = renders[name][1][0]
    np.testing.assert_allclose(frame["K"], [[focal * W, 0, W / 2], [0, focal * W, H / 2],
                                            [0, 0, 1]], rtol=1e-6)
    np.testing.assert_allclose(frame["K_norm"][:2, :3],
                               [[focal, 0, 0.5], [0, focal * W / H, 0.5]], rtol=1e-6)
  assert synthetic.FAMILIES["highway"].focal_norm > synthetic.FOCAL_NORM  # narrower
  assert synthetic.FAMILIES["van"].focal_norm < synthetic.FOCAL_NORM  # wider
  np.testing.assert_array_equal(synthetic.intrinsics(H, W, 0.75)[0], renders["highway"][1][0]["K"])


def test_moving_objects_of_the_families(renders):
  def moving(name):
    scene = renders[name][0]
    return scene.box_velocity[scene.box_moving]
  highway = moving("highway")
  assert np.any(highway[:, 2] < 0) and np.any(highway[:, 2] > 0)
  speed = renders["highway"][0].speed
  slow = highway[(highway[:, 2] > 0) & (highway[:, 2] < speed)]
  assert len(slow), "no slower cars to overtake"
  alley = moving("alley")
  assert not np.any(alley[:, 2] < -0.2), "oncoming cars in the alley"
  assert np.any(np.abs(alley[:, 2]) < 0.2), "no pedestrians in the alley"
  scene = renders["open_road"][0]
  assert np.any(scene.box_material == synthetic.FOLIAGE)
  assert not np.any(renders["city"][0].box_material >= synthetic.BARK)


def test_a_family_store_has_its_world_and_its_own_directory(tmp_path):
  from mono_vifi_jax.data import synthetic_tfds
  assert synthetic_tfds.world_config("tiny") is synthetic_tfds.SIZES["tiny"]
  cfg = synthetic_tfds.world_config("tiny", "highway")
  assert (cfg.name, cfg.family) == ("tiny_highway", "highway") and "highway" in cfg.description
  assert [c.name for c in synthetic_tfds.MonoVifiSynthetic.BUILDER_CONFIGS][:3] == [
      "tiny", "small", "kitti"]
  with pytest.raises(ValueError, match="unknown synthetic family 'nope'; the families are city"):
    synthetic_tfds.prepare(str(tmp_path), "tiny", family="nope")
  with pytest.raises(ValueError, match="unknown synthetic size 'huge'"):
    synthetic_tfds.world_config("huge", "city")
  with pytest.raises(ValueError, match="already names its world"):
    synthetic_tfds.prepare(str(tmp_path), "tiny_van", family="alley")
  assert not (tmp_path / synthetic_tfds.TFDS_SUBDIR).exists()
  builder = synthetic_tfds.prepare(str(tmp_path), "tiny", family="highway")
  assert builder.builder_config is cfg
  assert builder.data_dir != synthetic_tfds.MonoVifiSynthetic(
      data_dir=str(tmp_path / synthetic_tfds.TFDS_SUBDIR), config="tiny").data_dir
  assert "tiny_highway" in str(builder.data_dir)
  test = builder.as_data_source("test")
  example = test[1]
  np.testing.assert_allclose(example["K"][0, 0], 0.75 * cfg.width, rtol=1e-6)
  direct = synthetic.render_frame(
      synthetic.make_scene(example["sequence_id"], synthetic.FAMILIES["highway"]),
      example["frame_index"], cfg.height, cfg.width)
  for key in ("image", "depth", "K", "K_norm", "pose", "dynamic"):
    np.testing.assert_array_equal(example[key], direct[key], err_msg=key)
  # The same store by its config name.
  assert synthetic_tfds.prepare(str(tmp_path), "tiny_highway").data_dir == builder.data_dir


def test_build_dataset_builds_a_familys_store(tmp_path, capsys):
  script = experiment_scripts.load("build_dataset")
  args = ["synthetic", "--data_dir", str(tmp_path), "--synthetic_config", "tiny"]
  with pytest.raises(ValueError, match="unknown synthetic family 'nope'"):
    script.main(args + ["--synthetic_family", "nope"])
  assert script.main(args + ["--synthetic_family", "van"]) == 0
  store = capsys.readouterr().out.strip().splitlines()[-1]
  assert "mono_vifi_synthetic/tiny_van" in store


def test_the_config_field_reaches_the_datasets_and_the_teacher(tmp_path):
  from configs import common
  from configs import vfi as vfi_configs
  from mono_vifi_jax import checkpoint, run, trainer, vfi_training
  c = common.base_config()
  assert c.data.synthetic_family == "city" and vfi_configs.get_config().data.synthetic_family == \
      "city"
  c.data.name, c.data.synthetic_config, c.data.synthetic_family = "synthetic", "tiny", "alley"
  c.data.data_dir = str(tmp_path / "data")
  split = trainer.open_dataset(c, str(tmp_path), "train")
  k_norm = np.asarray(split.source[0]["K_norm"])
  assert k_norm[0, 0] == pytest.approx(synthetic.FAMILIES["alley"].focal_norm)
  v = vfi_configs.get_config("synthetic")
  v.data.synthetic_config, v.data.synthetic_family = "tiny", "alley"
  v.data.data_dir = str(tmp_path / "data")
  train, _ = vfi_training.open_splits(v, str(tmp_path / "vfi"))
  np.testing.assert_array_equal(train.source[3]["image"], split.source[3]["image"])
  v.data.exact_midframes = True
  reader = vfi_training.training_reader(v, train)
  assert "alley" in reader.split.name
  scene = synthetic.make_scene(0, synthetic.FAMILIES["alley"])
  mid = synthetic.render_frame(scene, 0.5, H, W)["image"]  # the tiny store's size
  np.testing.assert_array_equal(reader.triplet(0)[1], cv2.resize(
      mid, (v.data.width, v.data.height), interpolation=cv2.INTER_LINEAR))
  # The depth run's teacher pre-trains on the same world.
  c.teacher.pretrain = True
  _, teacher = run.teacher_config(c, str(tmp_path), vfi_configs.get_config("synthetic"))
  assert teacher.data.synthetic_family == "alley"
  # A resume may not change the world.
  checkpoint.save_config(str(tmp_path / "run"), c.to_dict())
  c.data.synthetic_family = "city"
  with pytest.raises(ValueError, match="data.synthetic_family: 'alley' -> 'city'"):
    checkpoint.config_changes(str(tmp_path / "run"), c.to_dict())


def test_exact_midframes_render_the_family():
  from mono_vifi_jax.data import triplets
  reader = triplets.SyntheticMidframes([3], 2, 1, H, W, family="van")
  scene = synthetic.make_scene(3, synthetic.FAMILIES["van"])
  np.testing.assert_array_equal(reader.triplet(1)[1],
                                synthetic.render_frame(scene, 1.5, H, W)["image"])
  with pytest.raises(ValueError, match="unknown synthetic family"):
    triplets.SyntheticMidframes([3], 2, 1, H, W, family="nope")


def test_the_synthetic_evaluator_uses_the_familys_world_and_intrinsics():
  from mono_vifi_jax.evaluation import evaluators, sources
  ev = evaluators.SyntheticEvaluator(num_sequences=1, num_frames=2, height=H, width=W,
                                     family="highway")
  np.testing.assert_allclose(ev.intrinsics(H, W)[0, 0], 0.75 * W, rtol=1e-6)
  assert "highway test sequences" in ev.describe(H, W)
  sample = next(iter(sources.synthetic_rendered(1, 2, H, W, family="highway")))
  from mono_vifi_jax.data.synthetic_tfds import TEST_SEED_OFFSET
  direct = synthetic.render_sequence(TEST_SEED_OFFSET, 2, H, W, synthetic.FAMILIES["highway"])
  np.testing.assert_array_equal(sample["depth"], direct["depth"][0])
  np.testing.assert_allclose(sample["K"], direct["K"][0])
  with pytest.raises(ValueError, match="unknown synthetic family"):
    evaluators.SyntheticEvaluator(num_sequences=1, num_frames=2, family="nope")


def test_the_worlds_script_writes_a_montage_and_statistics(tmp_path):
  script = experiment_scripts.load("worlds")
  out = tmp_path / "worlds"
  result = script.main(["--output", str(out), "--height", "24", "--width", "80", "--seeds", "1",
                        "--frames", "2", "--families", "city,alley"])
  assert set(result["families"]) == {"city", "alley"}
  png = out / "worlds.png"
  from PIL import Image
  img = np.asarray(Image.open(png))
  assert img.shape[0] > 2 * 24 and img.shape[1] >= 2 * 80
  stats = json.loads((out / "worlds.json").read_text())
  assert stats["families"]["alley"]["split"] == "tuning"
  assert stats["families"]["alley"]["texture"] > 0
  assert stats["height"] == 24 and stats["width"] == 80


def test_worker_processes_render_the_serial_frames_in_order():
  world = synthetic.FAMILIES["van"]
  serial = list(synthetic.render_sequences([3, 1, 2], 2, 24, 80, world, workers=1))
  parallel = list(synthetic.render_sequences([3, 1, 2], 2, 24, 80, world, workers=2))
  assert len(parallel) == 3
  for a, b in zip(serial, parallel):
    assert a.keys() == b.keys()
    for k in a:
      np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  np.testing.assert_array_equal(serial[0]["image"][1],
                                synthetic.render_frame(synthetic.make_scene(3, world), 1, 24,
                                                       80)["image"])


@pytest.mark.skipif(not os.path.exists(f"/proc/{os.getpid()}/task/{os.getpid()}/children"),
                    reason="needs Linux's /proc children lists")
def test_render_workers_end_when_their_parent_is_killed(tmp_path):
  script = tmp_path / "build.py"
  script.write_text(textwrap.dedent("""
      from mono_vifi_jax.data import synthetic
      if __name__ == "__main__":  # spawned workers import this file too
        gen = synthetic.render_sequences(range(8), 400, 96, 320, synthetic.SceneConfig(),
                                         workers=2)
        next(gen)  # does not return in time: 400 frames per sequence
  """))
  child = subprocess.Popen([sys.executable, str(script)], cwd=ROOT)
  try:
    workers, deadline = [], time.time() + 60
    while time.time() < deadline and len(workers) < 2:
      time.sleep(0.5)
      with open(f"/proc/{child.pid}/task/{child.pid}/children") as f:
        pids = f.read().split()
      workers = [int(p) for p in pids if _is_render_worker(int(p))]
    assert len(workers) == 2, pids
  finally:
    child.kill()
    child.wait()
  deadline = time.time() + 20
  while time.time() < deadline and any(_alive(p) for p in workers):
    time.sleep(0.5)
  assert not any(_alive(p) for p in workers), workers


def _is_render_worker(pid):
  try:
    with open(f"/proc/{pid}/cmdline", "rb") as f:
      return b"spawn_main" in f.read()
  except OSError:
    return False


def _alive(pid):
  try:
    with open(f"/proc/{pid}/stat") as f:
      return f.read().split()[2] != "Z"
  except OSError:
    return False
