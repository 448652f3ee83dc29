"""The train step against PyTorch's optimiser, scheduler and a 2-device run.

* A toy objective given in place of ``mono_vifi.compute_losses`` drives the real
  ``train_step`` update code (clip, encoder double update, schedule) for several
  steps; ``torch.optim.AdamW`` + ``clip_grad_norm_`` + ``MultiStepLR`` fed the
  same gradients, with the encoder parameters listed twice exactly as the
  official ``parameters_to_train`` lists them (docs/conventions.md §2), must agree.
  PyTorch runs its single-tensor AdamW (``foreach=False``): the CPU default, and
  what torch 1.11 (the version the official README installs) always ran.
* ``step_decay_schedule`` against ``MultiStepLR`` stepped once per epoch.
* Two steps of the jitted step on the real tiny model against the same torch
  optimiser fed ``jax.grad(compute_losses)`` at the same points (with Adam's
  epsilon raised to 1, see ``step_fixtures.REAL_EPS``).
* The same two steps data-parallel on 2 emulated CPU devices (a subprocess, since
  the device count is fixed when JAX starts) against the 1-device run.
"""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from torch_ref import torch

import step_fixtures as sf
from mono_vifi_jax import mono_vifi, train_step

TESTS_DIR = os.path.dirname(os.path.abspath(__file__))
REPO_DIR = os.path.dirname(TESTS_DIR)
# The official parameters_to_train order (train.py registers encoder, depth,
# encoder_mf (= encoder), depth_mf, fusion_module, then pose_encoder, pose).
TORCH_ORDER = ("encoder", "depth", "encoder", "depth_mf", "fusion_module", "pose_encoder", "pose")


# ---------------------------------------------------------------------------
# PyTorch reference optimiser.
# ---------------------------------------------------------------------------

class TorchOptimizer:
  """The official optimiser on torch copies of a ``{network: params}`` tree."""

  def __init__(self, params, *, lr, double_encoder, clip_norm, milestones=(), gamma=0.1,
               weight_decay=1e-2, eps=1e-8):
    self.treedef = jax.tree_util.tree_structure(params)
    self.tensors = {name: [torch.nn.Parameter(torch.tensor(np.asarray(x)))
                           for x in jax.tree_util.tree_leaves(params[name])]
                    for name in params}
    order = TORCH_ORDER if double_encoder else TORCH_ORDER[:2] + TORCH_ORDER[3:]
    self.param_list = [t for name in order for t in self.tensors[name]]
    self.clip_norm = clip_norm
    self.opt = torch.optim.AdamW(self.param_list, lr=lr, betas=(0.9, 0.999), eps=eps,
                                 weight_decay=weight_decay, foreach=False)
    self.sched = torch.optim.lr_scheduler.MultiStepLR(self.opt, list(milestones), gamma)

  def params(self):
    """The current torch values as a JAX tree (float32)."""
    # jax flattens dicts in sorted-key order.
    leaves = [t.detach().numpy().copy() for name in sorted(self.tensors)
              for t in self.tensors[name]]
    return jax.tree_util.tree_unflatten(self.treedef, [jnp.asarray(x) for x in leaves])

  @property
  def lr(self):
    return self.opt.param_groups[0]["lr"]

  def step(self, grads):
    """zero_grad, set the grads, clip_grad_norm_, step. Returns the clip's total norm."""
    self.opt.zero_grad()
    for name in self.tensors:
      for t, g in zip(self.tensors[name], jax.tree_util.tree_leaves(grads[name])):
        t.grad = torch.tensor(np.asarray(g))
    total = torch.nn.utils.clip_grad_norm_(self.param_list, max_norm=self.clip_norm)
    self.opt.step()
    return float(total)

  def end_epoch(self):
    self.sched.step()


# ---------------------------------------------------------------------------
# (a) The update code, on a toy objective.
# ---------------------------------------------------------------------------

TOY_SHAPES = {"encoder": {"conv": (3, 4), "bn": (4,)}, "depth": {"w": (5,)},
              "depth_mf": {"w": (2, 3)}, "fusion_module": {"w": (3,)},
              "pose_encoder": {"conv": (2, 2), "bn": (2,)}, "pose": {"w": (4,)}}
