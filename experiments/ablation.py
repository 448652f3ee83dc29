"""The method's ablation: each part of Mono-ViFI added in turn, from one shared warm-up.

  python experiments/ablation.py                      # the built-in world, runs/ablation
  python experiments/ablation.py --arm_steps 600 --workdir runs/ablation_600
  python experiments/ablation.py --config configs/folder.py:scratch \\
      --config.data.store_dir=STORE --workdir runs/ablation_mine

One warm-up run (the config's teacher pre-training and its ``warmup`` phase;
``<workdir>/warmup``) is trained once. Every arm then resumes from the warm-up's
last checkpoint (its parameters, BatchNorm statistics and AdamW moments) and
trains ``--arm_steps`` more steps at the config's ``optim.lr``, in
``<workdir>/<arm>``. The arms, in the order of the paper's ablation:

  monocular     monodepth2's objective on target t only (no teacher)
  virtual       + virtual frames: the single-frame terms of t-1/2 and t+1/2 too
  fusion        + the multi-frame model (MAFA + OAFF) and its photometric terms
  consistency   + triplet depth consistency (SVDC; SADC needs the affine views)
  affine        + affine augmentation: the affine views' terms and SADC (the full
                objective, as the config trains it)

The arms see the same batches in the same order; an arm without the affine
branch draws no affine views, so its colour-jitter draws differ. Every arm is
scored on the config's test split; the table (``ablation.md``, ``ablation.json``)
lists the warm-up too. Pictures: ``ablation.png`` (the first test frame's depth
and error maps, one column per arm) and ``ablation_loss.png`` (each arm's
target-t single-frame photometric term, the one term every arm optimises).
The built-in world is built once, in ``<workdir>/data``. Running again in the
same workdir resumes or reuses each finished part.
``--quick`` is a smoke test on the tiny world at 32×64 with an untrained teacher.
"""

import json
import os
import shutil
import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:  # so that `configs` imports when run as a script
  sys.path.insert(0, _ROOT)

from absl import flags  # noqa: E402

from mono_vifi_jax import cli  # noqa: E402

# name: (row label, main-phase objective, config.loss overrides)
ARMS = {
    "monocular": ("monocular only", "monocular", {"use_affine": False}),
    "virtual": ("+ virtual frames", "mono_vifi",
                {"multi_frame": False, "lamda": 0.0, "use_affine": False}),
    "fusion": ("+ multi-frame fusion", "mono_vifi", {"lamda": 0.0, "use_affine": False}),
    "consistency": ("+ triplet depth consistency", "mono_vifi", {"use_affine": False}),
    "affine": ("+ affine augmentation (full)", "mono_vifi", {}),
}
PARTS = ("virtual", "fusion", "consistency", "affine")  # the columns of the table
WARMUP_DIR = "warmup"
TABLE_METRICS = ("abs_rel", "sq_rel", "rmse", "a1")
DEFAULT_CONFIG = os.path.join(_ROOT, "configs", "synthetic_demo.py")


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  cli.define_config_file("config", DEFAULT_CONFIG, "The from-scratch run to ablate "
                         "(path[:variant]).", flag_values=fv, lock_config=False)
  flags.DEFINE_string("workdir", os.path.join("runs", "ablation"), "Ablation directory.",
                      flag_values=fv)
  flags.DEFINE_integer("warmup_steps", 0, "Steps of the shared warm-up (0: the config's "
                       "phases.main.start).", flag_values=fv)
  flags.DEFINE_integer("arm_steps", 300, "Steps of every arm after the warm-up.", flag_values=fv)
  flags.DEFINE_list("arms", list(ARMS), f"Arms to train, of {', '.join(ARMS)}.", flag_values=fv)
  cli.define_compilation_cache(fv)
  flags.DEFINE_boolean("quick", False, "A smoke test: the tiny world at 32x64, an untrained "
                       "teacher, 2 warm-up steps and 1 step per arm.", flag_values=fv)


def quick(config):
  """``config`` shrunk to a smoke test (``--quick``; its steps are the flags')."""
  from configs import common  # pylint: disable=import-outside-toplevel
  return common.smoke_test(config)


def warmup_config(config, warmup_steps: int):
  """The shared warm-up: the config's run stopped when its ``main`` phase would start."""
  c = config.copy_and_resolve_references()
  if "warmup" not in c.phases or "main" not in c.phases:
    raise ValueError("the ablation needs a config with a 'warmup' and a 'main' phase (a "
                     "from-scratch recipe, configs/common.py from_scratch)")
  c.phases.main.start = warmup_steps
  # The monocular objective reads no virtual frame: one warm-up serves either source
  # (and renders none).
  c.loss.virtual_frames = "teacher"
  c.optim.total_steps = warmup_steps
  c.checkpoint_every = warmup_steps
  c.evals.every_epochs = 1_000_000  # scored once, at the end
  return c


