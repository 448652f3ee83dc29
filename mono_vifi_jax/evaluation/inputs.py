"""Reading what depth is predicted on: images, folders of frames, videos, intrinsics.

Frames are RGB uint8 ``[H, W, 3]``. A sequence (a folder, sorted by name, or a
video) is streamed, never held in memory. ``with_neighbours`` gives each frame
its previous and next frame for the multi-frame model; the first and last
frame (and a lone image) use the frame itself as both neighbours, as the
official ``test_video.py``. Every unreadable input is an ``InputError`` naming
the file or value.
"""

import collections
import os
import pathlib
from typing import Iterator, List, Optional, Tuple

import cv2
import numpy as np
from PIL import Image

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")


class InputError(ValueError):
  """An input that cannot be read (missing, unreadable image or video, bad intrinsics)."""


def read_image(path: pathlib.Path) -> np.ndarray:
  """RGB uint8 ``[H, W, 3]`` of an image file, or ``InputError``."""
  try:
    with Image.open(path) as img:
      return np.asarray(img.convert("RGB"))
  except Exception as e:
    raise InputError(f"{path}: cannot read the image ({type(e).__name__}: {e}); replace or "
                     "remove the file") from e


def check_image(path: pathlib.Path) -> None:
  """Cheap validity check of an image file (header and structure, no full decode)."""
  try:
    with Image.open(path) as img:
      img.verify()
  except Exception as e:
    raise InputError(f"{path}: cannot read the image ({type(e).__name__}: {e}); replace or "
                     "remove the file") from e


def list_inputs(path: str) -> Tuple[str, List[pathlib.Path]]:
  """``("image" | "folder" | "video", files)`` of an input path, checked before any work."""
  p = pathlib.Path(path)
  if p.is_dir():
    files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_EXTS)
    if not files:
      raise InputError(f"{p}: no images ({', '.join(IMAGE_EXTS)}) in the folder")
    kind = "folder"
  elif not p.is_file():
    raise InputError(f"{p}: no such file or folder")
  elif p.suffix.lower() in IMAGE_EXTS:
    kind, files = "image", [p]
  else:
    cap = cv2.VideoCapture(os.fspath(p))
    opened = cap.isOpened()
    cap.release()
    if not opened:
      raise InputError(f"{p}: cannot open the video (not a video, or no decoder for it)")
    return "video", [p]
  for f in files:
    check_image(f)
  return kind, files


def video_frames(path: pathlib.Path) -> Iterator[Tuple[str, np.ndarray]]:
  """Frames of a video as ``(name, RGB uint8)``; ``InputError`` if it has none."""
  cap = cv2.VideoCapture(os.fspath(path))
  if not cap.isOpened():
    raise InputError(f"{path}: cannot open the video (not a video, or no decoder for it)")
  i = 0
  try:
    while True:
      ok, bgr = cap.read()
      if not ok:
        break
      yield f"frame_{i:06d}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
      i += 1
  finally:
    cap.release()
  if i == 0:
    raise InputError(f"{path}: the video has no readable frames")


def video_fps(path: pathlib.Path, default: float = 10.0) -> float:
  cap = cv2.VideoCapture(os.fspath(path))
  fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
  cap.release()
  return float(fps) if fps and np.isfinite(fps) and fps > 0 else default


def read_intrinsics(value: str) -> np.ndarray:
  """``fx,fy,cx,cy`` or a file of 9 numbers (3×3 K, pixels) → float64 ``[3, 3]``."""
  parts = value.replace(",", " ").split()
  numbers: Optional[List[float]] = None
  if len(parts) == 4 and not os.path.exists(value):
    try:
      numbers = [float(v) for v in parts]
    except ValueError:
      numbers = None
  if numbers is not None:
    fx, fy, cx, cy = numbers
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
  else:
    if not os.path.isfile(value):
      raise InputError(f"--intrinsics {value!r}: neither fx,fy,cx,cy nor an existing file")
    with open(value) as f:
      text = f.read().replace(",", " ")
    try:
      vals = [float(v) for v in text.split()]
    except ValueError as e:
      raise InputError(f"{value}: cannot parse the intrinsics ({e})") from e
    if len(vals) != 9:
      raise InputError(f"{value}: {len(vals)} numbers; a 3x3 K needs 9")
    K = np.asarray(vals, np.float64).reshape(3, 3)
  if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
    raise InputError(f"--intrinsics {value!r}: not a pinhole K (need fx, fy > 0, last row 0 0 1)")
  return K


def with_neighbours(frames: Iterator[Tuple[str, np.ndarray]]):
  """``(index, name, frame, prev, next, is_end)``; ends use the frame itself as both neighbours.

  Streams with one frame of look-ahead, so videos are never held in memory.
  """
  window = collections.deque(maxlen=3)
  index = 0
  for item in frames:
    window.append(item)
    if len(window) == 1:
      continue
    if index == 0:  # the first frame: its successor is now known to exist
      name, frame = window[0]
      yield 0, name, frame, frame, frame, True
      index = 1
    if len(window) == 3:
      (_, prev), (name, frame), (_, nxt) = window
      yield index, name, frame, prev, nxt, False
      index += 1
  if window:
    name, frame = window[-1]
    yield index, name, frame, frame, frame, True
