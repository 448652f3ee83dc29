"""Frame stores: raw datasets written once as per-frame TFDS ArrayRecord stores, and read back.

Every dataset reader (``kitti``, ``cityscapes``, ``make3d``, ``folder``) is a TFDS
``GeneratorBasedBuilder`` (``FrameStoreBuilder``) that reads the user's raw files
from its ``manual_dir`` (read only) and writes, once, into its own ``data_dir``
an ArrayRecord store with **one example per frame**, in generation order
(shuffling disabled). Building and reading need no TensorFlow. An example holds:

* ``image``: uint8 ``[h, w, 3]`` RGB at the stored (native) resolution, PNG
  encoded (a source PNG that is already 8-bit RGB is copied byte for byte);
* ``K``: float32 ``[3, 3]`` intrinsics **normalised** by the stored image size
  (row 0 divided by w, row 1 by h), as the official loaders' ``K`` (docs/conventions.md §1);
  pixel intrinsics at H×W are ``diag(W, H, 1)·K``;
* ``depth``: float32 ``[hd, wd]`` ground-truth depth in metres (0 = no
  measurement), or ``[0, 0]`` when the frame has none;
* ``sequence`` (text) and ``frame_index`` (int64): where the frame came from.

Samples are triplets of frame indices ``(prev, centre, next)``, kept in the
store's metadata (``triplets/<split>``), so each frame is stored once however many
triplets use it. ``open_split`` reads a split back as a ``FrameSplit``; it also
reads other per-frame stores such as ``synthetic_tfds`` (triplets formed from
consecutive ``frame_index`` within a sequence, normalised K from ``K_norm``).
Any object with ``len(source)`` and ``source[i] -> dict of numpy`` (as
``tfds.data_source`` returns) can stand in for a store. ``read_frame`` and
``read_triplet`` read a split's frames with the checks every consumer needs;
``data.samples`` turns them into samples.

Writing: ``build_store`` runs a ``FrameStoreBuilder`` subclass, whose
``_plan_splits`` returns one ``SplitPlan`` (``FrameRecord`` per frame, triplets)
per split; ``check_image(s)`` and ``ordered_map`` are the builders' shared helpers.
"""

import abc
import collections
import concurrent.futures
import contextlib
import dataclasses
import inspect
import io
import os
import pathlib
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Union

from etils import epath
import numpy as np
from PIL import Image
import tensorflow_datasets as tfds
from tqdm import tqdm

from mono_vifi_jax.data.errors import DataError, PathLike


STORE_VERSION = "1.0.0"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------
# Frame store: writing
# ----------------------------------------------------------------------------

@dataclasses.dataclass
class FrameRecord:
  """One frame to store.

  Attributes:
    image: path of the source image (stored verbatim when it is an 8-bit RGB
      PNG, re-encoded as PNG after PIL ``convert("RGB")`` otherwise) or a PIL
      image (PNG encoded).
    K: ``[3, 3]`` intrinsics normalised by the stored image size.
    sequence: name of the sequence the frame belongs to.
    frame_index: index of the frame in its sequence (the file's number).
    depth: ``None`` or a zero-argument function returning the ``[hd, wd]``
      ground-truth depth in metres (called only while writing, so the GT of a
      whole split never has to sit in memory).
  """
  image: Union[PathLike, Image.Image, Callable[[], Image.Image]]
  K: np.ndarray
  sequence: str
  frame_index: int
  depth: Optional[Callable[[], np.ndarray]] = None


@dataclasses.dataclass
class SplitPlan:
  """The frames of one split and its samples.

  Attributes:
    frames: the frames, stored in this order.
    triplets: ``[N, 3]`` int frame indices (prev, centre, next) per sample.
    depth_shape: largest ``(hd, wd)`` of the split's GT, or None without GT.
  """
  frames: List[FrameRecord]
  triplets: np.ndarray
  depth_shape: Optional[Sequence[int]] = None

  def sorted(self) -> "SplitPlan":
    """The same plan with frames in (sequence, frame_index) order, triplets remapped."""
    order = sorted(range(len(self.frames)),
                   key=lambda i: (self.frames[i].sequence, self.frames[i].frame_index))
    new_index = np.empty(len(order), np.int64)
    new_index[order] = np.arange(len(order))
    triplets = new_index[np.asarray(self.triplets, np.int64).reshape(-1, 3)]
    return SplitPlan([self.frames[i] for i in order], triplets, self.depth_shape)


