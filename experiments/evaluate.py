"""Evaluates Mono-ViFI depth (single- and/or multi-frame) on the benchmark protocols.

Datasets (``--dataset``, several allowed) and where their frames come from:

* ``synthetic``: the procedural test world, no download. Without a data dir the
  test sequences are rendered on the fly with ``synthetic.render_sequence`` at
  the network size (seeds ``1_000_000 + i``, the TFDS builder's test seeds);
  ``--data_dir synthetic=DIR`` reads a ``synthetic_tfds`` build instead. Every
  frame of every sequence is evaluated; the first and last frame of a sequence
  miss a neighbour, and, as KITTI's loader does, **both** neighbours are then the
  centre frame. Metrics are also reported on the static and dynamic pixels
  (``synthetic/static``, ``synthetic/dynamic``; the paper's Table 4 protocol).
* ``kitti_eigen``, ``kitti_benchmark``, ``cityscapes``, ``make3d``, ``folder``: a
  frame store built by ``mono_vifi_jax.data.{kitti,cityscapes,make3d,folder}``
  (``--data_dir NAME=STORE_DIR``, or plain paths in dataset order), split
  ``eigen`` / ``eigen_benchmark`` / ``test`` / ``test`` / ``test`` or the only split
  unless ``--split NAME=SPLIT``. Frames are resized to the network size with PIL
  LANCZOS, as the official loaders. ``--gt_file NAME=gt_depths.npz`` replaces
  the store's GT (one map per sample, in order).

The protocols are in ``mono_vifi_jax.evaluation.protocols`` (crop, mask, median
scaling, clamp). Prints, per dataset and model, the reference's table (abs_rel
sq_rel rmse rmse_log a1 a2 a3) and the median/std of the scale ratios; with
``--output DIR`` writes ``results.json`` (all tables and settings), one
``<dataset>_<model>.json`` of per-image results per table, and with
``--num_vis N`` coloured disparity, Abs-Rel error maps (fixed scale) and panels
of the first N images under ``vis/``.

With ``--camera_height METRES`` each image is also scored with its own metric
scale instead of median scaling (``mono_vifi_jax.evaluation.metric_scale``: a
ground-plane fit to the lower 35 % of the predicted depth at the network size,
with the dataset's intrinsics), in the tables ``<dataset>/metric``, next to the
scale's statistics over the dataset and per sequence. Frames where the fit
fails are listed and excluded from those tables (no fallback).

Run::

  python experiments/evaluate.py --weights WEIGHTS_DIR --dataset synthetic \\
      --synthetic_sequences 2 --synthetic_frames 20 --output /tmp/eval
  python experiments/evaluate.py --weights WEIGHTS_DIR --model both \\
      --dataset kitti_eigen kitti_benchmark \\
      --data_dir kitti_eigen=STORE kitti_benchmark=STORE --output /tmp/eval
"""

import argparse
import os
import pathlib
import sys
import time
from typing import Any, Dict, Iterable, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np
from tqdm import tqdm

from mono_vifi_jax import visualize
from mono_vifi_jax.data.errors import DataError
from mono_vifi_jax.evaluation import metric_scale, metrics, protocols
from mono_vifi_jax.evaluation.predictor import CheckpointError, Predictor

DATASETS = ("synthetic", "kitti_eigen", "kitti_benchmark", "cityscapes", "make3d", "folder")
DEFAULT_SPLITS = {"kitti_eigen": "eigen", "kitti_benchmark": "eigen_benchmark",
                  "cityscapes": "test", "make3d": "test", "folder": None, "synthetic": "test"}
MODEL_OF_OUTPUT = {"disp": "single", "disp_mf": "multi"}
# Defaults of the synthetic test split: the TFDS builder's "kitti" config.
SYNTHETIC_SEQUENCES = 8
SYNTHETIC_FRAMES = 100
ENDS_NOTE = ("the first and last frame of each sequence miss a neighbour: both neighbours are "
             "the centre frame there (KITTI's rule)")

Sample = Dict[str, Any]


