"""Where the fused train step's time goes: a per-op-family table from an XLA profile.

  python experiments/profile_step.py --config.data.height=192 --config.data.width=640 \
      --config.data.batch_size=2 --steps 2 --output profile.json

A benchmark tool, not a test. It compiles ``benchmarking.compile_step``'s step
(a fixed random batch), runs it once untimed, then ``--steps`` times under
``jax.profiler``, and reads the trace back (``jax.profiler.ProfileData``). Every
event that names an HLO instruction (XLA's CPU runtime records one per thunk;
on GPU one per kernel) is attributed to

* a **family**: what the instruction computes (a convolution, a gather or
  scatter, a dot, a windowed reduction, an elementwise fusion, a copy or
  transpose ...), read from the opcodes inside the instruction (its fused
  computation, for a fusion), and whether it belongs to the forward or the
  backward pass (JAX names the backward ops ``transpose(jvp(...))``);
* a **network**: the Flax module or loss function that emitted it, read from
  the instruction's ``op_name`` metadata (``IFRNet``, ``ResNetEncoder``,
  ``DepthDecoder`` ...; ``losses``/``geometry``/``optimizer`` otherwise).

The tables give milliseconds per step (event time summed over threads and
divided by the steps, so concurrent thunks add up) and the share of the
summed total. ``--output`` writes every instruction's time as JSON too.
"""

import collections
import glob
import json
import os
import re
import sys
import tempfile
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
  sys.path.insert(0, _ROOT)

from absl import flags  # noqa: E402

from mono_vifi_jax import benchmarking, cli  # noqa: E402

_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.+?)\s+([\w\-]+)\((.*)$")
_COMP = re.compile(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_CALLS = re.compile(r"calls=%?([\w.\-]+)")
_OP_NAME = re.compile(r'op_name="([^"]*)"')

# Opcode -> family, most specific first: an instruction (or fusion) belongs to
# the first family any of its opcodes names.
_FAMILIES = (
    ("convolution", ("convolution",)),
    ("dot", ("dot",)),
    ("scatter", ("scatter", "select-and-scatter")),
    ("gather", ("gather", "dynamic-slice")),
    ("reduce-window", ("reduce-window",)),
    ("reduce", ("reduce",)),
    ("sort", ("sort",)),
    ("rng", ("rng", "rng-bit-generator")),
    ("transcendental", ("exponential", "log", "tanh", "logistic", "sine", "cosine", "power",
                        "sqrt", "rsqrt", "exponential-minus-one", "log-plus-one")),
    ("copy/transpose/pad", ("copy", "transpose", "pad", "concatenate", "slice",
                            "dynamic-update-slice", "reverse", "broadcast", "reshape",
                            "bitcast", "iota")),
)
# op_name fragments -> network, first match wins.
_NETWORKS = (
    ("optimizer (clip, AdamW)", ("apply_gradients", "adamw", "clip", "scale_by")),
    ("IFRNet (teacher)", ("IFRNet",)),
    ("fusion module", ("FusionModule",)),
    ("pose encoder", ("PoseEncoder",)),
    ("pose decoder", ("PoseDecoder",)),
    ("depth decoders", ("DepthDecoder", "HRDepthDecoder", "LiteMonoDecoder")),
    ("depth encoder", ("ResNetEncoder", "LiteMono", "HRNet", "DepthEncoder")),
)


def parse_hlo(text: str):
  """``{instruction: (opcode, called computation or None, op_name)}`` and
  ``{computation: [opcodes]}`` from an HLO module's text."""
  instrs, comps, current = {}, collections.defaultdict(list), None
  for line in text.splitlines():
    m = _INSTR.match(line)
    if m:
      name, opcode, rest = m.group(1), m.group(3), m.group(4)
      calls = _CALLS.search(rest)
      op_name = _OP_NAME.search(rest)
      instrs[name] = (opcode, calls.group(1) if calls else None,
                      op_name.group(1) if op_name else "")
      if current is not None:
        comps[current].append((opcode, calls.group(1) if calls else None))
      continue
    m = _COMP.match(line)
    if m and "=" not in line.split("{")[0]:
      current = m.group(1)
  return instrs, comps


def opcodes_of(comp: str, comps, seen=None):
  """Every opcode in a computation and the computations it calls."""
  seen = set() if seen is None else seen
  if comp in seen:
    return set()
  seen.add(comp)
  out = set()
  for opcode, called in comps.get(comp, ()):
    out.add(opcode)
    if called:
      out |= opcodes_of(called, comps, seen)
  return out


def family(opcodes) -> str:
  for fam, names in _FAMILIES:
    if any(o in opcodes for o in names):
      return fam
  return "elementwise"


def network(op_name: str) -> str:
  for net, keys in _NETWORKS:
    if any(k in op_name for k in keys):
      return net
  if "losses" in op_name or "ssim" in op_name or "min_reprojection" in op_name:
    return "losses"
  return "losses, geometry, other"


def pass_of(op_name: str) -> str:
  return "backward" if "transpose(" in op_name else "forward"


def classify(name: str, instrs, comps):
  """``(family, pass, network)`` of one HLO instruction."""
  opcode, called, op_name = instrs.get(name, (name.split(".")[0], None, ""))
  ops = {opcode} | (opcodes_of(called, comps) if called else set())
  return family(ops), pass_of(op_name), network(op_name)


def hlo_events(trace_dir: str):
  """``{hlo_op: summed duration in ns}`` over every event of the trace naming one.

  An event's duration is the time from its start to its completion marker
  (``end: <op>``, linked to it by a flow id) where that is later than the
  event's own end: XLA's CPU runtime runs convolutions asynchronously on the
  Eigen thread pool, so their own events cover only the dispatch.
  """
  from jax.profiler import ProfileData  # pylint: disable=import-outside-toplevel
  files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True))
  if not files:
    raise SystemExit(f"error: the profiler wrote no trace under {trace_dir}")
  starts, ends = [], {}
  for plane in ProfileData.from_file(files[-1]).planes:
    for line in plane.lines:
      for event in line.events:
        stats = dict(event.stats)
        if "hlo_op" in stats:
          starts.append((str(stats["hlo_op"]), stats.get("_p"), event.start_ns, event.duration_ns))
        elif event.name.startswith("end: ") and "_c" in stats:
          ends[stats["_c"]] = event.start_ns
  totals = collections.Counter()
  for op, flow, start, duration in starts:
    done = ends.get(flow, start + duration) if flow is not None else start + duration
    totals[op] += float(max(duration, done - start))
  return totals


