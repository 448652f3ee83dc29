"""The host input pipeline: frame stores on disk → flat numpy batches.

Frame store
-----------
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
``tfds.data_source`` returns) can stand in for a store.

Training batches (``TrainPipeline``)
-----------------------------------
Keys, with B the per-host batch size and H×W the network input size:

* ``frames``: float32 ``[B, 3, H, W, 3]`` in [0, 1], frames ordered (−1, 0, +1),
  flipped but not colour-augmented (the reference's ``color``).
* ``frames_aug``: float32 ``[B, 3, H, W, 3]``, colour-jittered copies
  (``color_aug``); equal to ``frames`` where ``color_aug`` is False.
* ``K``: float32 ``[B, 3, 3]`` pixel intrinsics at H×W of the centre frame.
* ``inv_K``: float32 ``[B, 4, 4]``, ``np.linalg.pinv`` of ``[[K, 0], [0, 1]]``
  (``intrinsics.inverse_4x4``, as the reference dataset's ``inv_K``).
* ``flip``, ``color_aug``: bool ``[B]``, the two coin flips of each sample
  (the flip mirrors every native frame; K is unchanged, as in the reference).
* ``index``: int32 ``[B]`` triplet index of each sample in the split.
* ``depth``: float32 ``[B, H, W]`` ground truth of the centre frame, flipped
  with it and resized with PIL NEAREST (``depth_size="input"``), or
  ``[B, hd, wd]`` at the stored resolution zero-padded to the split's largest
  GT plus ``depth_hw`` int32 ``[B, 2]`` (``depth_size="native"``). Only when the
  split has ground truth.

With ``use_affine`` (default), also (docs/conventions.md §12, via ``mono_vifi_jax.affine``):

* ``frames_affine``: float32 ``[B, 3, H, W, 3]``, the zoom-rotate-crop view of
  each native frame (LANCZOS ×ratio, PIL rotate +angle bilinear, crop W×H),
  not colour-augmented (``color_affine``).
* ``frame_affine_aug``: float32 ``[B, H, W, 3]``, the colour-jittered affine view
  of the centre frame (``color_aug_affine`` of frame 0).
* ``ratio``: float32 ``[B]`` zoom factor in [1.2, 2); ``angle``: float32 ``[B]``
  degrees, counter-clockwise; ``box``: int32 ``[B, 4]`` ``(x0, y0, w, h)`` in
  the H×W frame; ``crop_offset``: int32 ``[B, 2]`` ``(w0, h0)`` in the zoomed
  frame; ``Rc``: float32 ``[B, 3, 3]``; ``valid_mask_rec``, ``valid_mask_cons``:
  float32 ``[B, H, W, 1]`` in {0, 1}.

Evaluation batches (``eval_batches``): ``frames``, ``K``, ``index`` as above
(no augmentation), ``_mask`` bool ``[B]`` (False on padding that fills the last
batch), and ``depth`` ``[B, hd, wd]`` + ``depth_hw`` (native GT, zero-padded)
when the split has ground truth.

Randomness and order
--------------------
A training batch is a pure function of ``(seed, step)``: epoch
``e = step // steps_per_epoch`` visits the triplets in the order
``default_rng(seed + e).permutation(N)`` (the reference seeds its sampler with
seed + epoch), the global batch of step s is the next ``global_batch_size`` of
that order (the remainder of each epoch is dropped), and host ``p`` of ``n``
takes the p-th contiguous slice of ``global_batch_size // n`` of it, so the host
batches laid end to end are the one-host batch. Each sample draws everything
from ``default_rng([seed, e, triplet index])`` in the reference's order:
colour coin (p = 0.5), flip coin (p = 0.5), the four affine uniforms (ratio,
w0, h0, angle), then one ColorJitter draw per augmented image (frames −1, 0, +1,
then the affine centre frame; docs/conventions.md §4), or a single draw shared by all four
with ``shared_color_jitter``. ``draw_sample`` makes these draws (a ``SampleDraws``) and
``sample_from_draws`` applies them, so a sample can also be made from another
loader's draws (``experiments/parity_data.py`` replays the official loaders'). A
pipeline started at ``start_step = k`` therefore
yields exactly the batches a running one yields from step k on. Samples are
decoded and augmented by a thread pool (PIL, OpenCV and zlib release the GIL),
``prefetch`` batches ahead.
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

from mono_vifi_jax import affine as _affine
from mono_vifi_jax import intrinsics
from mono_vifi_jax.data import augment
from mono_vifi_jax.data.errors import DataError


PathLike = Union[str, os.PathLike]
Batch = Dict[str, np.ndarray]

# Network input sizes must be multiples of this (5 stride-2 stages).
SIZE_MULTIPLE = 32
STORE_VERSION = "1.0.0"
DEPTH_SIZES = ("input", "native")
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
  MANUAL_DOWNLOAD_INSTRUCTIONS = "Pass the raw dataset root as manual_dir (see the reader's docstring)."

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


# ----------------------------------------------------------------------------
# Samples
# ----------------------------------------------------------------------------

def check_size(height: int, width: int) -> None:
  """Raises DataError unless H and W are positive multiples of 32."""
  for name, v in (("height", height), ("width", width)):
    if not isinstance(v, (int, np.integer)) or v <= 0 or v % SIZE_MULTIPLE:
      raise DataError(f"{name}={v!r}", f"the network input size must be a positive multiple of "
                      f"{SIZE_MULTIPLE}", "Use e.g. 640x192, 1024x320 or 512x192")


def _read(split: FrameSplit, i: int) -> Dict[str, np.ndarray]:
  try:
    ex = split.source[int(i)]
  except Exception as e:  # Corrupt records surface here as decoder errors.
    raise DataError(f"{split.name} frame {i}", f"cannot read the frame ({type(e).__name__}: {e})",
                    "Rebuild the store; if it persists, check the raw file") from e
  img = np.asarray(ex["image"])
  if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
    raise DataError(f"{split.name} frame {i}", f"image is {img.dtype} {img.shape}, not uint8 [h, w, 3]",
                    "Rebuild the store")
  return ex


def _read_triplet(split: FrameSplit, t: int):
  idx = [int(v) for v in split.triplets[t]]
  cache = {}
  for i in idx:
    if i not in cache:
      cache[i] = _read(split, i)
  return [cache[i] for i in idx]


def _depth_of(ex, flip: bool) -> Optional[np.ndarray]:
  depth = np.asarray(ex.get("depth", np.zeros((0, 0), np.float32)), np.float32)
  if depth.size == 0:
    return None
  return augment.flip_lr(depth) if flip else depth


def _resize_depth_nearest(depth: np.ndarray, height: int, width: int) -> np.ndarray:
  if depth.shape == (height, width):
    return depth
  return np.asarray(Image.fromarray(depth, "F").resize((width, height), Image.NEAREST), np.float32)


def _pad_depth(split: FrameSplit, depth: Optional[np.ndarray], t: int):
  hd, wd = (int(v) for v in split.depth_shape)
  out = np.zeros((hd, wd), np.float32)
  if depth is None:
    raise DataError(f"{split.name} sample {t}", "the centre frame has no ground truth although the "
                    "split has", "Rebuild the store so every centre frame has depth")
  h, w = depth.shape
  out[:h, :w] = depth
  return out, np.array([h, w], np.int32)


@dataclasses.dataclass(frozen=True)
class SampleDraws:
  """Every random choice of one training sample (the reference's, in its order).

  Attributes:
    color_aug: the colour coin (the reference's ``random.random() > 0.5``).
    flip: the flip coin.
    affine_uniforms: ``[4]`` float64 U[0, 1) draws (ratio, w0, h0, angle) of
      ``affine.affine_params_from_uniforms``, or None without the affine view.
    jitters: one ``augment.ColorJitterParams`` per augmented image (frames −1,
      0, +1, then the affine centre frame when there is one); empty when
      ``color_aug`` is False.
  """
  color_aug: bool
  flip: bool
  affine_uniforms: Optional[np.ndarray]
  jitters: Sequence[augment.ColorJitterParams]


def draw_sample(rng: np.random.Generator, *, use_affine: bool = True,
                shared_color_jitter: bool = False) -> SampleDraws:
  """Draws one sample's ``SampleDraws`` from ``rng`` (colour coin, flip coin, affine, jitters).

  Args:
    rng: the sample's generator.
    use_affine: draw the four affine uniforms.
    shared_color_jitter: one ColorJitter draw for all images of the sample
      instead of the reference's independent draws.
  """
  do_color = bool(rng.random() > 0.5)
  do_flip = bool(rng.random() > 0.5)
  u = rng.random(4) if use_affine else None
  jitters = []
  if do_color:
    n = 3 + int(use_affine)
    jitters = ([augment.sample_color_jitter(rng)] * n if shared_color_jitter
               else [augment.sample_color_jitter(rng) for _ in range(n)])
  return SampleDraws(do_color, do_flip, u, tuple(jitters))


def train_sample(split: FrameSplit, t: int, *, seed: int, epoch: int, height: int, width: int,
                 use_affine: bool = True, shared_color_jitter: bool = False,
                 depth_size: str = "input") -> Batch:
  """One augmented training sample (the keys of the module docstring, without B).

  Args:
    split: the split.
    t: triplet index.
    seed, epoch: with ``t``, the seed of this sample's generator.
    height, width: network input size.
    use_affine: add the affine view and its parameters.
    shared_color_jitter: one ColorJitter draw for all images of the sample
      instead of the reference's independent draws.
    depth_size: ``"input"`` or ``"native"`` (see the module docstring).

  Returns:
    dict of numpy arrays.
  """
  draws = draw_sample(np.random.default_rng([int(seed), int(epoch), int(t)]),
                      use_affine=use_affine, shared_color_jitter=shared_color_jitter)
  return sample_from_draws(split, t, draws, height=height, width=width, depth_size=depth_size)


def sample_from_draws(split: FrameSplit, t: int, draws: SampleDraws, *, height: int, width: int,
                      depth_size: str = "input") -> Batch:
  """The training sample of triplet ``t`` made with the given random choices.

  ``train_sample`` is this with ``draw_sample``'s draws; given the reference
  loader's own draws it reproduces that loader's sample
  (``experiments/parity_data.py``).

  Args:
    split: the split.
    t: triplet index.
    draws: the sample's random choices (the affine view iff
      ``draws.affine_uniforms`` is not None).
    height, width: network input size.
    depth_size: ``"input"`` or ``"native"`` (see the module docstring).

  Returns:
    dict of numpy arrays (the keys of the module docstring, without B).
  """
  use_affine = draws.affine_uniforms is not None
  n_aug = 3 + int(use_affine)
  if draws.color_aug and len(draws.jitters) != n_aug:
    raise ValueError(f"{len(draws.jitters)} ColorJitter draws for {n_aug} augmented images")
  params = (_affine.affine_params_from_uniforms(np.asarray(draws.affine_uniforms)[None], height,
                                                width) if use_affine else None)

  exs = _read_triplet(split, t)
  natives = [Image.fromarray(np.asarray(ex["image"])) for ex in exs]
  if draws.flip:
    natives = [img.transpose(Image.FLIP_LEFT_RIGHT) for img in natives]
  frames = [augment.resize_lanczos(img, width, height) for img in natives]
  to_jitter = list(frames)
  if use_affine:
    p = {k: v[0] for k, v in params.items()}
    views = [augment.affine_view(img, p["wr"], p["hr"], p["angle"], p["w0"], p["h0"], width, height)
             for img in natives]
    to_jitter.append(views[1])
  if draws.color_aug:
    jittered = [augment.apply_color_jitter(img, d) for img, d in zip(to_jitter, draws.jitters)]
  else:
    jittered = to_jitter

  K = intrinsics.to_pixels(np.asarray(exs[1]["K"], np.float32), height, width)
  if use_affine and not np.all(np.isfinite(K)):
    raise DataError(f"{split.name} sample {t}", "the frame has no intrinsics (K is not finite), "
                    "which the affine augmentation needs", "Train on a split with intrinsics "
                    "or pass use_affine=False")
  out = {
      "frames": np.stack([augment.to_float(f) for f in frames]),
      "frames_aug": np.stack([augment.to_float(f) for f in jittered[:3]]),
      "K": K,
      "inv_K": intrinsics.inverse_4x4(K),
      "flip": np.bool_(draws.flip),
      "color_aug": np.bool_(draws.color_aug),
      "index": np.int32(t),
  }
  if use_affine:
    out["frames_affine"] = np.stack([augment.to_float(v) for v in views])
    out["frame_affine_aug"] = augment.to_float(jittered[3])
    entries = _affine.host_affine_entries(params, K[None], height, width)
    out.update({k: v[0] for k, v in entries.items()})
    out["crop_offset"] = np.array([p["w0"], p["h0"]], np.int32)
  if split.has_depth:
    depth = _depth_of(exs[1], draws.flip)
    if depth_size == "input":
      if depth is None:
        _pad_depth(split, depth, t)  # raises
      out["depth"] = _resize_depth_nearest(depth, height, width)
    else:
      out["depth"], out["depth_hw"] = _pad_depth(split, depth, t)
  return out


def eval_sample(split: FrameSplit, t: int, *, height: int, width: int) -> Batch:
  """One evaluation sample: resized frames, K and native GT; no randomness."""
  exs = _read_triplet(split, t)
  frames = [augment.resize_lanczos(Image.fromarray(np.asarray(ex["image"])), width, height)
            for ex in exs]
  out = {
      "frames": np.stack([augment.to_float(f) for f in frames]),
      "K": intrinsics.to_pixels(np.asarray(exs[1]["K"], np.float32), height, width),
      "index": np.int32(t),
  }
  if split.has_depth:
    out["depth"], out["depth_hw"] = _pad_depth(split, _depth_of(exs[1], False), t)
  return out


def collate(samples: Sequence[Batch]) -> Batch:
  """Stacks per-sample dicts into a batch (new leading axis B)."""
  return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


# ----------------------------------------------------------------------------
# Batching
# ----------------------------------------------------------------------------

def _check_split(split: FrameSplit) -> None:
  trip = np.asarray(split.triplets)
  n = len(split.source)
  if trip.ndim != 2 or trip.shape[1] != 3:
    raise DataError(split.name, f"triplets have shape {trip.shape}, not [N, 3]", "Rebuild the store")
  if trip.size and (trip.min() < 0 or trip.max() >= n):
    raise DataError(split.name, f"triplets index frames outside [0, {n})", "Rebuild the store")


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
               depth_size: str = "input", num_workers: Optional[int] = None, prefetch: int = 2):
    check_size(height, width)
    self.local_batch_size = _check_sharding(global_batch_size, process_index, process_count)
    _check_split(split)
    if depth_size not in DEPTH_SIZES:
      raise DataError(f"depth_size={depth_size!r}", "unknown option", f"Use one of {DEPTH_SIZES}")
    if use_affine and _affine is None:
      raise DataError("use_affine=True", "mono_vifi_jax.affine is not importable",
                      "Install the full package or pass use_affine=False")
    self.split = split
    self.height, self.width = int(height), int(width)
    self.global_batch_size = int(global_batch_size)
    self.seed = int(seed)
    self.process_index, self.process_count = int(process_index), int(process_count)
    self.use_affine = use_affine
    self.shared_color_jitter = shared_color_jitter
    self.depth_size = depth_size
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
      self._perm_cache = (epoch, np.random.default_rng(self.seed + int(epoch)).permutation(len(self.split)))
    return self._perm_cache[1]

  def local_indices(self, step: int) -> np.ndarray:
    """``[local_batch_size]`` triplet indices of this host's share of ``step``."""
    epoch, b = divmod(int(step), self.steps_per_epoch)
    start = b * self.global_batch_size + self.process_index * self.local_batch_size
    return self.permutation(epoch)[start:start + self.local_batch_size]

  def sample(self, epoch: int, t: int) -> Batch:
    return train_sample(self.split, t, seed=self.seed, epoch=epoch, height=self.height,
                        width=self.width, use_affine=self.use_affine,
                        shared_color_jitter=self.shared_color_jitter, depth_size=self.depth_size)

  def batch(self, step: int) -> Batch:
    """This host's batch of ``step``, computed synchronously."""
    epoch = int(step) // self.steps_per_epoch
    futures = [self._executor().submit(self.sample, epoch, int(t)) for t in self.local_indices(step)]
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
      batches (see the module docstring).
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
    batches (see the module docstring).
  """
  # Validate now (this is not a generator function), not at the first next().
  check_size(height, width)
  local = _check_sharding(global_batch_size, process_index, process_count)
  _check_split(split)
  n = len(split)
  if n == 0:
    raise DataError(split.name, "the split is empty", "Check the split file")
  eval_sample(split, 0, height=height, width=width)

  def batches():
    with concurrent.futures.ThreadPoolExecutor(num_workers or default_workers()) as pool:
      for s in range(-(-n // global_batch_size)):
        pos = s * global_batch_size + process_index * local + np.arange(local)
        valid = pos < n
        idx = np.where(valid, pos, 0)
        batch = collate(list(pool.map(
            lambda t: eval_sample(split, int(t), height=height, width=width), idx)))
        batch["_mask"] = valid
        yield batch

  return batches()
