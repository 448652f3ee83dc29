"""Strong and weak scaling of the fused train step over sub-meshes of the devices present.

  python experiments/scaling.py --devices 1,2,4,8 --mode both --per_device_batch 2 \
      --height 192 --width 640 --backbone resnet18 --output runs/scaling
  XLA_FLAGS=--xla_force_host_platform_device_count=2 python experiments/scaling.py \
      --devices 1,2 --height 64 --width 192 --output runs/scaling_cpu      # host devices on a CPU

For each device count n (the first n devices, one ``data`` mesh): **weak** scaling
keeps ``--per_device_batch`` per device (global batch n·b); **strong** scaling
keeps the global batch ``--global_batch`` (default: the largest count × b). It
records the compile time, the median step time over ``--steps`` calls after the
first, samples/s, the scaling efficiency (weak: samples/s ÷ (n × one device's);
strong: one device's step time ÷ (n × this step time)), XLA's per-device
program memory and the bytes the compiled program's collectives move per step,
read from its optimised HLO, beside the gradients' bytes (what a data-parallel
step all-reduces). It writes ``scaling.json`` and ``scaling.png``
(samples/s and efficiency against devices) to ``--output``. Random weights and
a fixed random batch: the input pipeline is not timed. On several hosts, start
it on each with ``--coordinator``, ``--num_processes`` and ``--process_id``.
"""

import json
import os
import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
  sys.path.insert(0, _ROOT)

from absl import flags  # noqa: E402

from mono_vifi_jax import cli  # noqa: E402

MODES = ("weak", "strong")


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_string("devices", "1,2,4,8", "comma-separated device counts (those above the "
                      "devices present are skipped)", flag_values=fv)
  flags.DEFINE_enum("mode", "both", MODES + ("both",), "weak or strong scaling, or both",
                    flag_values=fv)
  flags.DEFINE_integer("per_device_batch", 2, "batch per device (weak scaling)", flag_values=fv)
  flags.DEFINE_integer("global_batch", 0, "strong scaling's fixed global batch (0: largest count "
                       "× per_device_batch)", flag_values=fv)
  flags.DEFINE_integer("height", 192, "input height", flag_values=fv)
  flags.DEFINE_integer("width", 640, "input width", flag_values=fv)
  flags.DEFINE_enum("backbone", "resnet18", ("resnet18", "litemono", "dhrnet"), "depth encoder",
                    flag_values=fv)
  flags.DEFINE_enum("vfi_size", "large", ("small", "large"), "the interpolator (teacher)",
                    flag_values=fv)
  flags.DEFINE_enum("dtype", "float32", ("float32", "bfloat16"), "compute dtype", flag_values=fv)
  flags.DEFINE_integer("steps", 3, "timed calls after the first", flag_values=fv)
  flags.DEFINE_string("output", None, "directory for scaling.json and scaling.png", required=True,
                      flag_values=fv)
  flags.DEFINE_string("coordinator", "", "host:port of process 0 (multi-host)", flag_values=fv)
  flags.DEFINE_integer("num_processes", 1, "number of processes (multi-host)", flag_values=fv)
  flags.DEFINE_integer("process_id", 0, "this process's index (multi-host)", flag_values=fv)


def step_config(args):
  from configs import depth  # pylint: disable=import-outside-toplevel
  config = depth.get_config({"resnet18": "ResNet18", "litemono": "LiteMono",
                             "dhrnet": "DHRNet"}[args.backbone] + "_KITTI_MR")
  with config.unlocked():
    config.data.height, config.data.width = args.height, args.width
    config.teacher.size, config.model.dtype = args.vfi_size, args.dtype
  return config


def measure(config, devices, batch_size, steps):
  """One point: compile and time the step on ``devices`` at global ``batch_size``."""
  # pylint: disable=import-outside-toplevel
  import jax
  from mono_vifi_jax import benchmarking
  compiled, state, batch, compile_s = benchmarking.compile_step(config, devices, batch_size)
  # What a data-parallel step must all-reduce each step: one gradient per trained parameter.
  gradient_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(state.params))
  holder = {"state": state}

  def run():
    holder["state"], metrics = compiled(holder["state"], batch)
    jax.block_until_ready(metrics)

  sec, times = benchmarking.time_calls(run, steps)
  program = benchmarking.program_memory(compiled)
  return {"devices": len(devices), "global_batch": batch_size,
          "per_device_batch": batch_size // len(devices), "compile_s": round(compile_s, 2),
          "sec_per_step": round(sec, 4), "step_times": [round(t, 4) for t in times],
          "samples_per_sec": round(batch_size / sec, 3),
          "program_bytes_per_device": program, "gradient_bytes": int(gradient_bytes),
          "collective_bytes_per_step": benchmarking.collective_bytes(compiled.as_text())}


