"""Host batches of a ``FrameSplit``: the training order, sharding over hosts, worker threads.

A batch is a dict of numpy arrays, the samples of ``data.samples`` stacked on a
new leading axis B (the per-host batch size); the keys and shapes are listed in
``data.samples``.

* ``TrainPipeline``: training batches. A training batch is a pure function of
  ``(seed, step)``: epoch ``e = step // steps_per_epoch`` visits the triplets in
  the order ``default_rng(seed + e).permutation(N)`` (the reference seeds its
  sampler with seed + epoch), the global batch of step s is the next
  ``global_batch_size`` of that order (the remainder of each epoch is dropped),
  and host ``p`` of ``n`` takes the p-th contiguous slice of
  ``global_batch_size // n`` of it, so the host batches laid end to end are the
  one-host batch. Sample t of epoch e is ``samples.train_sample(..., seed, e,
  t)``, so a pipeline started at ``start_step = k`` yields exactly the batches a
  running one yields from step k on.
* ``eval_batches``: evaluation batches in split order, sharded the same way,
  the last padded to a full batch; ``_mask`` bool ``[B]`` is False on padding.

Samples are decoded and augmented by a thread pool (PIL, OpenCV and zlib release
the GIL), ``prefetch`` batches ahead.
"""

import collections
import concurrent.futures
from typing import Dict, Iterator, Optional, Sequence

import numpy as np

from mono_vifi_jax.data import samples
from mono_vifi_jax.data.errors import DataError
from mono_vifi_jax.data.frame_store import FrameSplit, check_split, default_workers


Batch = Dict[str, np.ndarray]


def collate(items: Sequence[samples.Sample]) -> Batch:
  """Stacks per-sample dicts into a batch (new leading axis B)."""
  return {k: np.stack([s[k] for s in items]) for k in items[0]}


def _check_sharding(global_batch_size: int, process_index: int, process_count: int) -> int:
  if process_count < 1 or not 0 <= process_index < process_count:
    raise DataError(f"process_index={process_index}, process_count={process_count}",
                    "not a valid host position", "Pass jax.process_index() and jax.process_count()")
  if global_batch_size < 1 or global_batch_size % process_count:
    raise DataError(f"global_batch_size={global_batch_size}",
                    f"not a positive multiple of the {process_count} hosts",
                    "Use a global batch size divisible by the number of hosts")
  return global_batch_size // process_count


