"""Depth from an image, a folder of frames or a video, with Mono-ViFI.

For every frame, at the frame's own size (the network runs at its fixed size;
inputs are LANCZOS-resized to it and the disparity is resized back, bilinear
``align_corners=False``, as ``test_video.py``):

* ``<name>_depth.npy``: float32 ``[H, W]`` depth, relative (the network's
  ``disp_to_depth`` range 0.1–100) or multiplied by ``--scale``;
* ``<name>_disp.png``: the disparity coloured with magma (min to 95th percentile);
* with ``--model multi|both`` the same with ``_mf_`` for multi-frame depth. A
  frame's neighbours are the previous and next frames of the sequence; the first
  and last frame (and a single image) use the frame itself as both neighbours,
  as ``test_video.py`` does, and the script says so;
* with ``--ply`` (needs ``--intrinsics``: a file with a 3×3 K, or
  ``fx,fy,cx,cy``, in pixels of the input frames) a coloured point cloud
  ``<name>[_mf].ply``;
* with ``--camera_height METRES`` (needs ``--intrinsics``) the depth (and point
  cloud) in metres: each frame and output is scaled by its own ground-plane fit
  (``mono_vifi_jax.evaluation.metric_scale``, on the depth at the input size),
  and the scales and fit quality are printed and written to ``scales.json``. A
  frame where the fit fails is flagged there (``"metric": false``) and saved
  unscaled, in the network's units.

``--stream`` runs a sequence frame by frame (``evaluation.streaming``): each
frame is encoded once and its features reused as it moves from next to centre
to previous, with one frame of latency; the outputs are the same.

For sequences (a folder with several frames, or a video) also ``demo.gif`` and
``demo.mp4`` (when OpenCV can encode it) of the input next to the single- and
multi-frame disparities.

Run::

  python experiments/predict.py --weights WEIGHTS_DIR --input frames/ --output out/
  python experiments/predict.py --weights WEIGHTS_DIR --input clip.mp4 --output out/ \\
      --ply --intrinsics 721.5,721.5,609.6,172.9 --scale 5.4
"""

import collections
import os
import sys
from typing import Any, Dict, List, Optional, Tuple

from absl import flags
import numpy as np
from PIL import Image
from tqdm import tqdm

from mono_vifi_jax import cli, visualize
from mono_vifi_jax.evaluation import metric_scale, metrics
from mono_vifi_jax.evaluation import predictor as predictor_lib
from mono_vifi_jax.evaluation import protocols, streaming
from mono_vifi_jax.evaluation.inputs import (InputError, list_inputs, read_image, read_intrinsics,
                                             video_fps, video_frames, with_neighbours)
from mono_vifi_jax.evaluation.predictor import Predictor

GIF_MAX_WIDTH = 1280
SUFFIX = {"disp": "", "disp_mf": "_mf"}


# ----------------------------------------------------------------------------
# Prediction
# ----------------------------------------------------------------------------

def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_string("weights", None, "pretrained_io directory (converted or trained)",
                      required=True, flag_values=fv)
  flags.DEFINE_string("vfi_weights", None, "separate pretrained_io directory holding 'vfi'",
                      flag_values=fv)
  flags.DEFINE_string("input", None, "an image, a folder of images or a video file", required=True,
                      flag_values=fv)
  flags.DEFINE_string("output", None, "output directory", required=True, flag_values=fv)
  flags.DEFINE_enum("model", "both", ("single", "multi", "both"),
                    "single-frame depth, multi-frame depth, or both", flag_values=fv)
  flags.DEFINE_enum("vfi_size", None, ("small", "large"),
                    "the interpolator of multi-frame depth (default: metadata)", flag_values=fv)
  flags.DEFINE_integer("height", None, "network height (default: metadata)", flag_values=fv)
  flags.DEFINE_integer("width", None, "network width (default: metadata)", flag_values=fv)
  flags.DEFINE_integer("batch_size", 4, "frames per network call", flag_values=fv)
  flags.DEFINE_boolean("stream", False,
                       "frame by frame, each frame encoded once (one frame of latency)",
                       flag_values=fv)
  flags.DEFINE_boolean("post_process", False, "flip post-processing blend", flag_values=fv)
  flags.DEFINE_float("scale", 1.0, "multiplies the saved depth", flag_values=fv)
  flags.DEFINE_float("camera_height", None, "METRES: save metric depth: scale each frame by a "
                     "ground-plane fit and this camera height (KITTI: 1.65); needs --intrinsics",
                     flag_values=fv)
  flags.DEFINE_boolean("ply", False, "also write .ply point clouds", flag_values=fv)
  flags.DEFINE_string("intrinsics", None, "3x3 K file or fx,fy,cx,cy (pixels of the input)",
                      flag_values=fv)
  flags.DEFINE_float("max_depth_ply", None, "drop points farther than this", flag_values=fv)
  flags.DEFINE_integer("max_frames", None, "stop after N frames", flag_values=fv)
  flags.DEFINE_float("fps", None, "frame rate of demo.mp4/gif (default: the video's, or 10)",
                     flag_values=fv)
  flags.DEFINE_boolean("no_video", False, "skip demo.gif / demo.mp4", flag_values=fv)