def frame_features() -> tfds.features.FeaturesDict:
  """The TFDS features of one stored frame (see the module docstring)."""
  return tfds.features.FeaturesDict({
      "image": tfds.features.Image(shape=(None, None, 3), dtype=np.uint8, encoding_format="png"),
      "K": tfds.features.Tensor(shape=(3, 3), dtype=np.float32),
      "depth": tfds.features.Tensor(shape=(None, None), dtype=np.float32, encoding="zlib"),
      "sequence": tfds.features.Text(),
      "frame_index": np.int64,
  })


def _png_bytes(img: Image.Image) -> bytes:
  buf = io.BytesIO()
  (img if img.mode == "RGB" else img.convert("RGB")).save(buf, format="PNG")
  return buf.getvalue()


def _store_image(image) -> bytes:
  """PNG bytes of a record's image: the source file itself when it is 8-bit RGB PNG."""
  if callable(image) and not isinstance(image, Image.Image):
    image = image()
  if isinstance(image, Image.Image):
    return _png_bytes(image)
  data = pathlib.Path(image).read_bytes()
  # IHDR: bit depth at byte 24, colour type at 25 (2 = RGB), interlace at 28.
  if (data[:8] == _PNG_SIGNATURE and data[24] == 8 and data[25] == 2 and data[28] == 0
      and b"tRNS" not in data):
    return data
  with Image.open(image) as img:
    return _png_bytes(img.convert("RGB"))


def _example(rec: FrameRecord) -> Dict[str, Any]:
  depth = np.zeros((0, 0), np.float32) if rec.depth is None else np.asarray(rec.depth(), np.float32)
  return {
      "image": _store_image(rec.image),
      "K": np.asarray(rec.K, np.float32).reshape(3, 3),
      "depth": depth,
      "sequence": rec.sequence,
      "frame_index": int(rec.frame_index),
  }


