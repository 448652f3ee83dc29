"""The IFRNet pre-training input: frame triplets, their augmentation and the batcher.

Each sample is a (prev, centre, next) triplet of a ``frame_store.FrameSplit``
(docs/conventions.md §5); every frame is resized with OpenCV ``INTER_LINEAR`` to
the configured ``height × width``, then, on the host in NumPy and in this
order: a random ``crop_height × crop_width`` crop (the same window for the
three frames), an RGB↔BGR swap (p = 0.5), a vertical flip (p = 0.3), a
horizontal flip (p = 0.5) and a time reversal (p = 0.5, swapping prev and
next); then ``/255``.

Randomness and resume: epoch ``e = step // steps_per_epoch`` visits the
triplets in the order ``default_rng(seed + e).permutation(N)`` (remainder
dropped), and sample ``j`` of the global batch of step ``s`` draws its
augmentation from ``default_rng([seed, s, j])``. A batch is therefore a pure
function of ``(seed, step)`` (as the depth trainer's ``batching.TrainPipeline``),
and restoring a checkpoint resumes the run exactly.

Batches are ``{"img0", "imgt", "img1"}: float32 [B, h, w, 3]`` in [0, 1] and
``"index"`` (int32 ``[B]`` triplet indices, host bookkeeping). A reader with exact
flows (``SyntheticMidframes(flows=True)``; not official) adds ``"flow0"`` and
``"flow1"``: float32 ``[B, h, w, 2]``, the middle frame's flows to ``img0`` and to
``img1`` in pixels, (x, y), augmented with their frames (``apply_flow_augmentation``).
"""

import collections
import concurrent.futures
import dataclasses
import os
import types
from typing import Dict, Iterator, Optional, Sequence, Tuple

import cv2
import numpy as np

from mono_vifi_jax.data import frame_store, synthetic

Batch = Dict[str, np.ndarray]
KEYS = ("img0", "imgt", "img1")  # what the train step reads
FLOW_KEYS = ("flow0", "flow1")  # and, from a reader with exact flows, these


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
  ``height × width``, or at ``render_size`` and resized as ``TripletReader``
  resizes a store's frames (the teacher's training on exact middle frames,
  ``config.data.exact_midframes``, sees the store's image statistics). Stands
  in for a ``TripletReader`` in ``vfi_training.evaluate_psnr`` and ``VFIInput``.
  With ``flows``, it also gives each sample's exact flows (``flows(t)``), which
  ``VFIInput`` batches as ``flow0`` and ``flow1``.

  Args:
    seeds: world seeds (``synthetic_tfds.TEST_SEED_OFFSET + i``: the test worlds).
    frames: start frames ``t = 0 .. frames − 1`` per world.
    gap: frames between the two neighbours (1 or 2).
    height, width: image size.
    render_size: ``(height, width)`` to render at before the resize (None: no resize).
    family: the world, a ``synthetic.FAMILIES`` name (that of the store it stands in for).
    cache: keep every frame rendered (each is rendered once; the frame at
      ``t + gap`` of one sample is the first of the next). Training reads each
      sample once per epoch, so after the first epoch nothing is rendered. At
      64×192 the demo's 20 train worlds hold about 2,000 distinct frames (72 MB).
    flows: also render the middle frame's exact flows to its two neighbours
      (``synthetic.render_flow``), resized and scaled with the frames.
  """

  def __init__(self, seeds: Sequence[int], frames: int, gap: float, height: int, width: int,
               render_size: Optional[Tuple[int, int]] = None, family: str = "city",
               cache: bool = False, flows: bool = False):
    if gap <= 0:
      raise ValueError(f"gap must be positive, got {gap}")
    self._cache = {} if cache else None
    self.has_flows = bool(flows)
    self.gap, self.height, self.width = float(gap), int(height), int(width)
    self.render_size = (self.height, self.width) if render_size is None else tuple(render_size)
    world = synthetic.family(family)
    self._scenes = [synthetic.make_scene(int(s), world) for s in seeds]
    self._starts = [(i, t) for i in range(len(self._scenes)) for t in range(int(frames))]
    self.split = types.SimpleNamespace(
        name=f"synthetic {family} worlds {list(seeds)} at a {gap:g}-frame gap")

  def __len__(self) -> int:
    return len(self._starts)

  def triplet(self, t: int) -> np.ndarray:
    """uint8 ``[3, H, W, 3]``: frames (t, t + gap/2, t + gap) of sample ``t``'s world."""
    scene_index, start = self._starts[int(t)]
    return np.stack([self._frame(scene_index, start + k * self.gap / 2) for k in range(3)])

  def frame_at(self, t: int, tau: float) -> np.ndarray:
    """uint8 ``[H, W, 3]``: sample ``t``'s world at ``t + tau·gap`` (``tau`` = ½: its middle
    frame), rendered and resized as the triplet's frames."""
    scene_index, start = self._starts[int(t)]
    return self._frame(scene_index, start + float(tau) * self.gap)

  def flows(self, t: int) -> np.ndarray:
    """float32 ``[2, H, W, 2]``: sample ``t``'s exact flows from its middle frame to its
    first and to its last frame (IFRNet's ``flow0`` and ``flow1``), in pixels of
    ``height × width``, (x, y). Rendered at ``render_size`` and resized as the frames
    (``cv2.INTER_LINEAR``), each component scaled by the resize along its axis."""
    if not self.has_flows:
      raise ValueError(f"{self.split.name}: made without flows (SyntheticMidframes(flows=True))")
    scene_index, start = self._starts[int(t)]
    key = (scene_index, start, "flows")
    if self._cache is not None and key in self._cache:
      return self._cache[key]
    mid = start + self.gap / 2
    rh, rw = self.render_size
    out = []
    for other in (start, start + self.gap):
      flow = synthetic.render_flow(self._scenes[scene_index], mid, other, rh, rw)
      if (rh, rw) != (self.height, self.width):
        flow = cv2.resize(flow, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
        flow = flow * np.array([self.width / rw, self.height / rh], np.float32)
      out.append(flow)
    out = np.stack(out).astype(np.float32)
    if self._cache is not None:
      out.setflags(write=False)
      self._cache[key] = out
    return out

  def _frame(self, scene_index: int, time: float) -> np.ndarray:
    key = (scene_index, time)
    if self._cache is not None and key in self._cache:
      return self._cache[key]  # dict reads and writes are atomic: safe for reader threads
    img = synthetic.render_frame(self._scenes[scene_index], time, *self.render_size)["image"]
    if img.shape[:2] != (self.height, self.width):
      img = cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
    if self._cache is not None:
      img.setflags(write=False)  # shared by every sample that holds this frame
      self._cache[key] = img
    return img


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
                        crop: Tuple[int, int], time_reversal: bool = True) -> Augmentation:
  """Draws, in the reference's order: crop row, crop column, then the four coins.

  ``time_reversal=False`` (not official) still draws the last coin, so that every
  other draw is the same, and never reverses the triplet: the training pairs keep
  the video's direction of motion, the one Mono-ViFI asks the teacher for.
  """
  ch, cw = crop
  if not (0 < ch <= height and 0 < cw <= width):
    raise ValueError(f"crop {ch}x{cw} does not fit the {height}x{width} frames")
  y0 = int(rng.integers(0, height - ch + 1))
  x0 = int(rng.integers(0, width - cw + 1))
  swap_rgb, vflip, hflip = rng.random() < 0.5, rng.random() < 0.3, rng.random() < 0.5
  reverse_time = rng.random() < 0.5
  return Augmentation(y0, x0, swap_rgb=bool(swap_rgb), vflip=bool(vflip), hflip=bool(hflip),
                      reverse_time=bool(reverse_time) and bool(time_reversal))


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


