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
  python experiments/build_dataset.py kitti_gt --raw_dir /data/kitti_raw \
      --split test=splits/eigen/test_files.txt --output /data/gt_depths.npz

Prints the store directory: pass it as ``--config.data.store_dir``. The raw
folders are only read; everything is written under ``--data_dir``. Bad input
(a missing frame, a corrupt image, a missing intrinsics file, a short sequence)
stops before anything is written, with one message naming the file.
"""

import argparse
import sys


def _pairs(items, what):
  out = {}
  for item in items or []:
    if "=" not in item:
      raise SystemExit(f"error: --{what} {item!r}: expected NAME=VALUE")
    k, v = item.split("=", 1)
    out[k] = v
  return out


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument(
      "kind", choices=["kitti", "kitti_gt", "cityscapes", "make3d", "folder", "synthetic"])
  p.add_argument("--raw_dir", help="the raw dataset root (read only)")
  p.add_argument("--data_dir", help="where the store is written")
  p.add_argument("--split", action="append", help="NAME=FILE (kitti) or NAME=seq1,seq2 (folder)")
  p.add_argument("--gt", action="append", help="kitti: NAME=gt_depths.npz for a split")
  p.add_argument("--train_files")
  p.add_argument("--test_files")
  p.add_argument("--gt_depth_dir")
  p.add_argument("--collect_train", action="store_true", help="cityscapes: every train sequence")
  p.add_argument("--stride", type=int, default=1, help="folder: keep every n-th frame")
  p.add_argument(
      "--static_threshold",
      type=float,
      default=0.0,
      help="folder: drop frames whose mean abs difference to the last kept one is below this")
  p.add_argument("--synthetic_config", default="small", help="synthetic: tiny, small or kitti")
  p.add_argument("--output", help="kitti_gt: the .npz to write")
  return p


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  from mono_vifi_jax.data.errors import DataError  # pylint: disable=import-outside-toplevel
  try:
    if args.kind == "synthetic":
      from mono_vifi_jax.data import synthetic_tfds  # pylint: disable=import-outside-toplevel
      store = synthetic_tfds.prepare(args.data_dir or "runs/data", args.synthetic_config).data_dir
    elif args.kind == "kitti_gt":
      from mono_vifi_jax.data import kitti  # pylint: disable=import-outside-toplevel
      (name, split_file), = _pairs(args.split, "split").items()
      store = kitti.export_gt_depth(args.raw_dir, split_file, args.output or
                                    f"gt_depths_{name}.npz")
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
  sys.exit(main())