TOY_LR = 0.05
TOY_STEPS_PER_EPOCH = 2
TOY_MILESTONES = (2,)  # the LR drops after the second epoch, i.e. for steps 4 and 5
TOY_CLIP = 5.0
# Loss scales per step: the gradient norm is ~10–16 at scale 1 and ~3 at 0.25,
# so some steps are clipped and some are not.
TOY_SCALES = (1.0, 0.25, 1.0, 0.25, 0.25, 1.0)


def _toy_variables():
  rng = np.random.default_rng(7)
  out = {}
  for name, shapes in TOY_SHAPES.items():
    out[name] = {"params": {k: jnp.asarray(rng.uniform(-1, 1, s), jnp.float32)
                            for k, s in shapes.items()}}
  for name in mono_vifi.WITH_BATCH_STATS:
    out[name]["batch_stats"] = {"mean": jnp.zeros((2,), jnp.float32)}
  out["vfi"] = {"params": {"w": jnp.ones((1,), jnp.float32)}}
  return out


def _toy_loss(params, rng):
  """A smooth, non-quadratic objective whose gradient changes from step to step
  (targets drawn from ``rng``)."""
  loss = 0.0
  for i, p in enumerate(jax.tree_util.tree_leaves(params)):
    target = 0.3 * jax.random.normal(jax.random.fold_in(rng, i), p.shape)
    loss = loss + 1.5 * jnp.sum(jnp.square(p - target)) + 0.2 * jnp.sum(jnp.sin(3.0 * p))
  return loss


def _toy_compute_losses(params, batch_stats, vfi_variables, batch, rng, **unused):
  """Stands in for ``mono_vifi.compute_losses`` (same signature and outputs)."""
  loss = _toy_loss(params, rng) * batch["scale"]
  new_stats = jax.tree_util.tree_map(lambda s: s + 1.0, batch_stats)
  return loss, (new_stats, {"loss": loss}, {})


def _run_toy(double):
  tx = train_step.make_optimizer(lr=TOY_LR)
  schedule = train_step.step_decay_schedule(TOY_LR, TOY_STEPS_PER_EPOCH, TOY_MILESTONES)
  rng = jax.random.PRNGKey(5)
  state = train_step.create_train_state(_toy_variables(), jnp.array(rng), tx)  # (donated)
  step = train_step.jit_train_step(nets=None, tx=tx, schedule=schedule, clip_norm=TOY_CLIP,
                                   encoder_double_update=double, objective=_toy_compute_losses)
  metrics = []
  for scale in TOY_SCALES:
    state, m = step(state, {"scale": jnp.float32(scale)})
    metrics.append(jax.device_get(m))
  return jax.device_get(state), metrics, rng


def _run_torch_toy(rng, double):
  params = {k: v["params"] for k, v in _toy_variables().items() if k in mono_vifi.TRAINED}
  ref = TorchOptimizer(params, lr=TOY_LR, double_encoder=double, clip_norm=TOY_CLIP,
                       milestones=TOY_MILESTONES)
  norms, lrs = [], []
  for k, scale in enumerate(TOY_SCALES):
    lrs.append(ref.lr)
    grads = jax.grad(lambda p: scale * _toy_loss(p, jax.random.fold_in(rng, k)))(ref.params())
    norms.append(ref.step(grads))
    if (k + 1) % TOY_STEPS_PER_EPOCH == 0:
      ref.end_epoch()
  return ref.params(), norms, lrs


