"""One prepared check of an accelerator, in about 8 minutes on one GPU, written as one JSON.

  python experiments/device_check.py --output device_check.json [--official_repo PATH]
  python experiments/device_check.py --dry --output dry.json     # tiny sizes, on any machine

Sections, each timed and recorded even when another fails:

1. ``parity_tests``: the operator tests of warps, projection, losses, flow encoding
   and layers (``pytest``) with float32 matmuls at full precision
   (``JAX_DEFAULT_MATMUL_PRECISION=highest``, ``NVIDIA_TF32_OVERRIDE=0``).
2. ``train_step``: the fused step at 192×640 (ResNet18, IFRNet-L, affine on) with the
   official batch, 12 per device, halved until it fits; compile time, s/step,
   samples/s, peak device memory.
3. ``official_step``: the official PyTorch step on the same GPU
   (``benchmark_official.py --side official --torch_device cuda``), when
   ``--official_repo`` is given and torch has CUDA.
4. ``inference``: single- and multi-frame (IFRNet-S) latency at batch 1.
5. ``scaling``: ``scaling.py`` weak scaling over the devices present.

``--dry`` runs the same code at 32×64, batch 2, one timed call, and the parity
tests of one file, so that the tests can check the script on a CPU.
"""

import json
import os
import subprocess
import sys
import time
import traceback

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
  sys.path.insert(0, _ROOT)

from absl import flags  # noqa: E402

from mono_vifi_jax import cli  # noqa: E402

PARITY_TESTS = ("tests/test_warp.py", "tests/test_geometry.py", "tests/test_losses.py",
                "tests/test_flow_encoding.py", "tests/test_layers.py")
DRY_PARITY_TESTS = ("tests/test_flow_encoding.py",)


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_string("output", None, "the JSON to write", required=True, flag_values=fv)
  flags.DEFINE_string("official_repo", "", "a checkout of the official code (section 3)",
                      flag_values=fv)
  flags.DEFINE_boolean("dry", False, "tiny sizes, for a CPU", flag_values=fv)
  flags.DEFINE_integer("steps", 5, "timed calls per measurement", flag_values=fv)


def _config(height, width, batch_size, vfi_size="large"):
  from configs import depth  # pylint: disable=import-outside-toplevel
  config = depth.get_config("ResNet18_KITTI_MR")
  with config.unlocked():
    config.data.height, config.data.width, config.data.batch_size, config.teacher.size = (
        height, width, batch_size, vfi_size)
  return config


def parity_tests(dry):
  env = dict(os.environ, JAX_DEFAULT_MATMUL_PRECISION="highest", NVIDIA_TF32_OVERRIDE="0")
  files = DRY_PARITY_TESTS if dry else PARITY_TESTS
  proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *files],
                        cwd=_ROOT, env=env, capture_output=True, text=True, check=False)
  lines = proc.stdout.strip().splitlines()
  return {
      "files": list(files),
      "returncode": proc.returncode,
      "summary": lines[-1] if lines else "",
      "failures": [l for l in lines if l.startswith("FAILED")][:20]
  }


def train_step(dry, steps):
  # pylint: disable=import-outside-toplevel
  import jax
  from mono_vifi_jax import benchmarking
  n = jax.device_count()
  height, width = (32, 64) if dry else (192, 640)
  per_device = 2 if dry else 12
  tried = []
  while per_device >= 1:
    try:
      compiled, state, batch, compile_s = benchmarking.compile_step(
          _config(height, width, per_device * n, "small" if dry else "large"))
      holder = {"state": state}

      def run():
        holder["state"], metrics = compiled(holder["state"], batch)
        jax.block_until_ready(metrics)

      sec, times = benchmarking.time_calls(run, steps)
      mem, kind = benchmarking.peak_memory_bytes()
      return {"height": height, "width": width, "devices": n, "per_device_batch": per_device,
              "tried_per_device_batch": tried + [per_device], "compile_s": round(compile_s, 2),
              "sec_per_step": round(sec, 4), "step_times": [round(t, 4) for t in times],
              "samples_per_sec": round(per_device * n / sec, 3), "peak_memory_bytes": mem,
              "peak_memory_kind": kind, "xla_program_bytes": benchmarking.program_memory(compiled)}
    except Exception as e:  # pylint: disable=broad-except
      if "RESOURCE_EXHAUSTED" not in str(e) and "out of memory" not in str(e).lower():
        raise
      tried.append(per_device)
      per_device //= 2
  raise RuntimeError(f"the step does not fit at any batch (tried {tried} per device)")


