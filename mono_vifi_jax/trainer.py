"""``train_and_evaluate(config, workdir)``: the Mono-ViFI training loop.

Sections: data, networks and the frozen teacher, phases, and the loop: the
mesh, state and resume, one jitted step per phase, run by ``training.train_loop``
(compile, logs, NaN checks, checkpoints, end-of-epoch evaluation; shared with
the IFRNet pre-training). ``run.py`` (behind ``experiments/train.py``) calls this.

The run is exactly resumable: the state (step, parameters, BatchNorm
statistics, optimiser, RNG) is checkpointed whole, and every batch is a pure
function of (seed, step), so restarting in the same workdir continues as if
never interrupted.
"""

import dataclasses
import os
from typing import Any, Callable, Dict, List, Sequence, Tuple

import jax
import jax.numpy as jnp
import ml_collections

from mono_vifi_jax import checkpoint as ckpt_lib
from mono_vifi_jax import metric_writer, mono_vifi, pretrained_io, training
from mono_vifi_jax import train_step as ts
from mono_vifi_jax.data import batching, frame_store
from mono_vifi_jax.models import pose as pose_lib


# ---------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------

def open_dataset(config: ml_collections.ConfigDict, workdir: str, split: str):
  """The ``FrameSplit`` of ``split`` for ``config.data`` (building the synthetic world of
  ``synthetic_config``'s size and ``synthetic_family``'s world if absent)."""
  ds = config.data
  if ds.name == "synthetic":
    from mono_vifi_jax.data import synthetic_tfds  # pylint: disable=import-outside-toplevel
    root = ds.data_dir or os.path.join(workdir, "data")
    builder = synthetic_tfds.prepare(root, ds.synthetic_config, family=ds.synthetic_family)
    return frame_store.open_split(builder.data_dir, split)
  if not ds.store_dir:
    raise ValueError(
        f"config.data.store_dir is empty for dataset {ds.name!r}: build the store once "
        "with `python experiments/build_dataset.py` and pass its directory")
  return frame_store.open_split(ds.store_dir, split)


def virtual_frame_source(config: ml_collections.ConfigDict, split: frame_store.FrameSplit):
  """The source of the batches' exact ``frames_virtual`` when ``config.loss.virtual_frames``
  is not ``"teacher"`` (the built-in synthetic world only; not official), else None."""
  if config.loss.virtual_frames == "teacher":
    return None
  if config.data.name != "synthetic":
    raise ValueError(f"config.loss.virtual_frames={config.loss.virtual_frames!r} needs the "
                     f"built-in synthetic world, not data.name={config.data.name!r}: a video "
                     "holds no frame between two frames")
  from mono_vifi_jax.data import synthetic_tfds  # pylint: disable=import-outside-toplevel
  source = synthetic_tfds.VirtualFrames(config.data.synthetic_family)
  source.check(frame_store.read_frame(split, 0))
  return source


# ---------------------------------------------------------------------------
# Networks and the frozen teacher
# ---------------------------------------------------------------------------

def load_vfi(config: ml_collections.ConfigDict, nets: mono_vifi.Networks, fresh: Dict[str, Any]):
  """The teacher's variables: from ``config.teacher.weights`` (a pretrained dir), or fresh
  (``config.teacher.allow_random``)."""
  if config.teacher.weights:
    networks, meta = pretrained_io.load_pretrained(config.teacher.weights)
    if "vfi" not in networks:
      raise ValueError(f"{config.teacher.weights}: has no 'vfi' network (has {sorted(networks)})")
    size = meta.get("vfi_size")
    if size and size != nets.vfi.size:
      raise ValueError(
          f"{config.teacher.weights}: holds an IFRNet-{size}, but config.teacher.size is "
          f"{nets.vfi.size!r}")
    return networks["vfi"]
  if not config.teacher.allow_random:
    raise ValueError(
        "config.teacher.weights is empty: pre-train IFRNet with experiments/train_vfi.py (or "
        "convert official weights) and pass the directory, or set "
        "--config.teacher.allow_random=True for a smoke test")
  return fresh["vfi"]


