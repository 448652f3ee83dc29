"""Checkpoints of a whole train state in a workdir, with automatic resume.

Layout of a workdir::

    <workdir>/config.json        the run's config (checked on resume; paths inside the
                                 workdir stored relative to it)
    <workdir>/config_history.jsonl  the fields a resume changed (``RESUME_OVERRIDES``)
    <workdir>/checkpoints/<step>/  Orbax checkpoints of the train state, the last k kept

A checkpoint is written atomically by Orbax (a step directory only appears once
complete), so an interrupted save leaves the previous checkpoint intact and
``latest_step`` never points at a partial one. Because the input pipeline is a
pure function of (seed, step), the step is also the data position: restoring
the state restores the run exactly.
"""

import fnmatch
import json
import os
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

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


# Fields a resumed run may change, as dotted names (``*`` matches a phase's name).
# The cadence fields change nothing that is computed; the learning rates and
# ``seed`` change the run from the restored step on (the rate of every later
# step; the data order and augmentation draws, which are functions of (seed,
# step)), which is what the advice of a NaN stop asks for. Every change is
# appended to ``<workdir>/config_history.jsonl``.
RESUME_OVERRIDES = ("optim.total_steps", "optim.num_epochs", "log_every", "checkpoint_every",
                    "evals.every_epochs", "evals.every_steps", "evals.num_vis", "evals.benchmarks",
                    "data.num_workers", "keep_checkpoints", "optim.lr", "phases.*.lr", "seed")
HISTORY_FILE = "config_history.jsonl"
# Fields added to the config after workdirs were written without them, each with the
# value (as JSON) that computes what those runs computed: a saved config that lacks
# one resumes when the current config holds that value.
ADDED_FIELDS = {"phases.*.strides": [1], "model.init_pose_keep_kernel": False,
                "loss.virtual_pose": "network", "loss.sadc_mask": "official",
                "loss.virtual_frames": "teacher", "loss.ground_weight": 0.0,
                "loss.photometric_levels": 1}


def _portable(value: Any, workdir: str) -> Any:
  """``value`` with every string path inside ``workdir`` made relative to it (recursively)."""
  if isinstance(value, dict):
    return {k: _portable(v, workdir) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return [_portable(v, workdir) for v in value]
  if isinstance(value, str) and os.path.isabs(value):
    rel = os.path.relpath(value, workdir)
    if rel != os.pardir and not rel.startswith(os.pardir + os.sep):
      return rel
  return value


def _as_saved(config_dict: Mapping[str, Any], root: str) -> Dict[str, Any]:
  return _portable(json.loads(json.dumps(dict(config_dict), default=str)), os.path.abspath(root))


def _flat(tree: Mapping[str, Any], prefix: str = "") -> Dict[str, Any]:
  """``{dotted.name: leaf}`` of a nested config dict (a field that is an empty dict stays one)."""
  out = {}
  for k, v in tree.items():
    if isinstance(v, Mapping) and v:
      out.update(_flat(v, f"{prefix}{k}."))
    else:
      out[prefix + k] = v
  return out


def config_changes(workdir: str, config_dict: Mapping[str, Any],
                   may_differ: Sequence[str] = RESUME_OVERRIDES,
                   root: Optional[str] = None) -> Dict[str, Tuple[Any, Any]]:
  """Checks ``config_dict`` against the workdir's ``config.json`` without writing anything.

  Paths inside ``root`` are compared relative to it, so a moved workdir still
  resumes, and a field of ``ADDED_FIELDS`` that the saved config lacks is no
  change while it holds the value of the runs made before it existed.

  Args:
    workdir: the run directory.
    config_dict: the config as plain JSON-able data.
    may_differ: dotted names (``fnmatch`` patterns) of the fields that may change
      between a run and its resume.
    root: the directory that paths are stored relative to (default: ``workdir``;
      a run nested in another one's workdir passes that one).

  Returns:
    ``{key: (saved, current)}`` of the allowed changes (empty for a new workdir).

  Raises:
    ValueError: naming every other key whose value differs from the saved config.
  """
  path = os.path.join(workdir, CONFIG_FILE)
  if not os.path.exists(path):
    return {}
  with open(path) as f:
    saved = json.load(f)
  saved = _flat(saved)
  current = _flat(_as_saved(config_dict, root or workdir))
  added = lambda k: k not in saved and any(
      fnmatch.fnmatchcase(k, p) and current[k] == v for p, v in ADDED_FIELDS.items())
  changed = sorted(k for k in set(saved) | set(current)
                   if saved.get(k) != current.get(k) and not added(k))
  refused = [k for k in changed if not any(fnmatch.fnmatchcase(k, p) for p in may_differ)]
  if refused:
    details = ", ".join(f"{k}: {saved.get(k)!r} -> {current.get(k)!r}" for k in refused)
    raise ValueError(f"{path}: this workdir holds a run with a different config ({details}). "
                     "Use a new --workdir, or the original config to resume (a resume may change "
                     f"only {', '.join(may_differ)}).")
  return {k: (saved.get(k), current.get(k)) for k in changed}


def save_config(workdir: str, config_dict: Mapping[str, Any],
                may_differ: Sequence[str] = RESUME_OVERRIDES, step: Optional[int] = None,
                root: Optional[str] = None) -> None:
  """Writes ``<workdir>/config.json`` after ``config_changes`` has checked it.

  Allowed changes are appended to ``<workdir>/config_history.jsonl`` as
  ``{"step": step, "changes": {key: [old, new]}}`` (``step``: the step the run
  resumes from, when known).

  Raises:
    ValueError: as ``config_changes``, before anything is written.
  """
  changes = config_changes(workdir, config_dict, may_differ, root)
  os.makedirs(workdir, exist_ok=True)
  if changes:
    with open(os.path.join(workdir, HISTORY_FILE), "a") as f:
      f.write(json.dumps({"step": step, "changes": {k: list(v) for k, v in changes.items()}},
                         default=str) + "\n")
  path = os.path.join(workdir, CONFIG_FILE)
  with open(path + ".tmp", "w") as f:
    json.dump(_as_saved(config_dict, root or workdir), f, indent=2, sort_keys=True)
  os.replace(path + ".tmp", path)
