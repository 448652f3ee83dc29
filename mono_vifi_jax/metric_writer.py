"""Training logs: JSONL, TensorBoard event files and a console progress bar.

``MetricWriter`` writes every logged step to ``<workdir>/metrics.jsonl`` (one
JSON object per line) and to TensorBoard event files in
``<workdir>/tensorboard`` (via tensorboardX, no TensorFlow needed). Only
process 0 writes.

On resume from step ``s`` the log continues as if the run had never stopped:
rows after ``s`` (steps that ran after the restored checkpoint and are run
again) are cut from ``metrics.jsonl``, and TensorBoard is told to purge its
events from step ``s + 1`` on, so every step has one row and the curves never
go back in time.
"""

import json
import math
import os
import time
from typing import Any, Dict, Mapping, Optional

import jax
import numpy as np
from tqdm.auto import tqdm


JSONL = "metrics.jsonl"


class NonFiniteError(FloatingPointError):
  """A loss or metric became NaN or infinite."""


def to_host_scalars(metrics: Mapping[str, Any]) -> Dict[str, float]:
  """Fetches a dict of scalar device arrays as Python floats (one transfer)."""
  host = jax.device_get(dict(metrics))
  return {k: float(np.asarray(v)) for k, v in host.items()}


def check_finite(metrics: Mapping[str, float], step: int) -> None:
  """Raises ``NonFiniteError`` naming the first non-finite term (sorted order) and the step."""
  for name in sorted(metrics):
    if not math.isfinite(metrics[name]):
      raise NonFiniteError(f"step {step}: {name} = {metrics[name]} is not finite; nothing was "
                           "saved after the last finite check. "
                           "Check the input data, or rerun the same command with a lower "
                           "--config.optim.lr or another --config.seed: a resume may change both "
                           "(recorded in config_history.jsonl) and continues from the last "
                           "checkpoint.")


class MetricWriter:
  """Writes scalars to JSONL and TensorBoard, and drives a tqdm progress bar.

  Args:
    workdir: run directory.
    total_steps: length of the run (for the progress bar and ETA).
    initial_step: first step of this process (non-zero when resuming).
    desc: progress-bar label.
    enabled: write files (True on process 0 only).
  """

  def __init__(self, workdir: str, total_steps: int, initial_step: int = 0,
               desc: str = "train", enabled: Optional[bool] = None):
    self.enabled = jax.process_index() == 0 if enabled is None else enabled
    self.workdir = workdir
    self._jsonl = None
    self._tb = None
    if self.enabled:
      os.makedirs(workdir, exist_ok=True)
      path = os.path.join(workdir, JSONL)
      truncate_jsonl(path, initial_step)
      self._jsonl = open(path, "a")
      from tensorboardX import SummaryWriter  # pylint: disable=import-outside-toplevel
      self._tb = SummaryWriter(os.path.join(workdir, "tensorboard"),
                               purge_step=initial_step + 1 if initial_step > 0 else None)
    self._bar = tqdm(total=total_steps, initial=initial_step, desc=desc, dynamic_ncols=True,
                     disable=not self.enabled, mininterval=1.0)
    self._last_time = time.time()
    self._last_step = initial_step

  def write(self, step: int, scalars: Mapping[str, float], prefix: str = "") -> None:
    """Records ``scalars`` at ``step`` (keys get ``prefix``)."""
    if not self.enabled:
      return
    row = {"step": int(step)}
    row.update({prefix + k: float(v) for k, v in scalars.items()})
    self._jsonl.write(json.dumps(row) + "\n")
    self._jsonl.flush()
    for k, v in row.items():
      if k != "step":
        self._tb.add_scalar(k, v, step)
    self._tb.flush()

  def progress(self, step: int, loss: Optional[float] = None) -> Dict[str, float]:
    """Moves the bar to ``step``; returns ``{"steps_per_sec": ...}`` since the last call."""
    now = time.time()
    rate = (step - self._last_step) / max(now - self._last_time, 1e-9)
    self._bar.update(step - self._bar.n)
    postfix = {"steps/s": f"{rate:.2f}"}
    if loss is not None:
      postfix["loss"] = f"{loss:.4f}"
    self._bar.set_postfix(postfix, refresh=False)
    self._last_time, self._last_step = now, step
    return {"steps_per_sec": rate}

  def print(self, text: str) -> None:
    if self.enabled:
      self._bar.write(text)

  def close(self) -> None:
    self._bar.close()
    if self._jsonl:
      self._jsonl.close()
    if self._tb:
      self._tb.close()


def truncate_jsonl(path: str, last_step: int) -> int:
  """Drops the rows of ``path`` whose step is after ``last_step`` (atomically); returns how many."""
  if not os.path.exists(path):
    return 0
  with open(path) as f:
    lines = [line for line in f if line.strip()]
  keep = [line for line in lines if json.loads(line)["step"] <= last_step]
  if len(keep) == len(lines):
    return 0
  with open(path + ".tmp", "w") as f:
    f.writelines(keep)
  os.replace(path + ".tmp", path)
  return len(lines) - len(keep)


def read_jsonl(path: str):
  """All rows of a metrics.jsonl file (for plots and tests)."""
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]
