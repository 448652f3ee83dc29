"""IFRNet pre-training on driving triplets (the official ``train_vfi.py``), in JAX.

The trained interpolator becomes the frozen teacher of the depth trainer: the
run ends by writing ``<workdir>/vfi_weights`` (``pretrained_io`` format,
network ``vfi``), which the depth trainer reads with
``pretrained_io.load_pretrained(dir)[0]["vfi"]``.

Built on ``training`` (mesh and placement, AdamW and the torch clip, the loop
with its logs, checkpoints and resume), as the depth trainer is; this module
holds what is IFRNet's: the state and step, the schedule, initial and final
weights, and the PSNR evaluation. The input (triplets, augmentation, the
deterministic batcher) is ``data.triplets``.

Optimisation (docs/conventions.md §5, §10): AdamW (lr 1e-4, β 0.9/0.999, eps 1e-8, decoupled
weight decay 1e-2 on every parameter), a cosine learning rate from 1e-4 to
1e-5 stepped every iteration with ``T_max`` = the total number of steps
(``CosineAnnealingLR``), and ``clip_grad_norm_(5)`` before every update.
IFRNet is called as ``model(prev, next, embt=0.5, imgt=centre)``.

Resume: a batch is a pure function of ``(seed, step)`` (``data.triplets``), so
restoring a checkpoint (step, params, optimiser) resumes the run exactly.
"""

import json
import math
import os
import shutil
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mono_vifi_jax import checkpoint, metric_writer, pretrained_io, training, vfi_losses
from mono_vifi_jax import xla_options
from mono_vifi_jax.data import frame_store, triplets
from mono_vifi_jax.models import ifrnet

Array = jax.Array

EMBT = ifrnet.EMBT  # the interpolated frame is the temporal middle
WEIGHTS_DIR = "vfi_weights"
EVAL_FILE = "eval_vfi.json"
DATASETS = ("kitti", "cityscapes", "folder", "synthetic")


# ----------------------------------------------------------------------------
# Schedule, train state and step
# ----------------------------------------------------------------------------

def cosine_schedule(base_lr: float, eta_min: float, total_steps: int) -> Callable[[Array], Array]:
  """``CosineAnnealingLR(T_max=total_steps, eta_min)`` stepped every iteration.

  The learning rate of update ``k`` (0-based) is
  ``eta_min + (base_lr − eta_min)·(1 + cos(π·k / T_max))/2``: ``base_lr`` for
  the first update, ``eta_min`` at ``k = T_max``.
  """
  t_max = max(int(total_steps), 1)

  def schedule(step):
    k = jnp.asarray(step, jnp.float32)
    return eta_min + (base_lr - eta_min) * 0.5 * (1.0 + jnp.cos(jnp.pi * k / t_max))

  return schedule


@flax.struct.dataclass
class VFITrainState:
  """Everything that changes during pre-training (a pytree; checkpointed whole).

  Attributes:
    step: int32 scalar, optimiser steps taken (also the data position).
    params: IFRNet parameters (``variables["params"]``).
    opt_state: the AdamW state (its count equals ``step``).
    rng: uint32 ``[2]`` base key; nothing in the step is random today, it is
      kept so that stochastic additions fold in ``step``.
  """
  step: Array
  params: Any
  opt_state: Any
  rng: Array


def create_train_state(params: Any, tx: optax.GradientTransformation, seed: int) -> VFITrainState:
  params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), params)
  return VFITrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params),
                       rng=jax.random.PRNGKey(seed))