def arm_config(config, arm: str, warmup_steps: int, arm_steps: int, teacher_weights: str):
  """The config of one arm: the warm-up, then ``arm_steps`` of the arm's objective."""
  _, objective, loss = ARMS[arm]
  c = warmup_config(config, warmup_steps)
  c.name = f"{config.name}_ablation_{arm}"
  c.phases.main.objective = objective
  if objective == "mono_vifi":
    c.loss.virtual_frames = config.loss.virtual_frames
  if objective != "mono_vifi":
    c.phases.main.init = ""  # the multi-frame model is not trained
  for k, v in loss.items():
    c.loss[k] = v
  c.optim.total_steps = warmup_steps + arm_steps
  c.checkpoint_every = warmup_steps + arm_steps
  c.teacher.weights = teacher_weights  # the warm-up's teacher
  c.teacher.pretrain = False
  return c


def shared_data(config, workdir: str):
  """``config`` reading the built-in world from one place for every run (built once)."""
  c = config.copy_and_resolve_references()
  if c.data.name == "synthetic" and not c.data.data_dir:
    c.data.data_dir = os.path.join(os.path.abspath(workdir), "data")
  return c


def _seed_arm(arm_dir: str, warmup_dir: str, warmup_steps: int, config) -> None:
  """Starts ``arm_dir`` from the warm-up's last checkpoint (once)."""
  from mono_vifi_jax import checkpoint as ckpt_lib  # pylint: disable=import-outside-toplevel
  source = os.path.join(warmup_dir, "checkpoints", str(warmup_steps))
  target = os.path.join(arm_dir, "checkpoints", str(warmup_steps))
  if os.path.exists(os.path.join(arm_dir, ckpt_lib.CONFIG_FILE)):
    return  # already started: run.main resumes it (or refuses a changed config)
  if not os.path.isdir(source):
    raise FileNotFoundError(f"{source}: the warm-up's checkpoint of step {warmup_steps} is missing")
  os.makedirs(os.path.dirname(target), exist_ok=True)
  shutil.copytree(source, target)
  ckpt_lib.save_config(arm_dir, config.to_dict(), step=warmup_steps)


def _metric(entry, name):
  value = entry["metrics"].get(name)
  return float("nan") if value is None else float(value)


def table_rows(results):
  """``[{arm, label, parts, single: {metric}, multi: {metric} or None}]`` from the runs' results."""
  rows = []
  for arm, summary in results.items():
    label = "warm-up only" if arm == WARMUP_DIR else ARMS[arm][0]
    upto = -1 if arm in (WARMUP_DIR, "monocular") else PARTS.index(arm)
    multi = arm not in (WARMUP_DIR, "monocular", "virtual")  # its multi-frame model is trained
    rows.append({
        "arm": arm, "label": label, "parts": [i <= upto for i in range(len(PARTS))],
        "single": {m: _metric(summary["single-frame (trained)"], m) for m in TABLE_METRICS},
        "multi": ({m: _metric(summary["multi-frame (trained)"], m) for m in TABLE_METRICS}
                  if multi else None),
        "constant_abs_rel": _metric(summary["constant depth"], "abs_rel")})
  return rows


def format_markdown(rows, warmup_steps: int, arm_steps: int, config) -> str:
  head = ("| arm | VF | MF | TDC | Aff | single Abs Rel | Sq Rel | RMSE | δ<1.25 | multi Abs Rel | "
          "δ<1.25 | single vs constant |")
  lines = [f"Ablation of `{config.name}` at {config.data.height}×{config.data.width}, batch "
           f"{config.data.batch_size}: a shared warm-up of {warmup_steps} steps, then {arm_steps} "
           "steps per arm (`experiments/ablation.py`). VF: virtual frames; MF: multi-frame "
           "fusion; TDC: triplet depth consistency; Aff: affine augmentation.", "",
           head, "|" + "---|" * 12]
  for r in rows:
    marks = ["✓" if p else "" for p in r["parts"]]
    s, m = r["single"], r["multi"]
    below = 100.0 * (1.0 - s["abs_rel"] / r["constant_abs_rel"])
    multi = (f"{m['abs_rel']:.3f} | {m['a1']:.3f}" if m else "— | —")
    lines.append(f"| {r['label']} | {' | '.join(marks)} | {s['abs_rel']:.3f} | {s['sq_rel']:.3f} | "
                 f"{s['rmse']:.3f} | {s['a1']:.3f} | {multi} | {below:.0f}% |")
  lines.append("")
  lines.append(f"Constant depth (median-scaled): Abs Rel {rows[0]['constant_abs_rel']:.3f}.")
  return "\n".join(lines)