def initial_variables(config: ml_collections.ConfigDict, nets: mono_vifi.Networks, rng):
  """Fresh variables, overwritten by ``config.model.init_weights`` (any subset of the networks).

  ``config.model.init_pose_translation`` (when set) starts the pose decoder from that
  constant motion (``models.pose.constant_motion_params``; with
  ``config.model.init_pose_keep_kernel`` that motion is added to the untrained
  decoder's output) before the weights are loaded, so loaded pose weights win.
  """
  prior = tuple(config.model.init_pose_translation)
  if prior and len(prior) != 3:
    raise ValueError(
        f"config.model.init_pose_translation must be empty or (tx, ty, tz), got {prior!r}")
  variables = nets.init(rng, config.data.height, config.data.width)
  if prior:
    pose = variables["pose"]
    variables["pose"] = {**pose, "params": pose_lib.constant_motion_params(
        pose["params"], prior, keep_kernel=bool(config.model.init_pose_keep_kernel))}
  if config.model.init_weights:
    loaded, _ = pretrained_io.load_pretrained(config.model.init_weights)
    for name, value in loaded.items():
      if name in variables and name != "vfi":
        ref = jax.tree_util.tree_structure(variables[name])
        if jax.tree_util.tree_structure(value) != ref:
          raise ValueError(f"{config.model.init_weights}: network {name!r} does not fit the "
                           f"{config.model.backbone} model")
        variables[name] = value
  variables["vfi"] = load_vfi(config, nets, variables)
  return variables


def build_networks(config: ml_collections.ConfigDict) -> mono_vifi.Networks:
  """The networks of ``config.model.backbone`` at ``config.data.height × config.data.width``."""
  dtypes = {"float32": None, "bfloat16": jnp.bfloat16}
  if config.model.dtype not in dtypes:
    raise ValueError(
        f"config.model.dtype must be one of {sorted(dtypes)}, got {config.model.dtype!r}")
  return mono_vifi.Networks.build(
      config.model.backbone,
      height=config.data.height,
      width=config.data.width,
      vfi_size=config.teacher.size,
      dtype=dtypes[config.model.dtype],
      use_pi=config.model.use_pi)


# ---------------------------------------------------------------------------
# Phases
# ---------------------------------------------------------------------------

# What a phase may do to the parameters when it starts (``config.phases.<name>.init``).
PHASE_INITS = {"multi_from_single": mono_vifi.multi_from_single}


@dataclasses.dataclass(frozen=True)
class Phase:
  """One stage of a run: from step ``start`` until the next phase starts.

  Attributes:
    name: its key in ``config.phases``.
    objective: a key of ``mono_vifi.OBJECTIVES``.
    start: its first step.
    lr: a constant learning rate, or 0 for ``config.optim.lr`` with its decay.
    lr_scales: ``((network, multiplier), ...)`` of that rate.
    init: a key of ``PHASE_INITS`` applied to the parameters at ``start``, or "".
    strides: the frame gaps of its triplets (``frame_store.with_strides``).
  """
  name: str
  objective: str
  start: int
  lr: float = 0.0
  lr_scales: Tuple[Tuple[str, float], ...] = ()
  init: str = ""
  strides: Tuple[int, ...] = (1,)

  @property
  def step_key(self):
    """Phases with the same key train alike and share one compiled step."""
    return (self.objective, self.lr_scales)

  def describe(self) -> str:
    rate = f"lr {self.lr:g}" if self.lr > 0 else "config.optim.lr and its decay"
    scales = "".join(f", {n} at {m:g}x" for n, m in self.lr_scales)
    gaps = "" if self.strides == (1,) else f", triplets {self.strides} frames apart"
    return f"the {self.objective} objective at {rate}{scales}{gaps}"


def phases(config: ml_collections.ConfigDict) -> List[Phase]:
  """``config.phases`` as ``Phase``s in the order of their starts (``ValueError`` for a bad one)."""
  out = []
  for name, p in config.phases.items():
    where = f"config.phases.{name}"
    if p.objective not in mono_vifi.OBJECTIVES:
      raise ValueError(f"{where}.objective must be one of {sorted(mono_vifi.OBJECTIVES)}, got "
                       f"{p.objective!r}")
    if p.init and p.init not in PHASE_INITS:
      raise ValueError(f"{where}.init must be '' or one of {sorted(PHASE_INITS)}, got {p.init!r}")
    scales = tuple(sorted((str(k), float(v)) for k, v in dict(p.lr_scales).items()))
    unknown = [k for k, _ in scales if k not in mono_vifi.TRAINED]
    if unknown:
      raise ValueError(f"{where}.lr_scales names {unknown}, not trained networks "
                       f"{list(mono_vifi.TRAINED)}")
    if p.lr < 0:
      raise ValueError(f"{where}.lr must be >= 0 (0: config.optim.lr), got {p.lr}")
    strides = tuple(sorted(int(v) for v in p.get("strides", (1,))))
    if not strides or strides[0] < 1 or len(set(strides)) != len(strides):
      raise ValueError(f"{where}.strides must be distinct frame gaps >= 1, got {strides}")
    out.append(Phase(name, p.objective, int(p.start), float(p.lr), scales, p.init, strides))
  out.sort(key=lambda p: p.start)
  if not out or out[0].start != 0:
    raise ValueError(f"config.phases: the first phase must start at step 0, got "
                     f"{[(p.name, p.start) for p in out]}")
  starts = [p.start for p in out]
  if len(set(starts)) != len(starts):
    raise ValueError(f"config.phases: two phases start at the same step: "
                     f"{[(p.name, p.start) for p in out]}")
  return out