def train_step(state: VFITrainState, batch: Mapping[str, Array], *, model: ifrnet.IFRNet,
               tx: optax.GradientTransformation, schedule: Callable[[Array], Array],
               clip_norm: float = 5.0, flow_weight: float = 0.0
               ) -> Tuple[VFITrainState, Dict[str, Array]]:
  """One optimiser step on ``batch`` (``img0``, ``imgt``, ``img1``: ``[B, h, w, 3]`` in [0, 1];
  with ``flow_weight``, not official, also the exact ``flow0``, ``flow1``: ``[B, h, w, 2]``,
  which supervise IFRNet's flows, ``vfi_losses.vfi_loss``).

  Pure; bind the keyword arguments and jit it (``jit_train_step``).

  Returns:
    ``(new_state, metrics)``: the loss terms of ``vfi_losses.vfi_loss`` before
    the update, ``grad_norm`` (unclipped), ``param_norm``, ``update_norm`` and
    ``learning_rate`` (of this update).
  """
  embt = jnp.full((batch["img0"].shape[0], 1, 1, 1), EMBT, jnp.float32)

  def loss_fn(params):
    out = model.apply({"params": params}, batch["img0"], batch["img1"], embt, batch["imgt"])
    flows = (batch["flow0"], batch["flow1"]) if flow_weight else None
    return vfi_losses.vfi_loss(out, batch["imgt"], flows, flow_weight)

  (_, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
  grads, grad_norm = training.clip_grad_norm(grads, clip_norm)
  updates, opt_state = tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  metrics = dict(terms, grad_norm=grad_norm, param_norm=jnp.sqrt(training.sq_norm(params)),
                 update_norm=jnp.sqrt(training.sq_norm(updates)),
                 learning_rate=schedule(state.step))
  return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics


def jit_train_step(config, total_steps: int, mesh) -> Tuple[Callable, optax.GradientTransformation,
                                                             Callable[[Array], Array]]:
  """``(jitted step, tx, schedule)`` of ``config`` (``model.size``, ``optim.*``,
  ``loss.flow_weight``) on ``mesh``.

  The state is replicated and donated, the batch sharded on ``data``. One per
  configuration and process (``training.cached``), so that repeated runs (tests,
  a resume after ``stop_at``) compile once.
  """
  o = config.optim
  size, total_steps, clip_norm = str(config.model.size), int(total_steps), float(o.clip_norm)
  flow_weight = float(config.loss.flow_weight)
  lr, eta_min, b1, b2, eps, wd = (float(v) for v in (o.lr, o.eta_min, o.b1, o.b2, o.eps,
                                                     o.weight_decay))

  def build():
    schedule = cosine_schedule(lr, eta_min, total_steps)
    tx = training.adamw(schedule, b1=b1, b2=b2, eps=eps, weight_decay=wd)
    fn = lambda state, batch: train_step(state, batch, model=ifrnet.IFRNet(size), tx=tx,
                                         schedule=schedule, clip_norm=clip_norm,
                                         flow_weight=flow_weight)
    replicated, sharded = training.replicated(mesh), training.batch_sharded(mesh)
    step = xla_options.jit(fn, training=True, in_shardings=(replicated, sharded),
                           out_shardings=(replicated, replicated), donate_argnums=(0,))
    return step, tx, schedule

  key = ("vfi_train_step", size, lr, eta_min, total_steps, b1, b2, eps, wd, clip_norm,
         flow_weight, mesh)
  return training.cached(key, build)


# ----------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------

def _eval_fn(size: str, mesh) -> Callable:
  """Jitted ``(params, batch) -> (mse of pred, mse of the neighbour average)``, each ``[B]``."""

  def build():
    model = ifrnet.IFRNet(size)

    def fn(params, batch):
      embt = jnp.full((batch["img0"].shape[0], 1, 1, 1), EMBT, jnp.float32)
      pred = model.apply({"params": params}, batch["img0"], batch["img1"], embt)["pred"]
      average = 0.5 * (batch["img0"] + batch["img1"])
      mse = lambda x: jnp.mean(jnp.square(x - batch["imgt"]), axis=(1, 2, 3))
      return mse(pred), mse(average)

    return xla_options.jit(fn, in_shardings=(training.replicated(mesh),
                                             training.batch_sharded(mesh)),
                           out_shardings=training.replicated(mesh))

  return training.cached(("vfi_eval", size, mesh), build)


def psnr(mse: np.ndarray) -> np.ndarray:
  """``10·log10(1/mse)`` in dB for images in [0, 1] (mse floored at 1e-10)."""
  return 10.0 * np.log10(1.0 / np.maximum(np.asarray(mse, np.float64), 1e-10))


def evaluate_psnr(params: Any, reader: triplets.TripletReader, *, size: str, batch_size: int,
                  mesh, max_samples: int = 0) -> Dict[str, float]:
  """PSNR of IFRNet's ``pred`` against the true middle frame, and of the neighbour average.

  Frames are at the reader's full size (no crop, no augmentation). The PSNR is
  computed per image and averaged over images.

  Args:
    params: IFRNet parameters.
    reader: the evaluation split.
    size: IFRNet size.
    batch_size: images per evaluation batch (a multiple of the device count).
    mesh: the ``"data"`` mesh.
    max_samples: evaluate the first ``max_samples`` triplets only (0 = all).

  Returns:
    ``{"psnr", "psnr_average_baseline", "num_samples"}``.
  """
  n = len(reader) if max_samples <= 0 else min(len(reader), int(max_samples))
  if n == 0:
    raise ValueError(f"{reader.split.name}: no triplets to evaluate")
  fn = _eval_fn(size, mesh)
  sharded = training.batch_sharded(mesh)
  ours, base = [], []
  for start in range(0, n, batch_size):
    idx = np.arange(start, start + batch_size)
    valid = idx < n
    batch = triplets.as_batch(
        [triplets.to_float(reader.triplet(t)) for t in np.where(valid, idx, 0)])
    batch = jax.device_put(batch, sharded)
    m_pred, m_avg = jax.device_get(fn(params, batch))
    ours.append(np.asarray(m_pred)[valid])
    base.append(np.asarray(m_avg)[valid])
  return {"psnr": float(np.mean(psnr(np.concatenate(ours)))),
          "psnr_average_baseline": float(np.mean(psnr(np.concatenate(base)))),
          "num_samples": int(n)}


# ----------------------------------------------------------------------------
# Initialisation and data sources
# ----------------------------------------------------------------------------

def init_params(size: str, seed: int) -> Any:
  """Fresh IFRNet parameters (PyTorch-default uniform init); independent of the input size.

  The draws use an ``"rbg"`` key made from ``seed``: XLA's CPU compiler needs
  about a minute for the ~100 threefry draws of IFRNet, and seconds for rbg.
  """

  def build():
    model = ifrnet.IFRNet(size)
    # numpy, not jnp: a first call under a trace (jax.eval_shape of a train state) would
    # otherwise leave that trace's tracers in the cached function.
    x = np.zeros((1, 16, 32, 3), np.float32)
    t = np.full((1, 1, 1, 1), EMBT, np.float32)
    return xla_options.jit(lambda key: model.init(key, x, x, t)["params"])

  return training.cached(("vfi_init", size), build)(jax.random.key(int(seed), impl="rbg"))


def _check_tree(params: Any, size: str, source: str) -> None:
  want = jax.tree_util.tree_map(lambda s: tuple(s.shape), ifrnet.init_template(size)["params"])
  got = jax.tree_util.tree_map(lambda a: tuple(np.shape(a)), params)
  if jax.tree_util.tree_structure(want) != jax.tree_util.tree_structure(got) or want != got:
    flat_w = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(want)}
    flat_g = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(got)}
    diff = sorted(k for k in set(flat_w) | set(flat_g) if flat_w.get(k) != flat_g.get(k))
    raise ValueError(f"{source}: the weights do not fit IFRNet-{size}; first differences "
                     f"(key: expected vs found): "
                     + "; ".join(f"{k}: {flat_w.get(k)} vs {flat_g.get(k)}" for k in diff[:8]))


