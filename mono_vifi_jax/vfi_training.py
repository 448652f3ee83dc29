"""IFRNet pre-training on driving triplets (the official ``train_vfi.py``), in JAX.

The trained interpolator becomes the frozen teacher of the depth trainer: the
run ends by writing ``<workdir>/vfi_weights`` (``pretrained_io`` format,
network ``vfi``), which the depth trainer reads with
``pretrained_io.load_pretrained(dir)[0]["vfi"]``.

Optimisation (docs/conventions.md §5, §10): AdamW (lr 1e-4, β 0.9/0.999, eps 1e-8, decoupled
weight decay 1e-2 on every parameter), a cosine learning rate from 1e-4 to
1e-5 stepped every iteration with ``T_max`` = the total number of steps
(``CosineAnnealingLR``), and ``clip_grad_norm_(5)`` before every update.

Data (docs/conventions.md §5): each sample is a (prev, centre, next) triplet of a
``frame_store.FrameSplit``; every frame is resized with OpenCV ``INTER_LINEAR`` to
the configured ``height × width``, then, on the host in NumPy and in this
order: a random ``crop_height × crop_width`` crop (the same window for the
three frames), an RGB↔BGR swap (p = 0.5), a vertical flip (p = 0.3), a
horizontal flip (p = 0.5) and a time reversal (p = 0.5, swapping prev and
next); then ``/255``. IFRNet is called as ``model(prev, next, embt=0.5,
imgt=centre)``.

Randomness and resume: epoch ``e = step // steps_per_epoch`` visits the
triplets in the order ``default_rng(seed + e).permutation(N)`` (remainder
dropped), and sample ``j`` of the global batch of step ``s`` draws its
augmentation from ``default_rng([seed, s, j])``. A batch is therefore a pure
function of ``(seed, step)``, and restoring a checkpoint (step, params,
optimiser) resumes the run exactly.
"""

import collections
import concurrent.futures
import dataclasses
import json
import math
import os
import shutil
import types
from typing import Any, Callable, Dict, Iterator, Mapping, NamedTuple, Optional, Sequence, Tuple

import cv2
import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mono_vifi_jax import checkpoint, metric_writer, pretrained_io, vfi_losses, xla_options
from mono_vifi_jax.data import frame_store, synthetic
from mono_vifi_jax.models import ifrnet

Array = jax.Array
Batch = Dict[str, np.ndarray]

EMBT = ifrnet.EMBT  # the interpolated frame is the temporal middle
CLIP_EPS = 1e-6  # torch clip_grad_norm_: coef = max_norm / (norm + 1e-6)
WEIGHTS_DIR = "vfi_weights"
EVAL_FILE = "eval_vfi.json"
DATASETS = ("kitti", "cityscapes", "folder", "synthetic")


# ----------------------------------------------------------------------------
# Optimiser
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


def make_optimizer(schedule: Callable[[Array], Array], b1: float = 0.9, b2: float = 0.999,
                   eps: float = 1e-8, weight_decay: float = 1e-2) -> optax.GradientTransformation:
  """``torch.optim.AdamW`` with a per-step learning rate.

  optax's ``adamw`` equals PyTorch's here: ``p ← p − lr·(m̂/(√v̂ + eps) + wd·p)``,
  i.e. decay ``p·(1 − lr·wd)`` on every parameter (biases and PReLU slopes
  included), with the bias-corrected moments; update ``k`` uses ``schedule(k)``.
  """
  return optax.adamw(learning_rate=schedule, b1=b1, b2=b2, eps=eps, weight_decay=weight_decay)


def clip_grad_norm(grads: Any, max_norm: float) -> Tuple[Any, Array]:
  """``torch.nn.utils.clip_grad_norm_``: scales by ``min(1, max_norm/(‖g‖ + 1e-6))``.

  Returns:
    ``(clipped grads, ‖g‖)``: the global L2 norm before clipping.
  """
  leaves = jax.tree_util.tree_leaves(grads)
  norm = jnp.sqrt(sum(jnp.sum(jnp.square(g.astype(jnp.float32))) for g in leaves))
  coef = jnp.minimum(max_norm / (norm + CLIP_EPS), 1.0)
  return jax.tree_util.tree_map(lambda g: g * coef.astype(g.dtype), grads), norm


