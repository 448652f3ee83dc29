"""Make3D test set (134 images) for zero-shot evaluation (docs/conventions.md §9).

Raw layout (read only)::

  <root>/Test134/img-<name>.jpg
  <root>/Gridlaserdata/depth_sph_corr-<name>.mat

Each image (2272×1704) is cropped with the PIL box ``(0, 710, 1704, 1562)``
(1704×852, the 2:1 strip monodepth2 uses) and stored as PNG; the network input
is its LANCZOS resize, done by ``data.samples``. The ground truth is
``Position3DGrid[:, :, 3]`` of the ``.mat`` (55×305, metres) rows 17:38, i.e.
21×305, stored as float32. Make3D has no calibration, so ``K`` is NaN
(single-frame evaluation does not use it). A sample is the frame three times.

Several Test134 JPEGs are truncated; like the official loader
(``ImageFile.LOAD_TRUNCATED_IMAGES = True``), ``allow_truncated`` (default)
decodes what is there instead of failing.
"""

import contextlib
import pathlib
import threading
from typing import List, Optional, Sequence

import numpy as np
from PIL import Image, ImageFile
from scipy.io import loadmat

from mono_vifi_jax.data import frame_store
from mono_vifi_jax.data.errors import DataError, PathLike

CROP_BOX = (0, 710, 1704, 1562)
GT_ROWS = (17, 38)
GT_CHANNEL = 3  # Position3DGrid[..., 3] is the depth.


def read_split_file(path: PathLike) -> List[str]:
  """One image name per line (``060705-17.10.14-p-049t000``)."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise DataError(path, "split file not found", "Pass splits/make3d/test_files.txt")
  names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
  for n, name in enumerate(names, start=1):
    if len(name.split()) != 1:
      raise DataError(f"{path}:{n}", f"malformed line {name!r}", "One image name per line")
  if not names:
    raise DataError(path, "the split file has no lines", "Pass a non-empty split file")
  return names


def image_path(root: PathLike, name: str) -> pathlib.Path:
  return pathlib.Path(root) / "Test134" / f"img-{name}.jpg"


def depth_path(root: PathLike, name: str) -> pathlib.Path:
  return pathlib.Path(root) / "Gridlaserdata" / f"depth_sph_corr-{name}.mat"


_TRUNCATED_LOCK = threading.Lock()
_truncated_users = [0, False]  # active users, saved flag


@contextlib.contextmanager
def _truncated_images(allow: bool):
  """Sets PIL's global ``LOAD_TRUNCATED_IMAGES`` while any thread needs it.

  The flag is process-wide, so concurrent users are counted and the first value
  comes back when the last one leaves. ``allow=False`` leaves the flag alone.
  """
  if not allow:
    yield
    return
  with _TRUNCATED_LOCK:
    if _truncated_users[0] == 0:
      _truncated_users[1] = ImageFile.LOAD_TRUNCATED_IMAGES
      ImageFile.LOAD_TRUNCATED_IMAGES = True
    _truncated_users[0] += 1
  try:
    yield
  finally:
    with _TRUNCATED_LOCK:
      _truncated_users[0] -= 1
      if _truncated_users[0] == 0:
        ImageFile.LOAD_TRUNCATED_IMAGES = _truncated_users[1]


def load_image(path: PathLike, crop_box: Sequence[int] = CROP_BOX,
               allow_truncated: bool = True) -> Image.Image:
  """The cropped RGB test image."""
  with _truncated_images(allow_truncated), Image.open(path) as img:
    img = img.convert("RGB")
  return img.crop(tuple(int(v) for v in crop_box))


def load_depth(path: PathLike) -> np.ndarray:
  """``Position3DGrid[17:38, :, 3]`` as float32 ``[21, 305]`` (metres)."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise DataError(path, "ground-truth file not found", "Extract Test134Depth into the root")
  try:
    grid = loadmat(path)["Position3DGrid"]
  except Exception as e:
    raise DataError(path, f"cannot read Position3DGrid ({type(e).__name__}: {e})",
                    "Restore the original .mat file") from e
  if grid.ndim != 3 or grid.shape[2] <= GT_CHANNEL or grid.shape[0] < GT_ROWS[1]:
    raise DataError(path, f"Position3DGrid has shape {grid.shape}, expected [55, 305, 4]",
                    "Restore the original .mat file")
  return np.asarray(grid[GT_ROWS[0]:GT_ROWS[1], :, GT_CHANNEL], np.float32)


class Make3D(frame_store.FrameStoreBuilder):
  """Make3D Test134: cropped images and 21×305 laser depth (split ``test``)."""

  name = "mono_vifi_make3d"
  MANUAL_DOWNLOAD_INSTRUCTIONS = "manual_dir = the folder with Test134/ and Gridlaserdata/."

  def __init__(self, *, test_files: Optional[PathLike] = None,
               crop_box: Sequence[int] = CROP_BOX, allow_truncated: bool = True, **kwargs):
    """Args:
      test_files: list of names; default every ``Test134/img-*.jpg`` in name order.
      crop_box: PIL crop box ``(left, top, right, bottom)``.
      allow_truncated: decode truncated JPEGs as far as they go (official).
      **kwargs: for ``FrameStoreBuilder`` (``build_workers``, ``data_dir``, ...).
    """
    self._test_files = test_files
    self._crop_box = tuple(int(v) for v in crop_box)
    self._allow_truncated = allow_truncated
    super().__init__(**kwargs)

  def _plan_splits(self, root):
    if self._test_files is not None:
      names = read_split_file(self._test_files)
    else:
      names = sorted(p.name[len("img-"):-len(".jpg")] for p in (root / "Test134").glob("img-*.jpg"))
      if not names:
        raise DataError(root / "Test134", "no img-*.jpg found", "Extract Test134.tar.gz into the root")
    img_paths = [image_path(root, name) for name in names]
    fix = "Restore it or remove the name from the list"
    with _truncated_images(self._allow_truncated):
      sizes = frame_store.check_images([(p, fix) for p in img_paths], "Checking Make3D images",
                                       self._build_workers)
    frames, shapes = [], []
    nan_k = np.full((3, 3), np.nan, np.float32)
    left, top, right, bottom = self._crop_box
    for name, img_path, (w, h) in zip(names, img_paths, sizes):
      if right > w or bottom > h:
        raise DataError(img_path, f"{w}×{h} is smaller than the crop box {self._crop_box}",
                        "Use the original Test134 images")
      gt_path = depth_path(root, name)
      shapes.append(load_depth(gt_path).shape)
      frames.append(frame_store.FrameRecord(
          image=(lambda p=img_path: load_image(p, self._crop_box, self._allow_truncated)),
          K=nan_k, sequence="Test134", frame_index=len(frames),
          depth=(lambda p=gt_path: load_depth(p))))
    triplets = np.repeat(np.arange(len(frames), dtype=np.int64)[:, None], 3, axis=1)
    shape = tuple(max(s[a] for s in shapes) for a in (0, 1))
    return {"test": frame_store.SplitPlan(frames, triplets, shape)}


def build_make3d(raw_root: PathLike, data_dir: PathLike, **kwargs) -> str:
  """Builds (once) the Make3D frame store; returns its directory. See ``Make3D``."""
  return frame_store.build_store(Make3D, raw_root, data_dir, **kwargs)