def phase_at(run_phases: Sequence[Phase], step: int) -> Phase:
  """The phase that step ``step`` belongs to."""
  return [p for p in run_phases if p.start <= step][-1]


def phase_schedule(run_phases: Sequence[Phase], main: Callable[[Any], Any]) -> Callable[[Any], Any]:
  """The learning rate of each step: its phase's constant ``lr``, or ``main(step)``."""
  if all(p.lr == 0 for p in run_phases):
    return main

  def schedule(step):
    lr = main(step)
    for p, end in zip(run_phases, [q.start for q in run_phases[1:]] + [None]):
      if p.lr > 0:
        inside = step >= p.start if end is None else (step >= p.start) & (step < end)
        lr = jnp.where(inside, jnp.float32(p.lr), lr)
    return lr
  return schedule


def phase_batches(run_phases: Sequence[Phase], pipes, start: int, end: int):
  """The host batches of steps ``start .. end - 1``, each from its phase's pipeline.

  ``pipes`` maps a phase's ``strides`` to its ``batching.TrainPipeline``; a batch is a
  pure function of the step, so a resumed run yields the batches of an unbroken one.
  """
  for p, p_end in zip(run_phases, [q.start for q in run_phases[1:]] + [end]):
    lo, hi = max(start, p.start), min(p_end, end)
    if hi > lo:
      yield from pipes[p.strides].iterate(lo, hi - lo)