# ----------------------------------------------------------------------------
# Sample sources: dicts with "name", "frames" [3, h, w, 3], "depth" [H, W] and
# optionally "regions" {name: bool [H, W]} and "K" [3, 3] (pixels at h×w).
# ----------------------------------------------------------------------------

def sequence_triplets(num_frames: int) -> List[Tuple[int, int, int]]:
  """(prev, centre, next) per frame; a missing neighbour makes both the centre."""
  return [(t - 1, t, t + 1) if 0 < t < num_frames - 1 else (t, t, t) for t in range(num_frames)]


def _sequence_samples(prefix: str, images, depths, dynamic) -> Iterator[Sample]:
  for p, c, n in sequence_triplets(len(images)):
    sample = {"name": f"{prefix}_{c:04d}", "frames": np.stack([images[p], images[c], images[n]]),
              "depth": np.asarray(depths[c], np.float32)}
    if dynamic is not None:
      dyn = np.asarray(dynamic[c], bool)
      sample["regions"] = {"static": ~dyn, "dynamic": dyn}
    yield sample


def synthetic_rendered(num_sequences: int, num_frames: int, height: int, width: int,
                       seed_offset: int = 0) -> Iterator[Sample]:
  """Renders the synthetic test sequences at the network size (GT at that size too)."""
  from mono_vifi_jax.data import synthetic
  from mono_vifi_jax.data.synthetic_tfds import TEST_SEED_OFFSET
  for s in range(num_sequences):
    seed = TEST_SEED_OFFSET + seed_offset + s
    seq = synthetic.render_sequence(seed, num_frames, height, width)
    yield from _sequence_samples(f"{seed}", seq["image"], seq["depth"], seq["dynamic"])


def _builder_dir(path: str) -> pathlib.Path:
  root = pathlib.Path(path)
  if (root / "dataset_info.json").is_file():
    return root
  found = sorted(p.parent for p in root.glob("**/dataset_info.json"))
  if len(found) != 1:
    raise DataError(root, f"expected one TFDS build below it, found {len(found)}",
                    "Pass the build's directory (the one holding dataset_info.json)")
  return found[0]


def synthetic_from_tfds(path: str, split: str = "test") -> Tuple[int, Iterator[Sample]]:
  """Reads a ``synthetic_tfds`` build: (number of frames, samples)."""
  import tensorflow_datasets as tfds
  builder = tfds.builder_from_directory(os.fspath(_builder_dir(path)))
  if split not in builder.info.splits:
    raise DataError(path, f"no split {split!r} (has {sorted(builder.info.splits)})",
                    "Use --split synthetic=SPLIT")
  source = builder.as_data_source(split=split)

  def gen():
    seq: List[Mapping[str, Any]] = []
    for i in range(len(source) + 1):
      rec = source[i] if i < len(source) else None
      if seq and (rec is None or rec["sequence_id"] != seq[0]["sequence_id"]):
        yield from _sequence_samples(str(seq[0]["sequence_id"]), [r["image"] for r in seq],
                                     [r["depth"] for r in seq], [r["dynamic"] for r in seq])
        seq = []
      if rec is not None:
        seq.append(rec)
  return len(source), gen()


def _default_split(store_dir: str) -> str:
  """A store's ``test`` split, or its only split."""
  from mono_vifi_jax.data import pipeline
  splits = pipeline.store_splits(store_dir)
  if "test" in splits:
    return "test"
  if len(splits) != 1:
    raise DataError(store_dir, f"the store has splits {splits} and none is 'test'",
                    "Pick one with --split NAME=SPLIT")
  return splits[0]