def _norm(tree) -> Array:
  return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))


# ----------------------------------------------------------------------------
# Train state and step
# ----------------------------------------------------------------------------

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
               clip_norm: float = 5.0) -> Tuple[VFITrainState, Dict[str, Array]]:
  """One optimiser step on ``batch`` (``img0``, ``imgt``, ``img1``: ``[B, h, w, 3]`` in [0, 1]).

  Pure; bind the keyword arguments and jit it (``jit_train_step``).

  Returns:
    ``(new_state, metrics)``: the loss terms of ``vfi_losses.vfi_loss`` before
    the update, ``grad_norm`` (unclipped), ``param_norm``, ``update_norm`` and
    ``learning_rate`` (of this update).
  """
  embt = jnp.full((batch["img0"].shape[0], 1, 1, 1), EMBT, jnp.float32)

  def loss_fn(params):
    out = model.apply({"params": params}, batch["img0"], batch["img1"], embt, batch["imgt"])
    return vfi_losses.vfi_loss(out, batch["imgt"])

  (_, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
  grads, grad_norm = clip_grad_norm(grads, clip_norm)
  updates, opt_state = tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  metrics = dict(terms, grad_norm=grad_norm, param_norm=_norm(params), update_norm=_norm(updates),
                 learning_rate=schedule(state.step))
  return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics


def make_mesh(devices: Optional[Sequence[Any]] = None) -> jax.sharding.Mesh:
  """A one-axis ``"data"`` mesh over ``devices`` (default: all)."""
  return jax.sharding.Mesh(np.asarray(devices if devices is not None else jax.devices()), ("data",))


def shardings(mesh) -> Tuple[jax.sharding.NamedSharding, jax.sharding.NamedSharding]:
  """(replicated, batch-sharded along axis 0 over ``data``) shardings of ``mesh``.

  Place the state with the replicated one before the first step: an
  uncommitted state would make the second call (on the step's own outputs)
  compile again.
  """
  return (jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()),
          jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data")))


class _StepKey(NamedTuple):
  size: str
  lr: float
  eta_min: float
  total_steps: int
  b1: float
  b2: float
  eps: float
  weight_decay: float
  clip_norm: float
  mesh: Any


# Jitted steps by hyper-parameters, so that repeated runs in one process (tests,
# a resume after `stop_at`) reuse one compilation.
_STEP_CACHE: Dict[_StepKey, Tuple[Callable, optax.GradientTransformation, Callable]] = {}


def jit_train_step(key: _StepKey):
  """``(jitted step, tx, schedule)``: state replicated and donated, batch sharded on ``data``."""
  if key not in _STEP_CACHE:
    schedule = cosine_schedule(key.lr, key.eta_min, key.total_steps)
    tx = make_optimizer(schedule, key.b1, key.b2, key.eps, key.weight_decay)
    fn = lambda state, batch: train_step(state, batch, model=ifrnet.IFRNet(key.size), tx=tx,
                                         schedule=schedule, clip_norm=key.clip_norm)
    replicated, sharded = shardings(key.mesh)
    step = xla_options.jit(fn, in_shardings=(replicated, sharded),
                           out_shardings=(replicated, replicated), donate_argnums=(0,))
    _STEP_CACHE[key] = (step, tx, schedule)
  return _STEP_CACHE[key]


def step_key(config, total_steps: int, mesh) -> _StepKey:
  return _StepKey(
      str(config.model.size), float(config.optim.lr), float(config.optim.eta_min), int(total_steps),
      float(config.optim.b1), float(config.optim.b2), float(config.optim.eps),
      float(config.optim.weight_decay), float(config.optim.clip_norm), mesh)


# ----------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------

class TripletReader:
  """Triplets of a ``FrameSplit`` with every frame resized to ``height × width``.

  Args:
    split: the split.
    height, width: frame size after ``cv2.resize(..., INTER_LINEAR)`` (the
      reference resizes the uint8 RGB frames with OpenCV's default).
    cache: keep resized frames in memory (for small stores: decodes each PNG once).
  """

  def __init__(self, split: frame_store.FrameSplit, height: int, width: int, cache: bool = False):
    self.split = split
    self.height, self.width = int(height), int(width)
    self._cache = {} if cache else None

  def __len__(self) -> int:
    return len(self.split)

  def frame(self, i: int) -> np.ndarray:
    """uint8 ``[H, W, 3]`` RGB frame ``i`` of the store at the configured size."""
    i = int(i)
    if self._cache is not None and i in self._cache:
      return self._cache[i]
    img = np.asarray(self.split.source[i]["image"])
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
      raise ValueError(f"{self.split.name} frame {i}: image is {img.dtype} {img.shape}, "
                       "not uint8 [h, w, 3]; rebuild the store")
    if img.shape[:2] != (self.height, self.width):
      img = cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
    if self._cache is not None:
      self._cache[i] = img
    return img

  def triplet(self, t: int) -> np.ndarray:
    """uint8 ``[3, H, W, 3]``: frames (prev, centre, next) of triplet ``t``."""
    return np.stack([self.frame(i) for i in self.split.triplets[int(t)]])


class SyntheticMidframes:
  """Triplets ``(frame t, the exact frame at t + gap/2, frame t + gap)`` of the synthetic world.

  A real video holds the middle frame only for even gaps: the teacher is
  trained and scored on ``(t − 1, t, t + 1)``, a 2-frame gap. Mono-ViFI uses it
  at the 1-frame gap, for the virtual frames t ± ½ between real neighbours,
  which only the synthetic world can render exactly. Frames are rendered at
  ``height × width`` (no resize). Stands in for a ``TripletReader`` in
  ``evaluate_psnr``.

  Args:
    seeds: world seeds (``synthetic_tfds.TEST_SEED_OFFSET + i``: the test worlds).
    frames: start frames ``t = 0 .. frames − 1`` per world.
    gap: frames between the two neighbours (1 or 2).
    height, width: image size.
  """

  def __init__(self, seeds: Sequence[int], frames: int, gap: float, height: int, width: int):
    if gap <= 0:
      raise ValueError(f"gap must be positive, got {gap}")
    self.gap, self.height, self.width = float(gap), int(height), int(width)
    self._scenes = [synthetic.make_scene(int(s)) for s in seeds]
    self._starts = [(i, t) for i in range(len(self._scenes)) for t in range(int(frames))]
    self.split = types.SimpleNamespace(
        name=f"synthetic worlds {list(seeds)} at a {gap:g}-frame gap")

  def __len__(self) -> int:
    return len(self._starts)

  def triplet(self, t: int) -> np.ndarray:
    """uint8 ``[3, H, W, 3]``: frames (t, t + gap/2, t + gap) of sample ``t``'s world."""
    scene_index, start = self._starts[int(t)]
    scene = self._scenes[scene_index]
    return np.stack([synthetic.render_frame(scene, start + k * self.gap / 2, self.height,
                                            self.width)["image"] for k in range(3)])


@dataclasses.dataclass(frozen=True)
class Augmentation:
  """One sample's augmentation: crop offset (rows ``y0``, columns ``x0``) and four coins."""
  y0: int
  x0: int
  swap_rgb: bool
  vflip: bool
  hflip: bool
  reverse_time: bool


def sample_augmentation(rng: np.random.Generator, height: int, width: int,
                        crop: Tuple[int, int]) -> Augmentation:
  """Draws, in the reference's order: crop row, crop column, then the four coins."""
  ch, cw = crop
  if not (0 < ch <= height and 0 < cw <= width):
    raise ValueError(f"crop {ch}x{cw} does not fit the {height}x{width} frames")
  y0 = int(rng.integers(0, height - ch + 1))
  x0 = int(rng.integers(0, width - cw + 1))
  return Augmentation(y0, x0, swap_rgb=bool(rng.random() < 0.5), vflip=bool(rng.random() < 0.3),
                      hflip=bool(rng.random() < 0.5), reverse_time=bool(rng.random() < 0.5))


def apply_augmentation(frames: np.ndarray, aug: Augmentation, crop: Tuple[int, int]) -> np.ndarray:
  """Crop, RGB↔BGR, vertical flip, horizontal flip, time reversal of ``[3, H, W, 3]`` frames."""
  ch, cw = crop
  out = frames[:, aug.y0:aug.y0 + ch, aug.x0:aug.x0 + cw]
  if aug.swap_rgb:
    out = out[..., ::-1]
  if aug.vflip:
    out = out[:, ::-1]
  if aug.hflip:
    out = out[:, :, ::-1]
  if aug.reverse_time:
    out = out[::-1]  # prev ↔ next; the centre stays in the middle
  return np.ascontiguousarray(out)


def to_float(frames: np.ndarray) -> np.ndarray:
  """uint8 → float32 in [0, 1] (``/255`` as the reference, after augmentation)."""
  return frames.astype(np.float32) / 255.0


def as_batch(triplets: Sequence[np.ndarray]) -> Batch:
  """``[3, h, w, 3]`` float triplets → ``{"img0", "imgt", "img1"}: [B, h, w, 3]``."""
  stack = np.stack(triplets)
  return {"img0": stack[:, 0], "imgt": stack[:, 1], "img1": stack[:, 2]}


class VFIInput:
  """Deterministic, resumable training batches of augmented triplets.

  Args:
    reader: the ``TripletReader`` of the training split.
    crop: ``(crop_height, crop_width)``.
    global_batch_size: samples per step over all processes.
    seed: the run's seed.
    process_index, process_count: this process's slice of each global batch.
    num_workers: decoding threads (0 = one per CPU core); ``prefetch``:
      batches prepared ahead.
  """

  def __init__(self, reader: TripletReader, *, crop: Tuple[int, int], global_batch_size: int,
               seed: int, process_index: int = 0, process_count: int = 1,
               num_workers: int = 2, prefetch: int = 2):
    if global_batch_size % process_count:
      raise ValueError(f"batch {global_batch_size} is not divisible by {process_count} processes")
    self.reader = reader
    self.crop = (int(crop[0]), int(crop[1]))
    self.global_batch_size = int(global_batch_size)
    self.local_batch_size = self.global_batch_size // process_count
    self.process_index = int(process_index)
    self.seed = int(seed)
    self.steps_per_epoch = len(reader) // self.global_batch_size
    if self.steps_per_epoch < 1:
      raise ValueError(f"{reader.split.name}: {len(reader)} triplets, fewer than one batch of "
                       f"{global_batch_size}; use a smaller batch_size or more data")
    sample_augmentation(np.random.default_rng(0), reader.height, reader.width, self.crop)
    self.num_workers = int(num_workers) or os.cpu_count() or 1
    self.prefetch = max(0, int(prefetch))
    self._perm = (None, None)

  def permutation(self, epoch: int) -> np.ndarray:
    if self._perm[0] != epoch:
      self._perm = (epoch,
                    np.random.default_rng(self.seed + int(epoch)).permutation(len(self.reader)))
    return self._perm[1]

  def positions(self, step: int) -> Tuple[np.ndarray, np.ndarray]:
    """(positions ``j`` in the global batch, triplet indices) of this process at ``step``."""
    epoch, b = divmod(int(step), self.steps_per_epoch)
    j = self.process_index * self.local_batch_size + np.arange(self.local_batch_size)
    return j, self.permutation(epoch)[b * self.global_batch_size + j]

  def sample(self, step: int, j: int, t: int) -> np.ndarray:
    """Float32 ``[3, h, w, 3]`` augmented triplet ``t`` at position ``j`` of ``step``."""
    rng = np.random.default_rng([self.seed, int(step), int(j)])
    aug = sample_augmentation(rng, self.reader.height, self.reader.width, self.crop)
    return to_float(apply_augmentation(self.reader.triplet(t), aug, self.crop))

  def batch(self, step: int) -> Batch:
    """This process's batch of ``step`` (synchronous)."""
    j, t = self.positions(step)
    return self._collate([self.sample(step, a, b) for a, b in zip(j, t)], t)

  @staticmethod
  def _collate(samples: Sequence[np.ndarray], t: np.ndarray) -> Batch:
    out = as_batch(samples)
    out["index"] = np.asarray(t, np.int32)
    return out

  def iterate(self, start_step: int, end_step: int) -> Iterator[Batch]:
    """Batches of steps ``start_step … end_step − 1``; samples are decoded by a thread
    pool (OpenCV and PNG decoding release the GIL), ``prefetch`` batches ahead."""
    with concurrent.futures.ThreadPoolExecutor(self.num_workers,
                                               thread_name_prefix="vfi_input") as pool:
      pending = collections.deque()
      step = int(start_step)
      try:
        while True:
          while len(pending) <= self.prefetch and step < end_step:
            j, t = self.positions(step)
            pending.append((t, [pool.submit(self.sample, step, a, b) for a, b in zip(j, t)]))
            step += 1
          if not pending:
            return
          t, futures = pending.popleft()
          yield self._collate([f.result() for f in futures], t)
      finally:
        for _, futures in pending:
          for f in futures:
            f.cancel()


# ----------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------

_EVAL_CACHE: Dict[Tuple[str, Any], Callable] = {}


def _eval_fn(size: str, mesh) -> Callable:
  """Jitted ``(params, batch) -> (mse of pred, mse of the neighbour average)``, each ``[B]``."""
  key = (size, mesh)
  if key not in _EVAL_CACHE:
    model = ifrnet.IFRNet(size)

    def fn(params, batch):
      embt = jnp.full((batch["img0"].shape[0], 1, 1, 1), EMBT, jnp.float32)
      pred = model.apply({"params": params}, batch["img0"], batch["img1"], embt)["pred"]
      average = 0.5 * (batch["img0"] + batch["img1"])
      mse = lambda x: jnp.mean(jnp.square(x - batch["imgt"]), axis=(1, 2, 3))
      return mse(pred), mse(average)

    replicated, sharded = shardings(mesh)
    _EVAL_CACHE[key] = xla_options.jit(
        fn, in_shardings=(replicated, sharded), out_shardings=replicated)
  return _EVAL_CACHE[key]


def psnr(mse: np.ndarray) -> np.ndarray:
  """``10·log10(1/mse)`` in dB for images in [0, 1] (mse floored at 1e-10)."""
  return 10.0 * np.log10(1.0 / np.maximum(np.asarray(mse, np.float64), 1e-10))


def evaluate_psnr(params: Any, reader: TripletReader, *, size: str, batch_size: int, mesh,
                  max_samples: int = 0) -> Dict[str, float]:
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
  _, sharded = shardings(mesh)
  ours, base = [], []
  for start in range(0, n, batch_size):
    idx = np.arange(start, start + batch_size)
    valid = idx < n
    batch = as_batch([to_float(reader.triplet(t)) for t in np.where(valid, idx, 0)])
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

_INIT_CACHE: Dict[str, Callable] = {}


def init_params(size: str, seed: int) -> Any:
  """Fresh IFRNet parameters (PyTorch-default uniform init); independent of the input size.

  The draws use an ``"rbg"`` key made from ``seed``: XLA's CPU compiler needs
  about a minute for the ~100 threefry draws of IFRNet, and seconds for rbg.
  """
  if size not in _INIT_CACHE:
    model = ifrnet.IFRNet(size)
    x = jnp.zeros((1, 16, 32, 3), jnp.float32)
    t = jnp.full((1, 1, 1, 1), EMBT, jnp.float32)
    _INIT_CACHE[size] = xla_options.jit(lambda key: model.init(key, x, x, t)["params"])
  return _INIT_CACHE[size](jax.random.key(int(seed), impl="rbg"))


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


def open_splits(config,
                workdir: str) -> Tuple[frame_store.FrameSplit, Optional[frame_store.FrameSplit]]:
  """(train split, eval split or None) of the configured frame store.

  ``dataset="synthetic"`` builds (once) the synthetic world store
  ``synthetic_config`` under ``data_dir`` (default ``<workdir>/data``);
  ``"kitti"``/``"cityscapes"``/``"folder"`` open the frame store at
  ``data_dir`` (the directory ``experiments/build_dataset.py`` printed).
  """
  if config.data.name not in DATASETS:
    raise ValueError(f"config.data.name must be one of {DATASETS}, got {config.data.name!r}")
  if config.data.name == "synthetic":
    from mono_vifi_jax.data import synthetic_tfds  # pylint: disable=import-outside-toplevel
    root = config.data.data_dir or os.path.join(workdir, "data")
    store = synthetic_tfds.prepare(root, config.data.synthetic_config).data_dir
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
  mesh = make_mesh()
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
  reader = TripletReader(
      train_split, config.data.height, config.data.width, cache=config.data.cache_frames)
  data = VFIInput(reader, crop=crop, global_batch_size=config.data.batch_size, seed=config.seed,
                  process_index=jax.process_index(), process_count=jax.process_count(),
                  num_workers=config.data.num_workers)
  total_steps = int(config.optim.total_steps) or int(config.optim.num_epochs) * data.steps_per_epoch
  step_fn, tx, _ = jit_train_step(step_key(config, total_steps, mesh))
  replicated, sharded = shardings(mesh)

  ckpt = checkpoint.Checkpointer(workdir, keep=config.keep_checkpoints)
  latest = ckpt.latest_step()
  checkpoint.save_config(workdir, config.to_dict(), step=latest, root=root)
  if latest is None:
    if config.model.init_weights:
      params = load_init_params(config.model.init_weights, config.model.size)
    else:
      params = init_params(config.model.size, config.seed)
    state = jax.device_put(create_train_state(params, tx, config.seed), replicated)
  else:
    # Only shapes, dtypes and shardings of the template matter.
    template = jax.eval_shape(lambda: create_train_state(init_params(config.model.size, 0), tx, 0))
    template = jax.tree_util.tree_map(
        lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=replicated), template)
    state = ckpt.restore(template, latest)
  start = int(jax.device_get(state.step))
  end = total_steps if stop_at is None else min(total_steps, int(stop_at))

  writer = metric_writer.MetricWriter(workdir, total_steps, initial_step=start, desc="vfi")
  writer.print(f"IFRNet-{config.model.size} on {train_split.name}: {len(train_split)} triplets, "
               f"{data.steps_per_epoch} steps/epoch, steps {start} -> {end} of {total_steps}"
               + (f" (resumed from {latest})" if latest is not None else ""))
  try:
    step = start
    for local in data.iterate(start, end):
      batch = {k: local[k] for k in ("img0", "imgt", "img1")}
      batch = jax.tree_util.tree_map(
          lambda x: jax.make_array_from_process_local_data(sharded, x), batch)
      with jax.transfer_guard("disallow"):
        state, metrics = step_fn(state, batch)
      step += 1
      save = step % config.checkpoint_every == 0 or step == end
      # Steps are dispatched asynchronously; only log steps wait for the device,
      # so only they move the progress bar (and give a true steps/s).
      if step % config.log_every == 0 or save or step == start + 1:
        scalars = metric_writer.to_host_scalars(metrics)
        metric_writer.check_finite(scalars, step)
        scalars.update(writer.progress(step, scalars["loss"]))
        writer.write(step, scalars, prefix="train/")
      if save:
        ckpt.save(step, state)
    result = {"state": state, "total_steps": total_steps, "eval": None, "weights_dir": None}
    if step < total_steps:
      return result
    ckpt.save(step, state)
    result["weights_dir"] = _write_weights(workdir, state.params, config, step)
    writer.print(f"final IFRNet weights: {result['weights_dir']}")
    if eval_split is not None:  # every process takes part in the sharded evaluation
      ev_reader = TripletReader(eval_split, config.data.height, config.data.width, cache=False)
      ev = evaluate_psnr(state.params, ev_reader, size=config.model.size,
                         batch_size=_round_up(config.data.eval_batch_size, n_dev), mesh=mesh,
                         max_samples=config.data.eval_max_samples)
      ev.update(step=step, split=eval_split.name)
      writer.write(step, {k: ev[k] for k in ("psnr", "psnr_average_baseline")}, prefix="eval/")
      writer.print(f"eval on {eval_split.name} ({ev['num_samples']} triplets): PSNR "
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