def apply_flow_augmentation(flows: np.ndarray, aug: Augmentation,
                            crop: Tuple[int, int]) -> np.ndarray:
  """``apply_augmentation`` for a sample's ``[2, H, W, 2]`` flows (to the first and the
  last frame; (x, y) pixels): the same crop; a vertical flip negates y, a horizontal
  flip x; a time reversal swaps the two flows. The RGB swap leaves them alone."""
  ch, cw = crop
  out = flows[:, aug.y0:aug.y0 + ch, aug.x0:aug.x0 + cw]
  if aug.vflip:
    out = out[:, ::-1] * np.array([1.0, -1.0], np.float32)
  if aug.hflip:
    out = out[:, :, ::-1] * np.array([-1.0, 1.0], np.float32)
  if aug.reverse_time:
    out = out[::-1]  # the flow to the new first frame is the one to the old last
  return np.ascontiguousarray(out, np.float32)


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
    time_reversal: reverse half of the triplets in time, as the reference does;
      False (not official) keeps every triplet in the video's order
      (``sample_augmentation``).
  """

  def __init__(self, reader: TripletReader, *, crop: Tuple[int, int], global_batch_size: int,
               seed: int, process_index: int = 0, process_count: int = 1,
               num_workers: int = 2, prefetch: int = 2, time_reversal: bool = True):
    if global_batch_size % process_count:
      raise ValueError(f"batch {global_batch_size} is not divisible by {process_count} processes")
    self.reader = reader
    self.crop = (int(crop[0]), int(crop[1]))
    self.global_batch_size = int(global_batch_size)
    self.local_batch_size = self.global_batch_size // process_count
    self.process_index = int(process_index)
    self.seed = int(seed)
    self.time_reversal = bool(time_reversal)
    self.steps_per_epoch = len(reader) // self.global_batch_size
    if self.steps_per_epoch < 1:
      raise ValueError(f"{reader.split.name}: {len(reader)} triplets, fewer than one batch of "
                       f"{global_batch_size}; use a smaller batch_size or more data")
    sample_augmentation(np.random.default_rng(0), reader.height, reader.width, self.crop)
    self.num_workers = int(num_workers) or os.cpu_count() or 1
    self.prefetch = max(0, int(prefetch))
    self._perm = (None, None)
    self.keys = KEYS + (FLOW_KEYS if getattr(reader, "has_flows", False) else ())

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

  def sample(self, step: int, j: int, t: int) -> Batch:
    """Augmented triplet ``t`` at position ``j`` of ``step``: ``{key: float32 array}`` for
    ``self.keys`` (``[h, w, 3]`` frames, ``[h, w, 2]`` flows)."""
    rng = np.random.default_rng([self.seed, int(step), int(j)])
    aug = sample_augmentation(rng, self.reader.height, self.reader.width, self.crop,
                              self.time_reversal)
    frames = to_float(apply_augmentation(self.reader.triplet(t), aug, self.crop))
    out = dict(zip(KEYS, frames))
    if FLOW_KEYS[0] in self.keys:
      out.update(zip(FLOW_KEYS, apply_flow_augmentation(self.reader.flows(t), aug, self.crop)))
    return out

  def batch(self, step: int) -> Batch:
    """This process's batch of ``step`` (synchronous)."""
    j, t = self.positions(step)
    return self._collate([self.sample(step, a, b) for a, b in zip(j, t)], t)

  def _collate(self, samples: Sequence[Batch], t: np.ndarray) -> Batch:
    out = {k: np.stack([s[k] for s in samples]) for k in self.keys}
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