def open_store(store_dir: str, split_name: Optional[str], gt_file: Optional[str] = None):
  """Opens and checks a frame-store split and its GT: ``(FrameSplit, GT list or None)``."""
  from mono_vifi_jax.data import kitti, pipeline
  split_name = split_name or _default_split(store_dir)  # names a directory that is no store
  split = pipeline.open_split(store_dir, split_name)
  gts = kitti.load_gt_depths(gt_file) if gt_file else None
  if gts is not None and len(gts) != len(split):
    raise DataError(gt_file, f"{len(gts)} ground-truth maps for the {len(split)} samples of "
                    f"{split.name}", "Use the gt_depths.npz made for this split file")
  if gts is None and not split.has_depth:
    raise DataError(store_dir, f"split {split_name!r} has no ground-truth depth",
                    "Rebuild the store with GT or pass --gt_file NAME=gt_depths.npz")
  return split, gts


def store_samples(split, gts: Optional[List[np.ndarray]], height: int, width: int,
                  batch_size: int) -> Iterator[Sample]:
  """Samples of an opened split (frames LANCZOS-resized to the network size), in order."""
  from mono_vifi_jax.data import pipeline
  i = 0
  for batch in pipeline.eval_batches(split, height=height, width=width,
                                     global_batch_size=batch_size):
    for j in np.flatnonzero(batch["_mask"]):
      if gts is not None:
        gt = gts[i]
      else:
        hd, wd = (int(v) for v in batch["depth_hw"][j])
        gt = batch["depth"][j, :hd, :wd]
      yield {"name": f"{i:05d}", "frames": batch["frames"][j], "depth": gt, "K": batch["K"][j]}
      i += 1


# ----------------------------------------------------------------------------
# Evaluation loop
# ----------------------------------------------------------------------------

def _chunks(items: Iterable[Sample], size: int) -> Iterator[List[Sample]]:
  chunk = []
  for item in items:
    chunk.append(item)
    if len(chunk) == size:
      yield chunk
      chunk = []
  if chunk:
    yield chunk


def _vis_error(dataset: str, disp: np.ndarray, gt: np.ndarray, ratio: Optional[float],
               scale: Optional[float], align_corners: bool) -> np.ndarray:
  """Abs-Rel map at the GT size, of the prediction as the protocol scales it."""
  scaled, depth = protocols.disp_to_depth(disp)
  if dataset == "make3d":
    pred = protocols.resize_nearest(depth, gt.shape)
    cap, floor = protocols.MAKE3D_MAX_DEPTH, 0.0
  else:
    pred = 1.0 / protocols.resize_bilinear(scaled, gt.shape, align_corners)
    cap, floor = protocols.KITTI_MAX_DEPTH, protocols.KITTI_MIN_DEPTH
  factor = scale if scale is not None else (ratio if ratio is not None else 1.0)
  pred = np.clip(pred * factor, floor, cap)
  return visualize.abs_rel_map(gt, pred, mask=(gt > floor) & (gt < cap))


def _write_vis(out_dir: str, tag: str, sample: Sample, disp: np.ndarray, err: np.ndarray) -> None:
  disp_png = visualize.colorize_disparity(protocols.disp_to_depth(disp)[0])
  err_png = visualize.colorize_error(err)
  visualize.save_png(os.path.join(out_dir, f"{tag}_disp.png"), disp_png)
  visualize.save_png(os.path.join(out_dir, f"{tag}_error.png"), err_png)
  image = sample["frames"][1]
  width = visualize.to_uint8_image(image).shape[1]
  visualize.save_png(os.path.join(out_dir, f"{tag}_panel.png"), visualize.panels([
      visualize.titled(image, "input frame"),
      visualize.titled(disp_png, "predicted disparity"),
      visualize.titled(err_png, "Abs Rel error"),
      visualize.depth_colorbar(width), visualize.error_colorbar(width)], axis=0, gap=2))


