"""Where the evaluation samples come from: the synthetic world, its TFDS build, frame stores.

Every source yields **samples**, plain dicts with these keys:

* ``name`` (str): the sample's name in the per-image results and picture file
  names. Frame stores: ``f"{i:05d}"``, ``i`` the sample's position in the split
  (0-based, split order). Synthetic sequences: ``f"{sequence}_{t:04d}"``,
  ``sequence`` the sequence's seed (``sequence_id``) and ``t`` the centre
  frame's position in the sequence (``sequence_of`` in ``evaluators`` splits it).
* ``frames``: ``[3, h, w, 3]`` RGB, the frames (−1, 0, +1) around the centre
  frame (index 1). Frame stores: float32 in [0, 1], already LANCZOS-resized to
  the network size ``h × w`` (as the official loaders). Synthetic: uint8 at the
  rendered or stored size (``Predictor.prepare`` resizes when it differs).
* ``depth``: float32 ``[H, W]`` ground-truth z-depth of the centre frame in
  metres at its **native** size (0, or anything outside a protocol's range,
  where unknown); the protocols resize the prediction to it.
* ``regions`` (the synthetic world, rendered or from a store whose records
  carry ``dynamic`` masks): ``{"static": bool [H, W], "dynamic": bool [H, W]}``,
  the centre frame's pixels fixed in the world and those that are not (moving
  cars, the backdrop): the paper's Table 4 split.
* ``K``: float32 ``[3, 3]`` pixel intrinsics of the centre frame at the network
  size ``h × w`` (row 0 scaled by ``w``, row 1 by ``h``). Frame stores; the
  synthetic world (its family's field of view), when the network size is known.

Sequence ends: a frame without a previous or a next frame (the first and last
of a sequence) uses the centre frame as **both** neighbours (``sequence_triplets``,
as KITTI's loader), so every frame of a synthetic sequence is scored. Frame
stores hold their own triplets.

Every check of the input (a directory that is no store or build, a split it
lacks, ground truth that does not match) raises ``DataError`` naming the file
before any sample is read.
"""

import os
import pathlib
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from mono_vifi_jax.data.errors import DataError

Sample = Dict[str, Any]

# Defaults of the synthetic test split: the TFDS builder's "kitti" config.
SYNTHETIC_SEQUENCES = 8
SYNTHETIC_FRAMES = 100
ENDS_NOTE = ("the first and last frame of each sequence miss a neighbour: both neighbours are "
             "the centre frame there (KITTI's rule)")


def sequence_triplets(num_frames: int) -> List[Tuple[int, int, int]]:
  """``(prev, centre, next)`` positions per frame of a sequence of ``num_frames``.

  A frame that misses a neighbour (the first and the last) gets ``(t, t, t)``:
  the centre frame as both neighbours.
  """
  return [(t - 1, t, t + 1) if 0 < t < num_frames - 1 else (t, t, t) for t in range(num_frames)]


def sequence_samples(prefix: str, images: Sequence[np.ndarray], depths: Sequence[np.ndarray],
                     dynamic: Optional[Sequence[np.ndarray]],
                     intrinsics: Optional[Sequence[np.ndarray]] = None) -> Iterator[Sample]:
  """The samples of one sequence, one per frame (``sequence_triplets``).

  Args:
    prefix: the sequence's name (the sample names are ``f"{prefix}_{t:04d}"``).
    images: T frames ``[H, W, 3]``, in order.
    depths: T depth maps ``[H, W]`` in metres.
    dynamic: T bool ``[H, W]`` masks of the pixels that move, or None (no
      ``regions`` then).
    intrinsics: T ``[3, 3]`` pixel K at the network size, or None (no ``K``).

  Yields:
    samples (module docstring), frame 0 first.
  """
  for p, c, n in sequence_triplets(len(images)):
    sample = {"name": f"{prefix}_{c:04d}", "frames": np.stack([images[p], images[c], images[n]]),
              "depth": np.asarray(depths[c], np.float32)}
    if dynamic is not None:
      dyn = np.asarray(dynamic[c], bool)
      sample["regions"] = {"static": ~dyn, "dynamic": dyn}
    if intrinsics is not None:
      sample["K"] = np.asarray(intrinsics[c], np.float32)
    yield sample


def synthetic_rendered(num_sequences: int, num_frames: int, height: int, width: int,
                       seed_offset: int = 0, family: str = "city") -> Iterator[Sample]:
  """Renders the synthetic test sequences at the network size (GT and K at that size too).

  Sequence ``s`` is world ``TEST_SEED_OFFSET + seed_offset + s`` (the TFDS
  builder's test seeds) of family ``family`` (a ``synthetic.FAMILIES`` name),
  frames ``0 .. num_frames - 1``; frames are uint8 ``[3, height, width, 3]``.
  Nothing is read from disk.
  """
  from mono_vifi_jax.data import synthetic  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax.data.synthetic_tfds import TEST_SEED_OFFSET  # pylint: disable=import-outside-toplevel
  world = synthetic.family(family)
  for s in range(num_sequences):
    seed = TEST_SEED_OFFSET + seed_offset + s
    seq = synthetic.render_sequence(seed, num_frames, height, width, world)
    yield from sequence_samples(f"{seed}", seq["image"], seq["depth"], seq["dynamic"], seq["K"])