def load_init_params(path: str, size: str) -> Any:
  """IFRNet parameters from ``path``.

  Args:
    path: a ``pretrained_io`` directory holding network ``vfi`` (e.g. made by
      ``python -m mono_vifi_jax.convert --kind vfi``, or a previous run's
      ``vfi_weights``), or a PyTorch ``.pth`` (the original
      ``IFRNet_{L,S}_Vimeo90K.pth`` or a Mono-ViFI VFI checkpoint), converted
      on the fly with ``ifrnet_from_torch`` (needs torch).
    size: the IFRNet size the run trains.
  """
  if path.endswith((".pth", ".pt")):
    try:
      import torch  # pylint: disable=import-outside-toplevel
    except ImportError as e:
      raise ImportError(f"{path}: converting a .pth needs PyTorch; install it or convert the file "
                        "once with `python -m mono_vifi_jax.convert --kind vfi`") from e
    obj = torch.load(path, map_location="cpu", weights_only=True)
    stored = obj.get("vfi_scale") if isinstance(obj, Mapping) else None
    if stored is not None and stored != size:
      raise ValueError(f"{path} holds an IFRNet-{stored}, but vfi_size={size!r}")
    params = ifrnet.ifrnet_from_torch(obj, size)["params"]
  else:
    networks, meta = pretrained_io.load_pretrained(path)
    if "vfi" not in networks:
      raise ValueError(f"{path}: no network 'vfi' (has {sorted(networks)})")
    stored = meta.get("vfi_size")
    if stored is not None and stored != size:
      raise ValueError(f"{path} holds an IFRNet-{stored}, but vfi_size={size!r}")
    params = networks["vfi"]["params"]
  _check_tree(params, size, path)
  return params