@pytest.mark.parametrize("double", [True, False])
def test_update_matches_torch_adamw_and_clip(double):
  state, metrics, rng = _run_toy(double)
  want, norms, lrs = _run_torch_toy(rng, double)
  np.testing.assert_allclose([m["grad_norm"] for m in metrics], norms, rtol=1e-5)
  np.testing.assert_allclose([m["learning_rate"] for m in metrics], lrs, rtol=1e-6)
  # The run covers clipped and unclipped steps, and the LR drop.
  assert max(norms) > TOY_CLIP > min(norms), norms
  assert lrs[0] > lrs[-1]
  for name in mono_vifi.TRAINED:
    for got, ref in zip(jax.tree_util.tree_leaves(state.params[name]),
                        jax.tree_util.tree_leaves(want[name])):
      np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6, err_msg=name)
  # AdamW step counts: the encoder's moments see every gradient `copies` times.
  copies = 2 if double else 1
  assert int(state.opt_state["encoder"].inner_state[0].count) == copies * len(TOY_SCALES)
  assert int(state.opt_state["rest"].inner_state[0].count) == len(TOY_SCALES)
  assert int(state.step) == len(TOY_SCALES)
  # The step returns the statistics compute_losses produced, once per step.
  np.testing.assert_array_equal(state.batch_stats["encoder"]["mean"], len(TOY_SCALES))


def test_double_update_differs_from_single():
  """Teeth for the test above: the two modes give clearly different encoders."""
  double, _, _ = _run_toy(True)
  single, _, _ = _run_toy(False)
  diff = np.max(np.abs(double.params["encoder"]["conv"] - single.params["encoder"]["conv"]))
  assert diff > 1e-2


def test_lr_scales_multiply_one_networks_update():
  """``lr_scales={"depth": s}`` (the warm-up's ``warmup_depth_lr_scale``) scales
  that network's AdamW update, weight decay included, by s; the rest is unchanged."""
  tx = train_step.make_optimizer(lr=TOY_LR)
  start = jax.device_get(_toy_variables())
  moved = {}
  for scales in (None, {"depth": 0.25}):
    state = train_step.create_train_state(jax.tree_util.tree_map(jnp.array, start),
                                          jax.random.PRNGKey(5), tx)
    step = train_step.jit_train_step(nets=None, tx=tx, schedule=lambda s: jnp.float32(TOY_LR),
                                     clip_norm=TOY_CLIP, lr_scales=scales,
                                     objective=_toy_compute_losses)
    state, _ = step(state, {"scale": jnp.float32(1.0)})
    moved[scales is None] = jax.tree_util.tree_map(
        np.subtract, jax.device_get(state.params), {k: v["params"] for k, v in start.items()
                                                    if k != "vfi"})
  full, scaled = moved[True], moved[False]
  assert np.max(np.abs(full["depth"]["w"])) > 1e-2
  np.testing.assert_allclose(scaled["depth"]["w"], 0.25 * full["depth"]["w"], rtol=1e-5)
  for name in set(full) - {"depth"}:
    for a, b in zip(jax.tree_util.tree_leaves(scaled[name]), jax.tree_util.tree_leaves(full[name])):
      np.testing.assert_array_equal(a, b)


# ---------------------------------------------------------------------------
# (b) The schedule.
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("milestones", [[15], [3, 5], [5, 3], [4, 4], []])
def test_step_decay_schedule_matches_multisteplr(milestones):
  lr, steps_per_epoch, epochs = 1e-4, 3, 8
  schedule = jax.jit(train_step.step_decay_schedule(lr, steps_per_epoch, milestones))
  opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=lr)
  sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones, 0.1)
  for epoch in range(epochs):
    for i in range(steps_per_epoch):
      step = epoch * steps_per_epoch + i
      np.testing.assert_allclose(float(schedule(jnp.int32(step))), opt.param_groups[0]["lr"],
                                 rtol=1e-6, err_msg=f"step {step}")
    opt.step()  # (keeps torch from warning about the call order)
    sched.step()


# ---------------------------------------------------------------------------
# (c) The real model: two jitted steps, against torch and against 2 devices.
# ---------------------------------------------------------------------------

REAL_STEPS = 2
REAL_SEED = 3