def official_step(args):
  if not args.official_repo:
    return {"skipped": "no --official_repo"}
  try:
    import torch  # pylint: disable=import-outside-toplevel
  except ImportError:
    return {"skipped": "torch is not installed"}
  if not torch.cuda.is_available():
    return {"skipped": f"torch {torch.__version__} has no CUDA"}
  height, width, batch = (32, 64, 2) if args.dry else (192, 640, 12)
  out = os.path.join(os.path.dirname(os.path.abspath(args.output)), "official_step.json")
  cmd = [sys.executable, os.path.join(_ROOT, "experiments", "benchmark_official.py"), "--side",
         "official", "--official_repo", args.official_repo, "--mode", "step", "--height",
         str(height), "--width", str(width), "--batch_size", str(batch), "--steps",
         str(args.steps), "--torch_device", "cuda", "--output", out]
  proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
  if proc.returncode != 0:
    return {"error": "\n".join(proc.stderr.strip().splitlines()[-10:])}
  with open(out) as f:
    return json.load(f)


def inference(dry, steps):
  from mono_vifi_jax import benchmarking  # pylint: disable=import-outside-toplevel
  height, width = (32, 64) if dry else (192, 640)
  out = {}
  for mode in benchmarking.INFERENCE_MODES:
    run, _, compile_s = benchmarking.compile_inference(_config(height, width, 1), mode)
    sec, _ = benchmarking.time_calls(run, steps)
    out[mode] = {"height": height, "width": width, "compile_s": round(compile_s, 2),
                 "ms_per_frame": round(1e3 * sec, 3)}
  return out


def scaling(dry, steps, output):
  # pylint: disable=import-outside-toplevel
  import jax
  sys.path.insert(0, os.path.join(_ROOT, "experiments"))
  import scaling as scaling_lib
  counts = [n for n in (1, 2, 4, 8) if n <= jax.device_count()]
  if len(counts) < 2:
    return {"skipped": f"{jax.device_count()} device(s) present"}
  height, width = (32, 64) if dry else (192, 640)
  argv = ["--devices", ",".join(map(str, counts)), "--mode", "weak", "--per_device_batch", "2",
          "--height", str(height), "--width", str(width), "--steps", str(steps),
          "--output", os.path.join(os.path.dirname(os.path.abspath(output)), "scaling")]
  if dry:
    argv += ["--vfi_size", "small"]
  return scaling_lib.main(argv)["results"]


def main(argv=None):
  args = cli.parse_flags(define_flags, argv, __doc__)
  import jax  # pylint: disable=import-outside-toplevel
  steps = 1 if args.dry else args.steps
  dev = jax.devices()[0]
  report = {"dry": args.dry, "platform": dev.platform,
            "device_kind": getattr(dev, "device_kind", dev.platform),
            "devices": jax.device_count(), "jax": jax.__version__, "sections": {}}
  sections = (("parity_tests", lambda: parity_tests(args.dry)),
              ("train_step", lambda: train_step(args.dry, steps)),
              ("official_step", lambda: official_step(args)),
              ("inference", lambda: inference(args.dry, steps)),
              ("scaling", lambda: scaling(args.dry, steps, args.output)))
  for name, fn in sections:
    t0 = time.time()
    try:
      result = fn()
    except Exception:  # pylint: disable=broad-except
      result = {"error": traceback.format_exc(limit=3)}
    result = dict(result) if isinstance(result, dict) else {"result": result}
    result["wall_s"] = round(time.time() - t0, 1)
    report["sections"][name] = result
    print(f"{name}: {json.dumps(result)[:300]}", flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
    with open(args.output, "w") as f:  # written after each section: nothing lost on a timeout
      json.dump(report, f, indent=2)
  failed = [n for n, r in report["sections"].items()
            if "error" in r or r.get("returncode", 0) != 0]
  print(f"wrote {args.output}" + (f"; failed: {', '.join(failed)}" if failed else ""))
  return 1 if failed else 0


if __name__ == "__main__":
  cli.run(main)
