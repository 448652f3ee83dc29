"""End-to-end parity of our train step with the official ``Trainer.process_batch``.

  python experiments/parity_step.py --official_repo /path/to/Mono-ViFI
  python experiments/parity_step.py --official_repo /path/to/Mono-ViFI --data random --height 96 --width 320

``parity_official.py`` compares the networks one by one; this compares one
whole training step. The official ``train.py`` is imported from the checkout
(nothing of it is copied here) and its trainer assembled as
``benchmark_official.py`` does: the ResNet18 shared-encoder networks with
PyTorch's default initialisation, and an IFRNet-L teacher with random weights
whose flow outputs are scaled up (``--flow_gain``) so that the warps move by
pixels. Its networks are converted with ``mono_vifi_jax.convert`` (in
process), and both sides take one step on the same batch:

* the official side: ``process_batch``, ``backward``, ``clip_grad_norm_(5)``
  over the parameter group and ``AdamW.step``, as its ``run_epoch`` does;
* ours: ``mono_vifi.compute_losses`` and its gradient; and
  ``train_step.apply_gradients`` (the clip and AdamW, the encoder twice as in
  the official parameter list) applied to the *official* gradients. Adam's
  first update is ``lr·g/(|g| + eps)``, which follows the sign of even the
  tiniest gradient, so the optimiser is compared on identical gradients.

The batch is a training batch of our pipeline on the built-in synthetic world
(``--data synthetic``: real images, depth-driven motion and the sampled affine
views with their ``Rc``, box and masks) or ``data.fake.random_batch``
(``--data random``), handed to the official code as its input dict. Both sides
run without the auto-mask's tie-break noise (``1e-5·N(0, 1)``, drawn from
different generators): the official ``torch.randn`` is replaced by zeros for
the step, and our loss is given no noise key.

The table lists, per quantity, ``max|ours − official|`` and that error
relative to ``max|official|``: the three losses, every network's gradient
(before clipping, with the leaf of the largest error), the BatchNorm running
statistics after the step's calls, the clip norm, and every network's update
(new − old) of the optimiser step on the official gradients.

Gradients are compared at a looser tolerance: in float32 they are only
conditioned to ~1e-3 of their largest entry. On the built-in synthetic batch
(64×192) our float32 gradients and the official ones each differ from ours
computed in float64 (``--ours_float64``) by 5e-4 and 7e-4 (encoder), 3.7e-3
and 8e-4 (pose encoder), 6e-4 and 7e-4 (pose decoder), while ours in float64
matches the official losses to 2e-6. On the random batch at 96×320
the pose encoder's stem is worse conditioned still: ours in float32 is 1.4e-2
from the official, ours in float64 9.0e-3. XLA's default CPU convolutions (YNNPACK
fusions) are worse: up to 5% of a ResNet18 leaf's largest gradient; our programs are
compiled without them (``mono_vifi_jax.xla_options``), as here.
Exits with status 1 when a relative error exceeds ``--tol``.

It needs what ``benchmark_official.py`` needs (torch, torchvision,
configargparse) beside JAX and this package.
"""

import contextlib
import functools
import os
import sys
import tempfile
import time

from absl import flags
import numpy as np

from mono_vifi_jax import cli, mono_vifi

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import benchmark_official  # noqa: E402  pylint: disable=wrong-import-position

DEPTH_NETS = mono_vifi.TRAINED  # the official checkpoint's trained networks


def our_batch(kind: str, height: int, width: int, batch_size: int, seed: int):
  """A flat training batch (numpy) of our pipeline, or the fake random one."""
  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax.data import batching, fake, frame_store, samples, synthetic_tfds
  if kind == "random":
    return fake.random_batch(height, width, batch_size, seed)
  with tempfile.TemporaryDirectory() as tmp:
    split = frame_store.open_split(synthetic_tfds.prepare(tmp, "tiny").data_dir, "train")
    if len(split) < batch_size:
      raise SystemExit(f"error: the tiny synthetic split has {len(split)} triplets, fewer than "
                       f"--batch {batch_size}")
    items = [samples.train_sample(split, t, seed=seed, epoch=0, height=height, width=width)
             for t in range(batch_size)]
    return batching.collate(items)


