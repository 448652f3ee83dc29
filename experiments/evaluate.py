"""Evaluates Mono-ViFI depth (single- and/or multi-frame) on the benchmark protocols.

Datasets (``--dataset``, several allowed, comma-separated) and where their frames come from:

* ``synthetic``: the procedural test world, no download. Without a data dir the
  test sequences are rendered on the fly with ``synthetic.render_sequence`` at
  the network size (seeds ``1_000_000 + i``, the TFDS builder's test seeds; world
  ``--synthetic_family``, default ``city``);
  ``--data_dir synthetic=DIR`` reads a ``synthetic_tfds`` build instead. Every
  frame of every sequence is evaluated; the first and last frame of a sequence
  miss a neighbour, and, as KITTI's loader does, **both** neighbours are then the
  centre frame. Metrics are also reported on the static and dynamic pixels
  (``synthetic/static``, ``synthetic/dynamic``; the paper's Table 4 protocol).
* ``kitti_eigen``, ``kitti_benchmark``, ``cityscapes``, ``make3d``, ``folder``: a
  frame store built by ``mono_vifi_jax.data.{kitti,cityscapes,make3d,folder}``
  (``--data_dir NAME=STORE_DIR,...``, or plain paths in dataset order), split
  ``eigen`` / ``eigen_benchmark`` / ``test`` / ``test`` / ``test`` or the only split
  unless ``--split NAME=SPLIT``. Frames are resized to the network size with PIL
  LANCZOS, as the official loaders. ``--gt_file NAME=gt_depths.npz`` replaces
  the store's GT (one map per sample, in order).

Each dataset is a ``mono_vifi_jax.evaluation.evaluators.Evaluator`` (its samples:
``evaluation.sources``; its protocol: ``evaluation.protocols``: crop, mask,
median scaling, clamp); this script only reads the flags, prints and writes.
It prints, per dataset and model, the reference's table (abs_rel sq_rel rmse
rmse_log a1 a2 a3) and the median/std of the scale ratios; with ``--output DIR``
writes ``results.json`` (all tables and settings), one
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
      --dataset kitti_eigen,kitti_benchmark \\
      --data_dir kitti_eigen=STORE,kitti_benchmark=STORE --output /tmp/eval

Lists (``--dataset``, ``--data_dir``, ``--split``, ``--gt_file``) are
comma-separated; ``--help`` lists every flag. Booleans: ``--post_process``,
``--noalign_corners`` (or ``--align_corners=false``).
"""

import os
import time
from typing import Any, Dict, List, Optional, Sequence

from absl import flags

from mono_vifi_jax import cli
from mono_vifi_jax.evaluation import evaluators, metrics, protocols
from mono_vifi_jax.evaluation.predictor import Predictor
from mono_vifi_jax.evaluation.sources import SYNTHETIC_FRAMES, SYNTHETIC_SEQUENCES

DATASETS = evaluators.BENCHMARKS


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_string("weights", None, "pretrained_io directory (converted or trained).",
                      flag_values=fv)
  flags.DEFINE_string("vfi_weights", None, "Separate pretrained_io directory holding 'vfi'.",
                      flag_values=fv)
  flags.DEFINE_list("dataset", ["synthetic"], f"Datasets to score, comma-separated; of "
                    f"{', '.join(DATASETS)}.", flag_values=fv)
  flags.DEFINE_list("data_dir", None, "NAME=DIR,... (or DIRs in dataset order): frame stores, "
                    "or a synthetic_tfds build for synthetic.", flag_values=fv)
  flags.DEFINE_list("split", None, "NAME=SPLIT,... overrides of the default splits.",
                    flag_values=fv)
  flags.DEFINE_list("gt_file", None, "NAME=gt_depths.npz,... replacing a store's GT.",
                    flag_values=fv)
  flags.DEFINE_enum("model", "both", ("single", "multi", "both"), "Which outputs to score.",
                    flag_values=fv)
  flags.DEFINE_enum("vfi_size", None, ("small", "large"),
                    "IFRNet size (default: metadata, else inferred from the weights).",
                    flag_values=fv)
  flags.DEFINE_integer("height", None, "Network height (default: metadata).", flag_values=fv)
  flags.DEFINE_integer("width", None, "Network width (default: metadata).", flag_values=fv)
  flags.DEFINE_integer("batch_size", 4, "Samples per device call.", lower_bound=1,
                       flag_values=fv)
  flags.DEFINE_boolean("post_process", False, "Flip post-processing blend.", flag_values=fv)
  flags.DEFINE_boolean("align_corners", True, "Bilinear resize of the prediction to the GT size "
                       "(evaluate_depth.py: on; train.py's evaluation: off).", flag_values=fv)
  flags.DEFINE_float("scale", None, "Fixed depth scale instead of median scaling.",
                     flag_values=fv)
  flags.DEFINE_enum("ratio_from", "region", protocols.RATIO_FROM,
                    "Median ratio of region tables: from the region or the full mask.",
                    flag_values=fv)
  flags.DEFINE_float("camera_height", None, "METRES: also score each image with its metric "
                     "scale from a ground-plane fit and this camera height (KITTI, synthetic: "
                     "1.65; the family's SceneConfig.camera_height), no median scaling.", flag_values=fv)
  flags.DEFINE_integer("num_vis", 0, "Write pictures of the first N images.", flag_values=fv)
  flags.DEFINE_integer("max_images", None, "Evaluate only the first N images per dataset.",
                       flag_values=fv)
  flags.DEFINE_string("output", None, "Directory for results.json, per-image JSON and pictures.",
                      flag_values=fv)
  flags.DEFINE_integer("synthetic_sequences", SYNTHETIC_SEQUENCES,
                       "Rendered synthetic test sequences.", flag_values=fv)
  flags.DEFINE_integer("synthetic_frames", SYNTHETIC_FRAMES, "Frames per rendered sequence.",
                       flag_values=fv)
  flags.DEFINE_integer("synthetic_seed_offset", 0, "Seed offset of the rendered sequences.",
                       flag_values=fv)
  flags.DEFINE_string("synthetic_family", "city", "World of the rendered sequences: a "
                      "synthetic.FAMILIES name (docs/worlds.md; a build holds its own).",
                      flag_values=fv)
  flags.mark_flag_as_required("weights", flag_values=fv)
  flags.register_validator(
      "dataset", lambda v: bool(v) and set(v) <= set(DATASETS) and len(set(v)) == len(v),
      message=f"name each dataset once, of {', '.join(DATASETS)}", flag_values=fv)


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


