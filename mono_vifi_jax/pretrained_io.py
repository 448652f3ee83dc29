"""Reading and writing converted network weights (an Orbax checkpoint + JSON).

A *pretrained directory* holds

* ``variables/``: an Orbax PyTree checkpoint of ``{network name: Flax
  variables}``, e.g. ``{"encoder": {"params": ..., "batch_stats": ...},
  "depth": {"params": ...}}``, with the network names of the official
  checkpoints (``encoder``, ``depth``, ``depth_mf``, ``fusion_module``,
  ``pose_encoder``, ``pose``, ``vfi``);
* ``metadata.json``: what produced it (source file, backbone, input size, ...).

Training checkpoints (the whole train state) are handled by the trainer; this
format is for weights that come from elsewhere and are loaded to initialise or
evaluate a model.
"""

import json
import os
from typing import Any, Dict, Mapping, Optional, Tuple

import jax
import numpy as np
import orbax.checkpoint as ocp

METADATA_FILE = "metadata.json"
VARIABLES_DIR = "variables"


def save_pretrained(directory: str, networks: Mapping[str, Any],
                    metadata: Optional[Mapping[str, Any]] = None) -> str:
  """Writes ``networks`` (name -> Flax variables) and ``metadata`` to ``directory``.

  An existing ``directory`` is refused rather than overwritten.
  """
  directory = os.path.abspath(directory)
  if os.path.exists(os.path.join(directory, VARIABLES_DIR)):
    raise FileExistsError(f"{directory} already holds converted weights; choose another --output "
                          "or delete it first")
  os.makedirs(directory, exist_ok=True)
  tree = jax.tree_util.tree_map(np.asarray, {k: dict(v) for k, v in networks.items()})
  with ocp.StandardCheckpointer() as ckpt:
    ckpt.save(os.path.join(directory, VARIABLES_DIR), tree)
  meta = dict(metadata or {})
  meta["networks"] = sorted(networks)
  with open(os.path.join(directory, METADATA_FILE), "w") as f:
    json.dump(meta, f, indent=2, sort_keys=True)
  return directory


def load_pretrained(directory: str) -> Tuple[Dict[str, Any], Dict[str, Any]]:
  """Reads a directory written by ``save_pretrained``: (networks, metadata)."""
  directory = os.path.abspath(directory)
  path = os.path.join(directory, VARIABLES_DIR)
  if not os.path.isdir(path):
    raise FileNotFoundError(f"{directory} is not a weights directory (no {VARIABLES_DIR}/); "
                            + _how_to_make(directory))
  with ocp.StandardCheckpointer() as ckpt:
    networks = ckpt.restore(path)
  meta_path = os.path.join(directory, METADATA_FILE)
  metadata = {}
  if os.path.exists(meta_path):
    with open(meta_path) as f:
      metadata = json.load(f)
  return networks, metadata


def _how_to_make(directory: str) -> str:
  """The hint for a directory that is not a weights directory: which tool makes one from it."""
  parts = os.path.normpath(directory).split(os.sep)
  if "checkpoints" in parts:  # a training checkpoint, or a step of one
    workdir = os.sep.join(parts[:parts.index("checkpoints")]) or os.sep
    return ("it is a training checkpoint: export its weights with `python -m "
            f"mono_vifi_jax.export_weights --workdir {workdir} --output DIR`")
  if os.path.exists(os.path.join(directory, "checkpoints")):
    return (f"it is a training workdir: use {os.path.join(directory, 'weights')} (written at the "
            "end of a run), or export a checkpoint with `python -m mono_vifi_jax.export_weights "
            f"--workdir {directory} --output DIR`")
  return ("convert official PyTorch weights with `python -m mono_vifi_jax.convert`, or export a "
          "training checkpoint with `python -m mono_vifi_jax.export_weights`")