def official_inputs(batch):
  """Our flat NHWC batch as the official input dict (NCHW tensors, its key names)."""
  import torch  # pylint: disable=import-outside-toplevel
  from parity_official import nchw  # pylint: disable=import-outside-toplevel
  inputs = {}
  for kind, key in (("color", "frames"), ("color_aug", "frames_aug"),
                    ("color_affine", "frames_affine")):
    for i, k in enumerate((-1, 0, 1)):
      inputs[(kind, k, 0)] = nchw(batch[key][:, i]).float()
  inputs[("color_affine_aug", 0, 0)] = nchw(batch["frame_affine_aug"]).float()
  b = batch["K"].shape[0]
  k4 = np.tile(np.eye(4, dtype=np.float32), (b, 1, 1))
  k4[:, :3, :3] = batch["K"]
  inputs[("K", 0)] = torch.from_numpy(k4)
  inputs[("inv_K", 0)] = torch.from_numpy(np.asarray(batch["inv_K"], np.float32))
  inputs["Rc"] = torch.from_numpy(np.asarray(batch["Rc"], np.float32))
  inputs["angle"] = torch.from_numpy(np.asarray(batch["angle"], np.float32).reshape(b, 1))
  inputs["ratio_local"] = torch.from_numpy(np.asarray(batch["ratio"], np.float32).reshape(b, 1))
  inputs["box"] = torch.from_numpy(np.asarray(batch["box"], np.int64))
  for key in ("valid_mask_rec", "valid_mask_cons"):
    inputs[key] = nchw(batch[key]).float()
  return inputs


@contextlib.contextmanager
def no_tie_break_noise(torch):
  """The official step with ``torch.randn`` returning zeros (its only random draw)."""
  randn = torch.randn
  torch.randn = lambda *shape, **kw: torch.zeros(*shape, **{
      k: v for k, v in kw.items() if k in ("dtype", "device")})
  try:
    yield
  finally:
    torch.randn = randn


def state_dicts(tr, what: str):
  """``{net: state dict}`` of the official trainer: its values, or the gradients.

  ``what="grad"`` puts each parameter's ``.grad`` (zeros where none) in place
  of the value and keeps the buffers, so the converter maps gradients too.
  """
  import torch  # pylint: disable=import-outside-toplevel
  out = {}
  for name in DEPTH_NETS:
    module = tr.models[name]
    sd = {k: v.detach().clone() for k, v in module.state_dict().items()}
    if what == "grad":
      for k, p in module.named_parameters():
        sd[k] = torch.zeros_like(p) if p.grad is None else p.grad.detach().clone()
    out[name] = sd
  return out


def convert_depth(sds, height: int, width: int):
  from mono_vifi_jax import convert  # pylint: disable=import-outside-toplevel
  obj = dict(sds, encoder_mf=sds["encoder"], height=height, width=width, use_stereo=False)
  return convert.convert_depth_checkpoint(obj, height=height, width=width, source="official")


class Table:
  """Rows of (quantity, max |official|, max abs err, max rel err, worst leaf, tolerance)."""

  def __init__(self):
    self.rows = []

  def add(self, name: str, got, want, tol: float) -> None:
    import jax  # pylint: disable=import-outside-toplevel
    got_leaves = [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(got)]
    want_leaves = [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(want)]
    if jax.tree_util.tree_structure(got) != jax.tree_util.tree_structure(want):
      raise AssertionError(f"{name}: the trees differ")
    errs = [float(np.max(np.abs(g - w))) for g, w in zip(got_leaves, want_leaves)]
    scale = max(float(np.max(np.abs(w))) for w in want_leaves)
    paths = [jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_leaves_with_path(want)]
    worst = int(np.argmax(errs))
    self.rows.append((name, scale, errs[worst], errs[worst] / max(scale, 1e-30),
                      paths[worst] if len(paths) > 1 else "", tol))

  def render(self) -> str:
    lines = ["| quantity | max \\|official\\| | max abs err | max rel err | tolerance | | worst leaf |",
             "|---|---|---|---|---|---|---|"]
    for name, scale, err, rel, leaf, tol in self.rows:
      lines.append(f"| {name} | {scale:.4g} | {err:.2e} | {rel:.2e} | {tol:g} | "
                   f"{'ok' if rel <= tol else 'FAIL'} | {leaf} |")
    return "\n".join(lines)

  @property
  def ok(self) -> bool:
    return all(rel <= tol for _, _, _, rel, _, tol in self.rows)