def open_splits(config, workdir: str
                ) -> Tuple[frame_store.FrameSplit, Optional[frame_store.FrameSplit]]:
  """(train split, eval split or None) of the configured frame store.

  ``dataset="synthetic"`` builds (once) the synthetic world store of size
  ``synthetic_config`` and world ``synthetic_family`` under ``data_dir``
  (default ``<workdir>/data``);
  ``"kitti"``/``"cityscapes"``/``"folder"`` open the frame store at
  ``data_dir`` (the directory ``experiments/build_dataset.py`` printed).
  """
  if config.data.name not in DATASETS:
    raise ValueError(f"config.data.name must be one of {DATASETS}, got {config.data.name!r}")
  if config.data.name == "synthetic":
    from mono_vifi_jax.data import synthetic_tfds  # pylint: disable=import-outside-toplevel
    root = config.data.data_dir or os.path.join(workdir, "data")
    store = synthetic_tfds.prepare(root, config.data.synthetic_config,
                                   family=config.data.synthetic_family).data_dir
  else:
    if not config.data.data_dir:
      raise ValueError(
          f"data.name={config.data.name!r} needs --config.data.data_dir=<frame store directory> "
          "(the directory experiments/build_dataset.py printed)")
    store = config.data.data_dir
  train = frame_store.open_split(store, config.data.train_split)
  evaluation = frame_store.open_split(store,
                                   config.data.eval_split) if config.data.eval_split else None
  return train, evaluation


# ----------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------

def _write_weights(workdir: str, params: Any, config, step: int) -> str:
  """Writes ``<workdir>/vfi_weights`` atomically (replacing an older one)."""
  final = os.path.join(os.path.abspath(workdir), WEIGHTS_DIR)
  tmp = final + ".tmp"
  shutil.rmtree(tmp, ignore_errors=True)
  pretrained_io.save_pretrained(
      tmp, {"vfi": {
          "params": jax.device_get(params)
      }},
      metadata={
          "vfi_size": config.model.size,
          "height": config.data.height,
          "width": config.data.width,
          "step": int(step),
          "dataset": config.data.name,
          "source": "mono_vifi_jax.vfi_training",
          "config_total_steps": int(config.optim.total_steps),
          "config_num_epochs": int(config.optim.num_epochs)
      })
  shutil.rmtree(final, ignore_errors=True)
  os.replace(tmp, final)
  return final


def finished_run(workdir: str, config) -> Optional[Dict[str, Any]]:
  """The result of a finished pre-training in ``workdir`` (weights written at the run's
  last step, and its evaluation when one was made), or None; reads files only."""
  weights = os.path.join(os.path.abspath(workdir), WEIGHTS_DIR)
  meta_path = os.path.join(weights, pretrained_io.METADATA_FILE)
  if not os.path.exists(meta_path):
    return None
  with open(meta_path) as f:
    meta = json.load(f)
  if (meta.get("config_total_steps"), meta.get("config_num_epochs")) != (
      int(config.optim.total_steps), int(config.optim.num_epochs)):
    return None  # written by a run of another length (or by an older version)
  step = meta["step"]
  ev = None
  eval_path = os.path.join(workdir, EVAL_FILE)
  if os.path.exists(eval_path):
    with open(eval_path) as f:
      ev = json.load(f)
  elif config.data.eval_split:
    return None  # interrupted between the weights and the evaluation
  return {"state": None, "total_steps": step, "eval": ev, "weights_dir": weights}



