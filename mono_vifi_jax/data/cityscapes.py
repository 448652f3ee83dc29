"""Cityscapes: the official preprocessing of the training triplets, and the test set.

Raw layout (read only)::

  <root>/leftImg8bit_sequence/{train,test}/<city>/<city>_<seq>_<frame>_leftImg8bit.png
  <root>/camera/{train,test}/<city>/<city>_<seq>_<frame>_camera.json

Split files hold ``<city> <city>_<seq>_<frame>`` lines. A sample is the frames
``t − 2, t, t + 2`` (Cityscapes runs at 17 Hz; the gap of 2 matches KITTI's rate).

Training (docs/conventions.md §8, ``prepare_cityscapes.py`` + the train loader): every frame
is resized with LANCZOS to 1024×512 and its top 75 % (1024×384) kept, which
removes the ego car. The intrinsics come from the first ``camera.json`` of the
sequence, scaled by 1024/w and 512/h of the raw frame (no crop adjustment),
rounded to 6 decimals like the official ``_cam.txt`` dump, and normalised by 1024
and 384. Each preprocessed frame is stored once (the official dump repeats
every frame in three stacked triplets).

Test: the raw 2048×1024 frame and its ±2 neighbours are cropped to their top
``h·3 // 4`` = 768 rows; K is the frame's own ``camera.json`` normalised by the
raw width and the crop height (2048 and 768). The ground truth is ManyDepth's
``<gt_dir>/<i:03d>_depth.npy`` for the i-th test line, stored as given
(1024×2048; the evaluation cuts its top 768 rows). A missing neighbour makes
both neighbours copies of the centre frame (the official fallback is a bug that
never fires for the annotated 19th frames, docs/conventions.md §8).
"""

import json
import pathlib
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from PIL import Image

from mono_vifi_jax.data import augment, frame_store
from mono_vifi_jax.data.errors import DataError, PathLike

FRAME_GAP = 2
TRAIN_SIZE = (1024, 512)  # (width, height) of the LANCZOS resize.
KEEP_FRACTION = 0.75      # top part kept after the resize (training) / of the raw frame (test).
IMAGE_SUFFIX = "_leftImg8bit.png"
CAMERA_SUFFIX = "_camera.json"


def read_split_file(path: PathLike) -> List[Tuple[str, str]]:
  """Parses ``<city> <city>_<seq>_<frame>`` lines into (city, frame name) pairs."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise DataError(path, "split file not found", "Pass the path of a Cityscapes *_files.txt")
  out = []
  for n, raw in enumerate(path.read_text().splitlines(), start=1):
    parts = raw.split()
    if not parts:
      continue
    if len(parts) != 2 or len(parts[1].split("_")) != 3 or not parts[1].split("_")[2].isdigit():
      raise DataError(f"{path}:{n}", f"malformed line {raw!r}",
                      "Each line must read '<city> <city>_<seq>_<frame>'")
    out.append((parts[0], parts[1]))
  if not out:
    raise DataError(path, "the split file has no lines", "Pass a non-empty split file")
  return out


def offset_frame_name(name: str, offset: int) -> str:
  """``aachen_000000_000019`` → the name of frame 19 + offset (six digits)."""
  city, seq, frame = name.split("_")
  return f"{city}_{seq}_{int(frame) + offset:06d}"


def frame_path(root: PathLike, split: str, city: str, name: str) -> pathlib.Path:
  return pathlib.Path(root) / "leftImg8bit_sequence" / split / city / f"{name}{IMAGE_SUFFIX}"


def read_camera(path: PathLike) -> Tuple[float, float, float, float]:
  """``(fx, fy, u0, v0)`` in raw pixels from a Cityscapes ``camera.json``."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise DataError(path, "intrinsics file (camera.json) not found",
                    "Extract camera_trainvaltest.zip into the Cityscapes root")
  try:
    intr = json.loads(path.read_text())["intrinsic"]
    return tuple(float(intr[k]) for k in ("fx", "fy", "u0", "v0"))
  except (ValueError, KeyError, TypeError) as e:
    raise DataError(path, f"cannot read the intrinsics ({type(e).__name__}: {e})",
                    "Restore the original camera.json") from e


def train_intrinsics(camera: Tuple[float, float, float, float], raw_size: Tuple[int, int],
                     train_size: Tuple[int, int] = TRAIN_SIZE) -> np.ndarray:
  """Normalised K of a preprocessed training frame (float32 ``[3, 3]``).

  ``fx·zx, cx·zx, fy·zy, cy·zy`` with ``zx = W_t / w``, ``zy = H_t / h`` (float64),
  rounded to 6 decimals as the official ``%f`` text dump, then in float32 row 0
  divided by W_t and row 1 by ``int(0.75·H_t)`` (1024 and 384).
  """
  fx, fy, u0, v0 = camera
  zx, zy = train_size[0] / raw_size[0], train_size[1] / raw_size[1]
  fx, u0, fy, v0 = (float(f"{v:f}") for v in (fx * zx, u0 * zx, fy * zy, v0 * zy))
  K = np.array([[fx, 0, u0], [0, fy, v0], [0, 0, 1]], np.float32)
  K[0, :] /= np.float32(train_size[0])
  K[1, :] /= np.float32(int(train_size[1] * KEEP_FRACTION))
  return K


