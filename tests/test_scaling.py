"""experiments/scaling.py and experiments/device_check.py at tiny sizes on the CPU."""

import json
import os
import subprocess
import sys

import pytest

from mono_vifi_jax import benchmarking

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_collective_bytes_reads_the_hlo():
  hlo = """
  %all-reduce = f32[32,64]{1,0} all-reduce(%dot.1), channel_id=1, to_apply=%add
  %ar.2 = (f32[10]{0}, bf16[4,4]{1,0}) all-reduce(%a, %b), channel_id=2, to_apply=%add
  %all-gather-start = (f32[8]{0}, f32[16]{0}) all-gather-start(%x), dimensions={0}
  %all-gather-done = f32[16]{0} all-gather-done(%all-gather-start)
  %fusion = f32[32,64]{1,0} fusion(%all-reduce), kind=kLoop
  """
  assert benchmarking.collective_bytes(hlo) == {"all-reduce": 32 * 64 * 4 + 10 * 4 + 16 * 2,
                                                "all-gather": 16 * 4}
  assert benchmarking.collective_bytes("%fusion = f32[3]{0} fusion(%p)") == {}


@pytest.mark.slow
def test_weak_scaling_over_two_host_devices(tmp_path):
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
  proc = subprocess.run(
      [sys.executable, "experiments/scaling.py", "--devices", "1,2,4", "--mode", "weak",
       "--height", "32", "--width", "64", "--vfi_size", "small", "--steps", "1",
       "--output", str(tmp_path)], cwd=ROOT, env=env, capture_output=True, text=True,
      timeout=1500, check=False)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "skipping device counts [4]" in proc.stdout
  with open(tmp_path / "scaling.json") as f:
    out = json.load(f)
  points = out["results"]["weak"]
  assert [(p["devices"], p["global_batch"]) for p in points] == [(1, 2), (2, 4)]
  assert points[0]["efficiency"] == 1.0 and points[1]["efficiency"] > 0
  assert points[0]["collective_bytes_per_step"] == {}
  # Data-parallel: the two devices all-reduce the gradients and BatchNorm's statistics, and
  # gather no activations (mono_vifi.map_calls; docs/scaling.md).
  moved = points[1]["collective_bytes_per_step"]
  assert set(moved) == {"all-reduce"}, moved
  grads = points[1]["gradient_bytes"]
  assert grads > 10 ** 7 and grads <= moved["all-reduce"] <= 1.05 * grads, (moved, grads)
  # Each device holds its own half of the activations: the one-device program's buffers, plus
  # what the gradients' all-reduce keeps live. XLA combines it into one all-reduce of every
  # gradient, all alive at once, where the one-device program's memory-optimised schedule frees
  # some as the optimizer consumes them (20.6 MB of the 123 MB of gradients at 32x64; gathered
  # activations would add about the one-device program's whole temp, 184 MB; docs/scaling.md).
  temp = [p["program_bytes_per_device"]["temp"] for p in points]
  assert temp[1] <= temp[0] + 0.25 * grads, (temp, grads)
  assert os.path.getsize(tmp_path / "scaling.png") > 0


@pytest.mark.slow
def test_device_check_dry_run(tmp_path):
  out = tmp_path / "check.json"
  proc = subprocess.run([sys.executable, "experiments/device_check.py", "--dry", "--output",
                         str(out)], cwd=ROOT, capture_output=True, text=True, timeout=1500,
                        check=False)
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
  with open(out) as f:
    report = json.load(f)
  sections = report["sections"]
  assert sections["parity_tests"]["returncode"] == 0 and "passed" in sections["parity_tests"]["summary"]
  step = sections["train_step"]
  assert (step["height"], step["width"], step["per_device_batch"]) == (32, 64, 2)
  assert step["sec_per_step"] > 0 and step["compile_s"] > 0
  assert sections["official_step"] == {"skipped": "no --official_repo",
                                       "wall_s": sections["official_step"]["wall_s"]}
  assert set(sections["inference"]) >= {"single", "multi"}
  assert "skipped" in sections["scaling"]  # one device here