def _float64_everywhere() -> None:
  """Diagnostic: every ``jnp.float32`` in this package's modules means float64."""
  # pylint: disable=import-outside-toplevel
  import importlib
  import pkgutil
  import jax
  import jax.numpy as jnp
  import mono_vifi_jax
  jax.config.update("jax_enable_x64", True)

  class Float64Numpy:
    def __getattr__(self, name):
      return jnp.float64 if name == "float32" else getattr(jnp, name)

  for info in pkgutil.walk_packages(mono_vifi_jax.__path__, "mono_vifi_jax."):
    module = importlib.import_module(info.name)
    if getattr(module, "jnp", None) is jnp:
      module.jnp = Float64Numpy()


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_string("official_repo", None, "a checkout of LiuJF1226/Mono-ViFI", required=True,
                      flag_values=fv)
  flags.DEFINE_string("config", "configs/resnet18/ResNet18_KITTI_MR.txt",
                      "official config file, relative to the checkout", flag_values=fv)
  flags.DEFINE_enum("data", "synthetic", ("synthetic", "random"),
                    "the batch: our pipeline on the synthetic world, or data.fake.random_batch",
                    flag_values=fv)
  flags.DEFINE_integer("height", 64, "input height", flag_values=fv)
  flags.DEFINE_integer("width", 192, "input width", flag_values=fv)
  flags.DEFINE_integer("batch", 2, "batch size", flag_values=fv)
  flags.DEFINE_integer("seed", 0, "seed of the weights and the batch", flag_values=fv)
  flags.DEFINE_float("flow_gain", 20.0,
                     "scale of the random IFRNet flow outputs (default init gives < 1 px)",
                     flag_values=fv)
  flags.DEFINE_float("tol", 1e-4,
                     "largest max rel error of the losses, running statistics and clip norm",
                     flag_values=fv)
  flags.DEFINE_float("grad_tol", 2e-2, "largest max rel error of a network's gradient (float32 "
                     "conditioning: see the module docstring)", flag_values=fv)
  flags.DEFINE_float("update_tol", 2e-3, "largest max rel error of a network's update (new − old "
                     "carries the parameters' float32 rounding)", flag_values=fv)
  flags.DEFINE_float("image_noise", 0.0, "diagnostic: add U(0, this) noise to every image, "
                     "breaking exact ties of flat regions in the max-pools (on the synthetic batch "
                     "it changes the gradient errors little)", flag_values=fv)
  flags.DEFINE_boolean("ours_float64", False, "diagnostic: run our side in float64 (every float32 "
                       "of this package becomes float64) to tell rounding from a difference in "
                       "the maths", flag_values=fv)
  flags.DEFINE_string("dump", None, "save both sides' gradients here (.npz, flattened paths)",
                      flag_values=fv)


