"""``train_and_evaluate(config, workdir)``: the Mono-ViFI training loop.

Sections: data, networks and the frozen teacher, mesh and state, resume, the
loop (step, logs, NaN checks, checkpoints, end-of-epoch evaluation), and the
final pictures. ``experiments/train.py`` only parses flags and calls this.

The run is exactly resumable: the state (step, parameters, BatchNorm
statistics, optimiser, RNG) is checkpointed whole, and every batch is a pure
function of (seed, step), so restarting in the same workdir continues as if
never interrupted.
"""

import collections
import os
import time
from typing import Any, Deque, Dict, Iterator, Tuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from mono_vifi_jax import checkpoint as ckpt_lib
from mono_vifi_jax import metric_writer, mono_vifi, pretrained_io
from mono_vifi_jax import train_step as ts
from mono_vifi_jax.data import pipeline as data_pipeline
from mono_vifi_jax.models import pose as pose_lib


# ---------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------

def open_dataset(config: ml_collections.ConfigDict, workdir: str, split: str):
  """The ``FrameSplit`` of ``split`` for ``config.dataset`` (building the synthetic world if absent)."""
  ds = config.dataset
  if ds.name == "synthetic":
    from mono_vifi_jax.data import synthetic_tfds  # pylint: disable=import-outside-toplevel
    root = ds.data_dir or os.path.join(workdir, "data")
    builder = synthetic_tfds.prepare(root, ds.synthetic_config)
    return data_pipeline.open_split(builder.data_dir, split)
  if not ds.store_dir:
    raise ValueError(f"config.dataset.store_dir is empty for dataset {ds.name!r}: build the store once "
                     "with `python experiments/build_dataset.py` and pass its directory")
  return data_pipeline.open_split(ds.store_dir, split)


def _global_batch(local: Dict[str, np.ndarray], sharding) -> Dict[str, jax.Array]:
  """Host-local numpy batch -> global arrays sharded along the batch axis."""
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(local[k]))
          for k in mono_vifi.BATCH_KEYS if k in local}


def on_devices(batches: Iterator[Dict[str, np.ndarray]], sharding,
               ahead: int = 1) -> Iterator[Dict[str, jax.Array]]:
  """Host batches -> global device batches, ``ahead`` copies in flight (double buffering).

  Each batch's host-to-device copy is started ``ahead`` batches before it is
  handed out, so with asynchronous dispatch the copy of the next batch
  overlaps the step running on the current one, also when the loop waits for
  a step's metrics. The batches and their order are unchanged.
  """
  queue: Deque[Dict[str, jax.Array]] = collections.deque()
  for local in batches:
    queue.append(_global_batch(local, sharding))
    if len(queue) > ahead:
      yield queue.popleft()
  while queue:
    yield queue.popleft()


# ---------------------------------------------------------------------------
# Networks and the frozen teacher
# ---------------------------------------------------------------------------

def load_vfi(config: ml_collections.ConfigDict, nets: mono_vifi.Networks, fresh: Dict[str, Any]):
  """The teacher's variables: from ``config.vfi_weights`` (a pretrained dir), or fresh with a warning."""
  if config.vfi_weights:
    networks, meta = pretrained_io.load_pretrained(config.vfi_weights)
    if "vfi" not in networks:
      raise ValueError(f"{config.vfi_weights}: has no 'vfi' network (has {sorted(networks)})")
    size = meta.get("vfi_size")
    if size and size != nets.vfi.size:
      raise ValueError(f"{config.vfi_weights}: holds an IFRNet-{size}, but config.vfi_size is "
                       f"{nets.vfi.size!r}")
    return networks["vfi"]
  if not config.allow_random_vfi:
    raise ValueError("config.vfi_weights is empty: pre-train IFRNet with experiments/train_vfi.py (or "
                     "convert official weights) and pass the directory, or set "
                     "--config.allow_random_vfi=True for a smoke test")
  return fresh["vfi"]


