"""Checkpoints of a whole train state in a workdir, with automatic resume.

Layout of a workdir::

    <workdir>/config.json        the run's config (written once, checked on resume)
    <workdir>/checkpoints/<step>/  Orbax checkpoints of the train state, the last k kept

A checkpoint is written atomically by Orbax (a step directory only appears once
complete), so an interrupted save leaves the previous checkpoint intact and
``latest_step`` never points at a partial one. Because the input pipeline is a
pure function of (seed, step), the step is also the data position: restoring
the state restores the run exactly.
"""

import json
import os
from typing import Any, Mapping, Optional

import jax
import orbax.checkpoint as ocp

CONFIG_FILE = "config.json"


class Checkpointer:
  """Saves and restores train-state pytrees under ``<workdir>/checkpoints``.

  Args:
    workdir: the run directory (created if needed).
    keep: how many most recent checkpoints to keep.
  """

  def __init__(self, workdir: str, keep: int = 3):
    self.directory = os.path.join(os.path.abspath(workdir), "checkpoints")
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                           enable_async_checkpointing=False)
    self._manager = ocp.CheckpointManager(self.directory, options=options)

  def latest_step(self) -> Optional[int]:
    return self._manager.latest_step()

  def all_steps(self):
    return list(self._manager.all_steps())

  def save(self, step: int, state: Any) -> None:
    """Writes ``state`` as checkpoint ``step`` (a no-op if it already exists)."""
    if step in self._manager.all_steps():
      return
    self._manager.save(step, args=ocp.args.StandardSave(state))
    self._manager.wait_until_finished()

  def restore(self, target: Any, step: Optional[int] = None) -> Any:
    """Restores checkpoint ``step`` (default: the latest) shaped and sharded like ``target``."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, target)
    return self._manager.restore(step, args=ocp.args.StandardRestore(abstract))

  def close(self) -> None:
    self._manager.close()


def save_config(workdir: str, config_dict: Mapping[str, Any],
                may_differ=("total_steps", "num_epochs", "log_every", "checkpoint_every",
                            "eval_every_epochs", "num_vis")) -> None:
  """Writes ``<workdir>/config.json``; on resume, checks nothing essential changed.

  Args:
    workdir: the run directory.
    config_dict: the config as plain JSON-able data.
    may_differ: top-level keys that may change between a run and its resume.

  Raises:
    ValueError: naming every key whose value differs from the saved config.
  """
  os.makedirs(workdir, exist_ok=True)
  path = os.path.join(workdir, CONFIG_FILE)
  if os.path.exists(path):
    with open(path) as f:
      saved = json.load(f)
    current = json.loads(json.dumps(config_dict, default=str))
    changed = sorted(k for k in set(saved) | set(current)
                     if k not in may_differ and saved.get(k) != current.get(k))
    if changed:
      details = ", ".join(f"{k}: {saved.get(k)!r} -> {current.get(k)!r}" for k in changed)
      raise ValueError(f"{path}: this workdir holds a run with a different config ({details}). "
                       "Use a new --workdir, or the original config to resume.")
  with open(path + ".tmp", "w") as f:
    json.dump(config_dict, f, indent=2, sort_keys=True, default=str)
  os.replace(path + ".tmp", path)
