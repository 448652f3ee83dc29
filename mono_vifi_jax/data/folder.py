"""A folder of video sequences: your own footage as a frame store.

Raw layout (read only)::

  <root>/<sequence>/image/*.png|*.jpg     frames, in file-name order
  <root>/<sequence>/intrinsics.txt        3×3 pixel K of the images (3 rows of 3 numbers)
  <root>/<sequence>/depth/<stem>.npy      optional: float [h, w] depth in metres
                                          (0 = unknown), one per image, same size

Options: ``stride`` keeps every stride-th frame (after sorting), and
``static_threshold`` drops near-static frames: walking through the strided
frames, a frame is kept only if the mean absolute difference between it and the
last kept frame (RGB in [0, 1], all pixels and channels, native resolution) is
at least the threshold (the first frame is always kept). Samples are the
consecutive triplets of the kept frames. Each sequence must keep at least three
frames, and all its images must have one size. ``K`` is stored normalised by
that size.
"""

import pathlib
from typing import Iterable, List, Mapping, Optional, Sequence

import numpy as np
from PIL import Image
from tqdm import tqdm

from mono_vifi_jax.data import frame_store
from mono_vifi_jax.data.errors import DataError, PathLike

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
INTRINSICS_FILE = "intrinsics.txt"


def list_sequences(root: PathLike) -> List[str]:
  """Names of the sub-folders of ``root`` that have an ``image/`` folder, sorted."""
  root = pathlib.Path(root)
  seqs = sorted(p.name for p in root.iterdir() if (p / "image").is_dir()) if root.is_dir() else []
  if not seqs:
    raise DataError(root, "no <sequence>/image/ folder found",
                    "Lay the frames out as <root>/<sequence>/image/*.png")
  return seqs


def list_images(seq_dir: PathLike) -> List[pathlib.Path]:
  """The sequence's image files in name order."""
  img_dir = pathlib.Path(seq_dir) / "image"
  if not img_dir.is_dir():
    raise DataError(img_dir, "image folder not found", "Put the frames in <sequence>/image/")
  return sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_EXTS and p.is_file())


def read_intrinsics(path: PathLike) -> np.ndarray:
  """Reads a 3×3 pixel K (float64) from ``intrinsics.txt``."""
  path = pathlib.Path(path)
  fix = "Write the 3x3 pixel intrinsics of the images as three rows of three numbers"
  if not path.is_file():
    raise DataError(path, "intrinsics file not found", fix)
  try:
    K = np.loadtxt(path, dtype=np.float64, ndmin=2)
  except ValueError as e:
    raise DataError(path, f"cannot parse the intrinsics ({e})", fix) from e
  if K.shape != (3, 3) or not np.all(np.isfinite(K)):
    raise DataError(path, f"intrinsics of shape {K.shape} (or not finite), not 3x3", fix)
  if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
    raise DataError(path, "not a pinhole K (need fx, fy > 0 and last row 0 0 1)", fix)
  return K


def _load_rgb(path: pathlib.Path) -> np.ndarray:
  try:
    with Image.open(path) as img:
      return np.asarray(img.convert("RGB"))
  except Exception as e:
    raise DataError(path, f"cannot read the image ({type(e).__name__}: {e})",
                    "Replace or delete the file") from e


def select_frames(images: Iterable[np.ndarray], threshold: float) -> List[int]:
  """Indices of the frames kept by the static-frame rule (see the module docstring).

  Args:
    images: uint8 ``[h, w, 3]`` frames in order (any iterable; one frame is held
      at a time besides the last kept one).
    threshold: minimum mean absolute difference to the last kept frame, in [0, 1]
      units; 0 keeps everything.

  Returns:
    kept indices, starting with 0.
  """
  kept, last = [], None
  for i, img in enumerate(images):
    cur = img.astype(np.float32) / np.float32(255.0)
    if last is None or threshold <= 0 or float(np.mean(np.abs(cur - last))) >= threshold:
      kept.append(i)
      last = cur
  return kept


