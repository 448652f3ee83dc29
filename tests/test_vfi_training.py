"""IFRNet pre-training: optimiser and clip vs PyTorch, augmentation, the loop, exact resume."""

import dataclasses
import importlib.util
import json
import os
import pathlib

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from torch_ref import torch

import experiment_scripts

from mono_vifi_jax import cli, metric_writer, pretrained_io, training, vfi_training as vt
from mono_vifi_jax.data import frame_store, synthetic, synthetic_tfds, triplets
from mono_vifi_jax.models import ifrnet

CONFIG_FILE = pathlib.Path(__file__).resolve().parents[1] / "configs" / "vfi.py"


@pytest.fixture(autouse=True, scope="module")
def fast_compiles():
  """IFRNet's train step compiles in half the time without XLA's optimisation passes."""
  before = jax.config.read("jax_disable_most_optimizations")
  jax.config.update("jax_disable_most_optimizations", True)
  yield
  jax.config.update("jax_disable_most_optimizations", before)


def load_config(arg):
  spec = importlib.util.spec_from_file_location("vfi_config", CONFIG_FILE)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config(arg)


# ----------------------------------------------------------------------------- optimiser


def test_cosine_schedule_matches_torch():
  total = 10
  p = torch.nn.Parameter(torch.zeros(1))
  opt = torch.optim.AdamW([p], lr=1e-4)
  sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total, eta_min=1e-5)
  schedule = vt.cosine_schedule(1e-4, 1e-5, total)
  for k in range(total + 1):
    want = opt.param_groups[0]["lr"]  # the rate of update k
    assert float(schedule(k)) == pytest.approx(want, rel=1e-6, abs=1e-12)
    opt.step()
    sched.step()
  assert float(schedule(0)) == pytest.approx(1e-4)
  assert float(schedule(total)) == pytest.approx(1e-5)