def metric_result(fn, disp: np.ndarray, gt: np.ndarray, K: np.ndarray, camera_height: float,
                  **kw) -> Tuple[metric_scale.MetricScale, protocols.Result]:
  """Scores one prediction with its own ground-plane scale instead of median scaling.

  Args:
    fn: a protocol function (``protocols.get_protocol``).
    disp: ``[h, w]`` sigmoid disparity at the network size.
    gt: the GT depth, as the protocol takes it.
    K: ``[3, 3]`` pixel intrinsics at ``[h, w]``.
    camera_height: metres.
    **kw: protocol options (``align_corners``); ``scale`` is replaced.

  Returns:
    ``(fit, result)``: the ``MetricScale`` of the depth ``1 / scaled disparity``
    and the protocol's result with ``scale=fit.scale``; ``result`` is None when
    the fit failed (or no pixel is valid).
  """
  fit = metric_scale.scale_from_camera_height(protocols.disp_to_depth(disp)[1], K, camera_height)
  if not fit.ok:
    return fit, None
  return fit, fn(disp, gt, **{**kw, "scale": fit.scale})


def evaluate_dataset(predictor: Predictor, dataset: str, samples: Iterable[Sample], total: int,
                     *, scale: Optional[float] = None, align_corners: bool = True,
                     ratio_from: str = "region", num_vis: int = 0, vis_dir: Optional[str] = None,
                     max_images: Optional[int] = None, camera_height: Optional[float] = None,
                     intrinsics: Optional[np.ndarray] = None
                     ) -> Dict[Tuple[str, str], metrics.MetricAccumulator]:
  """Predicts and scores every sample; returns ``{(table name, model): accumulator}``.

  With ``camera_height`` (metres) also the table ``<dataset>/metric``: each image
  scaled by ``metric_result`` (the sample's ``K``, else ``intrinsics``). Its
  entries carry the fit (``fit_*``) and the main table's ratio and Abs Rel of
  the image (``median_ratio``, ``median_abs_rel``); frames whose fit failed are
  in its ``skipped`` list as dicts with ``fit_reason``.
  """
  fn = protocols.get_protocol(dataset)
  kw: Dict[str, Any] = {"scale": scale}
  if dataset != "make3d":
    kw["align_corners"] = align_corners
  accs: Dict[Tuple[str, str], metrics.MetricAccumulator] = {}

  def acc(name, model):
    if (name, model) not in accs:
      accs[(name, model)] = metrics.MetricAccumulator(f"{name}/{model}")
    return accs[(name, model)]

  if max_images is not None:
    total = min(total, max_images)
    samples = (s for i, s in zip(range(max_images), samples))
  done = 0
  with tqdm(total=total, desc=dataset, unit="img", file=sys.stderr) as bar:
    for chunk in _chunks(samples, predictor.batch_size):
      out = predictor.predict(np.stack([s["frames"] for s in chunk]))
      for j, sample in enumerate(chunk):
        for key, disps in out.items():
          model = MODEL_OF_OUTPUT[key]
          res = fn(disps[j], sample["depth"], **kw)
          table = acc(dataset, model)
          if res is None:
            table.skip(sample["name"])
          else:
            table.add(res, index=done + j, name=sample["name"])
          for region, mask in sample.get("regions", {}).items():
            r = fn(disps[j], sample["depth"], region=mask, ratio_from=ratio_from, **kw)
            t = acc(f"{dataset}/{region}", model)
            if r is None:
              t.skip(sample["name"])
            else:
              t.add(r, index=done + j, name=sample["name"])
          if camera_height is not None:
            fit, r = metric_result(fn, disps[j], sample["depth"], sample.get("K", intrinsics),
                                   camera_height, **kw)
            info = {f"fit_{k}": v for k, v in fit.to_dict().items() if k != "camera_height"}
            t = acc(f"{dataset}/metric", model)
            if not fit.ok:
              t.skip({"name": sample["name"], **info})
            elif r is None:
              t.skip(sample["name"])
            else:
              t.add(r, index=done + j, name=sample["name"],
                    median_ratio=None if res is None else res["ratio"],
                    median_abs_rel=None if res is None else res["abs_rel"], **info)
          if vis_dir is not None and done + j < num_vis:
            err = _vis_error(dataset, disps[j], sample["depth"],
                             None if res is None else res["ratio"], scale, align_corners)
            _write_vis(vis_dir, f"{dataset}_{model}_{sample['name']}", sample, disps[j], err)
      done += len(chunk)
      bar.update(len(chunk))
  return accs