def check_image(path: PathLike, fix: str):
  """Raises DataError if ``path`` is missing or not a readable image.

  PNGs are checked with PIL's ``verify`` (chunk CRCs up to IEND, so truncation
  shows), other formats are decoded fully.

  Returns:
    the image size ``(width, height)``.
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise DataError(path, "image file not found", fix)
  try:
    with Image.open(path) as img:
      size = img.size
      if img.format == "PNG":
        img.verify()
      else:
        img.load()
    return size
  except Exception as e:  # PIL raises many types (OSError, SyntaxError, ...).
    raise DataError(path, f"cannot read the image ({type(e).__name__}: {e})",
                    "Re-download or re-extract this file, or drop it from the split") from e


def default_workers() -> int:
  """Threads for building stores and decoding batches: the cores of this host."""
  return max(1, os.cpu_count() or 1)


def ordered_map(fn: Callable, items: Sequence, workers: Optional[int] = None,
                window: Optional[int] = None) -> Iterator:
  """``map(fn, items)`` on a thread pool, in order, with at most ``window`` results pending.

  Unlike ``Executor.map`` it does not submit everything up front, so decoded images
  of a long sequence never pile up in memory. Exceptions surface in order.
  """
  workers = workers or default_workers()
  window = window or 2 * workers
  if workers == 1:
    yield from map(fn, items)
    return
  with concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="store") as pool:
    pending = collections.deque()
    it = iter(items)
    try:
      for item in it:
        pending.append(pool.submit(fn, item))
        if len(pending) >= window:
          yield pending.popleft().result()
      while pending:
        yield pending.popleft().result()
    finally:
      for f in pending:
        f.cancel()


def check_images(items: Sequence, desc: str, workers: Optional[int] = None) -> List:
  """``check_image`` over ``(path, fix)`` pairs on a thread pool, with a progress bar.

  Returns:
    the ``(width, height)`` of each image, in order; the first bad one raises.
  """
  items = list(items)
  return list(tqdm(ordered_map(lambda pf: check_image(*pf), items, workers), total=len(items),
                   desc=desc))


class FrameStoreBuilder(tfds.core.GeneratorBasedBuilder):
  """Base class of the dataset builders: one example per frame, triplets in metadata.

  Subclasses implement ``_plan_splits(root)``, which must validate the raw input
  completely (raising ``DataError``) before returning; only then is anything
  written. Build with ``build_store``.
  """

  VERSION = tfds.core.Version(STORE_VERSION)
  RELEASE_NOTES = {STORE_VERSION: "One example per frame; triplets in metadata."}
  MANUAL_DOWNLOAD_INSTRUCTIONS = ("Pass the raw dataset root as manual_dir (see the reader's "
                                  "docstring).")

  def __init__(self, *, build_workers: Optional[int] = None, **kwargs):
    """Args:
      build_workers: threads that check and encode frames (default: all cores).
      **kwargs: for ``tfds.core.GeneratorBasedBuilder`` (``data_dir``, ...).
    """
    self._build_workers = build_workers or default_workers()
    super().__init__(**kwargs)

  @tfds.core.utils.classproperty
  @classmethod
  def code_path(cls) -> epath.Path:
    # TFDS's own lookup of a packaged builder's file needs the importlib_resources
    # backport, which is not a dependency here; the answer is just this file.
    return epath.Path(inspect.getfile(cls))

  def _info(self) -> tfds.core.DatasetInfo:
    return tfds.core.DatasetInfo(builder=self, description=(self.__doc__ or "").strip(),
                                 features=frame_features(), metadata=tfds.core.MetadataDict(),
                                 disable_shuffling=True)

  @abc.abstractmethod
  def _plan_splits(self, root: pathlib.Path) -> Dict[str, SplitPlan]:
    """Reads and validates the raw dataset under ``root``; returns one plan per split."""

  def _split_generators(self, dl_manager):
    plans = {name: plan.sorted()
             for name, plan in self._plan_splits(pathlib.Path(dl_manager.manual_dir)).items()}
    for name, plan in plans.items():
      triplets = np.asarray(plan.triplets, np.int64).reshape(-1, 3)
      self.info.metadata[f"triplets/{name}"] = triplets.tolist()
      self.info.metadata[f"depth_shape/{name}"] = (
          None if plan.depth_shape is None else [int(v) for v in plan.depth_shape])
    return {name: self._generate_examples(plan) for name, plan in plans.items()}

  def _generate_examples(self, plan: SplitPlan):
    # Decoding, resizing and PNG encoding run on worker threads (they release the
    # GIL); TFDS only serialises the finished examples, in order.
    examples = ordered_map(_example, plan.frames, self._build_workers)
    yield from enumerate(examples)


def build_store(builder_cls, raw_root: PathLike, data_dir: PathLike, **kwargs) -> str:
  """Builds a frame store once (a no-op when it already exists) and returns its directory.

  Args:
    builder_cls: a ``FrameStoreBuilder`` subclass.
    raw_root: the user's raw dataset root (read only).
    data_dir: where TFDS writes the store; must not lie inside ``raw_root``.
    **kwargs: the builder's own options.

  Returns:
    the store directory (``<data_dir>/<name>/<version>``), for ``open_split``.
  """
  raw = pathlib.Path(raw_root).resolve()
  out = pathlib.Path(data_dir).resolve()
  if not raw.is_dir() or not any(raw.iterdir()):
    raise DataError(raw, "raw dataset folder not found or empty",
                    "Pass the folder that holds the extracted dataset")
  if out == raw or raw in out.parents:
    raise DataError(out, f"data_dir lies inside the raw dataset folder {raw}",
                    "Choose a data_dir outside it; the readers never write into your data")
  builder = builder_cls(data_dir=os.fspath(out), file_format="array_record", **kwargs)
  prepare_locally(builder, download_dir=os.fspath(out / "downloads"),
                  # Local data only: never look for a prepared copy on GCS.
                  download_config=tfds.download.DownloadConfig(manual_dir=os.fspath(raw),
                                                               try_download_gcs=False))
  return os.fspath(builder.data_dir)


def prepare_locally(builder, **kwargs) -> None:
  """``builder.download_and_prepare(**kwargs)`` with our own one-line messages instead
  of TFDS's "Downloading and preparing dataset Unknown size ..." (nothing is
  downloaded here); TFDS's progress bars stay. A no-op for a prepared store."""
  if os.path.exists(os.path.join(builder.data_dir, "dataset_info.json")):
    return
  print(f"building the frame store {builder.name} in {builder.data_dir} (once; later runs "
        "reuse it)", flush=True)
  with contextlib.redirect_stdout(io.StringIO()):
    builder.download_and_prepare(**kwargs)
  print(f"built {builder.data_dir}", flush=True)


