"""Pictures of depth: colour maps, error maps, panels, PNG/GIF/MP4, loss curves, point clouds.

Host-side NumPy only. Images are uint8 ``[H, W, 3]`` RGB. Colour maps come
from ``matplotlib.colormaps`` (no pyplot, no GUI backend); figures are drawn
on an Agg canvas.

* Disparity is coloured as the official demos do: ``magma`` from the map's
  minimum to its 95th percentile (near = bright). Depth is shown through its
  inverse, so near is bright too.
* Abs-Rel error maps ``|gt − pred| / gt`` use a **fixed** scale
  ``[0, ERROR_VMAX]`` so that maps of different images and models compare;
  pixels without GT are black.
"""

import os
from typing import Iterable, Mapping, Optional, Sequence, Tuple, Union

import cv2
import matplotlib
import numpy as np
from PIL import Image

DISP_CMAP = "magma"
DISP_VMAX_PERCENTILE = 95
ERROR_CMAP = "inferno"
ERROR_VMAX = 0.3  # Abs-Rel at which the error colour map saturates
INVALID_COLOR = (0, 0, 0)
GIF_FRAME_MS = 150  # as test_video.py's demo.gif

PathLike = Union[str, os.PathLike]


def colorize(x: np.ndarray, vmin: Optional[float] = None, vmax: Optional[float] = None,
             cmap: str = DISP_CMAP, mask: Optional[np.ndarray] = None) -> np.ndarray:
  """``[H, W]`` values → uint8 ``[H, W, 3]`` through a matplotlib colour map.

  Args:
    x: the map.
    vmin, vmax: the colour range (values outside saturate); default the
      min/max of the (masked) finite values.
    cmap: a ``matplotlib.colormaps`` name.
    mask: optional boolean ``[H, W]``; False pixels get ``INVALID_COLOR``.
  """
  x = np.asarray(x, np.float64)
  if x.ndim != 2:
    raise ValueError(f"colorize expects a [H, W] map, got shape {x.shape}")
  ok = np.isfinite(x) if mask is None else (np.asarray(mask, bool) & np.isfinite(x))
  vals = x[ok]
  lo = float(vmin) if vmin is not None else (float(vals.min()) if vals.size else 0.0)
  hi = float(vmax) if vmax is not None else (float(vals.max()) if vals.size else 1.0)
  t = np.clip((np.nan_to_num(x) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
  rgb = (matplotlib.colormaps[cmap](t)[..., :3] * 255.0 + 0.5).astype(np.uint8)
  rgb[~ok] = INVALID_COLOR
  return rgb


def colorize_disparity(disp: np.ndarray) -> np.ndarray:
  """Disparity ``[H, W]`` → magma from its min to its 95th percentile."""
  disp = np.asarray(disp, np.float64)
  return colorize(disp, float(disp.min()), float(np.percentile(disp, DISP_VMAX_PERCENTILE)))


def colorize_depth(depth: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
  """Depth ``[H, W]`` (> 0) → coloured like its disparity ``1 / depth``; ``mask`` False = black."""
  depth = np.asarray(depth, np.float64)
  ok = depth > 0 if mask is None else (np.asarray(mask, bool) & (depth > 0))
  inv = np.where(ok, 1.0 / np.where(ok, depth, 1.0), np.nan)
  vals = inv[ok]
  if not vals.size:
    return np.zeros(depth.shape + (3,), np.uint8)
  return colorize(inv, float(vals.min()), float(np.percentile(vals, DISP_VMAX_PERCENTILE)),
                  mask=ok)


def abs_rel_map(gt: np.ndarray, pred: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
  """``|gt − pred| / gt`` ``[H, W]``, NaN where there is no GT (or ``mask`` is False)."""
  gt = np.asarray(gt, np.float64)
  pred = np.asarray(pred, np.float64)
  ok = gt > 0 if mask is None else (np.asarray(mask, bool) & (gt > 0))
  err = np.full(gt.shape, np.nan)
  err[ok] = np.abs(gt[ok] - pred[ok]) / gt[ok]
  return err


def colorize_error(err: np.ndarray, vmax: float = ERROR_VMAX) -> np.ndarray:
  """An Abs-Rel map → uint8 RGB on the fixed scale ``[0, vmax]``; NaN = black.

  Sparse GT (KITTI velodyne) is not densified: only measured pixels are coloured.
  """
  err = np.asarray(err, np.float64)
  return colorize(err, 0.0, vmax, cmap=ERROR_CMAP, mask=np.isfinite(err))


def to_uint8_image(img: np.ndarray) -> np.ndarray:
  """float [0, 1] or uint8 ``[H, W, 3]`` (or ``[H, W]`` grey) → uint8 RGB."""
  img = np.asarray(img)
  if img.dtype != np.uint8:
    img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
  if img.ndim == 2:
    img = np.repeat(img[..., None], 3, axis=-1)
  return img


def _resize_to(img: np.ndarray, height: int, width: int) -> np.ndarray:
  if img.shape[:2] == (height, width):
    return img
  return np.asarray(Image.fromarray(img).resize((width, height), Image.BILINEAR))


def panels(images: Sequence[np.ndarray], axis: int = 1, gap: int = 0) -> np.ndarray:
  """Places images side by side (``axis=1``) or stacked (``axis=0``).

  Every image is resized (bilinear) to the first one's height (side by side)
  or width (stacked), keeping its aspect ratio; ``gap`` white pixels between.
  """
  imgs = [to_uint8_image(i) for i in images]
  if not imgs:
    raise ValueError("panels needs at least one image")
  h0, w0 = imgs[0].shape[:2]
  out = []
  for i, img in enumerate(imgs):
    h, w = img.shape[:2]
    if axis == 1:
      img = _resize_to(img, h0, max(1, int(round(w * h0 / h))))
    else:
      img = _resize_to(img, max(1, int(round(h * w0 / w))), w0)
    if i and gap:
      shape = (img.shape[0], gap, 3) if axis == 1 else (gap, img.shape[1], 3)
      out.append(np.full(shape, 255, np.uint8))
    out.append(img)
  return np.concatenate(out, axis=axis)


def _text_scale(height: int) -> Tuple[float, int]:
  """cv2 font scale and thickness for text ``height`` pixels tall."""
  scale = max(height, 8) / 30.0
  return scale, max(1, int(round(scale * 1.5)))


def text_strip(width: int, text: str, height: Optional[int] = None,
               align: str = "left") -> np.ndarray:
  """A white ``[height, width, 3]`` uint8 strip with ``text`` in black (shrunk to fit)."""
  height = height or max(12, int(round(width / 20)))
  strip = np.full((height, width, 3), 255, np.uint8)
  font = cv2.FONT_HERSHEY_SIMPLEX
  scale, thick = _text_scale(height)
  (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
  if tw > width - 4:  # shrink to fit
    scale *= (width - 4) / tw
    thick = max(1, int(round(scale * 1.5)))
    (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
  x = {"left": 2, "center": (width - tw) // 2, "right": width - tw - 2}[align]
  cv2.putText(strip, text, (max(x, 0), (height + th) // 2), font, scale, (0, 0, 0), thick,
              cv2.LINE_AA)
  return strip


def titled(img: np.ndarray, title: str) -> np.ndarray:
  """``img`` (uint8 RGB) with a white title strip above it."""
  img = to_uint8_image(img)
  return np.concatenate([text_strip(img.shape[1], title), img], axis=0)


def colorbar(width: int, cmap: str, left: str, right: str, middle: str = "") -> np.ndarray:
  """A horizontal colour bar of ``cmap`` from its low end (left) to its high end (right),
  with three labels beneath: ``[bar + labels, width, 3]`` uint8."""
  bar_h = max(6, int(round(width / 40)))
  ramp = np.tile(np.linspace(0.0, 1.0, width)[None], (bar_h, 1))
  bar = (matplotlib.colormaps[cmap](ramp)[..., :3] * 255.0 + 0.5).astype(np.uint8)
  labels = text_strip(width, left)
  for text, align in ((middle, "center"), (right, "right")):
    if text:
      other = text_strip(width, text, height=labels.shape[0], align=align)
      labels = np.minimum(labels, other)  # black text over white: overlay by minimum
  return np.concatenate([bar, labels], axis=0)


def depth_colorbar(width: int) -> np.ndarray:
  """The key of ``colorize_depth``: far (low disparity) to near, per image."""
  return colorbar(width, DISP_CMAP, "far", "near", "depth")


def error_colorbar(width: int, vmax: float = ERROR_VMAX) -> np.ndarray:
  """The key of ``colorize_error``: Abs Rel 0 to ``vmax`` (saturating); black = no GT."""
  return colorbar(width, ERROR_CMAP, "0", f">={vmax:g}", "Abs Rel")


def save_png(path: PathLike, img: np.ndarray) -> str:
  """Writes an RGB (or grey) image as PNG; returns the path."""
  path = os.fspath(path)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  Image.fromarray(to_uint8_image(img)).save(path)
  return path


def save_gif(path: PathLike, frames: Sequence[np.ndarray], duration_ms: int = GIF_FRAME_MS,
             max_width: Optional[int] = None) -> str:
  """Writes an animated GIF (looping) of equally sized RGB frames.

  ``max_width`` shrinks wide frames first (GIFs of full-size panels are large).
  """
  imgs = [to_uint8_image(f) for f in frames]
  if not imgs:
    raise ValueError("save_gif needs at least one frame")
  h, w = imgs[0].shape[:2]
  if max_width is not None and w > max_width:
    h, w = max(1, int(round(h * max_width / w))), max_width
  pil = [Image.fromarray(_resize_to(i, h, w)) for i in imgs]
  path = os.fspath(path)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  pil[0].save(path, save_all=True, append_images=pil[1:], duration=duration_ms, loop=0)
  return path


class Mp4Writer:
  """Streams RGB frames into an ``.mp4`` with ``cv2.VideoWriter`` (mp4v).

  Frames are resized to the first frame's size, whose odd sides are padded to
  even (most codecs need even sides). ``ok`` is False when OpenCV has no
  encoder for the file; ``write`` is then a no-op. Use as a context manager.
  """

  def __init__(self, path: PathLike, fps: float = 10.0):
    self.path = os.fspath(path)
    self.fps = float(fps)
    self.ok = True
    self.frames = 0
    self._writer = None
    self._size = None

  def write(self, frame: np.ndarray) -> None:
    if not self.ok:
      return
    img = to_uint8_image(frame)
    if self._writer is None:
      h, w = img.shape[:2]
      self._size = (h, w)
      os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
      self._writer = cv2.VideoWriter(self.path, cv2.VideoWriter_fourcc(*"mp4v"), self.fps,
                                     (w + w % 2, h + h % 2))
      if not self._writer.isOpened():
        self.ok = False
        return
    h, w = self._size
    img = _resize_to(img, h, w)
    img = np.pad(img, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    self._writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    self.frames += 1

  def close(self) -> None:
    if self._writer is not None:
      self._writer.release()
      self._writer = None

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


def save_mp4(path: PathLike, frames: Iterable[np.ndarray], fps: float = 10.0) -> bool:
  """Writes frames to an ``.mp4`` (see ``Mp4Writer``); False if no encoder is available."""
  with Mp4Writer(path, fps) as writer:
    for frame in frames:
      writer.write(frame)
  return writer.ok and writer.frames > 0


def plot_curves(path: PathLike, curves: Mapping[str, Sequence[Tuple[float, float]]],
                title: str = "", xlabel: str = "step", ylabel: str = "loss",
                log_y: bool = False) -> str:
  """Plots ``{name: [(step, value), ...]}`` as lines on one axis and saves a PNG (Agg)."""
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure

  fig = Figure(figsize=(7, 4), dpi=100)
  FigureCanvasAgg(fig)
  ax = fig.add_subplot(1, 1, 1)
  for name, points in curves.items():
    pts = np.asarray(list(points), np.float64).reshape(-1, 2)
    ax.plot(pts[:, 0], pts[:, 1], label=name)
  if log_y:
    ax.set_yscale("log")
  ax.set_xlabel(xlabel)
  ax.set_ylabel(ylabel)
  if title:
    ax.set_title(title)
  if curves:
    ax.legend()
  ax.grid(True, alpha=0.3)
  fig.tight_layout()
  path = os.fspath(path)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path)
  return path


def depth_to_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
  """Back-projects ``[H, W]`` depth with pixel intrinsics ``K`` ``[3, 3]`` → ``[H, W, 3]``.

  Pixel (row i, column j) is at ``(u, v) = (j, i)`` (integer centres, as
  ``geometry.backproject``); points are ``depth · K⁻¹ [u, v, 1]ᵀ`` in camera
  coordinates (x right, y down, z forward), so z equals the depth.
  """
  depth = np.asarray(depth, np.float64)
  K = np.asarray(K, np.float64)
  if K.shape != (3, 3):
    raise ValueError(f"K must be 3x3, got {K.shape}")
  h, w = depth.shape
  v, u = np.mgrid[0:h, 0:w].astype(np.float64)
  pix = np.stack([u, v, np.ones_like(u)], -1)
  rays = pix @ np.linalg.inv(K).T
  return rays * depth[..., None]


def write_ply(path: PathLike, depth: np.ndarray, K: np.ndarray,
              colors: Optional[np.ndarray] = None, mask: Optional[np.ndarray] = None,
              max_depth: Optional[float] = None) -> int:
  """Writes a binary little-endian ``.ply`` point cloud from depth and intrinsics.

  Args:
    path: output file.
    depth: ``[H, W]`` depth (metres or relative).
    K: ``[3, 3]`` pixel intrinsics at ``H × W``.
    colors: optional ``[H, W, 3]`` RGB (uint8 or float in [0, 1]).
    mask: optional boolean ``[H, W]`` of pixels to keep (default depth > 0).
    max_depth: drop points farther than this (e.g. the sky).

  Returns:
    the number of points written. Vertices are float32 ``x y z`` (+ uint8
    ``red green blue``).
  """
  depth = np.asarray(depth, np.float64)
  keep = (depth > 0) & np.isfinite(depth)
  if mask is not None:
    keep &= np.asarray(mask, bool)
  if max_depth is not None:
    keep &= depth <= max_depth
  pts = depth_to_points(depth, K)[keep].astype("<f4")
  fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
  if colors is not None:
    rgb = to_uint8_image(colors)[keep]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
  data = np.empty(len(pts), dtype=fields)
  data["x"], data["y"], data["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
  if colors is not None:
    data["red"], data["green"], data["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
  header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(pts)}"]
  header += [f"property {'float' if t == '<f4' else 'uchar'} {n}" for n, t in fields]
  header.append("end_header")
  path = os.fspath(path)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, "wb") as f:
    f.write(("\n".join(header) + "\n").encode("ascii"))
    f.write(data.tobytes())
  return int(len(pts))


def read_ply(path: PathLike) -> np.ndarray:
  """Reads back a file written by ``write_ply`` (a structured array of vertices)."""
  with open(path, "rb") as f:
    content = f.read()
  end = content.index(b"end_header\n") + len(b"end_header\n")
  fields = []
  for line in content[:end].decode("ascii").splitlines():
    parts = line.split()
    if parts[:1] == ["property"]:
      fields.append((parts[2], "<f4" if parts[1] == "float" else "u1"))
  return np.frombuffer(content[end:], dtype=fields)
