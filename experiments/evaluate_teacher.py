"""The frame interpolator against averaging, on exact middle frames of the synthetic world.

  python experiments/evaluate_teacher.py --vfi_weights runs/demo/vfi/vfi_weights
  python experiments/evaluate_teacher.py --random_init --vfi_size small --height 64 --width 192

For each gap (frames between the two neighbours), it renders triplets
``(t, t + gap/2, t + gap)`` of the synthetic test worlds at the network size and
prints the PSNR of IFRNet's interpolated frame and of the neighbours' average
against the exact middle frame (``data.triplets.SyntheticMidframes``,
``vfi_training.evaluate_psnr``). Gap 2 is what a real video can score (the
teacher's training triplets); gap 1 is what Mono-ViFI asks of it (t ± ½).
"""

import argparse
import json
import sys
import time

import jax

from mono_vifi_jax import pretrained_io, training, vfi_training
from mono_vifi_jax.data import synthetic_tfds, triplets


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--vfi_weights", help="a weights directory holding 'vfi' (train_vfi.py's vfi_weights)")
  p.add_argument("--random_init", action="store_true", help="a freshly initialised IFRNet instead")
  p.add_argument("--vfi_size", choices=("small", "large"), help="default: the weights' metadata")
  p.add_argument("--height", type=int, help="image height (default: the weights' metadata, or 64)")
  p.add_argument("--width", type=int, help="image width (default: the weights' metadata, or 192)")
  p.add_argument("--gaps", type=float, nargs="+", default=[1.0, 2.0])
  p.add_argument("--worlds", type=int, default=4, help="synthetic test worlds")
  p.add_argument("--frames", type=int, default=24, help="start frames per world")
  p.add_argument("--batch_size", type=int, default=8)
  p.add_argument("--output", help="write the table here as JSON")
  return p.parse_args(argv)


def main(argv=None) -> dict:
  """Prints and returns ``{"rows": [{"gap", "psnr", "psnr_average_baseline", ...}], ...}``."""
  args = parse_args(argv)
  if bool(args.vfi_weights) == bool(args.random_init):
    raise ValueError("pass exactly one of --vfi_weights DIR and --random_init")
  meta = {}
  if args.vfi_weights:
    networks, meta = pretrained_io.load_pretrained(args.vfi_weights)
    if "vfi" not in networks:
      raise ValueError(f"{args.vfi_weights}: has no network 'vfi'")
    params = networks["vfi"]["params"]
  size = args.vfi_size or meta.get("vfi_size") or "small"
  if args.random_init:
    params = vfi_training.init_params(size, seed=0)
  height = args.height or int(meta.get("height", 64))
  width = args.width or int(meta.get("width", 192))
  mesh = training.make_data_mesh()
  batch = max(args.batch_size // mesh.devices.size, 1) * mesh.devices.size
  seeds = [synthetic_tfds.TEST_SEED_OFFSET + i for i in range(args.worlds)]
  rows = []
  print(f"IFRNet-{size} at {width}x{height}, {args.worlds} synthetic test worlds x {args.frames} "
        f"triplets per gap")
  print(f"{'gap':>5} {'IFRNet dB':>10} {'average dB':>11} {'gain dB':>8}")
  for gap in args.gaps:
    start = time.time()
    reader = triplets.SyntheticMidframes(seeds, args.frames, gap, height, width)
    ev = vfi_training.evaluate_psnr(params, reader, size=size, batch_size=batch, mesh=mesh)
    row = {"gap": gap, **ev, "gain": ev["psnr"] - ev["psnr_average_baseline"],
           "seconds": round(time.time() - start, 1)}
    rows.append(row)
    print(f"{gap:>5g} {ev['psnr']:>10.2f} {ev['psnr_average_baseline']:>11.2f} {row['gain']:>+8.2f}")
  result = {"vfi_size": size, "height": height, "width": width, "worlds": seeds,
            "frames": args.frames, "rows": rows, "devices": jax.device_count()}
  if args.output:
    with open(args.output, "w") as f:
      json.dump(result, f, indent=2)
  return result


def cli(argv=None) -> int:
  """``main`` with bad inputs reported as one line instead of a traceback."""
  try:
    main(argv)
  except (FileNotFoundError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(cli())
