"""A montage and statistics of the synthetic world's families (docs/worlds.md).

  python experiments/worlds.py --output runs/worlds
  python experiments/worlds.py --output /tmp/worlds --height 64 --width 192 --families city,alley

Writes ``<output>/worlds.png``: one row per family, titled with its name, split
(tuning or held_out) and axes, holding for each seed its first frame and that
frame's depth map (``visualize.colorize_depth``: near is bright), with the
depth key at the bottom; and ``<output>/worlds.json``: per family its split,
axes, the means of ``synthetic.frame_statistics`` over the rendered frames
(frames ``t = 0, stride, 2 stride, ...`` of seeds ``1_000_000 + i``, the test
worlds) and the seconds per ``make_scene`` and per ``render_frame`` at the
given size on this machine.
"""

import json
import os
import time

from absl import flags

from mono_vifi_jax import cli


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_string("output", None, "the directory to write worlds.png and worlds.json to",
                      required=True, flag_values=fv)
  flags.DEFINE_integer("height", 96, "image height in pixels", flag_values=fv)
  flags.DEFINE_integer("width", 320, "image width in pixels", flag_values=fv)
  flags.DEFINE_integer("seeds", 2, "worlds per family (test seeds 1_000_000 + i)", flag_values=fv)
  flags.DEFINE_integer("frames", 4, "frames per world for the statistics and timings",
                       flag_values=fv)
  flags.DEFINE_integer("stride", 10, "frames between two of them", flag_values=fv)
  flags.DEFINE_list("families", [], "comma-separated families (default: all, in registry order)",
                    flag_values=fv)


def _title(name, split, cfg):
  return (f"{name} ({split}): {cfg.layout}, {cfg.texture}, {cfg.sky} x{cfg.exposure:g}, "
          f"h {cfg.camera_height:g} m, {cfg.speed:g} m/frame, fx/W {cfg.focal_norm:g}")


def main(argv=None) -> dict:
  """Writes the montage and the statistics; returns ``{"families": {name: stats}, ...}``."""
  args = cli.parse_flags(define_flags, argv, __doc__)
  # pylint: disable=import-outside-toplevel
  import numpy as np
  from mono_vifi_jax import visualize
  from mono_vifi_jax.data import synthetic
  from mono_vifi_jax.data.synthetic_tfds import TEST_SEED_OFFSET
  names = list(args.families) or list(synthetic.FAMILIES)
  for name in names:
    synthetic.family(name)  # an unknown family fails before any work
  if min(args.height, args.width, args.seeds, args.frames, args.stride) < 1:
    raise ValueError("--height, --width, --seeds, --frames and --stride must be >= 1")
  h, w = args.height, args.width
  rows, out = [], {}
  print(f"{'family':<10} {'split':<9} {'std':>6} {'texture':>8} {'ground':>7} {'sky':>6} "
        f"{'moving':>7} {'depth':>6} {'s/frame':>8}")
  for name in names:
    cfg = synthetic.FAMILIES[name]
    split = "tuning" if name in synthetic.TUNING_FAMILIES else "held_out"
    stats, tiles, make_s, render_s = [], [], [], []
    for i in range(args.seeds):
      start = time.perf_counter()
      scene = synthetic.make_scene(TEST_SEED_OFFSET + i, cfg)
      make_s.append(time.perf_counter() - start)
      for k in range(args.frames):
        start = time.perf_counter()
        frame = synthetic.render_frame(scene, k * args.stride, h, w)
        render_s.append(time.perf_counter() - start)
        stats.append(synthetic.frame_statistics(frame))
        if k == 0:
          tiles += [frame["image"], visualize.colorize_depth(frame["depth"])]
    row = visualize.panels(tiles, gap=2)
    title = visualize.text_strip(row.shape[1], _title(name, split, cfg), height=max(14, h // 4))
    rows.append(np.concatenate([title, row], axis=0))
    mean = {key: round(float(np.mean([s[key] for s in stats])), 4) for key in stats[0]}
    out[name] = {"split": split, **mean,
                 "seconds_per_scene": round(float(np.mean(make_s)), 4),
                 "seconds_per_frame": round(float(np.mean(render_s)), 4),
                 "axes": synthetic.axes(cfg)}
    print(f"{name:<10} {split:<9} {mean['image_std']:>6.1f} {mean['texture']:>8.2f} "
          f"{mean['ground_below_horizon']:>7.2f} {mean['backdrop']:>6.2f} {mean['moving']:>7.3f} "
          f"{mean['depth_median']:>6.1f} {out[name]['seconds_per_frame']:>8.3f}")
  montage = visualize.panels(rows, axis=0, gap=4)
  key = visualize.depth_colorbar(w)  # as wide as one depth map
  key = np.pad(key, ((4, 0), (0, montage.shape[1] - w), (0, 0)), constant_values=255)
  montage = np.concatenate([montage, key], axis=0)
  os.makedirs(args.output, exist_ok=True)
  png = visualize.save_png(os.path.join(args.output, "worlds.png"), montage)
  result = {"height": h, "width": w, "seeds": [TEST_SEED_OFFSET + i for i in range(args.seeds)],
            "frames": [k * args.stride for k in range(args.frames)], "families": out,
            "tuning": list(synthetic.TUNING_FAMILIES),
            "held_out": list(synthetic.HELD_OUT_FAMILIES)}
  with open(os.path.join(args.output, "worlds.json"), "w") as f:
    json.dump(result, f, indent=2)
  print(f"wrote {png} and {os.path.join(args.output, 'worlds.json')}")
  return result


if __name__ == "__main__":
  cli.run(main)