def table(rows, total, title, key_name):
  lines = [f"\n{title}", f"| {key_name} | ms/step | share |", "|---|---:|---:|"]
  for key, ms in sorted(rows.items(), key=lambda kv: -kv[1]):
    lines.append(f"| {key} | {ms:.1f} | {100 * ms / total:.1f}% |")
  return "\n".join(lines)


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  cli.define_config_file(
      "config", os.path.join(_ROOT, "configs", "depth.py") + ":ResNet18_KITTI_MR",
      "Run configuration.", flag_values=fv, lock_config=True)
  flags.DEFINE_enum("mode", "step", ("step",) + benchmarking.INFERENCE_MODES,
                    "The train step, or single-/multi-frame inference (batch 1, IFRNet-S).",
                    flag_values=fv)
  flags.DEFINE_integer("steps", 2, "Profiled steps after the compiled first one.", flag_values=fv)
  flags.DEFINE_integer("top", 25, "Rows of the table of single instructions.", flag_values=fv)
  flags.DEFINE_string("output", "", "Write the per-instruction times here as JSON.",
                      flag_values=fv)


def main(argv=None):
  args = cli.parse_flags(define_flags, argv, __doc__)
  import jax  # pylint: disable=import-outside-toplevel

  config = args.config
  if args.mode == "step":
    compiled, state, batch, compile_s = benchmarking.compile_step(config)
    holder = {"state": state}

    def run():
      holder["state"], metrics = compiled(holder["state"], batch)
      jax.block_until_ready(metrics)
  else:
    run, compiled, compile_s = benchmarking.compile_inference(config, args.mode)
  instrs, comps = parse_hlo(compiled.as_text())
  run()
  steps = max(1, args.steps)
  trace_dir = tempfile.mkdtemp(prefix="profile_step_")
  t0 = time.time()
  jax.profiler.start_trace(trace_dir)
  for _ in range(steps):
    run()
  jax.profiler.stop_trace()
  wall = (time.time() - t0) / steps
  totals = hlo_events(trace_dir)

  per_op = {op: ns / steps / 1e6 for op, ns in totals.items()}
  total = sum(per_op.values())
  by_family, by_network, by_family_pass = (collections.Counter() for _ in range(3))
  rows = []
  for op, ms in per_op.items():
    fam, phase, net = classify(op, instrs, comps)
    by_family[fam] += ms
    by_family_pass[f"{fam} ({phase})"] += ms
    by_network[net] += ms
    rows.append({"hlo_op": op, "ms": round(ms, 3), "family": fam, "pass": phase, "network": net,
                 "op_name": instrs.get(op, ("", None, ""))[2]})
  rows.sort(key=lambda r: -r["ms"])
  print(f"{args.mode}: {config.name} {config.data.height}x{config.data.width} batch "
        f"{config.data.batch_size if args.mode == 'step' else 1}, "
        f"{jax.devices()[0].device_kind}: compile {compile_s:.1f} s, {wall:.2f} s/step under the "
        f"profiler, {total:.0f} ms/step of op time summed over threads")
  print(table(by_family_pass, total, "By family and pass", "family (pass)"))
  print(table(by_network, total, "By network", "network"))
  print(f"\nTop {args.top} instructions")
  print("| instruction | ms/step | family | pass | network | op_name |")
  print("|---|---:|---|---|---|---|")
  for r in rows[:args.top]:
    print(f"| {r['hlo_op']} | {r['ms']:.1f} | {r['family']} | {r['pass']} | {r['network']} | "
          f"{r['op_name'][-90:]} |")
  if args.output:
    with open(args.output, "w") as f:
      json.dump(
          {
              "mode": args.mode,
              "config": config.name,
              "height": config.data.height,
              "width": config.data.width,
              "batch_size": config.data.batch_size,
              "compile_s": compile_s,
              "sec_per_step_profiled": wall,
              "op_ms_per_step": total,
              "by_family": dict(by_family),
              "by_network": dict(by_network),
              "by_family_pass": dict(by_family_pass),
              "instructions": rows
          },
          f,
          indent=1)


if __name__ == "__main__":
  cli.run(main)