def test_clip_matches_torch(rng):
  for scale in (10.0, 0.01):  # clipped, and left alone (coef clamped at 1)
    grads = {"a": rng.normal(size=(3, 4)).astype(np.float32) * scale,
             "b": {"c": rng.normal(size=(5,)).astype(np.float32) * scale}}
    t = [torch.nn.Parameter(torch.zeros(3, 4)), torch.nn.Parameter(torch.zeros(5))]
    t[0].grad = torch.from_numpy(grads["a"].copy())
    t[1].grad = torch.from_numpy(grads["b"]["c"].copy())
    want_norm = float(torch.nn.utils.clip_grad_norm_(t, max_norm=5.0))
    clipped, norm = training.clip_grad_norm(jax.tree_util.tree_map(jnp.asarray, grads), 5.0)
    assert float(norm) == pytest.approx(want_norm, rel=1e-6)
    np.testing.assert_allclose(clipped["a"], t[0].grad.numpy(), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(clipped["b"]["c"], t[1].grad.numpy(), rtol=1e-6, atol=1e-9)


def test_adamw_clip_cosine_updates_match_torch(rng):
  """Six updates of AdamW + clip_grad_norm_(5) + per-iteration cosine, as train_vfi.py."""
  total = 6
  init = {
      "w": rng.normal(size=(4, 3)).astype(np.float32),
      "b": rng.normal(size=(3,)).astype(np.float32)
  }
  t_params = [torch.nn.Parameter(torch.from_numpy(init["w"].copy())),
              torch.nn.Parameter(torch.from_numpy(init["b"].copy()))]
  opt = torch.optim.AdamW(t_params, lr=1e-2, betas=(0.9, 0.999), eps=1e-8, weight_decay=1e-2)
  sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total, eta_min=1e-3)
  schedule = vt.cosine_schedule(1e-2, 1e-3, total)
  tx = training.adamw(schedule)
  params = jax.tree_util.tree_map(jnp.asarray, init)
  opt_state = tx.init(params)
  for k in range(total):
    scale = 20.0 if k % 2 else 0.5  # alternate clipped and unclipped steps
    g = {"w": rng.normal(size=(4, 3)).astype(np.float32) * scale,
         "b": rng.normal(size=(3,)).astype(np.float32) * scale}
    t_params[0].grad = torch.from_numpy(g["w"].copy())
    t_params[1].grad = torch.from_numpy(g["b"].copy())
    torch.nn.utils.clip_grad_norm_(t_params, max_norm=5.0)
    opt.step()
    sched.step()
    clipped, _ = training.clip_grad_norm(jax.tree_util.tree_map(jnp.asarray, g), 5.0)
    updates, opt_state = tx.update(clipped, opt_state, params)
    params = jax.tree_util.tree_map(lambda p, u: p + u, params, updates)
  np.testing.assert_allclose(params["w"], t_params[0].detach().numpy(), rtol=0, atol=1e-6)
  np.testing.assert_allclose(params["b"], t_params[1].detach().numpy(), rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------- data


def fake_split(rng, n_frames=8, h=30, w=50):
  """An in-memory FrameSplit: random frames, consecutive triplets."""
  frames = [{
      "image": rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
  } for _ in range(n_frames)]
  triplets = np.array([(i - 1, i, i + 1) for i in range(1, n_frames - 1)], np.int64)
  return frame_store.FrameSplit(source=frames, triplets=triplets, name="fake")


def test_reader_resizes_with_cv2_inter_linear(rng):
  split = fake_split(rng)
  reader = triplets.TripletReader(split, 16, 32)
  trip = reader.triplet(2)
  assert trip.shape == (3, 16, 32, 3) and trip.dtype == np.uint8
  for k, i in enumerate(split.triplets[2]):
    want = cv2.resize(split.source[i]["image"], (32, 16), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(trip[k], want)


def test_apply_augmentation_by_hand(rng):
  frames = rng.integers(0, 256, size=(3, 10, 12, 3), dtype=np.uint8)
  crop = (4, 6)
  plain = triplets.Augmentation(y0=3, x0=5, swap_rgb=False, vflip=False, hflip=False,
                                reverse_time=False)
  base = frames[:, 3:7, 5:11]
  np.testing.assert_array_equal(triplets.apply_augmentation(frames, plain, crop), base)
  cases = {"swap_rgb": base[..., ::-1], "vflip": base[:, ::-1], "hflip": base[:, :, ::-1],
           "reverse_time": base[[2, 1, 0]]}
  for field, want in cases.items():
    aug = triplets.Augmentation(**dict(vars(plain), **{field: True}))
    np.testing.assert_array_equal(triplets.apply_augmentation(frames, aug, crop), want)
  every = triplets.Augmentation(3, 5, True, True, True, True)
  np.testing.assert_array_equal(triplets.apply_augmentation(frames, every, crop),
                                base[::-1, ::-1, ::-1, ::-1])


def test_augmentation_draws():
  rng = np.random.default_rng(0)
  draws = [triplets.sample_augmentation(rng, 16, 32, (8, 20)) for _ in range(4000)]
  for field, p in (("swap_rgb", 0.5), ("vflip", 0.3), ("hflip", 0.5), ("reverse_time", 0.5)):
    assert abs(np.mean([getattr(d, field) for d in draws]) - p) < 0.03
  assert {d.y0 for d in draws} == set(range(9)) and {d.x0 for d in draws} == set(range(13))
  with pytest.raises(ValueError, match="does not fit"):
    triplets.sample_augmentation(rng, 16, 32, (20, 8))


def test_time_reversal_off_keeps_every_other_draw_and_the_video_order(rng):
  """Not official (data.time_reversal=False): the same crops and coins, no triplet reversed."""
  on = [triplets.sample_augmentation(np.random.default_rng(s), 16, 32, (8, 20)) for s in range(200)]
  off = [triplets.sample_augmentation(np.random.default_rng(s), 16, 32, (8, 20), False)
         for s in range(200)]
  assert any(a.reverse_time for a in on) and not any(a.reverse_time for a in off)
  for a, b in zip(on, off):
    assert dataclasses.replace(a, reverse_time=False) == b
  reader = triplets.TripletReader(fake_split(rng, n_frames=10), 16, 32)
  make = lambda **kw: triplets.VFIInput(reader, crop=(8, 16), global_batch_size=4, seed=7, **kw)
  official, forward = make(), make(time_reversal=False)
  kept = swapped = 0  # each forward pair is the official one as it is, or with its ends swapped
  for step in range(4):
    a, b = official.batch(step), forward.batch(step)
    np.testing.assert_array_equal(a["index"], b["index"])
    np.testing.assert_array_equal(a["imgt"], b["imgt"])
    for k in range(len(a["index"])):
      same = np.array_equal(b["img0"][k], a["img0"][k]) and np.array_equal(b["img1"][k], a["img1"][k])
      swap = np.array_equal(b["img0"][k], a["img1"][k]) and np.array_equal(b["img1"][k], a["img0"][k])
      assert same or swap, (step, k)
      kept, swapped = kept + same, swapped + (swap and not same)
  assert kept and swapped  # the official batches reversed some triplets, not all


def test_batches_are_deterministic_and_shard_consistently(rng):
  split = fake_split(rng, n_frames=10)
  reader = triplets.TripletReader(split, 16, 32)
  make = lambda **kw: triplets.VFIInput(reader, crop=(8, 16), global_batch_size=4, seed=7, **kw)
  data = make()
  assert data.steps_per_epoch == 2
  a, b = data.batch(3), make().batch(3)
  for k in ("img0", "imgt", "img1", "index"):
    np.testing.assert_array_equal(a[k], b[k])
  assert a["img0"].shape == (4, 8, 16, 3) and a["img0"].dtype == np.float32
  assert 0.0 <= a["img0"].min() and a["img0"].max() <= 1.0
  assert not np.array_equal(a["img0"], data.batch(2)["img0"])
  # Steps 0 and 1 (epoch 0) use disjoint triplets.
  assert not set(data.batch(0)["index"]) & set(data.batch(1)["index"])
  # Two processes' halves laid end to end are the one-process batch.
  halves = [make(process_index=p, process_count=2).batch(3) for p in (0, 1)]
  for k in ("img0", "imgt", "img1", "index"):
    np.testing.assert_array_equal(np.concatenate([h[k] for h in halves]), a[k])
  # The prefetching iterator yields the same batches.
  it = list(data.iterate(1, 4))
  for s, batch in zip(range(1, 4), it):
    np.testing.assert_array_equal(batch["imgt"], data.batch(s)["imgt"])


# ----------------------------------------------------------------------------- initialisation


def test_init_params_first_asked_for_under_a_trace_serves_later_calls(monkeypatch):
  """The cached init function built inside ``jax.eval_shape`` holds no tracer of that trace."""
  monkeypatch.setattr(training, "_CACHE", {})  # the build happens here, under the trace
  shapes = jax.eval_shape(lambda: vt.init_params("small", 0))
  params = vt.init_params("small", 0)  # a later concrete call of the same cached function
  jax.tree_util.tree_map(lambda a, b: np.testing.assert_equal((a.shape, a.dtype), (b.shape, b.dtype)),
                         shapes, params)
  assert np.isfinite(np.asarray(jax.tree_util.tree_leaves(params)[0])).all()


def test_init_from_pth_and_pretrained_dir(tmp_path):
  params = vt.init_params("small", 3)
  state_dict = {k: torch.from_numpy(np.ascontiguousarray(v))
                for k, v in ifrnet.ifrnet_to_torch({"params": params}).items()}
  torch.save({"VFI": state_dict, "height": 192, "width": 640, "vfi_scale": "small"},
             tmp_path / "vfi.pth")
  got = vt.load_init_params(str(tmp_path / "vfi.pth"), "small")
  jax.tree_util.tree_map(np.testing.assert_array_equal, got, jax.device_get(params))
  with pytest.raises(ValueError, match="IFRNet-small"):
    vt.load_init_params(str(tmp_path / "vfi.pth"), "large")
  pretrained_io.save_pretrained(str(tmp_path / "dir"), {"vfi": {"params": params}},
                                metadata={"vfi_size": "small"})
  got = vt.load_init_params(str(tmp_path / "dir"), "small")
  jax.tree_util.tree_map(np.testing.assert_array_equal, got, jax.device_get(params))


# ----------------------------------------------------------------------------- the loop


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
  root = tmp_path_factory.mktemp("vfi_data")
  synthetic_tfds.prepare(str(root), "tiny")  # 48×160, 4 train and 2 test triplets
  return str(root)


def tiny_config(root):
  c = load_config("synthetic")
  c.data.data_dir = root
  c.data.synthetic_config = "tiny"
  c.data.height, c.data.width = 48, 160
  c.data.crop_height, c.data.crop_width = 32, 64  # IFRNet internal 32×32
  c.data.batch_size = 2
  c.optim.total_steps = 4
  c.optim.lr, c.optim.eta_min = 1e-3, 1e-4
  c.log_every = 1
  c.checkpoint_every = 2
  c.data.eval_batch_size = 2
  c.data.num_workers = 1
  return c


def test_train_steps_reduce_the_loss(tiny_root):
  c = tiny_config(tiny_root)
  split = frame_store.open_split(synthetic_tfds.prepare(tiny_root, "tiny").data_dir, "train")
  data = triplets.VFIInput(
      triplets.TripletReader(split, c.data.height, c.data.width),
      crop=(c.data.crop_height, c.data.crop_width),
      global_batch_size=c.data.batch_size,
      seed=c.seed)
  mesh = training.make_data_mesh()
  step_fn, tx, _ = vt.jit_train_step(c, c.optim.total_steps, mesh)
  replicated, sharded = training.replicated(mesh), training.batch_sharded(mesh)
  state = jax.device_put(vt.create_train_state(vt.init_params(c.model.size, 0), tx, 0), replicated)
  batch = {k: jax.device_put(v, sharded) for k, v in data.batch(0).items() if k != "index"}
  losses = []
  for _ in range(6):
    state, metrics = step_fn(state, batch)
    losses.append(float(metrics["loss"]))
  assert np.all(np.isfinite(losses))
  assert losses[-1] < 0.95 * losses[0], losses
  assert step_fn._cache_size() == 1  # placed like the outputs: no retrace
  assert int(state.step) == 6 and int(state.opt_state[0].count) == 6
  assert float(metrics["learning_rate"]) == pytest.approx(
      float(vt.cosine_schedule(1e-3, 1e-4, 4)(5)))


def test_train_vfi_resumes_exactly_and_writes_weights(tiny_root, tmp_path):
  c = tiny_config(tiny_root)
  full = vt.train_vfi(c, str(tmp_path / "full"))
  assert int(full["state"].step) == 4

  part = vt.train_vfi(c, str(tmp_path / "split"), stop_at=2)
  assert int(part["state"].step) == 2 and part["weights_dir"] is None
  assert not os.path.exists(tmp_path / "split" / vt.WEIGHTS_DIR)
  rest = vt.train_vfi(c, str(tmp_path / "split"))  # resumes from checkpoint 2
  assert int(rest["state"].step) == 4
  jax.tree_util.tree_map(np.testing.assert_array_equal, jax.device_get(rest["state"].params),
                         jax.device_get(full["state"].params))
  jax.tree_util.tree_map(np.testing.assert_array_equal, jax.device_get(rest["state"].opt_state),
                         jax.device_get(full["state"].opt_state))

  # The teacher the depth trainer loads, and the evaluation report.
  networks, meta = pretrained_io.load_pretrained(full["weights_dir"])
  jax.tree_util.tree_map(np.testing.assert_array_equal, networks["vfi"]["params"],
                         jax.device_get(full["state"].params))
  assert (meta["vfi_size"], meta["height"], meta["width"]) == ("small", 48, 160)
  with open(tmp_path / "full" / vt.EVAL_FILE) as f:
    ev = json.load(f)
  assert ev["num_samples"] == 2 and np.isfinite(ev["psnr"]) and np.isfinite(
      ev["psnr_average_baseline"])
  assert ev == full["eval"] and rest["eval"]["psnr"] == ev["psnr"]
  rows = metric_writer.read_jsonl(tmp_path / "split" / "metrics.jsonl")
  assert [r["step"] for r in rows if "train/loss" in r] == [1, 2, 3, 4]

  # Run again, the finished pre-training is left as it is: nothing re-evaluated or rewritten.
  files = sorted(os.path.join(d, f) for d, _, fs in os.walk(tmp_path / "full") for f in fs)
  stamps = {f: os.stat(f).st_mtime_ns for f in files}
  again = vt.train_vfi(c, str(tmp_path / "full"))
  assert again["state"] is None and again["eval"] == ev and again["weights_dir"] == full[
      "weights_dir"]
  assert {f: os.stat(f).st_mtime_ns for f in files} == stamps
  longer = tiny_config(tiny_root)
  longer.optim.total_steps = 6  # a longer run is not finished
  assert vt.finished_run(str(tmp_path / "full"), longer) is None


def test_synthetic_midframes_are_exact_renders_and_the_teacher_tool_scores_them(capsys):
  seed = synthetic_tfds.TEST_SEED_OFFSET
  reader = triplets.SyntheticMidframes([seed], 3, 1, 48, 160)
  assert len(reader) == 3
  scene = synthetic.make_scene(seed)
  for k, t in enumerate((2.0, 2.5, 3.0)):  # sample 2: frames 2, 2.5 and 3
    np.testing.assert_array_equal(reader.triplet(2)[k],
                                  synthetic.render_frame(scene, t, 48, 160)["image"])
  tool = experiment_scripts.load("evaluate_teacher")
  res = tool.main(["--random_init", "--vfi_size", "small", "--height", "48", "--width", "160",
                   "--worlds", "1", "--frames", "2", "--batch_size", "2"])
  assert [r["gap"] for r in res["rows"]] == [1.0, 2.0]
  for r in res["rows"]:
    assert r["num_samples"] == 2 and np.isfinite(r["psnr"])
    assert r["gain"] == pytest.approx(r["psnr"] - r["psnr_average_baseline"])
  # Half the motion: the neighbours' average is closer to the middle frame at the 1-frame gap.
  assert res["rows"][0]["psnr_average_baseline"] > res["rows"][1]["psnr_average_baseline"]
  # The neighbours warped by the exact flows are far closer to it than their average.
  for r in res["rows"]:
    assert r["psnr_exact_flow_blend"] > r["psnr_average_baseline"] + 3.0, r
    assert r["flow_epe"] > 0 and r["zero_flow_epe"] > 0, r
  # Twice the gap, about twice the motion.
  assert res["rows"][1]["zero_flow_epe"] > 1.5 * res["rows"][0]["zero_flow_epe"]
  assert "IFRNet-small at 160x48" in capsys.readouterr().out
  # Rendered at a store's size and resized, as the teacher's training frames are.
  resized = tool.main(["--random_init", "--vfi_size", "small", "--height", "48", "--width", "160",
                       "--worlds", "1", "--frames", "2", "--batch_size", "2", "--gaps", "1",
                       "--render_size", "96x320"])
  assert resized["render_size"] == (96, 320) and resized["rows"][0]["num_samples"] == 2
  assert resized["rows"][0]["psnr_average_baseline"] != res["rows"][0]["psnr_average_baseline"]
  assert "rendered at 320x96 and resized" in capsys.readouterr().out
  with pytest.raises(cli.UsageError, match="--render_size 96: expected HxW"):
    tool.main(["--random_init", "--render_size", "96"])
  # The frame's timing: against the exact frames at t + tau (tau = 0.5: the middle frame).
  np.testing.assert_array_equal(reader.frame_at(2, 0.5), reader.triplet(2)[1])
  np.testing.assert_array_equal(reader.frame_at(2, 0.25),
                                synthetic.render_frame(scene, 2.25, 48, 160)["image"])
  timed = tool.main(["--random_init", "--vfi_size", "small", "--height", "48", "--width", "160",
                     "--worlds", "1", "--frames", "2", "--batch_size", "2", "--gaps", "1",
                     "--taus", "0,0.5,1"])
  row = timed["rows"][0]
  assert row["psnr_average_at_tau"][1] == pytest.approx(row["psnr_average_baseline"], abs=1e-4)
  assert row["psnr_at_tau"][1] == pytest.approx(row["psnr"], abs=1e-4)
  # The average is closer to either neighbour than to the middle frame.
  edges = row["psnr_average_at_tau"]
  assert min(edges[0], edges[2]) > edges[1]
  assert "dB against the exact frame at t + tau * gap" in capsys.readouterr().out
  with pytest.raises(cli.UsageError, match="each tau must lie in"):
    tool.main(["--random_init", "--taus", "1.5"])
  with pytest.raises(SystemExit) as exit_info:
    cli.run(tool.main, ["--random_init", "--vfi_weights", "x"])
  assert exit_info.value.code == 1
  err = capsys.readouterr().err
  assert err == "error: pass exactly one of --vfi_weights DIR and --random_init\n"


def test_exact_midframes_train_the_teacher_at_the_one_frame_gap(tmp_path):
  """config.data.exact_midframes: the train worlds' exact (t, t+1/2, t+1), rendered at the
  store's size and resized as the store's frames are; refused for a video store."""
  c = load_config("synthetic")
  c.data.synthetic_config = "tiny"
  c.data.exact_midframes = True
  reader = vt.training_reader(c, None)
  world = {w.name: w for w in synthetic_tfds.MonoVifiSynthetic.BUILDER_CONFIGS}["tiny"]
  assert len(reader) == world.num_train_sequences * (world.frames_per_sequence - 1)
  trip = reader.triplet(4)  # world 1, t = 1
  scene = synthetic.make_scene(world.seeds("train")[1])
  for k, t in enumerate((1.0, 1.5, 2.0)):
    img = synthetic.render_frame(scene, t, world.height, world.width)["image"]
    want = cv2.resize(img, (c.data.width, c.data.height), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(trip[k], want)
  # Training keeps what it rendered: the same frames again, shared between neighbouring samples.
  np.testing.assert_array_equal(reader.triplet(4), trip)
  np.testing.assert_array_equal(reader.triplet(5)[0], trip[2])  # t = 2 starts sample 5
  assert len(reader._cache) == 5  # frames 1, 1.5, 2, 2.5, 3 of world 1
  # The teacher is scored on the held-out worlds at the same gap.
  ev = vt.eval_reader(c, None)
  assert len(ev) == world.num_test_sequences * (world.frames_per_sequence - 1)
  scene = synthetic.make_scene(world.seeds("test")[0])
  img = synthetic.render_frame(scene, 0.5, world.height, world.width)["image"]
  np.testing.assert_array_equal(
      ev.triplet(0)[1], cv2.resize(img, (c.data.width, c.data.height),
                                   interpolation=cv2.INTER_LINEAR))
  assert "1-frame gap" in ev.split.name
  c.data.name = "folder"
  with pytest.raises(ValueError, match="exact_midframes needs the built-in synthetic world"):
    vt.training_reader(c, None)


def _backward_warp(img, flow):
  """``img`` [H, W, C] sampled at ``(j + flow_x, i + flow_y)`` (bilinear, border clamp)."""
  h, w = img.shape[:2]
  v, u = np.mgrid[0:h, 0:w].astype(np.float32)
  return cv2.remap(img, u + flow[..., 0], v + flow[..., 1], cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REPLICATE)


def test_exact_flows_follow_their_frames_through_every_augmentation():
  """Not official (config.loss.flow_weight): the middle frame's exact flows to its neighbours,
  resized and scaled with the frames, and flipped, cropped and time-reversed with them."""
  seed = synthetic_tfds.TEST_SEED_OFFSET
  reader = triplets.SyntheticMidframes([seed], 3, 1, 48, 160, render_size=(96, 320), flows=True)
  flows = reader.flows(2)  # frames 2, 2.5, 3
  assert flows.shape == (2, 48, 160, 2) and flows.dtype == np.float32
  scene = synthetic.make_scene(seed)
  want = cv2.resize(synthetic.render_flow(scene, 2.5, 3.0, 96, 320), (160, 48),
                    interpolation=cv2.INTER_LINEAR) * np.array([0.5, 0.5], np.float32)
  np.testing.assert_allclose(flows[1], want, rtol=1e-6, atol=1e-6)
  frames = triplets.to_float(reader.triplet(2))
  crop = (40, 144)
  for bits in range(8):
    aug = triplets.Augmentation(y0=3, x0=7, swap_rgb=bool(bits % 2), vflip=bool(bits & 1),
                                hflip=bool(bits & 2), reverse_time=bool(bits & 4))
    f = triplets.apply_augmentation(frames, aug, crop)
    fl = triplets.apply_flow_augmentation(flows, aug, crop)
    for k, other in ((0, 0), (1, 2)):  # flow0: middle -> first frame, flow1: -> last
      warp = np.abs(_backward_warp(f[other], fl[k]) - f[1]).mean()
      ident = np.abs(f[other] - f[1]).mean()
      assert warp < 0.6 * ident, (aug, k, warp, ident)
  data = triplets.VFIInput(reader, crop=crop, global_batch_size=2, seed=0)
  assert data.keys == triplets.KEYS + triplets.FLOW_KEYS
  batch = data.batch(0)
  assert batch["flow0"].shape == batch["flow1"].shape == (2, 40, 144, 2)
  with pytest.raises(ValueError, match="made without flows"):
    triplets.SyntheticMidframes([seed], 3, 1, 48, 160).flows(0)
  c = load_config("synthetic")
  c.data.synthetic_config = "tiny"
  c.loss.flow_weight = 0.01
  with pytest.raises(ValueError, match="flow_weight=0.01 needs exact flows"):
    vt.training_reader(c, None)
  c.data.exact_midframes = True
  assert vt.training_reader(c, None).has_flows
  assert not vt.eval_reader(c, None).has_flows  # the teacher is scored on frames only


@pytest.mark.parametrize("variant, size, hw, crop, dataset", [
    ("L_KITTI", "large", (192, 640), (160, 576), "kitti"),
    ("S_KITTI", "small", (192, 640), (160, 576), "kitti"),
    ("L_CS", "large", (192, 512), (176, 480), "cityscapes"),
    ("S_CS", "small", (192, 512), (176, 480), "cityscapes"),
])
def test_official_configs_and_their_step_shapes(variant, size, hw, crop, dataset):
  c = load_config(variant)
  assert (c.model.size, (c.data.height, c.data.width), (c.data.crop_height, c.data.crop_width),
          c.data.name) == (size, hw, crop, dataset)
  assert (c.data.batch_size, c.optim.num_epochs, c.optim.lr, c.optim.eta_min, c.optim.weight_decay,
          c.optim.clip_norm) == (16, 150, 1e-4, 1e-5, 1e-2, 5.0)
  if variant in ("L_KITTI", "S_CS"):  # trace (no compile) one step at the official shapes
    mesh = training.make_data_mesh()
    step_fn, tx, _ = vt.jit_train_step(c, 1000, mesh)
    state = jax.eval_shape(lambda: vt.create_train_state(vt.init_params(size, 0), tx, 0))
    batch = {k: jax.ShapeDtypeStruct((c.data.batch_size,) + crop + (3,), jnp.float32)
             for k in ("img0", "imgt", "img1")}
    new_state, metrics = jax.eval_shape(step_fn, state, batch)
    assert metrics["loss"].shape == () and new_state.step.dtype == jnp.int32
  with pytest.raises(ValueError, match="unknown VFI config"):
    load_config("M_KITTI")
