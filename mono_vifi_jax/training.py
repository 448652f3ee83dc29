"""The training library both trainers are built on: placement, optimiser pieces and the loop.

``trainer.train_and_evaluate`` (Mono-ViFI, via ``train_step``) and
``vfi_training.train_vfi`` (the IFRNet teacher's pre-training) each bring their
own state, step function, batches and evaluation; everything they share is
here, once:

* Placement: the one-axis ``"data"`` mesh, replicated and batch-sharded
  shardings, ``replicate`` (host state → replicated global arrays) and
  ``on_devices`` (host batches → batch-sharded global arrays, copied one step
  ahead); ``host_barrier`` for multi-process starts.
* Optimiser pieces: ``adamw`` (``torch.optim.AdamW``), the pieces of
  ``torch.nn.utils.clip_grad_norm_`` (``sq_norm``, ``clip_coefficient``) and the
  plain clip ``clip_grad_norm``. The depth trainer composes them in
  ``train_step.apply_gradients`` (its encoder counted and updated twice, per-network
  rate multipliers); IFRNet uses them as they are.
* The loop: ``init_or_restore`` (the fresh state, or the latest checkpoint)
  and ``train_loop`` (compile, step, log, NaN check, checkpoint, evaluate, on
  a ``Cadence``).
* ``cached``: jitted functions (with what they close over) by key, shared by
  the runs of one process.

Conventions: a step function is ``(state, batch) -> (state, metrics)``, jitted
with the state replicated (and donated) and the batch sharded along axis 0;
``metrics`` holds scalar arrays, one of them ``"loss"``. Steps are counted as
completed updates: after the update of step index ``s`` (0-based), ``done = s + 1``.
"""

import collections
import dataclasses
from typing import (Any, Callable, Deque, Dict, Hashable, Iterator, Mapping, Optional, Sequence,
                    Tuple)

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mono_vifi_jax import metric_writer, xla_options

Array = jax.Array
PyTree = Any
StepFn = Callable[[PyTree, Mapping[str, Array]], Tuple[PyTree, Dict[str, Array]]]

CLIP_EPS = 1e-6  # torch clip_grad_norm_: coef = max_norm / (norm + 1e-6)


# ---------------------------------------------------------------------------
# Placement
# ---------------------------------------------------------------------------

def make_data_mesh(devices: Optional[Sequence[Any]] = None) -> jax.sharding.Mesh:
  """A one-axis ``"data"`` mesh over ``devices`` (default: all), in GSPMD's auto mode.

  Auto axis types let XLA propagate shardings through the step (the batch is
  sharded on its first axis, everything else replicated) without per-op
  sharding annotations.
  """
  devices = jax.devices() if devices is None else list(devices)
  return jax.make_mesh((len(devices),), ("data",), devices=devices,
                       axis_types=(jax.sharding.AxisType.Auto,))


def replicated(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
  """The sharding of the state: a full copy on every device of ``mesh``."""
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def batch_sharded(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
  """The sharding of a batch: axis 0 split over the mesh's ``"data"`` axis."""
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))


def replicate(tree: PyTree, mesh: jax.sharding.Mesh) -> PyTree:
  """Places a host pytree (identical on every process) fully replicated on ``mesh``.

  Unlike ``jax.device_put``, this needs no cross-process check, so processes
  that reach it at different times (one still compiling) do not time out.
  """
  sharding = replicated(mesh)
  return jax.tree_util.tree_map(
      lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), tree)


def global_batch(local: Mapping[str, np.ndarray], sharding,
                 keys: Optional[Sequence[str]] = None) -> Dict[str, Array]:
  """This process's share of a batch (``[B / processes, ...]`` arrays) → global arrays.

  Args:
    local: the host batch.
    sharding: ``batch_sharded(mesh)``.
    keys: the keys the step reads (default: all); others (host bookkeeping such
      as sample indices or masks) are dropped.
  """
  keys = list(local) if keys is None else [k for k in keys if k in local]
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(local[k])) for k in keys}


def on_devices(batches: Iterator[Mapping[str, np.ndarray]], sharding,
               keys: Optional[Sequence[str]] = None, ahead: int = 1) -> Iterator[Dict[str, Array]]:
  """Host batches → global device batches (``global_batch``), ``ahead`` copies in flight.

  Each batch's host-to-device copy is started ``ahead`` batches before it is
  handed out, so with asynchronous dispatch the copy of the next batch
  overlaps the step running on the current one, also when the loop waits for
  a step's metrics. The batches and their order are unchanged.
  """
  queue: Deque[Dict[str, Array]] = collections.deque()
  for local in batches:
    queue.append(global_batch(local, sharding, keys))
    if len(queue) > ahead:
      yield queue.popleft()
  while queue:
    yield queue.popleft()


