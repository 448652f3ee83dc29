"""Throughput of the host input pipeline: samples/s at 640×192 from KITTI-sized PNGs.

Writes a small KITTI-raw-like tree of textured 1242×375 PNG frames into a
temporary folder, builds its frame store, then times ``TrainPipeline`` batches
(decode, flip, LANCZOS resizes, colour jitter, affine views, masks, Rc) for
several worker counts. Nothing outside the temporary folder is touched.

Run::

  python experiments/benchmark_input.py --steps 8 --batch 8 --output runs/input

With ``--output`` it writes ``benchmark_input.json`` (samples/s per setting, and
per worker: the per-core rate when each worker has a core) and
``benchmark_input.png`` (samples/s against workers, with and without the
affine views). docs/scaling.md turns the per-core rate into the cores a host
needs to feed N devices.
"""

import json
import os
import pathlib
import tempfile
import time

from absl import flags
import numpy as np
from PIL import Image

from mono_vifi_jax import cli

DRIVE = "2011_09_26/2011_09_26_drive_0001_sync"


def _texture(rng, h, w, i):
  """A smooth textured frame (compresses like a photo, unlike white noise)."""
  small = rng.random((h // 8 + 2, w // 8 + 2, 3)).astype(np.float32)
  img = np.asarray(Image.fromarray((small * 255).astype(np.uint8)).resize((w + 24, h), Image.BICUBIC))
  img = np.roll(img, 3 * i, axis=1)[:, :w].astype(np.float32)
  img += rng.normal(0, 6, img.shape)  # sensor noise
  return np.clip(img, 0, 255).astype(np.uint8)


def write_raw(root: pathlib.Path, frames: int, height: int, width: int) -> pathlib.Path:
  rng = np.random.default_rng(0)
  d = root / DRIVE / "image_02" / "data"
  d.mkdir(parents=True)
  for i in range(frames):
    Image.fromarray(_texture(rng, height, width, i)).save(d / f"{i:010d}.png")
  split = root.parent / "train_files.txt"
  split.write_text("".join(f"{DRIVE} {i} l\n" for i in range(1, frames - 1)))
  return split


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_integer("frames", 34, "native frames to write", flag_values=fv)
  flags.DEFINE_string("native", "375x1242", "native HxW", flag_values=fv)
  flags.DEFINE_integer("height", 192, "network input height", flag_values=fv)
  flags.DEFINE_integer("width", 640, "network input width", flag_values=fv)
  flags.DEFINE_integer("batch", 8, "batch size", flag_values=fv)
  flags.DEFINE_integer("steps", 8, "timed batches per setting", flag_values=fv)
  flags.DEFINE_string("workers", f"1,{os.cpu_count()}", "comma-separated worker counts",
                      flag_values=fv)
  flags.DEFINE_string("output", "", "directory for the JSON and the plot", flag_values=fv)


def main(argv=None):
  args = cli.parse_flags(define_flags, argv, __doc__)
  from mono_vifi_jax.data import batching, frame_store, kitti  # pylint: disable=import-outside-toplevel
  results = []
  nh, nw = (int(v) for v in args.native.split("x"))

  with tempfile.TemporaryDirectory() as tmp:
    tmp = pathlib.Path(tmp)
    t0 = time.perf_counter()
    split_file = write_raw(tmp / "raw", args.frames, nh, nw)
    t1 = time.perf_counter()
    store = kitti.build_kitti(tmp / "raw", tmp / "store", {"train": split_file})
    t2 = time.perf_counter()
    print(f"wrote {args.frames} PNGs {nw}x{nh} in {t1 - t0:.1f}s, built the store in {t2 - t1:.1f}s")
    split = frame_store.open_split(store, "train")
    print(f"cpu cores: {os.cpu_count()}; input {args.width}x{args.height}; batch {args.batch}")
    for use_affine in (True, False):
      for workers in (int(w) for w in args.workers.split(",")):
        with batching.TrainPipeline(split, height=args.height, width=args.width,
                                    global_batch_size=args.batch, seed=0, num_workers=workers,
                                    prefetch=2, use_affine=use_affine) as p:
          it = p.iterate()
          next(it)  # warm-up: thread start, first decodes
          start = time.perf_counter()
          for _ in range(args.steps):
            next(it)
          dt = time.perf_counter() - start
          it.close()
        rate = args.steps * args.batch / dt
        results.append({"affine": use_affine, "workers": workers, "samples_per_sec": round(rate, 2),
                         "samples_per_sec_per_worker": round(rate / workers, 2),
                         "ms_per_batch": round(dt / args.steps * 1e3, 1)})
        print(f"affine={use_affine!s:5} workers={workers:2d}: "
              f"{rate:6.1f} samples/s ({dt / args.steps * 1e3:.0f} ms/batch, "
              f"{rate / workers:.1f} per worker)", flush=True)
  if args.output:
    write(args, results)


def write(args, results):
  """``benchmark_input.json`` and ``benchmark_input.png`` in ``args.output``."""
  # pylint: disable=import-outside-toplevel
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure
  os.makedirs(args.output, exist_ok=True)
  report = {"height": args.height, "width": args.width, "native": args.native,
            "batch": args.batch, "cpu_cores": os.cpu_count(), "results": results}
  with open(os.path.join(args.output, "benchmark_input.json"), "w") as f:
    json.dump(report, f, indent=2)
  fig = Figure(figsize=(5, 3.6), dpi=100)
  FigureCanvasAgg(fig)
  ax = fig.add_subplot(1, 1, 1)
  for use_affine in (True, False):
    rows = [r for r in results if r["affine"] == use_affine]
    ax.plot([r["workers"] for r in rows], [r["samples_per_sec"] for r in rows], "o-",
            label="with affine views" if use_affine else "without affine views")
  ax.set_xlabel(f"workers (this host: {os.cpu_count()} cores)")
  ax.set_ylabel("samples/s")
  ax.set_title(f"host input pipeline, {args.width}x{args.height}, batch {args.batch}")
  ax.grid(True, alpha=0.3)
  ax.legend()
  fig.tight_layout()
  fig.savefig(os.path.join(args.output, "benchmark_input.png"))
  print(f"wrote {os.path.join(args.output, 'benchmark_input.json')} and benchmark_input.png")


if __name__ == "__main__":
  cli.run(main)
