"""KITTI raw: split files, the frame-store builder, and ground-truth depth.

Raw layout (the official ``kitti_data`` folder, read only)::

  <root>/<date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt
  <root>/<date>/<date>_drive_<nnnn>_sync/image_02/data/<idx:010d>.png   (left)
  <root>/<date>/<date>_drive_<nnnn>_sync/image_03/data/<idx:010d>.png   (right)
  <root>/<date>/<date>_drive_<nnnn>_sync/velodyne_points/data/<idx:010d>.bin

Split files hold one ``<date>/<drive>_sync <frame> <side>`` line per sample, side
``l``/``2`` (image_02) or ``r``/``3`` (image_03). A sample is the frames
``frame − 1, frame, frame + 1`` of that camera. Every frame is stored once per
split, with the official fixed normalised intrinsics ``KITTI_K_NORM`` (the
loaders ignore the calibration files; docs/conventions.md §8): at 640×192 the pixel K has
fx = 371.2, fy = 368.64, cx = 320, cy = 96.

If a neighbour file is missing, the official loader replaces **both**
neighbours with the centre frame (docs/conventions.md §8); ``missing_neighbour="copy_center"``
(default) does the same, ``"error"`` raises instead. A missing centre frame is
always an error.

Ground truth: ``load_gt_depths`` reads a ``gt_depths.npz`` (the improved
``eigen_benchmark`` GT as released, or the Eigen velodyne export of
``export_gt_depth``); its entries line up with the split file's lines and are
stored with the centre frames at their native resolution.
"""

import collections
import os
import pathlib
from typing import Dict, List, Mapping, Optional, Tuple

import numpy as np
from tqdm import tqdm

from mono_vifi_jax.data import frame_store
from mono_vifi_jax.data.errors import DataError, PathLike

KITTI_K_NORM = np.array([[0.58, 0.0, 0.5],
                         [0.0, 1.92, 0.5],
                         [0.0, 0.0, 1.0]], np.float32)
# (width, height) the official loaders assume for GT depth maps.
FULL_RES_SHAPE = (1242, 375)
SIDE_TO_CAMERA = {"l": 2, "r": 3, "2": 2, "3": 3}
MISSING_NEIGHBOUR = ("copy_center", "error")


class SplitLine(collections.namedtuple("SplitLine", ["folder", "frame", "side"])):
  """One split-file line: drive folder (``<date>/<drive>_sync``), frame number, side."""

  @property
  def camera(self) -> int:
    return SIDE_TO_CAMERA[self.side]


def read_split_file(path: PathLike) -> List[SplitLine]:
  """Parses a KITTI split file (``folder frame side`` per line; blank lines ignored).

  Raises:
    DataError: naming the file and line when a line is malformed.
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise DataError(path, "split file not found", "Pass the path of a split's *_files.txt")
  lines = []
  for n, raw in enumerate(path.read_text().splitlines(), start=1):
    parts = raw.split()
    if not parts:
      continue
    fix = "Each line must read '<date>/<drive>_sync <frame> <l|r>'"
    if len(parts) != 3 or parts[2] not in SIDE_TO_CAMERA:
      raise DataError(f"{path}:{n}", f"malformed line {raw!r}", fix)
    try:
      frame = int(parts[1])
    except ValueError:
      raise DataError(f"{path}:{n}", f"frame {parts[1]!r} is not an integer", fix) from None
    lines.append(SplitLine(parts[0], frame, parts[2]))
  if not lines:
    raise DataError(path, "the split file has no lines", "Pass a non-empty split file")
  return lines


def image_path(root: PathLike, folder: str, frame: int, camera: int, ext: str = ".png") -> pathlib.Path:
  """``<root>/<folder>/image_0<camera>/data/<frame:010d><ext>``."""
  return pathlib.Path(root) / folder / f"image_0{camera}" / "data" / f"{frame:010d}{ext}"


def load_gt_depths(path: PathLike) -> List[np.ndarray]:
  """Reads a ``gt_depths.npz`` (key ``data``): one float32 ``[h, w]`` depth map per split line.

  Accepts both layouts numpy writes: a ``[N, h, w]`` array, or an object array of
  maps of different sizes (KITTI drives differ in resolution).
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise DataError(path, "ground-truth file not found",
                    "Download gt_depths.npz or write it with export_gt_depth")
  try:
    with np.load(path, allow_pickle=True) as npz:
      data = npz["data"]
  except Exception as e:
    raise DataError(path, f"cannot read the ground truth ({type(e).__name__}: {e})",
                    "Re-download or re-export gt_depths.npz") from e
  maps = [np.asarray(d, np.float32) for d in data]
  for i, d in enumerate(maps):
    if d.ndim != 2:
      raise DataError(path, f"entry {i} has shape {d.shape}, not [h, w]",
                      "Re-export gt_depths.npz")
  return maps