def _save_frame(out_dir: str, name: str, key: str, disp: np.ndarray, image: np.ndarray,
                scale: float, K: Optional[np.ndarray], max_depth: Optional[float]) -> np.ndarray:
  """Writes one output of one frame at its input size; returns the coloured disparity."""
  h, w = image.shape[:2]
  scaled, depth = protocols.disp_to_depth(predictor_lib.to_size(disp, (h, w)))
  suffix = SUFFIX[key]
  np.save(os.path.join(out_dir, f"{name}{suffix}_depth.npy"), (depth * np.float32(scale)))
  colour = visualize.colorize_disparity(scaled)
  visualize.save_png(os.path.join(out_dir, f"{name}{suffix}_disp.png"), colour)
  if K is not None:
    visualize.write_ply(os.path.join(out_dir, f"{name}{suffix}.ply"), depth * scale, K,
                        colors=image, max_depth=max_depth)
  return colour


def fit_frame_scale(disp: np.ndarray, size: Tuple[int, int], K: np.ndarray,
                    camera_height: float) -> metric_scale.MetricScale:
  """The ground-plane scale of one output, fitted on the depth as ``_save_frame`` saves it.

  Args:
    disp: ``[h, w]`` sigmoid disparity at the network size.
    size: ``(H, W)`` of the input frame.
    K: ``[3, 3]`` pixel intrinsics of the input frame.
    camera_height: metres.
  """
  depth = protocols.disp_to_depth(predictor_lib.to_size(disp, size))[1]
  return metric_scale.scale_from_camera_height(depth, K, camera_height)