def _print_table(key: str, acc: metrics.MetricAccumulator, table: Dict[str, Any],
                 results: Dict[str, Dict[str, Any]], scale: Optional[float],
                 camera_height: Optional[float]) -> None:
  name, model = evaluators.table_and_model(key)
  metric = name.endswith("/metric")
  ratio = None if scale is not None or metric else (table["ratio_median"], table["ratio_std"])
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
    print(evaluators.format_metric_summary(table, camera_height))
    base = results.get(name[:-len("/metric")], {}).get(model)
    fitted = sum(e.get("median_abs_rel") is not None for e in acc.per_image)
    if base is not None:
      how = "median-scaled" if scale is None else f"scale {scale:g}"
      print(f" Abs Rel {name[:-len('/metric')]} {model}-frame | {how} "
            f"{base['metrics']['abs_rel']:.3f} (all images), "
            f"{table['median_abs_rel_same_images']:.3f} (the {fitted} fitted ones) | "
            f"metric {table['metrics']['abs_rel']:.3f}")


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, Any]:
  """Runs the evaluation; returns ``{"results": {table: {model: table}}, "settings": ...}``.

  Args:
    argv: the command line without the program name (default ``sys.argv[1:]``).
  """
  args = cli.parse_flags(define_flags, argv, __doc__)
  datasets: List[str] = list(args.dataset)
  stores = [d for d in datasets if d != "synthetic"]
  data_dirs = _assign(args.data_dir, datasets, "data_dir", stores or ["synthetic"])
  splits = _assign(args.split, datasets, "split", [])
  gt_files = _assign(args.gt_file, datasets, "gt_file", [])
  missing = [d for d in stores if d not in data_dirs]
  if missing:
    raise SystemExit(f"--data_dir is needed for {missing} (a frame store directory)")
  if args.camera_height is not None and not args.camera_height > 0:
    raise ValueError(f"--camera_height must be a height > 0 in metres, got {args.camera_height}")

  # Check every data source before loading weights and compiling; the network
  # size is the predictor's.
  synthetic = {"num_sequences": args.synthetic_sequences, "num_frames": args.synthetic_frames,
               "seed_offset": args.synthetic_seed_offset}
  if args.synthetic_family != "city":
    synthetic["family"] = args.synthetic_family
  evals = evaluators.build_evaluators(
      [(d, data_dirs.get(d)) for d in datasets], None, None, splits=splits, gt_files=gt_files,
      per_benchmark={"synthetic": synthetic} if "synthetic" in datasets else None,
      max_images=args.max_images, batch_size=args.batch_size, scale=args.scale,
      align_corners=args.align_corners, ratio_from=args.ratio_from, camera_height=args.camera_height,
      cache=False)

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

  settings = dict(vars(args))
  settings.update(height=h, width=w, vfi_size=predictor.vfi_size)
  results: Dict[str, Dict[str, Any]] = {}
  for dataset, evaluator in evals.items():
    start = time.time()
    print(evaluator.describe(h, w))
    accs = evaluator.evaluate(predictor, num_vis=args.num_vis, vis_dir=vis_dir)
    for key, acc in accs.items():
      name, model = evaluators.table_and_model(key)
      table = evaluators.table_of(acc)
      results.setdefault(name, {})[model] = table
      _print_table(key, acc, table, results, args.scale, args.camera_height)
      if args.output:
        metrics.dump_json(acc.to_json(),
                          os.path.join(args.output, f"{name.replace('/', '_')}_{model}.json"))
    print(f" {dataset}: {time.time() - start:.1f} s")
  summary = {"results": results, "settings": settings}
  if args.output:
    metrics.dump_json(summary, os.path.join(args.output, "results.json"))
    print(f"-> Wrote {os.path.join(args.output, 'results.json')}")
  return summary


if __name__ == "__main__":
  cli.run(main)