def sequence_of(name: str) -> str:
  """The sequence of a sample named ``<sequence>_<frame>`` (synthetic); ``"all"`` otherwise."""
  seq, sep, _ = name.rpartition("_")
  return seq if sep else "all"


def metric_summary(acc: metrics.MetricAccumulator) -> Dict[str, Any]:
  """Scale statistics of a ``<dataset>/metric`` table (``evaluate_dataset``).

  Returns:
    ``{"scale": scale_statistics over all frames, "scale_per_sequence": {sequence:
    statistics}, "scale_over_median_ratio": {"mean", "std"}, "fit_failures":
    [{"name", "reason"}], "failed_frames": what happened to them}``.
  """
  failures = [s for s in acc.skipped if isinstance(s, dict)]
  frames = [(e["name"], e["fit_scale"]) for e in acc.per_image]
  frames += [(f["name"], np.nan) for f in failures]
  by_seq: Dict[str, List[float]] = {}
  for name, value in frames:
    by_seq.setdefault(sequence_of(name), []).append(value)
  rel = np.asarray([e["fit_scale"] / e["median_ratio"] for e in acc.per_image
                    if e.get("median_ratio")], np.float64)
  return {"scale": metric_scale.scale_statistics([v for _, v in frames]),
          "scale_per_sequence": {k: metric_scale.scale_statistics(v) for k, v in by_seq.items()},
          "scale_over_median_ratio": {
              "mean": float(rel.mean()) if rel.size else np.nan,
              "std": float(rel.std(ddof=1)) if rel.size > 1 else np.nan},
          "fit_failures": [{"name": f["name"], "reason": f["fit_reason"]} for f in failures],
          "failed_frames": "excluded from the metric table (no fallback scale)"}


def format_metric_summary(summary: Mapping[str, Any], camera_height: float,
                          max_failures: int = 10) -> str:
  """The printout of ``metric_summary``: scale statistics, per sequence, and the failures."""
  lines = [f" Metric scale (camera height {camera_height:g} m) | "
           + metric_scale.format_statistics(summary["scale"])]
  rel = summary["scale_over_median_ratio"]
  if np.isfinite(rel["mean"]):
    lines.append(f" Metric scale / median ratio | mean {rel['mean']:.3f} | std {rel['std']:.3f}")
  per_seq = summary["scale_per_sequence"]
  if len(per_seq) > 1:
    for seq, stats in per_seq.items():
      lines.append(f"   sequence {seq}: {metric_scale.format_statistics(stats)}")
  failures = summary["fit_failures"]
  for f in failures[:max_failures]:
    lines.append(f"   {f['name']}: ground-plane fit failed, frame excluded: {f['reason']}")
  if len(failures) > max_failures:
    lines.append(f"   ... {len(failures) - max_failures} more failed frames (see the JSON)")
  return "\n".join(lines)


