"""Shared pieces of the benchmark tools (``experiments/benchmark*.py``, ``profile_step.py``).

Nothing here runs at import; every function builds what it times on a fixed
random batch, so a measurement does not include the input pipeline.
"""

import resource
import time


def peak_memory_bytes():
  import jax  # pylint: disable=import-outside-toplevel
  stats = jax.devices()[0].memory_stats() or {}
  if "peak_bytes_in_use" in stats:
    return int(stats["peak_bytes_in_use"]), "device peak_bytes_in_use"
  return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024, "host peak RSS"


def program_memory(compiled):
  """XLA's own account of a compiled program's buffers, in bytes (or {} where unknown).

  ``temp`` is the peak of the intermediate buffers XLA allocates while the
  program runs; ``argument``/``output`` are its inputs and results (aliased
  where donated). On the CPU the process's peak RSS also holds the compiler.
  """
  try:
    m = compiled.memory_analysis()
  except Exception:  # pylint: disable=broad-except
    return {}
  if m is None:
    return {}
  keys = ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes",
          "alias_size_in_bytes", "generated_code_size_in_bytes")
  return {k.replace("_size_in_bytes", ""): int(getattr(m, k)) for k in keys if hasattr(m, k)}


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


INFERENCE_MODES = ("single", "multi")


def compile_inference(config, mode: str, batch_size: int = 1, vfi_size: str = "small"):
  """The depth predictor's forward pass (``evaluation.predictor.forward``), compiled.

  ``mode="single"``: encoder and depth decoder on one frame. ``mode="multi"``:
  the multi-frame model as the official ``evaluate_depth_mf.py`` runs it: the
  interpolator's flows and mask of (−1, +1) (IFRNet-``vfi_size``), the encoder on
  the three frames, the fusion module and the multi-frame decoder. Random
  weights (timings do not depend on the values), eval-mode BatchNorm.

  Returns:
    ``(run, compiled, compile_seconds)``: ``run()`` computes one batch and
    blocks until done; ``compiled`` is the XLA executable.
  """
  # pylint: disable=import-outside-toplevel
  import jax
  import numpy as np
  from mono_vifi_jax import mono_vifi
  from mono_vifi_jax.evaluation import predictor
  if mode not in INFERENCE_MODES:
    raise ValueError(f"mode must be one of {INFERENCE_MODES}, got {mode!r}")
  nets = mono_vifi.Networks.build(config.backbone, height=config.height, width=config.width,
                                  vfi_size=vfi_size, use_pi=config.use_pi)
  variables = nets.init(jax.random.PRNGKey(0), config.height, config.width)
  frames = np.random.default_rng(0).random((batch_size, 3, config.height, config.width, 3),
                                           np.float32)
  kwargs = dict(nets=nets, single=mode == "single", multi=mode == "multi")
  t0 = time.time()
  compiled = predictor.forward.lower(variables, frames, **kwargs).compile()
  compile_s = time.time() - t0
  frames = jax.device_put(frames)

  def run():
    jax.block_until_ready(compiled(variables, frames))

  return run, compiled, compile_s


def time_calls(run, steps: int, warmup: int = 1):
  """Median and list of wall seconds of ``steps`` calls of ``run()`` after ``warmup`` calls."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  for _ in range(warmup):
    run()
  times = []
  for _ in range(steps):
    t0 = time.time()
    run()
    times.append(time.time() - t0)
  return float(np.median(times)), times