def main(argv=None) -> Dict[str, Any]:
  """Runs the prediction; returns ``{"frames": n, "ends": [...], "files": [...]}``.

  With ``--camera_height`` also ``"scales"``: one record per frame and output.
  """
  args = cli.parse_flags(define_flags, argv, __doc__)
  kind, files = list_inputs(args.input)
  K = None
  if args.ply:
    if not args.intrinsics:
      raise InputError("--ply needs --intrinsics (a 3x3 K file or fx,fy,cx,cy)")
    K = read_intrinsics(args.intrinsics)
  fit_K = None
  if args.camera_height is not None:
    if not args.camera_height > 0:
      raise InputError(f"--camera_height must be a height > 0 in metres, got {args.camera_height}")
    if not args.intrinsics:
      raise InputError("--camera_height needs --intrinsics (a 3x3 K file or fx,fy,cx,cy)")
    if args.scale != 1.0:
      raise InputError(f"--scale {args.scale} and --camera_height exclude each other (the "
                       "camera height sets each frame's scale)")
    fit_K = read_intrinsics(args.intrinsics)
  predictor = Predictor(args.weights, model=args.model, height=args.height, width=args.width,
                        vfi_size=args.vfi_size, vfi_weights=args.vfi_weights,
                        batch_size=args.batch_size, post_process=args.post_process)
  os.makedirs(args.output, exist_ok=True)
  print(f"-> {kind} {args.input}: network {predictor.height}x{predictor.width}, "
        f"model {args.model}")

  if kind == "video":
    frames = video_frames(files[0])
    fps = args.fps or video_fps(files[0])
  else:
    frames = ((f.stem, read_image(f)) for f in files)
    fps = args.fps or 10.0
  if args.max_frames is not None:
    frames = (fr for _, fr in zip(range(args.max_frames), frames))
  # Resize once per frame; each frame serves up to three samples.
  resized = ((name, (img, predictor.prepare(img))) for name, img in frames)

  multi = args.model in ("multi", "both")
  sequence = kind != "image"
  gif: List[np.ndarray] = []
  mp4 = None
  if sequence and not args.no_video:
    mp4 = visualize.Mp4Writer(os.path.join(args.output, "demo.mp4"), fps)
  ends: List[str] = []
  count = 0
  scales: List[Dict[str, Any]] = []

  def frame_scale(name: str, key: str, disp: np.ndarray, image: np.ndarray) -> float:
    """``--scale``, or the frame's ground-plane scale (1 where the fit fails, flagged)."""
    if fit_K is None:
      return args.scale
    fit = fit_frame_scale(disp, image.shape[:2], fit_K, args.camera_height)
    out_name = f"{name}{SUFFIX[key]}_depth.npy"
    scales.append({"name": name, "key": key, "output": out_name, "metric": fit.ok,
                   **fit.to_dict()})
    if fit.ok:
      tqdm.write(f" {out_name}: scale {fit.scale:.4g} m/unit | inliers {fit.inlier_fraction:.0%}"
                 f" | rms {fit.rms_residual:.3g} units | tilt {fit.tilt_deg:.1f} deg")
    else:
      tqdm.write(f" {out_name}: ground-plane fit failed, saved unscaled (network units, not "
                 f"metres): {fit.reason}")
    return fit.scale if fit.ok else 1.0

  def write(name: str, image: np.ndarray, disps: Dict[str, np.ndarray]) -> None:
    nonlocal count
    colours = [_save_frame(args.output, name, key, disps[key], image,
                           frame_scale(name, key, disps[key], image), K, args.max_depth_ply)
               for key in predictor.outputs]
    if sequence and not args.no_video:
      axis = 0 if image.shape[1] >= 2 * image.shape[0] else 1
      panel = visualize.panels([image] + colours, axis=axis)
      mp4.write(panel)
      scale = min(1.0, GIF_MAX_WIDTH / panel.shape[1])
      if scale < 1.0:
        panel = np.asarray(Image.fromarray(panel).resize(
            (GIF_MAX_WIDTH, max(1, int(round(panel.shape[0] * scale)))), Image.BILINEAR))
      gif.append(panel)
    count += 1

  def note_end(index: int, name: str) -> None:
    if multi:
      ends.append(name)
      what = "the only frame" if not sequence else ("the first frame" if index == 0
                                                    else "the last frame")
      tqdm.write(f" {name}: {what} of the sequence; multi-frame depth uses the frame itself "
                 "as both neighbours")

  def flush(batch):
    trip = np.stack([np.stack([p[1], c[1], n[1]]) for _, _, c, p, n, _ in batch])
    out = predictor.predict(trip)
    for j, (_, name, (image, _), _, _, _) in enumerate(batch):
      write(name, image, {key: out[key][j] for key in predictor.outputs})

  def run_batched():
    batch = []
    for item in tqdm(with_neighbours(resized), desc="frames", unit="frame", file=sys.stderr):
      index, name, _, _, _, is_end = item
      if is_end:
        note_end(index, name)
      batch.append(item)
      if len(batch) == predictor.batch_size:
        flush(batch)
        batch = []
    if batch:
      flush(batch)

  def run_streamed():
    # Frames enter one at a time; each output comes one frame later, in order.
    stream = streaming.StreamingPredictor(predictor)
    pending = collections.deque()

    def emit(outputs):
      for out in outputs:
        name, image = pending.popleft()
        if out.is_end:
          note_end(out.index, name)
        write(name, image, out.disps)

    for name, (image, prepared) in tqdm(resized, desc="frames", unit="frame", file=sys.stderr):
      pending.append((name, image))
      emit(stream.push(prepared))
    emit(stream.finish())

  try:
    if args.stream:
      run_streamed()
    else:
      run_batched()
  finally:
    if mp4 is not None:
      mp4.close()
  written = []
  if gif:
    written.append(visualize.save_gif(os.path.join(args.output, "demo.gif"), gif,
                                      duration_ms=int(round(1000 / fps))))
    if mp4.ok and mp4.frames:
      written.append(mp4.path)
    else:
      print(" OpenCV could not encode demo.mp4; wrote demo.gif only")
  print(f"-> {count} frames written to {args.output}")
  result = {"frames": count, "ends": ends, "files": written}
  if fit_K is not None:
    summary = {}
    for key in predictor.outputs:
      summary[key] = metric_scale.scale_statistics([s["scale"] for s in scales if s["key"] == key])
      print(f" Metric scale of {key} (camera height {args.camera_height:g} m) | "
            + metric_scale.format_statistics(summary[key]))
    path = os.path.join(args.output, "scales.json")
    metrics.dump_json({"camera_height": args.camera_height, "intrinsics": fit_K.tolist(),
                       "failed_frames": "saved unscaled (network units), \"metric\": false",
                       "summary": summary, "frames": scales}, path)
    print(f"-> Wrote {path}")
    written.append(path)
    result["scales"] = scales
  return result


if __name__ == "__main__":
  cli.run(main)