def _assign(values: Optional[Sequence[str]], datasets: Sequence[str], what: str,
            positional: Sequence[str]) -> Dict[str, str]:
  """``NAME=VALUE`` pairs, or plain values given to ``positional`` datasets in order."""
  out, plain = {}, []
  for v in values or []:
    name, sep, rest = v.partition("=")
    if sep and name in DATASETS:
      out[name] = rest
    else:
      plain.append(v)
  need = [d for d in positional if d not in out]
  if len(plain) > len(need):
    raise SystemExit(f"--{what}: {len(plain)} plain values for the datasets {need}; write "
                     "NAME=VALUE to say which dataset each one is for")
  out.update(zip(need, plain))
  unknown = sorted(set(out) - set(datasets))
  if unknown:
    raise SystemExit(f"--{what} given for {unknown}, which are not in --dataset {list(datasets)}")
  return out


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--weights", required=True, help="pretrained_io directory (converted or trained)")
  p.add_argument("--vfi_weights", help="separate pretrained_io directory holding 'vfi'")
  p.add_argument("--dataset", nargs="+", default=["synthetic"], choices=DATASETS)
  p.add_argument("--data_dir", nargs="*", help="NAME=DIR (or DIRs in dataset order)")
  p.add_argument("--split", nargs="*", help="NAME=SPLIT overrides of the default splits")
  p.add_argument("--gt_file", nargs="*", help="NAME=gt_depths.npz replacing a store's GT")
  p.add_argument("--model", default="both", choices=("single", "multi", "both"))
  p.add_argument("--vfi_size", choices=("small", "large"),
                 help="IFRNet size (default: metadata, else inferred from the weights)")
  p.add_argument("--height", type=int, help="network height (default: metadata)")
  p.add_argument("--width", type=int, help="network width (default: metadata)")
  p.add_argument("--batch_size", type=int, default=4)
  p.add_argument("--post_process", action="store_true", help="flip post-processing blend")
  p.add_argument("--align_corners", action=argparse.BooleanOptionalAction, default=True,
                 help="bilinear resize of the prediction to the GT size (evaluate_depth.py: "
                      "on; train.py's evaluation: off)")
  p.add_argument("--scale", type=float, help="fixed depth scale instead of median scaling")
  p.add_argument("--ratio_from", default="region", choices=protocols.RATIO_FROM,
                 help="median ratio of region tables: from the region or the full mask")
  p.add_argument("--camera_height", type=float, metavar="METRES",
                 help="also score each image with its metric scale from a ground-plane fit and "
                      "this camera height (KITTI, synthetic: 1.65), no median scaling")
  p.add_argument("--num_vis", type=int, default=0, help="write pictures of the first N images")
  p.add_argument("--max_images", type=int, help="evaluate only the first N images per dataset")
  p.add_argument("--output", help="directory for results.json, per-image JSON and pictures")
  p.add_argument("--synthetic_sequences", type=int, default=SYNTHETIC_SEQUENCES)
  p.add_argument("--synthetic_frames", type=int, default=SYNTHETIC_FRAMES)
  p.add_argument("--synthetic_seed_offset", type=int, default=0)
  return p.parse_args(argv)