def host_barrier(name: str, timeout_s: float = 3600.0) -> None:
  """Waits until every process reaches ``name`` (a no-op with one process).

  Used after compiling the step: the first collective of a CPU (gloo) job
  times out after 30 s if one process is still compiling.
  """
  if jax.process_count() == 1:
    return
  from jax._src import distributed  # pylint: disable=import-outside-toplevel
  distributed.global_state.client.wait_at_barrier(name, int(timeout_s * 1000))


# ---------------------------------------------------------------------------
# Optimiser pieces (PyTorch's AdamW and clip_grad_norm_)
# ---------------------------------------------------------------------------

def adamw(learning_rate: Any, b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8,
          weight_decay: float = 1e-2, injectable: bool = False) -> optax.GradientTransformation:
  """``torch.optim.AdamW``.

  optax's ``adamw`` equals PyTorch's here: ``p ← p − lr·(m̂/(√v̂ + eps) + wd·p)``,
  i.e. decoupled decay ``p·(1 − lr·wd)`` on every parameter (biases,
  BatchNorm and PReLU slopes included), with the bias-corrected moments.

  Args:
    learning_rate: a float, or a schedule ``f(count)`` (update ``k`` uses ``f(k)``).
    b1, b2, eps, weight_decay: as PyTorch's.
    injectable: make the rate a hyper-parameter of the state
      (``optax.inject_hyperparams``) that the caller sets before each update
      (``set_learning_rate``): the depth trainer does, so that its second
      encoder update per step does not advance the schedule.
  """
  factory = optax.inject_hyperparams(optax.adamw) if injectable else optax.adamw
  return factory(learning_rate=learning_rate, b1=b1, b2=b2, eps=eps, weight_decay=weight_decay)


def set_learning_rate(opt_state, lr: Array):
  """The state of an ``adamw(..., injectable=True)`` with its rate set to ``lr``."""
  hp = dict(opt_state.hyperparams)
  hp["learning_rate"] = jnp.asarray(lr, jnp.float32)
  return opt_state._replace(hyperparams=hp)


def sq_norm(tree: PyTree) -> Array:
  """``Σ x²`` over every leaf, in float32 (the square of the global L2 norm)."""
  return sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree_util.tree_leaves(tree))


def clip_coefficient(norm: Array, max_norm: float) -> Array:
  """``clip_grad_norm_``'s scale of the gradients: ``min(1, max_norm / (norm + 1e-6))``."""
  return jnp.minimum(max_norm / (norm + CLIP_EPS), 1.0)


def clip_grad_norm(grads: PyTree, max_norm: float) -> Tuple[PyTree, Array]:
  """``torch.nn.utils.clip_grad_norm_`` of a parameter list holding every leaf once.

  Returns:
    ``(clipped grads, ‖g‖)``: the global L2 norm before clipping.
  """
  norm = jnp.sqrt(sq_norm(grads))
  coef = clip_coefficient(norm, max_norm)
  return jax.tree_util.tree_map(lambda g: g * coef.astype(g.dtype), grads), norm


# ---------------------------------------------------------------------------
# Compiled functions shared by the runs of a process
# ---------------------------------------------------------------------------

# Jitted functions (or tuples holding them) by key. JAX keeps the compilations of a
# jitted function object (also of its ``lower(...).compile()``), so runs in one process
# that ask for the same key (tests, a resume after ``stop_at``, a teacher pre-trained
# before the depth run) compile once.
_CACHE: Dict[Hashable, Any] = {}


def cached(key: Hashable, build: Callable[[], Any]) -> Any:
  """``build()`` the first time ``key`` is asked for, the same object after.

  ``key`` must hold everything ``build`` closes over (hyper-parameters, model
  size, mesh): two builds with one key must give the same function.
  """
  if key not in _CACHE:
    _CACHE[key] = build()
  return _CACHE[key]