# ----------------------------------------------------------------------------
# Frame store: reading
# ----------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class FrameSplit:
  """A readable split: frames with random access and the samples over them.

  Attributes:
    source: ``len(source)`` and ``source[i] -> dict`` with ``image`` uint8
      ``[h, w, 3]``, ``K`` float32 ``[3, 3]`` (normalised) and optionally
      ``depth`` float32 ``[hd, wd]`` (``[0, 0]`` = none).
    triplets: ``[N, 3]`` int64 frame indices (prev, centre, next).
    name: used in error messages.
    depth_shape: largest GT ``(hd, wd)``; None when the split has no GT.
  """
  source: Any
  triplets: np.ndarray
  name: str = "split"
  depth_shape: Optional[Sequence[int]] = None

  @property
  def has_depth(self) -> bool:
    return self.depth_shape is not None

  def __len__(self) -> int:
    return len(self.triplets)


class _NormalisedK:
  """A source view whose ``K`` is the top-left 3×3 of the record's ``K_norm``.

  Stores such as ``synthetic_tfds`` keep pixel intrinsics in ``K`` and the
  KITTI-style normalised 4×4 in ``K_norm``; the pipeline reads normalised ``K``.
  """

  def __init__(self, source):
    self._source = source

  def __len__(self):
    return len(self._source)

  def __getitem__(self, i):
    ex = dict(self._source[i])
    ex["K"] = np.asarray(ex["K_norm"], np.float32)[:3, :3]
    return ex


def triplets_from_sequences(sequence: Sequence, frame_index: Sequence) -> np.ndarray:
  """Consecutive-frame triplets of records laid out in (sequence, frame) order.

  Record i is a centre when records i − 1 and i + 1 belong to its sequence and have
  frame indices one less and one more than its own.

  Args:
    sequence: per-record sequence key (any comparable value).
    frame_index: per-record frame number.

  Returns:
    ``[N, 3]`` int64 (prev, centre, next).
  """
  seq = list(sequence)
  idx = np.asarray(frame_index, np.int64)
  out = [(i - 1, i, i + 1) for i in range(1, len(seq) - 1)
         if seq[i - 1] == seq[i] == seq[i + 1] and idx[i - 1] + 1 == idx[i] == idx[i + 1] - 1]
  return np.array(out, np.int64).reshape(-1, 3)


def with_strides(split: FrameSplit, strides: Sequence[int]) -> FrameSplit:
  """``split`` with triplets ``s`` frames apart for each ``s`` in ``strides``, stride 1 first.

  The stride-``s`` triplet of a centre ``c`` is ``(prev^s(c), c, next^s(c))``, where
  ``prev`` and ``next`` follow the split's own (stride-1) triplets, so it exists when the
  chain of triplets reaches ``s`` frames to each side of ``c`` (frames of one sequence;
  no sequence metadata is needed). ``strides=(1,)`` returns ``split`` itself.

  Raises:
    DataError: a stride below 1, a repeated stride, or one that leaves no triplet.
  """
  strides = [int(s) for s in strides]
  if not strides or min(strides) < 1 or len(set(strides)) != len(strides):
    raise DataError(f"strides={tuple(strides)}", "not distinct positive frame gaps",
                    "Use e.g. (1,) or (1, 2)")
  if strides == [1]:
    return split
  trip = np.asarray(split.triplets, np.int64).reshape(-1, 3)
  prev = dict(zip(trip[:, 1].tolist(), trip[:, 0].tolist()))
  nxt = dict(zip(trip[:, 1].tolist(), trip[:, 2].tolist()))
  out = []
  for s in sorted(strides):
    rows = []
    for c in trip[:, 1].tolist():
      p, n = c, c
      for _ in range(s):  # s steps along the triplets to each side
        p, n = prev.get(p), nxt.get(n)
        if p is None or n is None:
          break
      else:
        rows.append((p, c, n))
    if not rows:
      raise DataError(split.name, f"no triplet spans {s} frames to each side",
                      "Use smaller strides or longer sequences")
    out.append(np.array(rows, np.int64))
  return dataclasses.replace(split, triplets=np.concatenate(out),
                             name=f"{split.name} (strides {tuple(sorted(strides))})")


def _store_builder(store_dir: PathLike):
  """The TFDS builder of a frame store's directory, or ``DataError`` naming it."""
  store_dir = pathlib.Path(store_dir)
  if not (store_dir / "dataset_info.json").is_file():
    raise DataError(store_dir, "not a frame store (no dataset_info.json)",
                    "Pass the directory that experiments/build_dataset.py printed")
  return tfds.builder_from_directory(os.fspath(store_dir))