def main(argv=None) -> int:
  args = cli.parse_flags(define_flags, argv, __doc__)
  start = time.time()

  # pylint: disable=import-outside-toplevel
  import torch
  from torch import nn
  import parity_official
  import jax
  import jax.numpy as jnp
  from mono_vifi_jax import convert, losses, xla_options
  from mono_vifi_jax import train_step as ts
  jax.config.update("jax_default_matmul_precision", "highest")
  if args.ours_float64:
    _float64_everywhere()

  shims = []
  train, nets_mod = benchmark_official.import_official_trainer(args.official_repo, args.config,
                                                               shims)
  for s in shims:
    print(f"shim: {s}")
  h, w, b = args.height, args.width, args.batch
  tr = benchmark_official.build_trainer(train, nets_mod, h, w, b, args.seed)
  opt = tr.opt
  gen = torch.Generator().manual_seed(args.seed)
  parity_official.randomize(tr.model_vfi_train, gen)  # eval mode, random PReLU slopes
  parity_official.amplify_flows(tr.model_vfi_train, args.flow_gain)
  print(f"torch {torch.__version__}, jax {jax.__version__}; {args.data} batch {b}x{h}x{w}, "
        f"seed {args.seed}; official config {args.config} (lr {opt.learning_rate}, "
        f"weight decay {opt.weight_decay}, lamda {opt.lamda}, use_affine {opt.use_affine})")

  batch = our_batch(args.data, h, w, b, args.seed)
  if args.image_noise:
    noise_rng = np.random.default_rng(args.seed + 1)
    for key in ("frames", "frames_aug", "frames_affine", "frame_affine_aug"):
      batch[key] = np.clip(batch[key] + noise_rng.uniform(0, args.image_noise, batch[key].shape),
                           0.0, 1.0).astype(np.float32)
  inputs = official_inputs(batch)

  # Our variables: the official networks through the converter, before the step.
  before = state_dicts(tr, "value")
  variables = dict(convert_depth(before, h, w))
  variables.update(convert.convert_vfi_checkpoint(
      {"VFI": tr.model_vfi_train.state_dict(), "vfi_scale": "large"}, source="official VFI"))

  # --- the official step
  with no_tie_break_noise(torch):
    _, off_losses = tr.process_batch(dict(inputs))
  tr.model_optimizer.zero_grad()
  off_losses["loss"].backward()
  off_grads = convert_depth(state_dicts(tr, "grad"), h, w)
  off_norms = [float(nn.utils.clip_grad_norm_(group["params"], max_norm=5.0))
               for group in tr.model_optimizer.param_groups]
  tr.model_optimizer.step()
  after = convert_depth(state_dicts(tr, "value"), h, w)  # running statistics and new params

  # --- ours, with no tie-break noise either
  base_loss = losses.base_loss

  def noiseless(disp, target, warped, sources, key_or_noise=None, *a, **kw):
    del key_or_noise
    return base_loss(disp, target, warped, sources, None, *a, **kw)

  losses.base_loss = noiseless
  try:
    nets = mono_vifi.Networks.resnet18("large")
    tx = ts.make_optimizer(opt.learning_rate, opt.beta1, opt.beta2, weight_decay=opt.weight_decay)
    if args.ours_float64:
      variables = jax.tree_util.tree_map(lambda v: np.asarray(v, np.float64), variables)
      batch = {k: np.asarray(v, np.float64) if np.asarray(v).dtype == np.float32 else v
               for k, v in batch.items()}
    state = ts.create_train_state(variables, jax.random.PRNGKey(args.seed), tx)
    jbatch = {k: jnp.asarray(batch[k]) for k in mono_vifi.BATCH_KEYS if k in batch}
    objective = functools.partial(mono_vifi.compute_losses, nets=nets, lamda=opt.lamda,
                                  use_affine=bool(opt.use_affine),
                                  smoothness_weight=opt.disparity_smoothness)
    grad_fn = xla_options.jit(jax.grad(
        lambda p: objective(p, state.batch_stats, state.vfi, jbatch, state.rng), has_aux=True))
    print("compiling our loss gradient ...", flush=True)
    grads, (new_stats, terms, _) = grad_fn(state.params)
    # The optimiser on the official gradients: Adam's first step is lr·g/(|g| + eps), whose
    # sign follows tiny gradients, so updates from two sets of gradients are not comparable.
    apply = xla_options.jit(functools.partial(
        ts.apply_gradients, tx=tx, schedule=lambda s: jnp.float32(opt.learning_rate),
        clip_norm=5.0, encoder_copies=2))
    off_params_grads = {n: off_grads[n]["params"] for n in DEPTH_NETS}
    new_params, _, norms = apply(state, off_params_grads)
  finally:
    losses.base_loss = base_loss

  if args.dump:
    flat = {}
    for side, tree in (("ours", grads), ("official", off_params_grads)):
      for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        flat[f"{side}{jax.tree_util.keystr(path)}"] = np.asarray(leaf)
    np.savez(args.dump, **flat)
  table = Table()
  for name in ("loss_base", "loss_dc", "loss"):
    table.add(name, terms[name], off_losses[name].detach().numpy(), args.tol)
  for name in DEPTH_NETS:
    table.add(f"gradient: {name}", grads[name], off_grads[name]["params"], args.grad_tol)
  for name in mono_vifi.WITH_BATCH_STATS:
    table.add(f"running stats: {name}", new_stats[name], after[name]["batch_stats"], args.tol)
  table.add("clip norm (official gradients)", norms["grad_norm"], np.float32(off_norms[0]),
            args.tol)
  delta = lambda new, old: jax.tree_util.tree_map(
      lambda a, b: np.asarray(a, np.float64) - np.asarray(b, np.float64), new, old)
  for name in DEPTH_NETS:
    table.add(f"update from the official gradients: {name}",
              delta(new_params[name], state.params[name]),
              delta(after[name]["params"], variables[name]["params"]), args.update_tol)
  print(f"\nlosses (official): loss_base {float(off_losses['loss_base']):.6f}, "
        f"loss_dc {float(off_losses['loss_dc']):.6f}, loss {float(off_losses['loss']):.6f}")
  print("max rel = max|ours − official| / max|official| over the quantity's leaves")
  print(table.render())
  print(f"\n{'all within tolerance' if table.ok else 'FAILED'}; {time.time() - start:.0f} s")
  return 0 if table.ok else 1


if __name__ == "__main__":
  cli.run(main)