def training_reader(config, train_split: frame_store.FrameSplit):
  """The training triplets: the store's (prev, centre, next), or with
  ``config.data.exact_midframes`` (the built-in world only; not official) the
  exact (t, t + ½, t + 1) of the same train worlds, the 1-frame gap at which
  Mono-ViFI asks the teacher for its virtual frames, rendered at the store's size
  and resized as its frames are; with ``config.loss.flow_weight`` (not official)
  with their exact flows, which supervise IFRNet's."""
  if config.loss.flow_weight and not config.data.exact_midframes:
    raise ValueError(f"config.loss.flow_weight={config.loss.flow_weight} needs exact flows: "
                     "set config.data.exact_midframes=True (the built-in synthetic world)")
  if not config.data.exact_midframes:
    return triplets.TripletReader(train_split, config.data.height, config.data.width,
                                  cache=config.data.cache_frames)
  if config.data.name != "synthetic":
    raise ValueError(f"config.data.exact_midframes needs the built-in synthetic world, not "
                     f"data.name={config.data.name!r}: a video holds no frame between two frames")
  return _exact_midframes(config, "train", cache=True, flows=bool(config.loss.flow_weight))


def eval_reader(config, eval_split: frame_store.FrameSplit):
  """The evaluation triplets: the store's held-out (prev, centre, next), or with
  ``config.data.exact_midframes`` the exact (t, t + ½, t + 1) of the same held-out
  worlds: the teacher is scored at the gap it was trained at and is used at."""
  if not config.data.exact_midframes:
    return triplets.TripletReader(eval_split, config.data.height, config.data.width)
  return _exact_midframes(config, config.data.eval_split)


def _exact_midframes(config, split: str, cache: bool = False,
                     flows: bool = False) -> triplets.SyntheticMidframes:
  """The exact 1-frame-gap triplets of the worlds of ``split`` of the configured store."""
  from mono_vifi_jax.data import synthetic_tfds  # pylint: disable=import-outside-toplevel
  world = synthetic_tfds.world_config(config.data.synthetic_config, config.data.synthetic_family)
  return triplets.SyntheticMidframes(
      world.seeds(split), world.frames_per_sequence - 1, 1.0, config.data.height,
      config.data.width, render_size=(world.height, world.width), family=world.family,
      cache=cache, flows=flows)