def initial_variables(config: ml_collections.ConfigDict, nets: mono_vifi.Networks, rng):
  """Fresh variables, overwritten by ``config.init_weights`` (any subset of the networks).

  ``config.init_pose_translation`` (when set) starts the pose decoder from that
  constant motion (``models.pose.constant_motion_params``) before the weights
  are loaded, so loaded pose weights win.
  """
  prior = tuple(config.get("init_pose_translation", ()))
  if prior and len(prior) != 3:
    raise ValueError(f"config.init_pose_translation must be empty or (tx, ty, tz), got {prior!r}")
  variables = nets.init(rng, config.height, config.width)
  if prior:
    pose = variables["pose"]
    variables["pose"] = {**pose, "params": pose_lib.constant_motion_params(pose["params"], prior)}
  if config.init_weights:
    loaded, _ = pretrained_io.load_pretrained(config.init_weights)
    for name, value in loaded.items():
      if name in variables and name != "vfi":
        ref = jax.tree_util.tree_structure(variables[name])
        if jax.tree_util.tree_structure(value) != ref:
          raise ValueError(f"{config.init_weights}: network {name!r} does not fit the "
                           f"{config.backbone} model")
        variables[name] = value
  variables["vfi"] = load_vfi(config, nets, variables)
  return variables


def build_networks(config: ml_collections.ConfigDict) -> mono_vifi.Networks:
  """The networks of ``config.backbone`` at ``config.height × config.width``."""
  dtypes = {"float32": None, "bfloat16": jnp.bfloat16}
  if config.dtype not in dtypes:
    raise ValueError(f"config.dtype must be one of {sorted(dtypes)}, got {config.dtype!r}")
  return mono_vifi.Networks.build(config.backbone, height=config.height, width=config.width,
                                  vfi_size=config.vfi_size, dtype=dtypes[config.dtype],
                                  use_pi=config.use_pi)


# ---------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------