def efficiencies(points, mode):
  """Adds ``efficiency`` to each point, relative to the smallest device count measured."""
  base = points[0]
  for p in points:
    n = p["devices"] / base["devices"]
    if mode == "weak":
      p["efficiency"] = round(p["samples_per_sec"] / (n * base["samples_per_sec"]), 4)
    else:
      p["efficiency"] = round(base["sec_per_step"] / (n * p["sec_per_step"]), 4)
  return points


def plot(path, results):
  """samples/s (left) and scaling efficiency (right) against the device count, per mode."""
  # pylint: disable=import-outside-toplevel
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure
  fig = Figure(figsize=(9, 3.6), dpi=100)
  FigureCanvasAgg(fig)
  rate, eff = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
  for mode, points in results.items():
    n = [p["devices"] for p in points]
    rate.plot(n, [p["samples_per_sec"] for p in points], "o-", label=mode)
    eff.plot(n, [p["efficiency"] for p in points], "o-", label=mode)
  for ax, label in ((rate, "samples/s"), (eff, "scaling efficiency")):
    ax.set_xlabel("devices")
    ax.set_ylabel(label)
    ax.grid(True, alpha=0.3)
    ax.legend()
  eff.set_ylim(0, 1.1)
  fig.suptitle("Mono-ViFI train step")
  fig.tight_layout()
  fig.savefig(path)


def main(argv=None):
  args = cli.parse_flags(define_flags, argv, __doc__)
  import jax  # pylint: disable=import-outside-toplevel
  if args.coordinator:
    jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
  counts = sorted({int(c) for c in args.devices.split(",") if c.strip()})
  present = jax.device_count()
  skipped = [n for n in counts if n > present]
  counts = [n for n in counts if n <= present]
  if not counts:
    print(f"error: none of --devices {args.devices} fits the {present} devices present",
          file=sys.stderr)
    sys.exit(1)
  if skipped:
    print(f"skipping device counts {skipped}: only {present} devices", flush=True)
  config = step_config(args)
  modes = MODES if args.mode == "both" else (args.mode,)
  strong_batch = args.global_batch or max(counts) * args.per_device_batch
  results, measured = {}, {}
  for mode in modes:
    points = []
    for n in counts:
      batch = n * args.per_device_batch if mode == "weak" else strong_batch
      if batch % n:
        print(f"{mode}: skipping {n} devices (global batch {batch} does not divide)", flush=True)
        continue
      if (n, batch) not in measured:  # weak and strong share the point at n·b
        measured[(n, batch)] = measure(config, jax.devices()[:n], batch, args.steps)
      point = dict(measured[(n, batch)])
      points.append(point)
      print(f"{mode}: {n} device(s), global batch {batch}: {point['sec_per_step']:.3f} s/step, "
            f"{point['samples_per_sec']:.2f} samples/s, compile {point['compile_s']:.0f} s, "
            f"collectives {sum(point['collective_bytes_per_step'].values()) / 1e6:.1f} MB/step",
            flush=True)
    results[mode] = efficiencies(points, mode)
  dev = jax.devices()[0]
  out = {"backbone": args.backbone, "height": args.height, "width": args.width,
         "vfi_size": args.vfi_size, "dtype": args.dtype, "platform": dev.platform,
         "device_kind": getattr(dev, "device_kind", dev.platform), "devices_present": present,
         "processes": jax.process_count(), "results": results}
  if jax.process_index() == 0:
    os.makedirs(args.output, exist_ok=True)
    with open(os.path.join(args.output, "scaling.json"), "w") as f:
      json.dump(out, f, indent=2)
    plot(os.path.join(args.output, "scaling.png"), results)
    print(f"wrote {os.path.join(args.output, 'scaling.json')} and scaling.png")
  return out


if __name__ == "__main__":
  cli.run(main)
