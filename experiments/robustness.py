"""The from-scratch recipe on worlds it was not tuned on: one run per family and seed.

  python experiments/robustness.py                          # held-out families, seeds 0,1,2
  python experiments/robustness.py --families alley,highway --seeds 3,4,5 \\
      --config.data.height=96 --config.data.width=320 --workdir runs/robustness_96
  python experiments/robustness.py --families city --seeds 0 --workdir runs/robustness_city
  python experiments/robustness.py --config configs/synthetic_demo.py:transfer --workdir runs/transfer

Every (family, seed) is one whole run of the config (default
``configs/synthetic_demo.py``, the demo's recipe) with
``data.synthetic_family`` and ``seed`` set: the teacher's pre-training, the
warm-up, the Mono-ViFI phase and the evaluation on that family's held-out
sequences, next to the constant-depth baseline. The runs are independent; each
family's world is built once, in ``<workdir>/data``, and a run lives in
``<workdir>/<family>/seed_<seed>`` (running again resumes or reuses it;
``--reevaluate`` scores a finished one again).

Written to the workdir: ``robustness.md`` and ``robustness.json`` (Abs Rel of the
single- and multi-frame models and of the constant baseline, how far below the
baseline each is, the same on the static and on the moving pixels, whether
multi-frame is at most single-frame, the wall time of each run) and
``robustness.png`` (every run's first test picture, one row per family). The
goal it checks (``GOAL_BELOW_CONSTANT``): both models at least 30% below the
constant baseline in every run, and multi-frame ≤ single-frame.
``--quick`` is a smoke test: the tiny world at 32×64, an untrained teacher and 3 steps.
"""

import json
import os
import sys
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:  # so that `configs` imports when run as a script
  sys.path.insert(0, _ROOT)

from absl import flags  # noqa: E402

from mono_vifi_jax import cli  # noqa: E402

DEFAULT_CONFIG = os.path.join(_ROOT, "configs", "synthetic_demo.py")
GOAL_BELOW_CONSTANT = 0.30  # fraction of the constant baseline's Abs Rel to be below
TIME_FILE = "robustness_time.json"  # per run: the wall time of its first complete run
MODELS = (("single", "single-frame (trained)"), ("multi", "multi-frame (trained)"))


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  from mono_vifi_jax.data import synthetic  # pylint: disable=import-outside-toplevel
  cli.define_config_file("config", DEFAULT_CONFIG, "The recipe to run on every family "
                         "(path[:variant]).", flag_values=fv, lock_config=False)
  flags.DEFINE_string("workdir", os.path.join("runs", "robustness"), "Directory of the runs.",
                      flag_values=fv)
  flags.DEFINE_list("families", list(synthetic.HELD_OUT_FAMILIES),
                    f"World families to run, of {', '.join(synthetic.FAMILIES)}.", flag_values=fv)
  flags.DEFINE_list("seeds", ["0", "1", "2"], "Run seeds (config.seed) for every family.",
                    flag_values=fv)
  cli.define_compilation_cache(fv)
  flags.DEFINE_boolean("reevaluate", False, "Score finished runs again (their final tables) "
                       "instead of reusing their results.json.", flag_values=fv)
  flags.DEFINE_boolean("quick", False, "A smoke test: the tiny world at 32x64, an untrained "
                       "teacher, 2 warm-up steps and 1 Mono-ViFI step.", flag_values=fv)


def quick(config):
  """``config`` shrunk to a smoke test (``--quick``): 2 warm-up steps and 1 of the main phase."""
  from configs import common  # pylint: disable=import-outside-toplevel
  c = common.smoke_test(config)
  if "warmup" in c.phases and "main" in c.phases:
    c.phases.main.start = 2
  c.optim.total_steps = 3
  return c


def run_config(config, family: str, seed: int, workdir: str):
  """The config of one run: ``config`` on world ``family`` at ``seed``, data in ``<workdir>/data``."""
  from mono_vifi_jax.data import synthetic  # pylint: disable=import-outside-toplevel
  if family not in synthetic.FAMILIES:
    raise ValueError(f"--families: unknown family {family!r}; choose of "
                     f"{list(synthetic.FAMILIES)}")
  if config.data.name != "synthetic":
    raise ValueError(f"the robustness runs need the built-in world (data.name='synthetic'), "
                     f"not {config.data.name!r}")
  c = config.copy_and_resolve_references()
  c.name = f"{config.name}_{family}_seed{seed}"
  c.data.synthetic_family = family
  c.seed = seed
  if not c.data.data_dir:
    c.data.data_dir = os.path.join(os.path.abspath(workdir), "data")
  return c


def _abs_rel(summary, key):
  if key not in summary:  # e.g. the region rows of a run finished before they existed
    return float("nan")
  value = summary[key]["metrics"].get("abs_rel")
  return float("nan") if value is None else float(value)


def row(family: str, seed: int, summary, seconds) -> dict:
  """One run's line of the table from its ``results.json`` summary."""
  from mono_vifi_jax.run import REGIONS  # pylint: disable=import-outside-toplevel
  constant = _abs_rel(summary, "constant depth")
  out = {"family": family, "seed": seed, "constant": constant, "seconds": seconds}
  for name, key in MODELS:
    out[name] = _abs_rel(summary, key)
    out[f"{name}_below"] = 1.0 - out[name] / constant
  for region in REGIONS:  # the same models on the static and on the moving pixels
    base = out[f"{region}_constant"] = _abs_rel(summary, f"constant depth, {region}")
    for name, _ in MODELS:
      out[f"{region}_{name}"] = _abs_rel(summary, f"{name}-frame, {region}")
      out[f"{region}_{name}_below"] = 1.0 - out[f"{region}_{name}"] / base
  out["multi_le_single"] = out["multi"] <= out["single"]
  out["goal"] = bool(min(out["single_below"], out["multi_below"]) >= GOAL_BELOW_CONSTANT
                     and out["multi_le_single"])
  return out


