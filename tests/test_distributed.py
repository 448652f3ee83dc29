"""Two local processes (jax.distributed, CPU collectives) give the one-process result."""

import os
import socket
import subprocess
import sys

import numpy as np

WORKER = os.path.join(os.path.dirname(__file__), "distributed_worker.py")


def _free_port():
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _env():
  env = dict(os.environ)
  # One CPU device per process: the two processes together form a 2-device mesh.
  env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1 --xla_cpu_multi_thread_eigen=false"
  env["JAX_PLATFORMS"] = "cpu"
  return env


def test_two_processes_match_one(tmp_path):
  single = tmp_path / "single.npz"
  subprocess.run([sys.executable, WORKER, str(single), "1", "0", "0"], check=True, env=_env(),
                 timeout=1500)
  port = _free_port()
  multi = tmp_path / "multi.npz"
  logs = [open(tmp_path / f"process_{i}.log", "w+") for i in range(2)]
  procs = [subprocess.Popen([sys.executable, "-u", WORKER, str(multi), "2", str(i), str(port)],
                            env=_env(), stdout=log, stderr=subprocess.STDOUT)
           for i, log in enumerate(logs)]
  for p in procs:
    p.wait(timeout=1500)
  outputs = []
  for log in logs:
    log.seek(0)
    outputs.append(log.read())
    log.close()
  for i, (p, out) in enumerate(zip(procs, outputs)):
    assert p.returncode == 0, f"process {i} failed:\n{out[-2500:]}\nother:\n{outputs[1 - i][-1500:]}"
  with np.load(single) as f:
    a = dict(f)
  with np.load(multi) as f:
    b = dict(f)
  np.testing.assert_allclose(b["losses"], a["losses"], rtol=1e-5)
  names = [k for k in a if k != "losses"]
  assert len(names) > 100
  # Decoders, fusion and pose networks agree to 1e-5 relative. The shared
  # encoder gets a looser bound: many of its gradients are noise-level
  # cancelling sums (a conv followed by BatchNorm has no gradient along a
  # per-channel constant shift), which the all-reduce's summation order moves.
  # (The worker uses Adam eps 1: with 1e-8 the first steps are ±lr whatever
  # |g| is, and such flipped signs moved even the decoders by 1.3e-4.)
  def rel(keys):
    diff = np.sqrt(sum(float(np.sum((a[k] - b[k]) ** 2)) for k in keys))
    return diff / np.sqrt(sum(float(np.sum(a[k] ** 2)) for k in keys))

  encoder = [k for k in names if k.startswith("param:['encoder']")]
  others = [k for k in names if k not in encoder]
  assert encoder and others
  assert rel(others) <= 1e-5, rel(others)
  assert rel(encoder) <= 1e-3, rel(encoder)