def main(argv=None) -> Dict[str, Any]:
  """Runs the evaluation; returns ``{"results": {table: {model: table}}, "settings": ...}``."""
  args = parse_args(argv)
  stores = [d for d in args.dataset if d != "synthetic"]
  data_dirs = _assign(args.data_dir, args.dataset, "data_dir", stores or ["synthetic"])
  splits = {**DEFAULT_SPLITS, **_assign(args.split, args.dataset, "split", [])}
  gt_files = _assign(args.gt_file, args.dataset, "gt_file", [])
  missing = [d for d in stores if d not in data_dirs]
  if missing:
    raise SystemExit(f"--data_dir is needed for {missing} (a frame store directory)")
  if args.camera_height is not None and not args.camera_height > 0:
    raise ValueError(f"--camera_height must be a height > 0 in metres, got {args.camera_height}")

  # Check every data source before loading weights and compiling.
  opened = {}
  for dataset in args.dataset:
    if dataset == "synthetic":
      if "synthetic" in data_dirs:
        opened[dataset] = synthetic_from_tfds(data_dirs[dataset], splits["synthetic"])
    else:
      opened[dataset] = open_store(data_dirs[dataset], splits.get(dataset), gt_files.get(dataset))

  predictor = Predictor(args.weights, model=args.model, height=args.height, width=args.width,
                        vfi_size=args.vfi_size, vfi_weights=args.vfi_weights,
                        batch_size=args.batch_size, post_process=args.post_process)
  h, w = predictor.height, predictor.width
  print(f"-> Weights {args.weights}: network {h}x{w}, model {args.model}"
        + (f", IFRNet-{predictor.vfi_size}" if predictor.vfi_size else ""))
  if predictor.metadata.get("use_stereo") and args.scale is None:
    print(f" Note: the weights were trained with stereo pairs; the official evaluation then "
          f"uses --scale {protocols.STEREO_SCALE_FACTOR} instead of median scaling")
  print(" Post-process is used" if args.post_process else " No post-process")
  print(f" Fixed scale {args.scale}" if args.scale is not None else
        " Mono evaluation - using median scaling")
  vis_dir = None
  if args.output:
    os.makedirs(args.output, exist_ok=True)
    if args.num_vis > 0:
      vis_dir = os.path.join(args.output, "vis")

  settings = {k: v for k, v in vars(args).items()}
  settings.update(height=h, width=w, vfi_size=predictor.vfi_size)
  results: Dict[str, Dict[str, Any]] = {}
  for dataset in args.dataset:
    start = time.time()
    if dataset == "synthetic" and dataset not in opened:
      total = args.synthetic_sequences * args.synthetic_frames
      samples = synthetic_rendered(args.synthetic_sequences, args.synthetic_frames, h, w,
                                   args.synthetic_seed_offset)
      print(f" synthetic: rendering {args.synthetic_sequences} test sequences of "
            f"{args.synthetic_frames} frames at {h}x{w}; {ENDS_NOTE}")
    elif dataset == "synthetic":
      total, samples = opened[dataset]
      print(f" synthetic: {total} frames from {data_dirs[dataset]}; {ENDS_NOTE}")
    else:
      split, gts = opened[dataset]
      total, samples = len(split), store_samples(split, gts, h, w, predictor.batch_size)
      print(f" {dataset}: {total} samples of {split.name}")
    intrinsics = None
    if args.camera_height is not None and dataset == "synthetic":
      from mono_vifi_jax.data import synthetic  # pylint: disable=import-outside-toplevel
      intrinsics = synthetic.intrinsics(h, w)[0]
    accs = evaluate_dataset(predictor, dataset, samples, total, scale=args.scale,
                            align_corners=args.align_corners, ratio_from=args.ratio_from,
                            num_vis=args.num_vis, vis_dir=vis_dir, max_images=args.max_images,
                            camera_height=args.camera_height, intrinsics=intrinsics)
    for (name, model), acc in accs.items():
      table = acc.table()
      results.setdefault(name, {})[model] = table
      metric = name.endswith("/metric")
      if metric:
        table.update(metric_summary(acc))
      ratio = (None if args.scale is not None or metric else
               (table["ratio_median"], table["ratio_std"]))
      title = f"\n {name} | {model}-frame | {table['num_images']} images"
      failed = len(table.get("fit_failures", ()))
      if metric:
        title += " each scaled by its own ground-plane fit, no median scaling"
        if failed:
          title += f" ({failed} where the fit failed excluded)"
      if table["num_skipped"] - failed:
        title += f" ({table['num_skipped'] - failed} without valid pixels skipped)"
      print(metrics.format_table(table["metrics"], ratio, title))
      if metric:
        print(format_metric_summary(table, args.camera_height))
        base = results.get(name[:-len("/metric")], {}).get(model)
        same = [e["median_abs_rel"] for e in acc.per_image if e.get("median_abs_rel") is not None]
        table["median_abs_rel_same_images"] = float(np.mean(same)) if same else np.nan
        if base is not None:
          how = "median-scaled" if args.scale is None else f"scale {args.scale:g}"
          print(f" Abs Rel {name[:-len('/metric')]} {model}-frame | {how} "
                f"{base['metrics']['abs_rel']:.3f} (all images), "
                f"{table['median_abs_rel_same_images']:.3f} (the {len(same)} fitted ones) | "
                f"metric {table['metrics']['abs_rel']:.3f}")
      if args.output:
        metrics.dump_json(acc.to_json(),
                          os.path.join(args.output, f"{name.replace('/', '_')}_{model}.json"))
    print(f" {dataset}: {time.time() - start:.1f} s")
  summary = {"results": results, "settings": settings}
  if args.output:
    metrics.dump_json(summary, os.path.join(args.output, "results.json"))
    print(f"-> Wrote {os.path.join(args.output, 'results.json')}")
  return summary


def cli(argv=None) -> int:
  """``main`` with bad inputs reported as one line instead of a traceback."""
  try:
    main(argv)
  except (CheckpointError, DataError, FileNotFoundError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(cli())
