"""Builds a frame store once from raw data (KITTI, Cityscapes, Make3D, a video folder, synthetic).

  python experiments/build_dataset.py kitti --raw_dir /data/kitti_raw --data_dir /data/stores/kitti \
      --split train=splits/eigen_zhou/train_files.txt --split test=splits/eigen/test_files.txt \
      --gt test=/data/gt_depths.npz
  python experiments/build_dataset.py cityscapes --raw_dir /data/cityscapes --data_dir /data/stores/cs \
      --train_files splits/cityscapes/train_files.txt --test_files splits/cityscapes/test_files.txt \
      --gt_depth_dir splits/cityscapes/gt_depths
  python experiments/build_dataset.py make3d --raw_dir /data/make3d --data_dir /data/stores/make3d
  python experiments/build_dataset.py folder --raw_dir /my/videos --data_dir /my/stores --stride 1 \
      --split train=seq_a,seq_b --split test=seq_c --static_threshold 0.01
  python experiments/build_dataset.py synthetic --data_dir runs/data --synthetic_config small
  python experiments/build_dataset.py synthetic --data_dir runs/data --synthetic_config small \
      --synthetic_family alley
  python experiments/build_dataset.py kitti_gt --raw_dir /data/kitti_raw \
      --split test=splits/eigen/test_files.txt --output /data/gt_depths.npz

Usage: ``build_dataset.py KIND [flags]``, KIND one of ``kitti``, ``kitti_gt``,
``cityscapes``, ``make3d``, ``folder``, ``synthetic``; ``--split`` and ``--gt``
are repeated, once per split.

Prints the store directory: pass it as ``--config.data.store_dir``. The raw
folders are only read; everything is written under ``--data_dir``. Bad input
(a missing frame, a corrupt image, a missing intrinsics file, a short sequence)
stops before anything is written, with one message naming the file.
"""

import sys

from absl import flags

from mono_vifi_jax import cli

KINDS = ("kitti", "kitti_gt", "cityscapes", "make3d", "folder", "synthetic")


def _pairs(items, what):
  out = {}
  for item in items or []:
    if "=" not in item:
      raise SystemExit(f"error: --{what} {item!r}: expected NAME=VALUE")
    k, v = item.split("=", 1)
    out[k] = v
  return out


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``); the positional KIND is checked in ``main``."""
  flags.DEFINE_string("raw_dir", None, "the raw dataset root (read only)", flag_values=fv)
  flags.DEFINE_string("data_dir", None, "where the store is written", flag_values=fv)
  flags.DEFINE_multi_string("split", [], "NAME=FILE (kitti, kitti_gt) or NAME=seq1,seq2 (folder)",
                            flag_values=fv)
  flags.DEFINE_multi_string("gt", [], "kitti: NAME=gt_depths.npz for a split", flag_values=fv)
  flags.DEFINE_string("train_files", None, "cityscapes: the train split file", flag_values=fv)
  flags.DEFINE_string("test_files", None, "cityscapes, make3d: the test split file",
                      flag_values=fv)
  flags.DEFINE_string("gt_depth_dir", None, "cityscapes: the folder of ground-truth depths",
                      flag_values=fv)
  flags.DEFINE_boolean("collect_train", False, "cityscapes: every train sequence", flag_values=fv)
  flags.DEFINE_integer("stride", 1, "folder: keep every n-th frame", flag_values=fv)
  flags.DEFINE_float("static_threshold", 0.0, "folder: drop frames whose mean abs difference to "
                     "the last kept one is below this", flag_values=fv)
  flags.DEFINE_string("synthetic_config", "small", "synthetic: tiny, small or kitti",
                      flag_values=fv)
  flags.DEFINE_string("synthetic_family", "city", "synthetic: the world, a synthetic.FAMILIES "
                      "name (city, open_road, alley, dusk, highway, van, plain; docs/worlds.md)",
                      flag_values=fv)
  flags.DEFINE_string("output", None, "kitti_gt: the .npz to write", flag_values=fv)


def main(argv=None) -> int:
  args = cli.parse_flags(define_flags, argv, __doc__, positional=("kind",))
  if args.kind not in KINDS:
    raise cli.UsageError(f"KIND {args.kind!r}: expected one of {', '.join(KINDS)}")
  from mono_vifi_jax.data.errors import DataError  # pylint: disable=import-outside-toplevel
  try:
    if args.kind == "synthetic":
      from mono_vifi_jax.data import synthetic_tfds  # pylint: disable=import-outside-toplevel
      store = synthetic_tfds.prepare(args.data_dir or "runs/data", args.synthetic_config,
                                     family=args.synthetic_family).data_dir
    elif args.kind == "kitti_gt":
      from mono_vifi_jax.data import kitti  # pylint: disable=import-outside-toplevel
      (name, split_file), = _pairs(args.split, "split").items()
      store = kitti.export_gt_depth(args.raw_dir, split_file, args.output or f"gt_depths_{name}.npz")
    elif args.kind == "kitti":
      from mono_vifi_jax.data import kitti  # pylint: disable=import-outside-toplevel
      store = kitti.build_kitti(args.raw_dir, args.data_dir, _pairs(args.split, "split"),
                                gt_depths=_pairs(args.gt, "gt") or None)
    elif args.kind == "cityscapes":
      from mono_vifi_jax.data import cityscapes  # pylint: disable=import-outside-toplevel
      store = cityscapes.build_cityscapes(
          args.raw_dir, args.data_dir, train_files=args.train_files,
          collect_train=args.collect_train, test_files=args.test_files,
          gt_depth_dir=args.gt_depth_dir)
    elif args.kind == "make3d":
      from mono_vifi_jax.data import make3d  # pylint: disable=import-outside-toplevel
      store = make3d.build_make3d(args.raw_dir, args.data_dir, test_files=args.test_files)
    else:
      from mono_vifi_jax.data import folder  # pylint: disable=import-outside-toplevel
      splits = {k: v.split(",") for k, v in _pairs(args.split, "split").items()} or None
      store = folder.build_folder(args.raw_dir, args.data_dir, splits=splits, stride=args.stride,
                                  static_threshold=args.static_threshold)
  except (DataError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  print(store)
  return 0


if __name__ == "__main__":
  cli.run(main)