# ----------------------------------------------------------------------------
# Eigen ground truth from the velodyne scans
# ----------------------------------------------------------------------------

def read_calib_file(path: PathLike) -> Dict[str, object]:
  """Reads a KITTI ``key: values`` calibration file; numeric values become float64 arrays."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise DataError(path, "calibration file not found",
                    "Extract the <date>_calib.zip of this drive's date next to its drives")
  out = {}
  for raw in path.read_text().splitlines():
    if ":" not in raw:
      continue
    key, value = raw.split(":", 1)
    value = value.strip()
    try:
      out[key] = np.array([float(v) for v in value.split()], np.float64)
    except ValueError:
      out[key] = value  # e.g. calib_time
  return out


def _calib_entry(calib, key, size, path):
  value = calib.get(key)
  if not isinstance(value, np.ndarray) or value.size != size:
    raise DataError(path, f"entry {key!r} is missing or does not have {size} numbers",
                    "Restore the original KITTI calibration file")
  return value


def velodyne_depth_map(calib_dir: PathLike, velo_path: PathLike, camera: int = 2,
                       vel_depth: bool = True) -> np.ndarray:
  """Projects one velodyne scan into the rectified image of ``camera`` (the Eigen GT).

  With T the velodyne→camera-0 rigid transform (``calib_velo_to_cam.txt`` R, T),
  R_rect the 4×4-padded ``R_rect_00`` and P the ``P_rect_0<camera>`` 3×4 matrix of
  ``calib_cam_to_cam.txt``, each point X (forward, left, up) with forward ≥ 0 maps to
  ``p = P·R_rect·T·X``, pixel ``(round(p_x / p_z) − 1, round(p_y / p_z) − 1)`` with
  numpy's round-half-to-even (the −1 reproduces KITTI's MATLAB devkit). Points
  outside the image (size from ``S_rect_02``, whatever the camera) are dropped.
  The depth is the forward velodyne coordinate (``vel_depth=True``, the Eigen
  protocol) or ``p_z``. Where several points hit one pixel the last one is written,
  then monodepth2's duplicate rule runs: points are grouped by the index
  ``row·(w − 1) + col − 1`` (which also merges the last column of a row with the
  first column of the next) and each group of two or more writes its minimum
  depth at the pixel of its first point. Negative depths become 0.

  Args:
    calib_dir: the ``<date>`` folder with the two calibration files.
    velo_path: ``.bin`` scan, float32 ``[n, 4]`` (x, y, z, reflectance).
    camera: 2 (left) or 3 (right).
    vel_depth: depth = velodyne x (True) or camera z.

  Returns:
    float32 ``[h, w]`` depth in metres, 0 where there is no point.
  """
  calib_dir = pathlib.Path(calib_dir)
  c2c_path = calib_dir / "calib_cam_to_cam.txt"
  v2c_path = calib_dir / "calib_velo_to_cam.txt"
  cam2cam, velo2cam = read_calib_file(c2c_path), read_calib_file(v2c_path)
  rigid = np.eye(4)
  rigid[:3, :3] = _calib_entry(velo2cam, "R", 9, v2c_path).reshape(3, 3)
  rigid[:3, 3] = _calib_entry(velo2cam, "T", 3, v2c_path)
  width, height = (int(v) for v in _calib_entry(cam2cam, "S_rect_02", 2, c2c_path))
  rect = np.eye(4)
  rect[:3, :3] = _calib_entry(cam2cam, "R_rect_00", 9, c2c_path).reshape(3, 3)
  proj = _calib_entry(cam2cam, f"P_rect_0{camera}", 12, c2c_path).reshape(3, 4) @ rect @ rigid

  velo_path = pathlib.Path(velo_path)
  if not velo_path.is_file():
    raise DataError(velo_path, "velodyne scan not found", "Extract the drive's velodyne_points")
  raw = np.fromfile(velo_path, dtype=np.float32)
  if raw.size % 4:
    raise DataError(velo_path, f"{raw.size} floats, not a multiple of 4", "Re-extract the scan")
  pts = raw.reshape(-1, 4).copy()
  pts[:, 3] = 1.0
  pts = pts[pts[:, 0] >= 0]
  im = pts.astype(np.float64) @ proj.T  # float32 points, float64 projection, as numpy promotes.
  z = pts[:, 0].astype(np.float64) if vel_depth else im[:, 2]
  u = np.round(im[:, 0] / im[:, 2]) - 1
  v = np.round(im[:, 1] / im[:, 2]) - 1
  ok = (u >= 0) & (v >= 0) & (u < width) & (v < height)
  u, v, z = u[ok].astype(np.int64), v[ok].astype(np.int64), z[ok]

  depth = np.zeros((height, width), np.float64)
  # Fancy assignment with repeated pixels keeps the last point; make that explicit.
  flat = v * width + u
  _, last_rev = np.unique(flat[::-1], return_index=True)
  last = len(flat) - 1 - last_rev
  depth[v[last], u[last]] = z[last]
  # monodepth2's (odd) linear index for the duplicate search.
  key = v * (width - 1) + u - 1
  order = np.argsort(key, kind="stable")
  keys_sorted = key[order]
  starts = np.flatnonzero(np.r_[True, keys_sorted[1:] != keys_sorted[:-1]])
  counts = np.diff(np.r_[starts, len(key)])
  mins = np.minimum.reduceat(z[order], starts) if len(key) else np.zeros(0)
  first = order[starts]  # Stable sort: the first point of each group in scan order.
  dup = counts > 1
  depth[v[first[dup]], u[first[dup]]] = mins[dup]
  depth[depth < 0] = 0
  return depth.astype(np.float32)


def export_gt_depth(raw_root: PathLike, split_file: PathLike, out_path: PathLike) -> str:
  """Writes the Eigen ground truth of a split (camera 2, velodyne depth) to ``out_path``.

  One map per split line, in order, saved as ``np.savez_compressed(out, data=...)``:
  a ``[N, h, w]`` float32 array when all maps share a size, else an object
  array (what ``load_gt_depths`` reads).

  Args:
    raw_root: KITTI raw root (read only).
    split_file: e.g. ``splits/kitti/eigen/test_files.txt``.
    out_path: the ``.npz`` to write; must lie outside ``raw_root``.

  Returns:
    ``out_path`` as a string.
  """
  raw_root = pathlib.Path(raw_root).resolve()
  out_path = pathlib.Path(out_path).resolve()
  if raw_root in out_path.parents:
    raise DataError(out_path, f"lies inside the raw dataset folder {raw_root}",
                    "Write the ground truth somewhere else; the readers never write into your data")
  lines = read_split_file(split_file)

  def project(line):
    date = line.folder.split("/")[0]
    velo = raw_root / line.folder / "velodyne_points" / "data" / f"{line.frame:010d}.bin"
    # The official export always projects into camera 2, whatever the line's side.
    return velodyne_depth_map(raw_root / date, velo, camera=2, vel_depth=True)

  maps = list(tqdm(frame_store.ordered_map(project, lines), total=len(lines),
                   desc="Exporting KITTI Eigen GT"))
  if len({m.shape for m in maps}) == 1:
    data = np.stack(maps)
  else:
    data = np.empty(len(maps), object)
    for i, m in enumerate(maps):
      data[i] = m
  out_path.parent.mkdir(parents=True, exist_ok=True)
  np.savez_compressed(out_path, data=data)
  return os.fspath(out_path)


# ----------------------------------------------------------------------------
# Frame store
# ----------------------------------------------------------------------------

class KittiRaw(frame_store.FrameStoreBuilder):
  """KITTI raw frames (one example per frame) with the official normalised K."""

  name = "mono_vifi_kitti_raw"
  MANUAL_DOWNLOAD_INSTRUCTIONS = "manual_dir = the KITTI raw root holding the <date> folders."

  def __init__(self, *, split_files: Mapping[str, PathLike],
               gt_depths: Optional[Mapping[str, PathLike]] = None, img_ext: str = ".png",
               missing_neighbour: str = "copy_center", check_images: bool = True, **kwargs):
    """Args:
      split_files: split name → split file, e.g. ``{"train": ".../train_files.txt"}``.
      gt_depths: split name → ``gt_depths.npz`` whose entries follow that split's lines.
      img_ext: image extension (``.png``; ``.jpg`` for converted copies).
      missing_neighbour: ``"copy_center"`` (official) or ``"error"``.
      check_images: verify every image before writing anything.
      **kwargs: for ``FrameStoreBuilder`` (``build_workers``, ``data_dir``, ...).
    """
    if missing_neighbour not in MISSING_NEIGHBOUR:
      raise DataError(f"missing_neighbour={missing_neighbour!r}", "unknown option",
                      f"Use one of {MISSING_NEIGHBOUR}")
    self._split_files = dict(split_files)
    self._gt_depths = dict(gt_depths or {})
    unknown = set(self._gt_depths) - set(self._split_files)
    if unknown:
      raise DataError(f"gt_depths={sorted(unknown)}", "ground truth for splits without a split file",
                      "Give each split with GT a split file too")
    self._img_ext = img_ext
    self._missing_neighbour = missing_neighbour
    self._check_images = check_images
    super().__init__(**kwargs)

  def _plan_splits(self, root: pathlib.Path) -> Dict[str, frame_store.SplitPlan]:
    return {name: self._plan_split(root, name, pathlib.Path(path))
            for name, path in self._split_files.items()}

  def _plan_split(self, root, name, split_file) -> frame_store.SplitPlan:
    lines = read_split_file(split_file)
    gt = load_gt_depths(self._gt_depths[name]) if name in self._gt_depths else None
    if gt is not None and len(gt) != len(lines):
      raise DataError(self._gt_depths[name], f"{len(gt)} depth maps for the {len(lines)} lines of "
                      f"{split_file}", "Use the gt_depths.npz made for this split file")
    index: Dict[Tuple[str, int, int], int] = {}
    frames: List[frame_store.FrameRecord] = []
    gt_of_frame: Dict[int, int] = {}

    def frame_id(folder, frame, camera):
      key = (folder, frame, camera)
      if key not in index:
        index[key] = len(frames)
        frames.append(frame_store.FrameRecord(
            image=image_path(root, folder, frame, camera, self._img_ext), K=KITTI_K_NORM,
            sequence=f"{folder}/image_0{camera}", frame_index=frame))
      return index[key]

    triplets = []
    for n, line in enumerate(lines, start=1):
      centre = image_path(root, line.folder, line.frame, line.camera, self._img_ext)
      if not centre.is_file():
        raise DataError(centre, f"missing frame named by {split_file}:{n}",
                        "Restore the file or remove that line from the split file")
      neighbours = [image_path(root, line.folder, line.frame + o, line.camera, self._img_ext)
                    for o in (-1, 1)]
      missing = [p for p in neighbours if not p.is_file()]
      c = frame_id(line.folder, line.frame, line.camera)
      if missing and self._missing_neighbour == "error":
        raise DataError(missing[0], f"missing neighbour of {split_file}:{n}",
                        "Restore it, remove the line, or pass missing_neighbour='copy_center'")
      if missing:
        triplets.append((c, c, c))  # Both neighbours become the centre (docs/conventions.md §8).
      else:
        triplets.append((frame_id(line.folder, line.frame - 1, line.camera), c,
                         frame_id(line.folder, line.frame + 1, line.camera)))
      if gt is not None:
        gt_of_frame.setdefault(c, n - 1)
    if self._check_images:
      fix = f"Re-extract the drive, or remove the lines that use this frame from {split_file}"
      frame_store.check_images([(rec.image, fix) for rec in frames],
                               f"Checking KITTI {name} images", self._build_workers)
    depth_shape = None
    if gt is not None:
      for f, g in gt_of_frame.items():
        frames[f].depth = (lambda g=g: gt[g])
      depth_shape = tuple(int(max(gt[g].shape[a] for g in gt_of_frame.values())) for a in (0, 1))
    return frame_store.SplitPlan(frames=frames, triplets=np.array(triplets, np.int64),
                                 depth_shape=depth_shape)


def build_kitti(raw_root: PathLike, data_dir: PathLike, split_files: Mapping[str, PathLike],
                gt_depths: Optional[Mapping[str, PathLike]] = None, **kwargs) -> str:
  """Builds (once) the KITTI frame store and returns its directory for ``frame_store.open_split``.

  Args:
    raw_root: KITTI raw root (read only).
    data_dir: output folder of the store (one per configuration of splits).
    split_files, gt_depths, **kwargs: see ``KittiRaw``.
  """
  return frame_store.build_store(KittiRaw, raw_root, data_dir, split_files=split_files,
                                 gt_depths=gt_depths, **kwargs)