def store_splits(store_dir: PathLike) -> List[str]:
  """The names of a frame store's splits, sorted."""
  return sorted(_store_builder(store_dir).info.splits)


def open_split(store_dir: PathLike, split: str) -> FrameSplit:
  """Opens one split of a frame store (``build_store``'s, or any per-frame TFDS store).

  Triplets come from the ``triplets/<split>`` metadata when present; otherwise they
  are formed from consecutive records of one sequence (``sequence`` or
  ``sequence_id``, and ``frame_index``), read without decoding images. A
  ``K_norm`` feature, when present, provides the normalised K.

  Args:
    store_dir: the store's directory (``<data_dir>/<name>[/<config>]/<version>``).
    split: split name, e.g. ``"train"``.

  Returns:
    the ``FrameSplit`` (reads through ``tfds`` ArrayRecord data sources).
  """
  store_dir = pathlib.Path(store_dir)
  builder = _store_builder(store_dir)
  if split not in builder.info.splits:
    raise DataError(store_dir, f"no split {split!r} (has {sorted(builder.info.splits)})",
                    "Pick one of the splits the store was built with")
  features = builder.info.features
  missing = {"image", "K"} - set(features.keys())
  if missing:
    raise DataError(store_dir, f"records lack {sorted(missing)}", "Use a per-frame image store")
  meta = builder.info.metadata or {}
  source = builder.as_data_source(split=split)
  if f"triplets/{split}" in meta:
    triplets = np.asarray(meta[f"triplets/{split}"], np.int64).reshape(-1, 3)
    depth_shape = meta.get(f"depth_shape/{split}")
  else:
    seq_key = "sequence" if "sequence" in features else "sequence_id"
    if seq_key not in features or "frame_index" not in features:
      raise DataError(store_dir, "no triplets in the metadata and no sequence/frame_index "
                      "features to form them", "Rebuild the store with a FrameStoreBuilder")
    skip = {k: tfds.decode.SkipDecoding() for k in features.keys()
            if k not in (seq_key, "frame_index")}
    light = builder.as_data_source(split=split, decoders=skip)
    recs = [light[i] for i in range(len(light))]
    triplets = triplets_from_sequences([r[seq_key] for r in recs], [r["frame_index"] for r in recs])
    depth_shape = None
    if "depth" in features:
      shape = features["depth"].shape
      depth_shape = list(shape) if None not in shape else None
  if "K_norm" in features:
    source = _NormalisedK(source)
  return FrameSplit(source=source, triplets=triplets, name=f"{store_dir.name}:{split}",
                    depth_shape=depth_shape)


def check_split(split: FrameSplit) -> None:
  """Raises DataError unless the split's triplets are ``[N, 3]`` indices of its frames."""
  trip = np.asarray(split.triplets)
  n = len(split.source)
  if trip.ndim != 2 or trip.shape[1] != 3:
    raise DataError(split.name, f"triplets have shape {trip.shape}, not [N, 3]",
                    "Rebuild the store")
  if trip.size and (trip.min() < 0 or trip.max() >= n):
    raise DataError(split.name, f"triplets index frames outside [0, {n})", "Rebuild the store")


def read_frame(split: FrameSplit, i: int) -> Dict[str, np.ndarray]:
  """Frame ``i`` of the split's source, checked: ``image`` uint8 ``[h, w, 3]``, ``K``, ...

  Raises:
    DataError: when the record cannot be decoded or its image is not uint8 RGB.
  """
  try:
    ex = split.source[int(i)]
  except Exception as e:  # Corrupt records surface here as decoder errors.
    raise DataError(f"{split.name} frame {i}", f"cannot read the frame ({type(e).__name__}: {e})",
                    "Rebuild the store; if it persists, check the raw file") from e
  img = np.asarray(ex["image"])
  if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
    raise DataError(f"{split.name} frame {i}",
                    f"image is {img.dtype} {img.shape}, not uint8 [h, w, 3]", "Rebuild the store")
  return ex


def read_triplet(split: FrameSplit, t: int) -> List[Dict[str, np.ndarray]]:
  """The three frames (prev, centre, next) of triplet ``t``, each read once."""
  idx = [int(v) for v in split.triplets[t]]
  cache = {}
  for i in idx:
    if i not in cache:
      cache[i] = read_frame(split, i)
  return [cache[i] for i in idx]