def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str,
                       evaluate_fn=None) -> Tuple[ts.TrainState, Dict[str, float]]:
  """Trains (resuming from ``workdir`` if it holds a checkpoint) and evaluates.

  Args:
    config: see ``configs/common.py``.
    workdir: run directory: config.json, checkpoints/, metrics.jsonl,
      tensorboard/, pictures.
    evaluate_fn: optional ``f(state, nets, step) -> {name: value}`` run at the end of
      each ``config.eval_every_epochs`` epochs, every ``config.eval_every_steps``
      steps (if > 0) and at the end.

  Returns:
    (final state, last logged metrics).
  """
  workdir = os.path.abspath(workdir)
  ckpt_lib.config_changes(workdir, config.to_dict())  # refuse a changed config before any write

  # Data.
  split = open_dataset(config, workdir, config.dataset.train_split)
  pipe = data_pipeline.TrainPipeline(
      split, height=config.height, width=config.width, global_batch_size=config.batch_size,
      seed=config.seed, process_index=jax.process_index(), process_count=jax.process_count(),
      use_affine=config.use_affine, shared_color_jitter=config.shared_color_jitter,
      num_workers=config.num_workers or None)
  steps_per_epoch = pipe.steps_per_epoch
  total_steps = config.total_steps if config.total_steps > 0 else steps_per_epoch * config.num_epochs

  # Networks, state, mesh.
  nets = build_networks(config)
  tx = ts.make_optimizer(config.lr, weight_decay=config.weight_decay)
  warmup = config.get("warmup_monocular_steps", 0)
  depth_lr_scale = config.get("warmup_depth_lr_scale", 1.0)
  schedule = ts.warmup_schedule(
      ts.step_decay_schedule(config.lr, steps_per_epoch, list(config.decay_epochs)), warmup,
      config.get("warmup_lr", config.lr))
  mesh = ts.make_data_mesh()
  batch_sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
  if config.batch_size % jax.device_count():
    raise ValueError(f"config.batch_size={config.batch_size} is not divisible by the "
                     f"{jax.device_count()} devices")
  rng = jax.random.PRNGKey(config.seed)
  init_rng, state_rng = jax.random.split(rng)
  state = ts.create_train_state(initial_variables(config, nets, init_rng), state_rng, tx)
  state = ts.replicate(jax.device_get(state), mesh)

  checkpointer = ckpt_lib.Checkpointer(workdir, keep=config.keep_checkpoints)
  ckpt_lib.save_config(workdir, config.to_dict(), step=checkpointer.latest_step())
  if checkpointer.latest_step() is not None:
    state = checkpointer.restore(state)
  start = int(jax.device_get(state.step))

  # One jitted step per objective: the monocular warm-up (if any), then Mono-ViFI.
  # Only the Mono-ViFI objective sees the shared encoder twice (docs/conventions.md §2).
  step_fns = {objective: ts.jit_train_step(
      mesh=mesh, nets=nets, tx=tx, schedule=schedule, clip_norm=config.clip_norm,
      encoder_double_update=config.encoder_double_update and objective == "mono_vifi",
      lamda=config.lamda, use_affine=config.use_affine,
      smoothness_weight=config.smoothness_weight, objective=mono_vifi.OBJECTIVES[objective],
      lr_scales=({"depth": depth_lr_scale} if objective == "monocular" and depth_lr_scale != 1.0
                 else None)) for objective in ("monocular", "mono_vifi")}
  objective_of = lambda step: "monocular" if step < warmup else "mono_vifi"

  writer = metric_writer.MetricWriter(workdir, total_steps, start)
  writer.print(f"training {total_steps} steps ({steps_per_epoch} per epoch, batch "
               f"{config.batch_size}, {config.height}x{config.width}) on {jax.device_count()} "
               f"{jax.devices()[0].platform} device(s); starting at step {start}")
  last: Dict[str, float] = {}
  if warmup > start:
    writer.print(f"steps {start}-{min(warmup, total_steps)}: monocular warm-up at lr "
                 f"{config.get('warmup_lr', config.lr):g} (config.warmup_monocular_steps), depth "
                 f"decoder at {depth_lr_scale:g}x that rate")
  metrics = None
  compiled = {}
  try:
    batches = on_devices(pipe.iterate(start, total_steps - start), batch_sharding)
    for step, batch in zip(range(start, total_steps), batches):
      objective = objective_of(step)
      if step == warmup > 0 and config.get("warmup_init_multi_from_single", False):
        state = ts.replicate(jax.device_get(
            state.replace(params=mono_vifi.multi_from_single(state.params))), mesh)
        writer.print(f"step {step}: the multi-frame decoder and fusion start as the single-frame "
                     "model (config.warmup_init_multi_from_single)")
      if objective not in compiled:
        t_compile = time.time()
        compiled[objective] = step_fns[objective].lower(state, batch).compile()
        writer.print(f"compiled the {objective} train step in {time.time() - t_compile:.1f} s")
        ts.host_barrier(f"train_step_compiled_{objective}")
      state, metrics = compiled[objective](state, batch)
      done = step + 1
      end_of_epoch = done % steps_per_epoch == 0
      save_now = done % config.checkpoint_every == 0 or end_of_epoch or done == total_steps
      if done % config.log_every == 0 or save_now or done == start + 1:
        last = metric_writer.to_host_scalars(metrics)
        metric_writer.check_finite(last, done)
        last.update(writer.progress(done, last["loss"]))
        writer.write(done, last)
      if save_now:
        checkpointer.save(done, state)
      if evaluate_fn is not None and (
          done == total_steps
          or (config.get("eval_every_steps", 0) > 0 and done % config.eval_every_steps == 0)
          or (end_of_epoch and (done // steps_per_epoch) % config.eval_every_epochs == 0)):
        results = evaluate_fn(state, nets, done)
        writer.write(done, results, prefix="eval/")
        writer.print(f"step {done}: " + ", ".join(f"{k} {v:.4f}" for k, v in results.items()))
  finally:
    writer.close()
    pipe.close()
    checkpointer.close()
  return state, last