class TrainPipeline:
  """Deterministic, resumable, host-sharded training batches with background prefetch.

  Everything is validated in the constructor (sizes, sharding, triplets, and
  one decoded sample), so bad input fails before training starts.

  Args:
    split: the ``FrameSplit`` to train on.
    height, width: network input size (multiples of 32).
    global_batch_size: samples per step over all hosts.
    seed: the run's seed (epoch order and every augmentation draw).
    process_index, process_count: this host and the number of hosts.
    use_affine: add the affine view, its parameters, Rc and the masks.
    shared_color_jitter: one ColorJitter draw per sample instead of one per image.
    depth_size: ``"input"`` or ``"native"`` ground truth (when the split has GT).
    virtual_frames: a ``samples.VirtualFrameSource``: each sample gets its exact
      ``frames_virtual`` (the synthetic world's; not official).
    num_workers: decoding threads (default: all cores).
    prefetch: batches prepared ahead of the one being consumed.

  Attributes:
    split, height, width, global_batch_size, seed, process_index,
    process_count: as given.
    local_batch_size: ``global_batch_size // process_count``.
    steps_per_epoch: ``len(split) // global_batch_size`` (drop remainder).
  """

  def __init__(self, split: FrameSplit, *, height: int, width: int, global_batch_size: int,
               seed: int = 1234, process_index: int = 0, process_count: int = 1,
               use_affine: bool = True, shared_color_jitter: bool = False,
               depth_size: str = "input",
               virtual_frames: Optional[samples.VirtualFrameSource] = None,
               num_workers: Optional[int] = None, prefetch: int = 2):
    samples.check_size(height, width)
    self.local_batch_size = _check_sharding(global_batch_size, process_index, process_count)
    check_split(split)
    if depth_size not in samples.DEPTH_SIZES:
      raise DataError(f"depth_size={depth_size!r}", "unknown option",
                      f"Use one of {samples.DEPTH_SIZES}")
    self.split = split
    self.height, self.width = int(height), int(width)
    self.global_batch_size = int(global_batch_size)
    self.seed = int(seed)
    self.process_index, self.process_count = int(process_index), int(process_count)
    self.use_affine = use_affine
    self.shared_color_jitter = shared_color_jitter
    self.depth_size = depth_size
    self.virtual_frames = virtual_frames
    self.steps_per_epoch = len(split) // self.global_batch_size
    if self.steps_per_epoch < 1:
      raise DataError(split.name, f"{len(split)} samples, fewer than one global batch of "
                      f"{global_batch_size}", "Use a smaller batch or a larger split")
    self.num_workers = max(1, int(num_workers or default_workers()))
    self.prefetch = max(0, int(prefetch))
    self._pool = None
    self._perm_cache = (None, None)
    self.sample(0, 0)  # Fails now, not at step 0, if the data cannot be read.

  # -- pure functions of (seed, step) --------------------------------------

  def permutation(self, epoch: int) -> np.ndarray:
    """Order of the triplets in ``epoch``: ``default_rng(seed + epoch).permutation(N)``."""
    if self._perm_cache[0] != epoch:
      order = np.random.default_rng(self.seed + int(epoch)).permutation(len(self.split))
      self._perm_cache = (epoch, order)
    return self._perm_cache[1]

  def local_indices(self, step: int) -> np.ndarray:
    """``[local_batch_size]`` triplet indices of this host's share of ``step``."""
    epoch, b = divmod(int(step), self.steps_per_epoch)
    start = b * self.global_batch_size + self.process_index * self.local_batch_size
    return self.permutation(epoch)[start:start + self.local_batch_size]

  def sample(self, epoch: int, t: int) -> samples.Sample:
    """Triplet ``t``'s training sample in ``epoch`` (``samples.train_sample``)."""
    return samples.train_sample(self.split, t, seed=self.seed, epoch=epoch, height=self.height,
                                width=self.width, use_affine=self.use_affine,
                                shared_color_jitter=self.shared_color_jitter,
                                depth_size=self.depth_size,
                                virtual_frames=self.virtual_frames)

  def batch(self, step: int) -> Batch:
    """This host's batch of ``step``, computed synchronously."""
    epoch = int(step) // self.steps_per_epoch
    pool = self._executor()
    futures = [pool.submit(self.sample, epoch, int(t)) for t in self.local_indices(step)]
    return collate([f.result() for f in futures])

  # -- iteration --------------------------------------------------------------

  def _executor(self):
    if self._pool is None:
      self._pool = concurrent.futures.ThreadPoolExecutor(self.num_workers,
                                                         thread_name_prefix="input")
    return self._pool

  def iterate(self, start_step: int = 0, num_steps: Optional[int] = None) -> Iterator[Batch]:
    """Yields this host's batches for steps ``start_step, start_step + 1, ...``.

    Args:
      start_step: first step (resume position).
      num_steps: how many batches; None = endless (epochs roll over).

    Yields:
      batches (keys in ``data.samples``).
    """
    end = None if num_steps is None else int(start_step) + int(num_steps)
    pending = collections.deque()
    next_step = int(start_step)
    pool = self._executor()
    try:
      while True:
        while len(pending) <= self.prefetch and (end is None or next_step < end):
          epoch = next_step // self.steps_per_epoch
          pending.append([pool.submit(self.sample, epoch, int(t))
                          for t in self.local_indices(next_step)])
          next_step += 1
        if not pending:
          return
        yield collate([f.result() for f in pending.popleft()])
    finally:
      for futures in pending:
        for f in futures:
          f.cancel()

  def __iter__(self) -> Iterator[Batch]:
    return self.iterate()

  def close(self) -> None:
    """Stops the worker threads."""
    if self._pool is not None:
      self._pool.shutdown(wait=True, cancel_futures=True)
      self._pool = None

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


def eval_batches(split: FrameSplit, *, height: int, width: int, global_batch_size: int,
                 process_index: int = 0, process_count: int = 1,
                 num_workers: Optional[int] = None) -> Iterator[Batch]:
  """Evaluation batches in split order, padded to full batches (``_mask`` False on padding).

  Global batch s covers samples ``[s·G, (s+1)·G)`` and host p its p-th slice, as in
  training; every host yields the same number of batches.

  Args:
    split: the split.
    height, width: network input size.
    global_batch_size, process_index, process_count: sharding as in training.
    num_workers: decoding threads.

  Yields:
    batches (keys in ``data.samples``).
  """
  # Validate now (this is not a generator function), not at the first next().
  samples.check_size(height, width)
  local = _check_sharding(global_batch_size, process_index, process_count)
  check_split(split)
  n = len(split)
  if n == 0:
    raise DataError(split.name, "the split is empty", "Check the split file")
  samples.eval_sample(split, 0, height=height, width=width)

  def batches():
    with concurrent.futures.ThreadPoolExecutor(num_workers or default_workers()) as pool:
      for s in range(-(-n // global_batch_size)):
        pos = s * global_batch_size + process_index * local + np.arange(local)
        valid = pos < n
        idx = np.where(valid, pos, 0)
        batch = collate(list(pool.map(
            lambda t: samples.eval_sample(split, int(t), height=height, width=width), idx)))
        batch["_mask"] = valid
        yield batch

  return batches()