def builder_dir(path: str) -> pathlib.Path:
  """The directory of the one TFDS build at or below ``path`` (holding ``dataset_info.json``)."""
  root = pathlib.Path(path)
  if (root / "dataset_info.json").is_file():
    return root
  found = sorted(p.parent for p in root.glob("**/dataset_info.json"))
  if len(found) != 1:
    raise DataError(root, f"expected one TFDS build below it, found {len(found)}",
                    "Pass the build's directory (the one holding dataset_info.json)")
  return found[0]


def synthetic_from_tfds(path: str, split: str = "test", height: Optional[int] = None,
                        width: Optional[int] = None) -> Tuple[int, Iterator[Sample]]:
  """Reads a ``synthetic_tfds`` build: ``(number of frames, samples)``.

  The split is checked now; the samples are read lazily, sequence by sequence
  (records of a sequence are consecutive), at the stored size, with ``regions``,
  and with ``height`` and ``width`` (the network size) each record's ``K`` at that
  size (from its ``K_norm``: the build's world's field of view).
  Each call opens the build again, so the samples can be read once per call.
  """
  import tensorflow_datasets as tfds  # pylint: disable=import-outside-toplevel
  builder = tfds.builder_from_directory(os.fspath(builder_dir(path)))
  if split not in builder.info.splits:
    raise DataError(path, f"no split {split!r} (has {sorted(builder.info.splits)})",
                    "Pick one of them (evaluate.py: --split synthetic=SPLIT)")
  source = builder.as_data_source(split=split)

  def gen():
    seq: List[Mapping[str, Any]] = []
    for i in range(len(source) + 1):
      rec = source[i] if i < len(source) else None
      if seq and (rec is None or rec["sequence_id"] != seq[0]["sequence_id"]):
        ks = None
        if height is not None and width is not None:
          scale = np.array([[width], [height], [1.0]], np.float32)
          ks = [np.asarray(r["K_norm"], np.float32)[:3, :3] * scale for r in seq]
        yield from sequence_samples(str(seq[0]["sequence_id"]), [r["image"] for r in seq],
                                    [r["depth"] for r in seq], [r["dynamic"] for r in seq], ks)
        seq = []
      if rec is not None:
        seq.append(rec)
  return len(source), gen()


def default_split(store_dir: str) -> str:
  """A store's ``test`` split, or its only split (``DataError`` when neither exists)."""
  from mono_vifi_jax.data import frame_store  # pylint: disable=import-outside-toplevel
  splits = frame_store.store_splits(store_dir)
  if "test" in splits:
    return "test"
  if len(splits) != 1:
    raise DataError(store_dir, f"the store has splits {splits} and none is 'test'",
                    "Pick one (evaluate.py: --split NAME=SPLIT)")
  return splits[0]


def open_store(store_dir: str, split_name: Optional[str], gt_file: Optional[str] = None):
  """Opens and checks a frame-store split and its GT: ``(FrameSplit, GT list or None)``.

  Args:
    store_dir: a frame store's directory (``experiments/build_dataset.py``).
    split_name: the split; None takes ``default_split``.
    gt_file: a ``gt_depths.npz`` (one ``[H, W]`` map in metres per sample, in
      split order) replacing the store's own GT, or None.

  Returns:
    ``(split, gts)``: the opened ``FrameSplit`` and the GT file's maps (None
    without ``gt_file``). Raises ``DataError`` when the GT file does not match
    the split or the split has no GT at all.
  """
  from mono_vifi_jax.data import frame_store, kitti  # pylint: disable=import-outside-toplevel
  split_name = split_name or default_split(store_dir)  # names a directory that is no store
  split = frame_store.open_split(store_dir, split_name)
  gts = kitti.load_gt_depths(gt_file) if gt_file else None
  if gts is not None and len(gts) != len(split):
    raise DataError(gt_file, f"{len(gts)} ground-truth maps for the {len(split)} samples of "
                    f"{split.name}", "Use the gt_depths.npz made for this split file")
  if gts is None and not split.has_depth:
    raise DataError(store_dir, f"split {split_name!r} has no ground-truth depth",
                    "Rebuild the store with GT or pass a gt_depths.npz (evaluate.py: "
                    "--gt_file NAME=gt_depths.npz)")
  return split, gts


def store_samples(split, gts: Optional[List[np.ndarray]], height: int, width: int,
                  batch_size: int) -> Iterator[Sample]:
  """Samples of an opened split, in split order (module docstring: frames, depth, K, and
  ``regions`` where the store's records mark the moving pixels).

  Args:
    split: a ``FrameSplit`` (``open_store``).
    gts: ground truth replacing the store's (one map per sample), or None.
    height, width: network size the frames are LANCZOS-resized to.
    batch_size: samples decoded together (``batching.eval_batches``); no effect
      on the values.
  """
  from mono_vifi_jax.data import batching  # pylint: disable=import-outside-toplevel
  i = 0
  for batch in batching.eval_batches(split, height=height, width=width,
                                     global_batch_size=batch_size):
    for j in np.flatnonzero(batch["_mask"]):
      # The store's own GT size (the padded maps are cropped to it); none without GT.
      hd, wd = (int(v) for v in batch["depth_hw"][j]) if "depth_hw" in batch else (0, 0)
      gt = batch["depth"][j, :hd, :wd] if gts is None else gts[i]
      sample = {"name": f"{i:05d}", "frames": batch["frames"][j], "depth": gt, "K": batch["K"][j]}
      if "dynamic" in batch:
        dyn = batch["dynamic"][j, :hd, :wd]
        if dyn.shape == gt.shape:  # a replacing GT of another size has no regions
          sample["regions"] = {"static": ~dyn, "dynamic": dyn}
      yield sample
      i += 1