def format_markdown(rows, config) -> str:
  lines = [f"`{config.name}` at {config.data.height}×{config.data.width}, batch "
           f"{config.data.batch_size}, {config.optim.total_steps} steps, on each world family's "
           "held-out sequences (`experiments/robustness.py`). Below: how far each model's Abs "
           "Rel is below the constant-depth baseline's (goal: ≥ "
           f"{100 * GOAL_BELOW_CONSTANT:.0f}% for both, and multi ≤ single).", "",
           "| family | seed | single Abs Rel | multi Abs Rel | constant | single below | "
           "multi below | multi ≤ single | goal | static: below (single / multi) | "
           "moving: below (single / multi) | wall time |", "|" + "---|" * 12]

  def below(r, region):
    if r[f"{region}_single"] != r[f"{region}_single"]:  # NaN: no region tables
      return "—"
    return (f"{100 * r[f'{region}_single_below']:.0f}% / {100 * r[f'{region}_multi_below']:.0f}% "
            f"({r[f'{region}_single']:.3f} / {r[f'{region}_multi']:.3f} vs "
            f"{r[f'{region}_constant']:.3f})")

  for r in rows:
    wall = "—" if r["seconds"] is None else f"{r['seconds'] / 60:.1f} min"
    lines.append(
        f"| {r['family']} | {r['seed']} | {r['single']:.3f} | {r['multi']:.3f} | "
        f"{r['constant']:.3f} | {100 * r['single_below']:.0f}% | {100 * r['multi_below']:.0f}% | "
        f"{'yes' if r['multi_le_single'] else 'no'} | {'met' if r['goal'] else 'not met'} | "
        f"{below(r, 'static')} | {below(r, 'dynamic')} | {wall} |")
  met = sum(r["goal"] for r in rows)
  lines += ["", f"Goal met in {met} of {len(rows)} runs. The static and moving columns score "
            "the same models on the pixels whose point is fixed in the world and on the moving "
            "objects', with the whole image's median scaling; the goal is on all pixels."]
  return "\n".join(lines)


def write_picture(workdir: str, run_dirs) -> None:
  """``robustness.png``: each run's first test picture, one row per family."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  from PIL import Image  # pylint: disable=import-outside-toplevel

  from mono_vifi_jax import visualize  # pylint: disable=import-outside-toplevel
  rows = {}
  for (family, seed), d in run_dirs.items():
    path = os.path.join(d, "pictures", "test_000.png")
    if os.path.exists(path):
      img = np.asarray(Image.open(path).convert("RGB"))
      rows.setdefault(family, []).append(visualize.titled(img, f"{family}, seed {seed}"))
  if rows:
    lines = [visualize.panels(cols, gap=4) for cols in rows.values()]
    visualize.save_png(os.path.join(workdir, "robustness.png"), visualize.panels(lines, axis=0,
                                                                                  gap=4))


def run_all(config, workdir: str, families, seeds, vfi_base, reevaluate: bool = False):
  """Trains (or reuses, or with ``reevaluate`` scores again) every run and writes the table;
  returns its rows."""
  from mono_vifi_jax import run  # pylint: disable=import-outside-toplevel
  workdir = os.path.abspath(workdir)
  rows, dirs = [], {}
  for family in families:
    for seed in seeds:
      c = run_config(config, family, seed, workdir)
      run_dir = os.path.join(workdir, family, f"seed_{seed}")
      print(f"== family {family!r}, seed {seed}: {run_dir}", flush=True)
      fresh = run.finished_run(c, run_dir) is None if os.path.isdir(run_dir) else True
      start = time.time()
      summary = run.main(c, run_dir, reevaluate=reevaluate, vfi_base=vfi_base)
      time_path = os.path.join(run_dir, TIME_FILE)
      if fresh and not os.path.exists(time_path):
        with open(time_path, "w") as f:  # a resumed or reused run keeps no time
          json.dump({"seconds": time.time() - start}, f)
      seconds = None
      if os.path.exists(time_path):
        with open(time_path) as f:
          seconds = json.load(f)["seconds"]
      rows.append(row(family, seed, summary, seconds))
      dirs[(family, seed)] = run_dir
  text = format_markdown(rows, config)
  print("\n" + text, flush=True)
  with open(os.path.join(workdir, "robustness.md"), "w") as f:
    f.write(text + "\n")
  with open(os.path.join(workdir, "robustness.json"), "w") as f:
    json.dump({"config": config.to_dict(), "rows": rows}, f, indent=2, default=str)
  write_picture(workdir, dirs)
  return rows


def main(argv=None):
  args = cli.parse_flags(define_flags, argv, __doc__)
  from absl import logging  # pylint: disable=import-outside-toplevel
  logging.set_verbosity(logging.WARNING)
  from configs import vfi as vfi_configs  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax import xla_options  # pylint: disable=import-outside-toplevel
  xla_options.use_compilation_cache(args.compilation_cache)
  config = quick(args.config) if args.quick else args.config
  try:
    seeds = [int(s) for s in args.seeds]
  except ValueError as e:
    raise ValueError(f"--seeds must be integers, got {args.seeds}") from e
  return run_all(config, args.workdir, args.families, seeds, vfi_configs.get_config("synthetic"),
                 reevaluate=args.reevaluate)


if __name__ == "__main__":
  cli.run(main)