def loss_options(config: ml_collections.ConfigDict) -> Dict[str, Any]:
  """``train_step``'s keyword arguments of the objective, from ``config.loss``."""
  mono_vifi.loss_selection(config.loss.virtual_targets, config.loss.multi_frame,
                           config.loss.use_affine)  # refuses a combination that does not exist
  if config.loss.virtual_pose not in mono_vifi.VIRTUAL_POSES:
    raise ValueError(f"config.loss.virtual_pose must be one of {mono_vifi.VIRTUAL_POSES}, got "
                     f"{config.loss.virtual_pose!r}")
  if config.loss.sadc_mask not in mono_vifi.SADC_MASKS:
    raise ValueError(f"config.loss.sadc_mask must be one of {mono_vifi.SADC_MASKS}, got "
                     f"{config.loss.sadc_mask!r}")
  if config.loss.virtual_frames not in mono_vifi.VIRTUAL_FRAMES:
    raise ValueError(f"config.loss.virtual_frames must be one of {mono_vifi.VIRTUAL_FRAMES}, "
                     f"got {config.loss.virtual_frames!r}")
  ground_weight = float(config.loss.ground_weight)
  if ground_weight < 0:
    raise ValueError(f"config.loss.ground_weight must be >= 0 (0: off), got {ground_weight}")
  levels = config.loss.photometric_levels
  if isinstance(levels, bool) or not isinstance(levels, int) or levels < 1:
    raise ValueError(f"config.loss.photometric_levels must be an integer >= 1 (1: off), got "
                     f"{levels!r}")
  pooled = 2 ** (levels - 1)
  if config.data.height % pooled or config.data.width % pooled:
    raise ValueError(f"config.loss.photometric_levels={levels} pools by {pooled}, which does not "
                     f"divide the image size {config.data.height}x{config.data.width}")
  return {"lamda": config.loss.lamda, "use_affine": config.loss.use_affine,
          "smoothness_weight": config.loss.smoothness_weight,
          "objective_options": {"virtual_targets": config.loss.virtual_targets,
                                "multi_frame": config.loss.multi_frame,
                                "virtual_pose": config.loss.virtual_pose,
                                "sadc_mask": config.loss.sadc_mask,
                                "virtual_frames": config.loss.virtual_frames,
                                "ground_weight": ground_weight,
                                "photometric_levels": levels}}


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
      each ``config.evals.every_epochs`` epochs, every ``config.evals.every_steps``
      steps (if > 0) and at the end.

  Returns:
    (final state, last logged metrics).
  """
  workdir = os.path.abspath(workdir)
  ckpt_lib.config_changes(workdir, config.to_dict())  # refuse a changed config before any write

  # Data.
  split = open_dataset(config, workdir, config.data.train_split)
  run_phases = phases(config)
  between = virtual_frame_source(config, split)
  # One pipeline per set of triplet strides; stride 1's sets the epoch length.
  pipes = {}
  for strides in [(1,)] + [p.strides for p in run_phases]:
    if strides not in pipes:
      pipes[strides] = batching.TrainPipeline(
          frame_store.with_strides(split, strides),
          height=config.data.height,
          width=config.data.width,
          global_batch_size=config.data.batch_size,
          seed=config.seed,
          process_index=jax.process_index(),
          process_count=jax.process_count(),
          use_affine=config.loss.use_affine,
          shared_color_jitter=config.data.shared_color_jitter,
          virtual_frames=between,
          num_workers=config.data.num_workers or None)
  steps_per_epoch = pipes[(1,)].steps_per_epoch
  total_steps = (config.optim.total_steps if config.optim.total_steps > 0 else
                 steps_per_epoch * config.optim.num_epochs)

  # Networks, state, mesh.
  nets = build_networks(config)
  tx = ts.make_optimizer(config.optim.lr, weight_decay=config.optim.weight_decay)
  schedule = phase_schedule(run_phases, ts.step_decay_schedule(
      config.optim.lr, steps_per_epoch, list(config.optim.decay_epochs)))
  mesh = training.make_data_mesh()
  if config.data.batch_size % jax.device_count():
    raise ValueError(f"config.data.batch_size={config.data.batch_size} is not divisible by the "
                     f"{jax.device_count()} devices")
  rng = jax.random.PRNGKey(config.seed)
  init_rng, state_rng = jax.random.split(rng)
  # Built before anything is written: bad weights or teacher settings fail here.
  fresh = ts.create_train_state(initial_variables(config, nets, init_rng), state_rng, tx)

  checkpointer = ckpt_lib.Checkpointer(workdir, keep=config.keep_checkpoints)
  ckpt_lib.save_config(workdir, config.to_dict(), step=checkpointer.latest_step())
  state, _ = training.init_or_restore(checkpointer, mesh, lambda: fresh)
  fresh = None  # the run holds the replicated copy
  start = int(jax.device_get(state.step))

  # One jitted step per phase (phases that train alike share it). Only the
  # Mono-ViFI objective sees the shared encoder twice (docs/conventions.md §2).
  step_fns = {}
  for p in run_phases:
    if p.step_key not in step_fns:
      step_fns[p.step_key] = ts.jit_train_step(
          mesh=mesh, nets=nets, tx=tx, schedule=schedule, clip_norm=config.optim.clip_norm,
          encoder_double_update=config.optim.encoder_double_update and p.objective == "mono_vifi",
          objective=mono_vifi.OBJECTIVES[p.objective], lr_scales=dict(p.lr_scales) or None,
          **loss_options(config))

  writer = metric_writer.MetricWriter(workdir, total_steps, start)
  writer.print(
      f"training {total_steps} steps ({steps_per_epoch} per epoch, batch "
      f"{config.data.batch_size}, {config.data.height}x{config.data.width}) on "
      f"{jax.device_count()} "
      f"{jax.devices()[0].platform} device(s); starting at step {start}")
  for p, end in zip(run_phases, [q.start for q in run_phases[1:]] + [total_steps]):
    if end > start and p.start < total_steps:
      writer.print(f"steps {p.start}-{min(end, total_steps)}: phase {p.name!r}, {p.describe()}")

  def step_for(step):
    p = phase_at(run_phases, step)
    return p.objective, step_fns[p.step_key]

  def before_step(step, state):
    p = phase_at(run_phases, step)
    if step == p.start and p.init:
      state = training.replicate(
          jax.device_get(state.replace(params=PHASE_INITS[p.init](state.params))), mesh)
      writer.print(f"step {step}: phase {p.name!r} starts with {p.init} "
                   f"(config.phases.{p.name}.init)")
    return state

  cadence = training.Cadence(
      log_every=config.log_every, checkpoint_every=config.checkpoint_every,
      steps_per_epoch=steps_per_epoch, eval_every_steps=config.evals.every_steps,
      eval_every_epochs=config.evals.every_epochs)
  try:
    batches = training.on_devices(phase_batches(run_phases, pipes, start, total_steps),
                                  training.batch_sharded(mesh), keys=mono_vifi.BATCH_KEYS)
    state, last = training.train_loop(
        state, batches, step_for=step_for, start=start, end=total_steps, total_steps=total_steps,
        cadence=cadence, writer=writer, checkpointer=checkpointer, before_step=before_step,
        evaluate=None if evaluate_fn is None else lambda s, done: evaluate_fn(s, nets, done))
  finally:
    writer.close()
    for pipe in pipes.values():
      pipe.close()
    checkpointer.close()
  return state, last