def train_vfi(config, workdir: str, *, stop_at: Optional[int] = None,
              root: Optional[str] = None) -> Dict[str, Any]:
  """Pre-trains IFRNet as configured; resumes automatically from ``workdir``.

  Args:
    config: a ``configs/vfi.py`` ConfigDict.
    workdir: run directory: ``config.json``, ``checkpoints/``, ``metrics.jsonl``,
      ``tensorboard/``, and at the end ``vfi_weights/`` and ``eval_vfi.json``.
    stop_at: end this process after step ``stop_at`` (checkpointed), as if it
      were pre-empted; the schedule still spans the full run.
    root: the directory that ``config.json`` stores paths relative to (default:
      ``workdir``; the depth trainer's workdir when this is its teacher).

  Returns:
    ``{"state": VFITrainState, "total_steps": int, "eval": dict or None,
    "weights_dir": str or None}`` (the last two only when the run completed).
  """
  checkpoint.config_changes(workdir, config.to_dict(), root=root)  # refuse before any write
  done = finished_run(workdir, config)
  if done is not None and stop_at is None:
    print(f"{workdir}: the IFRNet pre-training is complete ({done['weights_dir']}); nothing was "
          "changed", flush=True)
    return done
  os.makedirs(workdir, exist_ok=True)
  train_split, eval_split = open_splits(config, workdir)
  mesh = training.make_data_mesh()
  n_dev = mesh.devices.size
  if config.data.batch_size % n_dev:
    raise ValueError(
        f"batch_size {config.data.batch_size} must be a multiple of the {n_dev} devices")
  crop = (int(config.data.crop_height), int(config.data.crop_width))
  fh, fw = ifrnet.internal_size(*crop)
  if fh % ifrnet.INTERNAL_MULTIPLE or fw % ifrnet.INTERNAL_MULTIPLE:
    raise ValueError(
        f"crop {crop[0]}x{crop[1]} gives the IFRNet internal size {fh}x{fw}; both must "
        f"be multiples of {ifrnet.INTERNAL_MULTIPLE}")
  reader = training_reader(config, train_split)
  data = triplets.VFIInput(
      reader, crop=crop, global_batch_size=config.data.batch_size, seed=config.seed,
      process_index=jax.process_index(), process_count=jax.process_count(),
      num_workers=config.data.num_workers, time_reversal=config.data.time_reversal)
  total_steps = int(config.optim.total_steps) or int(config.optim.num_epochs) * data.steps_per_epoch
  step_fn, tx, _ = jit_train_step(config, total_steps, mesh)

  def init():
    params = (load_init_params(config.model.init_weights, config.model.size)
              if config.model.init_weights else init_params(config.model.size, config.seed))
    return create_train_state(params, tx, config.seed)

  # Only shapes and dtypes matter for a restore: no weights are read or drawn.
  template = lambda: jax.eval_shape(
      lambda: create_train_state(init_params(config.model.size, 0), tx, 0))
  ckpt = checkpoint.Checkpointer(workdir, keep=config.keep_checkpoints)
  checkpoint.save_config(workdir, config.to_dict(), step=ckpt.latest_step(), root=root)
  state, latest = training.init_or_restore(ckpt, mesh, init, template)
  start = int(jax.device_get(state.step))
  end = total_steps if stop_at is None else min(total_steps, int(stop_at))

  writer = metric_writer.MetricWriter(workdir, total_steps, initial_step=start, desc="vfi")
  writer.print(f"IFRNet-{config.model.size} on {train_split.name}: {len(train_split)} triplets, "
               f"{data.steps_per_epoch} steps/epoch, steps {start} -> {end} of {total_steps}"
               + (f" (resumed from {latest})" if latest is not None else ""))
  try:
    batches = training.on_devices(data.iterate(start, end), training.batch_sharded(mesh),
                                  keys=data.keys)
    state, _ = training.train_loop(
        state, batches, step_for=lambda _: (f"IFRNet-{config.model.size}", step_fn),
        start=start, end=end, total_steps=total_steps, writer=writer, checkpointer=ckpt,
        cadence=training.Cadence(config.log_every, config.checkpoint_every), prefix="train/")
    step = max(start, end)
    result = {"state": state, "total_steps": total_steps, "eval": None, "weights_dir": None}
    if step < total_steps:
      return result
    result["weights_dir"] = _write_weights(workdir, state.params, config, step)
    writer.print(f"final IFRNet weights: {result['weights_dir']}")
    if eval_split is not None:  # every process takes part in the sharded evaluation
      ev_reader = eval_reader(config, eval_split)
      ev = evaluate_psnr(state.params, ev_reader, size=config.model.size,
                         batch_size=_round_up(config.data.eval_batch_size, n_dev), mesh=mesh,
                         max_samples=config.data.eval_max_samples)
      ev.update(step=step, split=ev_reader.split.name)
      writer.write(step, {k: ev[k] for k in ("psnr", "psnr_average_baseline")}, prefix="eval/")
      writer.print(f"eval on {ev_reader.split.name} ({ev['num_samples']} triplets): PSNR "
                   f"{ev['psnr']:.2f} dB (IFRNet) vs {ev['psnr_average_baseline']:.2f} dB "
                   "(average of the neighbours)")
      if jax.process_index() == 0:
        with open(os.path.join(workdir, EVAL_FILE), "w") as f:
          json.dump(ev, f, indent=2, sort_keys=True)
      result["eval"] = ev
    return result
  finally:
    writer.close()
    ckpt.close()


def _round_up(n: int, k: int) -> int:
  return int(math.ceil(max(int(n), 1) / k) * k)
