"""Benchmarks the fused Mono-ViFI train step (a benchmark, not a test).

  python experiments/benchmark.py --config configs/depth.py:ResNet18_KITTI_MR \
      --config.height=96 --config.width=320 --config.batch_size=2 --steps 5 --output bench.json

Feeds a fixed random batch (no input pipeline, so this measures the device
step alone) and prints and writes as JSON: compile time, seconds per step
(median over ``--steps`` after the first), samples/s, and peak device memory
(``memory_stats`` where the backend reports it, else the process's peak RSS).
"""

import json
import os
import resource
import sys
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
  sys.path.insert(0, _ROOT)

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file(
    "config", os.path.join(_ROOT, "configs", "depth.py") + ":ResNet18_KITTI_MR", "Run configuration.",
    lock_config=True)
_STEPS = flags.DEFINE_integer("steps", 5, "Timed steps after the compiled first one.")
_OUTPUT = flags.DEFINE_string("output", "", "Write the results here as JSON.")


def peak_memory_bytes():
  import jax  # pylint: disable=import-outside-toplevel
  stats = jax.devices()[0].memory_stats() or {}
  if "peak_bytes_in_use" in stats:
    return int(stats["peak_bytes_in_use"]), "device peak_bytes_in_use"
  return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024, "host peak RSS"


def compile_step(config):
  """The fused train step for ``config`` on a fixed random batch, compiled.

  Returns ``(compiled, state, batch, compile_seconds)``; ``compiled(state,
  batch)`` returns ``(state, metrics)`` and donates the state.
  """
  # pylint: disable=import-outside-toplevel
  import jax
  from mono_vifi_jax import train_step as ts
  from mono_vifi_jax import trainer
  from mono_vifi_jax.data import fake

  nets = trainer.build_networks(config)
  tx = ts.make_optimizer(config.lr, weight_decay=config.weight_decay)
  state = ts.create_train_state(nets.init(jax.random.PRNGKey(0), config.height, config.width),
                                jax.random.PRNGKey(1), tx)
  step = ts.jit_train_step(mesh=ts.make_data_mesh(), nets=nets, tx=tx,
                           schedule=ts.step_decay_schedule(config.lr, 1000, [15]),
                           encoder_double_update=config.encoder_double_update,
                           use_affine=config.use_affine, lamda=config.lamda)
  batch = fake.random_batch(config.height, config.width, config.batch_size)
  t0 = time.time()
  compiled = step.lower(state, batch).compile()
  return compiled, state, batch, time.time() - t0


def main(argv):
  del argv
  import jax  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel

  config = _CONFIG.value
  compiled, state, batch, compile_s = compile_step(config)
  state, metrics = compiled(state, batch)
  jax.block_until_ready(metrics)
  times = []
  for _ in range(_STEPS.value):
    t0 = time.time()
    state, metrics = compiled(state, batch)
    jax.block_until_ready(metrics)
    times.append(time.time() - t0)
  sec = float(np.median(times))
  mem, mem_kind = peak_memory_bytes()
  dev = jax.devices()[0]
  result = {
      "config": config.name, "height": config.height, "width": config.width,
      "batch_size": config.batch_size, "vfi_size": config.vfi_size, "backbone": config.backbone,
      "dtype": config.dtype, "devices": jax.device_count(),
      "device_kind": getattr(dev, "device_kind", dev.platform),
      "compile_s": round(compile_s, 2), "sec_per_step": round(sec, 4),
      "samples_per_sec": round(config.batch_size / sec, 3), "step_times": [round(t, 4) for t in times],
      "peak_memory_bytes": mem, "peak_memory_kind": mem_kind, "loss": float(metrics["loss"]),
  }
  print(json.dumps(result, indent=2))
  if _OUTPUT.value:
    with open(_OUTPUT.value, "w") as f:
      json.dump(result, f, indent=2)


if __name__ == "__main__":
  app.run(main)