@pytest.fixture(scope="module")
def two_device_run(tmp_path_factory):
  """Starts the 2-device run in a subprocess now, so it compiles while this
  process does; ``.result()`` waits for it."""
  out = str(tmp_path_factory.mktemp("two_devices") / "run.npz")
  env = dict(os.environ)
  flags = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
  env["XLA_FLAGS"] = flags.strip()
  env["JAX_PLATFORMS"] = "cpu"
  env["PYTHONPATH"] = os.pathsep.join([TESTS_DIR, REPO_DIR, env.get("PYTHONPATH", "")])
  code = f"import step_fixtures; step_fixtures.two_device_main({out!r}, {REAL_STEPS}, {REAL_SEED})"
  proc = subprocess.Popen([sys.executable, "-c", code], env=env, cwd=REPO_DIR,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

  class Result:
    def result(self):
      log, _ = proc.communicate(timeout=3600)
      assert proc.returncode == 0, log[-4000:]
      with np.load(out) as f:
        data = dict(f)
      os.remove(out)  # ~250 MB; pytest keeps its last temporary directories
      return data

  yield Result()
  if proc.poll() is None:
    proc.kill()
    proc.communicate()


@pytest.fixture(scope="module")
def real_run(two_device_run):
  """(snapshots of the state before each step and after the last, metrics)."""
  del two_device_run  # started first, to overlap its compile with ours
  return sf.run_real_steps(REAL_STEPS, REAL_SEED, mesh=None)


ULP_SLACK = 6  # float32 roundings of p in 2 steps × 2 encoder updates, both sides


def _update_errors(params, want_params, start_params):
  """Per leaf, ``max(max|Δ − Δ_want| − 6 ulp, 0) / max|Δ_want|`` for the updates
  ``Δ = p − p0``.

  Updates (~lr·g) are compared, not parameters (~0.1), or a wrong update of
  the small-gradient networks would hide below 1e-5 of the parameters. The
  encoder's updates are only some tens of ulps of its parameters, and each
  side rounds p after every update (PyTorch ``p·(1 − lr·wd)`` then ``− step``;
  optax ``p + (−lr·(step + wd·p))``), so a few ulps (of the leaf's largest
  |p|) of difference are rounding, not error.
  """
  errs = {}
  for name in mono_vifi.TRAINED:
    for (path, p), w, p0 in zip(jax.tree_util.tree_leaves_with_path(params[name]),
                                jax.tree_util.tree_leaves(want_params[name]),
                                jax.tree_util.tree_leaves(start_params[name])):
      p0 = np.asarray(p0, np.float64)
      got, want = np.asarray(p, np.float64) - p0, np.asarray(w, np.float64) - p0
      ulp = float(np.spacing(np.float32(np.max(np.abs(p0)))))
      excess = max(float(np.max(np.abs(got - want))) - ULP_SLACK * ulp, 0.0)
      errs[name + jax.tree_util.keystr(path)] = excess / max(float(np.max(np.abs(want))), 1e-30)
  return errs


def _worst(errs):
  key = max(errs, key=errs.get)
  return errs[key], key


# The step-1 gradients are taken at the same parameters, so updates agree to
# float noise. The step-2 gradients are taken at parameters an ulp or so apart,
# and this network is only piecewise smooth (ReLU, max-pool, the auto-mask
# minimum, bilinear cells): a few components of the pose-encoder gradient then
# jump by up to ~1e-4 of the leaf's largest (measured 2.5e-3 of the largest
# update). Parameters themselves agree to 1e-5 at both steps. On the 2-core AMD
# EPYC (2026-12-18) the near-tie flips of the auto-mask between the two programs
# move the step-1 updates by 1.2e-2 (pose encoder layer2.1.conv1). There, since the
# encoder's features are picked by slices (their gradient a sum of pads, not a
# scatter), the one- and two-device programs' step-2 updates are 7.3e-2 apart
# (pose encoder layer3.1.conv1, 2026-12-23) and their update norms 1.4e-4.
UPDATE_TOL = {1: 3e-2, 2: 1e-1}


def _unflatten_like(tree, flat, prefix):
  return jax.tree_util.tree_unflatten(
      jax.tree_util.tree_structure(tree),
      [flat[prefix + "/".join(str(p.key) for p in path)]
       for path, _ in jax.tree_util.tree_leaves_with_path(tree)])


def _assert_params_close(got, want, tol=1e-5):
  worst = max((sf.rel_err(g, w), jax.tree_util.keystr(path)) for (path, g), w in zip(
      jax.tree_util.tree_leaves_with_path(got), jax.tree_util.tree_leaves(want)))
  assert worst[0] <= tol, worst


def test_real_step_matches_torch_fed_jax_gradients(real_run):
  snapshots, metrics = real_run
  s0 = snapshots[0]
  kw = dict(lr=sf.REAL_LR, eps=sf.REAL_EPS, clip_norm=5.0)
  ref = TorchOptimizer(s0.params, double_encoder=True, **kw)
  single = TorchOptimizer(s0.params, double_encoder=False, **kw)
  batch = sf.batch()
  stats = s0.batch_stats
  for k in range(REAL_STEPS):
    rng = jax.random.fold_in(s0.rng, k)  # the step's key
    (loss, (stats, _, _)), grads = sf.jit_loss_and_grad(True)(
        ref.params(), stats, s0.vfi, batch, rng)
    np.testing.assert_allclose(metrics[k]["loss"], loss, rtol=1e-5)
    # The gradient comes from another XLA program (the fused step vs a standalone
    # loss-and-grad), with another float32 summation order: ~1e-5 apart in the
    # pose nets, up to 8e-5 in the norm on some CPUs.
    np.testing.assert_allclose(metrics[k]["grad_norm"], ref.step(grads), rtol=2e-4)
    np.testing.assert_allclose(metrics[k]["learning_rate"], sf.REAL_LR, rtol=1e-6)
    single.step(grads)
    want = ref.params()
    _assert_params_close(snapshots[k + 1].params, want)
    worst = _worst(_update_errors(snapshots[k + 1].params, want, s0.params))
    assert worst[0] <= UPDATE_TOL[k + 1], (k + 1, worst)
  assert min(m["grad_norm"] for m in metrics) > 5.0  # both steps are clipped
  # Teeth: without the double update every encoder leaf moves clearly
  # differently, while the other networks barely notice.
  errs = _update_errors(single.params(), want, s0.params)
  assert min(v for k, v in errs.items() if k.startswith("encoder[")) > 0.2
  assert max(v for k, v in errs.items() if not k.startswith("encoder[")) < 1e-3
  # The running statistics are those compute_losses returns.
  _assert_params_close(snapshots[-1].batch_stats, stats)


def test_two_devices_match_one_device(real_run, two_device_run):
  snapshots, metrics = real_run
  other = two_device_run.result()
  n_pixels = sf.B * sf.H * sf.W
  for k in range(REAL_STEPS):
    assert {f"metrics/{k}/{name}" for name in metrics[k]} <= set(other)
    for name, value in metrics[k].items():
      if name.startswith("automask_fraction/"):
        np.testing.assert_allclose(other[f"metrics/{k}/{name}"], value, atol=1.5 / n_pixels)
      else:
        # The gradient norm is dominated by the pose networks, whose gradients
        # carry ~1e-5 of float noise between XLA programs.
        tol = {"grad_norm": 1e-4, "update_norm": 3e-4}.get(name, 1e-5)
        assert sf.rel_err(other[f"metrics/{k}/{name}"], value) <= tol, (k, name)
  for k in range(1, REAL_STEPS + 1):
    mine = snapshots[k]
    assert set(sf.flatten_state(mine)) == {
        n[len(f"step{k}/"):] for n in other if n.startswith(f"step{k}/")}
    theirs_params = _unflatten_like(mine.params, other, f"step{k}/params/")
    # 2.2e-5 on the AMD EPYC (the updates' auto-mask flips above), 1e-5 on the Xeon.
    _assert_params_close(theirs_params, mine.params, tol=1e-4)
    _assert_params_close(_unflatten_like(mine.batch_stats, other, f"step{k}/batch_stats/"),
                         mine.batch_stats, tol=3e-5)
    worst = _worst(_update_errors(theirs_params, mine.params, snapshots[0].params))
    assert worst[0] <= UPDATE_TOL[k], (k, worst)