def preprocess_train_frame(path: PathLike, train_size: Tuple[int, int] = TRAIN_SIZE) -> Image.Image:
  """Raw frame → LANCZOS to ``train_size`` → top 75 % (the official training frame)."""
  with Image.open(path) as img:
    img = augment.resize_lanczos(img.convert("RGB"), *train_size)
  return img.crop((0, 0, img.size[0], int(img.size[1] * KEEP_FRACTION)))


def crop_test_frame(path: PathLike) -> Image.Image:
  """Raw test frame → its top ``h·3 // 4`` rows."""
  with Image.open(path) as img:
    img = img.convert("RGB")
  w, h = img.size
  return img.crop((0, 0, w, h * 3 // 4))


class Cityscapes(frame_store.FrameStoreBuilder):
  """Cityscapes frames: preprocessed training frames (``train``) and the test set (``test``)."""

  name = "mono_vifi_cityscapes"
  MANUAL_DOWNLOAD_INSTRUCTIONS = ("manual_dir = the Cityscapes root with leftImg8bit_sequence/ "
                                  "and camera/.")

  def __init__(self, *, train_files: Optional[PathLike] = None, collect_train: bool = False,
               test_files: Optional[PathLike] = None, gt_depth_dir: Optional[PathLike] = None,
               train_size: Sequence[int] = TRAIN_SIZE, check_images: bool = True, **kwargs):
    """Args:
      train_files: training split file; or ``collect_train=True`` to use every
        frame of ``leftImg8bit_sequence/train`` whose ±2 neighbours exist.
      test_files: test split file.
      gt_depth_dir: folder of ManyDepth's ``<i:03d>_depth.npy`` for the test lines.
      train_size: ``(W, H)`` of the training resize (1024×512 officially).
      check_images: verify every raw image before writing anything.
      **kwargs: for ``FrameStoreBuilder`` (``build_workers``, ``data_dir``, ...).
    """
    if train_files is None and not collect_train and test_files is None:
      raise DataError("Cityscapes()", "no split requested",
                      "Pass train_files (or collect_train=True) and/or test_files")
    if gt_depth_dir is not None and test_files is None:
      raise DataError(gt_depth_dir, "ground truth given without test_files", "Pass test_files too")
    self._train_files, self._collect_train = train_files, collect_train
    self._test_files, self._gt_dir = test_files, gt_depth_dir
    self._train_size = (int(train_size[0]), int(train_size[1]))
    self._check_images = check_images
    super().__init__(**kwargs)

  def _plan_splits(self, root):
    plans = {}
    if self._train_files is not None or self._collect_train:
      plans["train"] = self._plan_train(root)
    if self._test_files is not None:
      plans["test"] = self._plan_test(root)
    return plans

  def _sizes(self, paths_and_fixes, desc):
    """Checks that the frames exist (and decode); returns their raw (w, h)."""
    for path, fix in paths_and_fixes:
      if not path.is_file():
        raise DataError(path, "missing frame", fix)
    if self._check_images:
      return frame_store.check_images(paths_and_fixes, desc, self._build_workers)
    sizes = []
    for path, _ in paths_and_fixes:
      with Image.open(path) as img:
        sizes.append(img.size)
    return sizes

  def _collect(self, root) -> List[Tuple[str, str]]:
    base = root / "leftImg8bit_sequence" / "train"
    if not base.is_dir():
      raise DataError(base, "folder not found", "Extract leftImg8bit_sequence_trainvaltest.zip")
    lines = []
    for path in sorted(base.glob(f"*/*{IMAGE_SUFFIX}")):
      city, name = path.parent.name, path.name[:-len(IMAGE_SUFFIX)]
      if all(frame_path(root, "train", city, offset_frame_name(name, o)).is_file()
             for o in (-FRAME_GAP, FRAME_GAP)):
        lines.append((city, name))
    if not lines:
      raise DataError(base, "no frame has both neighbours at ±2",
                      "Check that the sequence frames were extracted")
    return lines

  def _plan_train(self, root) -> frame_store.SplitPlan:
    lines = (read_split_file(self._train_files) if self._train_files is not None
             else self._collect(root))
    where = self._train_files or "the collected training frames"
    cameras: Dict[Tuple[str, str], Tuple[float, ...]] = {}
    needed: Dict[str, Tuple[str, str, pathlib.Path, str]] = {}  # name → city, seq, path, fix
    for n, (city, name) in enumerate(lines, start=1):
      seq = "_".join(name.split("_")[:2])
      if (city, seq) not in cameras:
        found = sorted((root / "camera" / "train" / city).glob(f"{seq}_*{CAMERA_SUFFIX}"))
        if not found:
          raise DataError(root / "camera" / "train" / city / f"{seq}_*{CAMERA_SUFFIX}",
                          f"missing intrinsics file for {where} line {n}",
                          "Extract camera_trainvaltest.zip into the Cityscapes root")
        cameras[(city, seq)] = read_camera(found[0])
      for o in (-FRAME_GAP, 0, FRAME_GAP):
        fname = offset_frame_name(name, o)
        if fname not in needed:
          needed[fname] = (city, seq, frame_path(root, "train", city, fname),
                           f"Restore it or remove line {n} from {where}")
    names = list(needed)
    sizes = self._sizes([needed[f][2:] for f in names], "Checking Cityscapes train frames")
    index = {f: i for i, f in enumerate(names)}
    frames = []
    for fname, size in zip(names, sizes):
      city, seq, path, _ = needed[fname]
      frames.append(frame_store.FrameRecord(
          image=(lambda p=path: preprocess_train_frame(p, self._train_size)),
          K=train_intrinsics(cameras[(city, seq)], size, self._train_size),
          sequence=f"train/{city}/{seq}", frame_index=int(fname.split("_")[2])))
    triplets = [[index[offset_frame_name(name, o)] for o in (-FRAME_GAP, 0, FRAME_GAP)]
                for _, name in lines]
    return frame_store.SplitPlan(frames, np.array(triplets, np.int64))

  def _plan_test(self, root) -> frame_store.SplitPlan:
    lines = read_split_file(self._test_files)
    needed: Dict[str, Tuple[str, pathlib.Path, str]] = {}  # name → city, path, fix
    samples = []
    for n, (city, name) in enumerate(lines, start=1):
      fix = f"Restore it or remove line {n} from {self._test_files}"
      names = [offset_frame_name(name, o) for o in (-FRAME_GAP, 0, FRAME_GAP)]
      paths = [frame_path(root, "test", city, f) for f in names]
      if not all(p.is_file() for p in paths):
        names = [name] * 3  # A missing neighbour: both become the centre frame.
        paths = [paths[1]] * 3
      for f, p in zip(names, paths):
        needed.setdefault(f, (city, p, fix))
      samples.append(names)
    order = list(needed)
    sizes = dict(zip(order, self._sizes([needed[f][1:] for f in order],
                                        "Checking Cityscapes test frames")))
    # K of each frame from the centre frame's camera.json (neighbours share the centre's K).
    K_of = {}
    for (city, name), names in zip(lines, samples):
      fx, fy, u0, v0 = read_camera(root / "camera" / "test" / city / f"{name}{CAMERA_SUFFIX}")
      w, h = sizes[name]
      K = np.array([[fx, 0, u0], [0, fy, v0], [0, 0, 1]], np.float32)
      K[0, :] /= np.float32(w)
      K[1, :] /= np.float32(h * 3 // 4)
      for f in names:
        K_of.setdefault(f, K)
    index = {f: i for i, f in enumerate(order)}
    frames = [frame_store.FrameRecord(image=(lambda p=needed[f][1]: crop_test_frame(p)), K=K_of[f],
                                      sequence=f"test/{needed[f][0]}/{'_'.join(f.split('_')[:2])}",
                                      frame_index=int(f.split("_")[2])) for f in order]
    triplets = np.array([[index[f] for f in names] for names in samples], np.int64)
    depth_shape = None
    if self._gt_dir is not None:
      shapes = []
      for n, names in enumerate(samples):
        gt = pathlib.Path(self._gt_dir) / f"{n:03d}_depth.npy"
        if not gt.is_file():
          raise DataError(gt, f"ground truth of {self._test_files} line {n + 1} not found",
                          "Pass the folder of ManyDepth's Cityscapes gt_depths")
        arr = np.load(gt, mmap_mode="r")
        if arr.ndim != 2:
          raise DataError(gt, f"shape {arr.shape}, not [h, w]", "Restore the original file")
        shapes.append(arr.shape)
        centre = frames[index[names[1]]]
        if centre.depth is None:
          centre.depth = (lambda gt=gt: np.load(gt))
      depth_shape = tuple(max(s[a] for s in shapes) for a in (0, 1))
    return frame_store.SplitPlan(frames, triplets, depth_shape)


def build_cityscapes(raw_root: PathLike, data_dir: PathLike, **kwargs) -> str:
  """Builds (once) the Cityscapes frame store; returns its directory. See ``Cityscapes``."""
  return frame_store.build_store(Cityscapes, raw_root, data_dir, **kwargs)