def write_pictures(workdir: str, results_dirs) -> None:
  """``ablation.png``: each run's first test picture side by side; ``ablation_loss.png``."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  from PIL import Image  # pylint: disable=import-outside-toplevel

  from mono_vifi_jax import metric_writer, visualize  # pylint: disable=import-outside-toplevel
  columns = []
  for arm, d in results_dirs.items():
    path = os.path.join(d, "pictures", "test_000.png")
    if os.path.exists(path):
      label = "warm-up only" if arm == WARMUP_DIR else ARMS[arm][0]
      columns.append(visualize.titled(np.asarray(Image.open(path).convert("RGB")), label))
  if columns:
    visualize.save_png(os.path.join(workdir, "ablation.png"), visualize.panels(columns, gap=4))
  curves = {}
  for arm, d in results_dirs.items():
    rows = metric_writer.read_jsonl(os.path.join(d, metric_writer.JSONL))
    by_step = {r["step"]: r["base/sf_0"] for r in rows if "base/sf_0" in r}
    if by_step:
      curves[arm] = sorted(by_step.items())
  if curves:
    visualize.plot_curves(os.path.join(workdir, "ablation_loss.png"), curves)


def ablate(config, workdir: str, warmup_steps: int, arm_steps: int, arms, vfi_base):
  """Trains the warm-up and the arms (resuming what exists); returns the table's rows."""
  from mono_vifi_jax import run  # pylint: disable=import-outside-toplevel
  unknown = [a for a in arms if a not in ARMS]
  if unknown:
    raise ValueError(f"--arms: unknown arm(s) {unknown}; choose of {list(ARMS)}")
  if warmup_steps <= 0 or arm_steps <= 0:
    raise ValueError(f"--warmup_steps={warmup_steps} and --arm_steps={arm_steps} must be > 0")
  workdir = os.path.abspath(workdir)
  config = shared_data(config, workdir)
  warm_dir = os.path.join(workdir, WARMUP_DIR)
  warm = warmup_config(config, warmup_steps)
  print(f"== the shared warm-up: {warmup_steps} steps in {warm_dir}", flush=True)
  results = {WARMUP_DIR: run.main(warm, warm_dir, vfi_base=vfi_base)}
  dirs = {WARMUP_DIR: warm_dir}
  teacher = run.teacher_config(warm, warm_dir, vfi_base)[0].teacher.weights
  for arm in arms:
    arm_dir = os.path.join(workdir, arm)
    c = arm_config(config, arm, warmup_steps, arm_steps, teacher)
    print(f"== arm {arm!r} ({ARMS[arm][0]}): {arm_steps} steps in {arm_dir}", flush=True)
    _seed_arm(arm_dir, warm_dir, warmup_steps, c)
    results[arm] = run.main(c, arm_dir)
    dirs[arm] = arm_dir
  rows = table_rows(results)
  text = format_markdown(rows, warmup_steps, arm_steps, config)
  print("\n" + text, flush=True)
  with open(os.path.join(workdir, "ablation.md"), "w") as f:
    f.write(text + "\n")
  with open(os.path.join(workdir, "ablation.json"), "w") as f:
    json.dump({"config": config.to_dict(), "warmup_steps": warmup_steps, "arm_steps": arm_steps,
               "rows": rows}, f, indent=2, default=str)
  write_pictures(workdir, dirs)
  return rows


def main(argv=None):
  args = cli.parse_flags(define_flags, argv, __doc__)
  from absl import logging  # pylint: disable=import-outside-toplevel
  logging.set_verbosity(logging.WARNING)
  from configs import vfi as vfi_configs  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax import xla_options  # pylint: disable=import-outside-toplevel
  xla_options.use_compilation_cache(args.compilation_cache)
  config, warmup_steps, arm_steps = args.config, args.warmup_steps, args.arm_steps
  if args.quick:
    config, warmup_steps, arm_steps = quick(config), 2, 1
  warmup_steps = warmup_steps or config.phases.main.start
  return ablate(config, args.workdir, warmup_steps, arm_steps, args.arms,
                vfi_configs.get_config("synthetic"))


if __name__ == "__main__":
  cli.run(main)