# ---------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Cadence:
  """When ``train_loop`` logs, checkpoints and evaluates, in completed steps ``done``.

  Attributes:
    log_every: log every ``log_every`` steps, at every checkpoint, and after the
      first step of the process (which also shows the compile time).
    checkpoint_every: checkpoint every ``checkpoint_every`` steps and at the
      last step of the process.
    steps_per_epoch: > 0: also checkpoint at the end of every epoch.
    eval_every_steps: > 0: evaluate every ``eval_every_steps`` steps.
    eval_every_epochs: > 0 (with ``steps_per_epoch``): evaluate at the end of
      every ``eval_every_epochs``-th epoch. Evaluations also run at the last step
      of the run.
  """
  log_every: int
  checkpoint_every: int
  steps_per_epoch: int = 0
  eval_every_steps: int = 0
  eval_every_epochs: int = 0

  def end_of_epoch(self, done: int) -> bool:
    return self.steps_per_epoch > 0 and done % self.steps_per_epoch == 0

  def saves(self, done: int, end: int) -> bool:
    return done % self.checkpoint_every == 0 or self.end_of_epoch(done) or done == end

  def logs(self, done: int, start: int, saved: bool) -> bool:
    return done % self.log_every == 0 or saved or done == start + 1

  def evaluates(self, done: int, total_steps: int) -> bool:
    return (done == total_steps
            or (self.eval_every_steps > 0 and done % self.eval_every_steps == 0)
            or (self.eval_every_epochs > 0 and self.end_of_epoch(done)
                and (done // self.steps_per_epoch) % self.eval_every_epochs == 0))


def init_or_restore(checkpointer, mesh: jax.sharding.Mesh, init: Callable[[], PyTree],
                    template: Optional[Callable[[], PyTree]] = None
                    ) -> Tuple[PyTree, Optional[int]]:
  """The state a run starts from, replicated on ``mesh``, and the checkpoint it came from.

  Args:
    checkpointer: the run's ``checkpoint.Checkpointer``.
    mesh: the data mesh.
    init: the fresh (step 0) state, called only without a checkpoint.
    template: a function giving the state's shapes and dtypes (a pytree of arrays
      or ``jax.ShapeDtypeStruct``), e.g. ``jax.eval_shape`` of a cheaper init, for
      a restore (default: ``init``).

  Returns:
    ``(state, latest step or None)``.
  """
  latest = checkpointer.latest_step()
  if latest is None:
    return replicate(jax.device_get(init()), mesh), None
  sharding = replicated(mesh)
  abstract = jax.tree_util.tree_map(
      lambda s: jax.ShapeDtypeStruct(np.shape(s), s.dtype, sharding=sharding),
      (template or init)())
  return checkpointer.restore(abstract, latest), latest


def train_loop(state: PyTree, batches: Iterator[Mapping[str, Array]], *,
               step_for: Callable[[int], Tuple[str, StepFn]], start: int, end: int,
               total_steps: int, cadence: Cadence, writer: metric_writer.MetricWriter,
               checkpointer, prefix: str = "",
               before_step: Optional[Callable[[int, PyTree], PyTree]] = None,
               evaluate: Optional[Callable[[PyTree, int], Mapping[str, float]]] = None
               ) -> Tuple[PyTree, Dict[str, float]]:
  """Runs steps ``start … end − 1`` of a run of ``total_steps``.

  Each jitted step function is compiled at its first use (the time printed,
  then ``host_barrier``) and runs under ``jax.transfer_guard("disallow")``: the
  state and batch must already be on the devices. Steps are dispatched
  asynchronously; only logged steps wait for the device (``metrics`` to the
  host, ``metric_writer.check_finite``, the progress bar and its steps/s, a row
  ``prefix + name`` in the writer).

  Args:
    state: the replicated state at step ``start``.
    batches: the device batches of steps ``start, start + 1, ...``.
    step_for: ``step index -> (name, jitted step function)`` (the name is printed
      with the compile time; steps may change function, e.g. at phase starts).
    start, end: the first step index and the end (exclusive) of this process.
    total_steps: the run's length (evaluations run at its last step).
    cadence: when to log, checkpoint and evaluate.
    writer: the run's ``MetricWriter``.
    checkpointer: the run's ``checkpoint.Checkpointer``.
    prefix: of the logged training scalars.
    before_step: ``(step index, state) -> state`` before each step (e.g. a phase's
      parameter init).
    evaluate: ``(state, done) -> {name: value}``, logged as ``eval/<name>`` and printed.

  Returns:
    ``(state at end, the last logged training scalars)``.
  """
  compiled: Dict[Callable, Callable] = {}
  last: Dict[str, float] = {}
  for step, batch in zip(range(start, end), batches):
    if before_step is not None:
      state = before_step(step, state)
    name, fn = step_for(step)
    if fn not in compiled:
      # The compiler's freed heap is released before the step's buffers are allocated.
      compiled[fn], seconds = xla_options.compile_and_release(fn, state, batch)
      writer.print(f"compiled the {name} train step in {seconds:.1f} s")
      host_barrier(f"train_step_compiled_{len(compiled)}")
    with jax.transfer_guard("disallow"):
      state, metrics = compiled[fn](state, batch)
    done = step + 1
    save = cadence.saves(done, end)
    if cadence.logs(done, start, save):
      last = metric_writer.to_host_scalars(metrics)
      metric_writer.check_finite(last, done)
      last.update(writer.progress(done, last["loss"]))
      writer.write(done, last, prefix=prefix)
    if save:
      checkpointer.save(done, state)
    if evaluate is not None and cadence.evaluates(done, total_steps):
      results = evaluate(state, done)
      writer.write(done, results, prefix="eval/")
      writer.print(f"step {done}: " + ", ".join(f"{k} {v:.4f}" for k, v in results.items()))
  return state, last