class VideoFolder(frame_store.FrameStoreBuilder):
  """Frames of ``<root>/<sequence>/image/`` with per-sequence intrinsics and optional depth."""

  name = "mono_vifi_video_folder"
  MANUAL_DOWNLOAD_INSTRUCTIONS = "manual_dir = <root> with <sequence>/image/ folders."

  def __init__(self, *, splits: Optional[Mapping[str, Sequence[str]]] = None, stride: int = 1,
               static_threshold: float = 0.0, **kwargs):
    """Args:
      splits: split name → sequence names; default ``{"train": every sequence}``.
      stride: keep every stride-th frame (>= 1).
      static_threshold: drop frames closer than this to the last kept one (0 = off).
      **kwargs: for ``FrameStoreBuilder`` (``build_workers``, ``data_dir``, ...).
    """
    if int(stride) != stride or stride < 1:
      raise DataError(f"stride={stride!r}", "not a positive integer", "Use stride >= 1")
    if not static_threshold >= 0:
      raise DataError(f"static_threshold={static_threshold!r}", "negative or NaN",
                      "Use a threshold >= 0 (0 keeps every frame)")
    self._splits = None if splits is None else {k: list(v) for k, v in splits.items()}
    self._stride = int(stride)
    self._threshold = float(static_threshold)
    super().__init__(**kwargs)

  def _plan_splits(self, root):
    splits = self._splits if self._splits is not None else {"train": list_sequences(root)}
    return {name: self._plan_split(root, name, seqs) for name, seqs in splits.items()}

  def _plan_split(self, root, name, seqs) -> frame_store.SplitPlan:
    frames: List[frame_store.FrameRecord] = []
    triplets = []
    with_depth = []
    sizes = []
    for seq in tqdm(seqs, desc=f"Checking {name} sequences"):
      seq_dir = root / seq
      paths = list_images(seq_dir)[::self._stride]
      K = read_intrinsics(seq_dir / INTRINSICS_FILE)
      seq_sizes = set()

      def images():
        for p, img in zip(paths, frame_store.ordered_map(_load_rgb, paths, self._build_workers)):
          seq_sizes.add(img.shape[:2])
          if len(seq_sizes) > 1:
            raise DataError(p, f"image of size {img.shape[:2]}, other frames of the sequence "
                            f"are {sorted(seq_sizes - {img.shape[:2]})}",
                            "Resize the frames to one size (and adapt intrinsics.txt) or split "
                            "the sequence")
          yield img

      kept = select_frames(images(), self._threshold)
      if len(kept) < 3:
        raise DataError(seq_dir, f"{len(kept)} usable frame(s) after stride {self._stride} and "
                        f"static threshold {self._threshold}; a sample needs three",
                        "Add frames, lower the stride or threshold, or leave the sequence out")
      (h, w), = seq_sizes
      sizes.append((h, w))
      K_norm = K.astype(np.float32)
      K_norm[0] /= np.float32(w)
      K_norm[1] /= np.float32(h)
      depth_dir = seq_dir / "depth"
      with_depth.append(depth_dir.is_dir())
      base = len(frames)
      for i in kept:
        depth = None
        if depth_dir.is_dir():
          depth = self._depth_loader(depth_dir / f"{paths[i].stem}.npy", (h, w))
        frames.append(frame_store.FrameRecord(image=paths[i], K=K_norm, sequence=seq,
                                              frame_index=i * self._stride, depth=depth))
      triplets += [(base + k - 1, base + k, base + k + 1) for k in range(1, len(kept) - 1)]
    if any(with_depth) and not all(with_depth):
      missing = [s for s, f in zip(seqs, with_depth) if not f]
      raise DataError(root / missing[0] / "depth", f"no depth folder, while other sequences of "
                      f"split {name!r} have one", "Give every sequence of a split depth, or none")
    depth_shape = None
    if with_depth and all(with_depth):
      depth_shape = tuple(max(s[a] for s in sizes) for a in (0, 1))
    return frame_store.SplitPlan(frames, np.array(triplets, np.int64).reshape(-1, 3), depth_shape)

  @staticmethod
  def _depth_loader(path: pathlib.Path, hw):
    if not path.is_file():
      raise DataError(path, "depth map missing for this image",
                      "Write one <stem>.npy per image, or remove the depth folder")
    try:
      arr = np.load(path, mmap_mode="r")
    except ValueError as e:
      raise DataError(path, f"cannot read the depth ({e})", "Rewrite it with np.save") from e
    if arr.shape != tuple(hw):
      raise DataError(path, f"depth of shape {arr.shape}, not the image's {tuple(hw)}",
                      "Save the depth at the image resolution")

    return lambda: np.asarray(np.load(path), np.float32)


def build_folder(raw_root: PathLike, data_dir: PathLike, **kwargs) -> str:
  """Builds (once) the video-folder frame store; returns its directory. See ``VideoFolder``."""
  return frame_store.build_store(VideoFolder, raw_root, data_dir, **kwargs)
