"""Turns a training checkpoint into a pretrained-weights directory.

  python -m mono_vifi_jax.export_weights --workdir runs/demo --output demo_weights
  python -m mono_vifi_jax.export_weights --workdir runs/demo --step 250 --output demo_250

The output is what ``experiments/evaluate.py``, ``experiments/predict.py`` and
``--config.model.init_weights`` load (``pretrained_io``): every trained network with
its BatchNorm statistics, and the frozen teacher (``vfi``). The workdir's
``config.json`` supplies the metadata (backbone, input size, teacher size). A
finished run of ``experiments/train.py`` has already written the last step's
weights to ``<workdir>/weights``; this tool gives any kept step, of a finished
or an interrupted run.
"""

import argparse
import json
import os
import sys
from typing import Optional

import orbax.checkpoint as ocp

from mono_vifi_jax import checkpoint as ckpt_lib
from mono_vifi_jax import pretrained_io
from mono_vifi_jax.evaluation import predictor as predictor_lib


def export(workdir: str, output: str, step: Optional[int] = None) -> str:
  """Writes checkpoint ``step`` (default: the latest) of ``workdir`` to ``output``; returns it.

  Raises:
    FileNotFoundError: ``workdir`` has no config.json or no such checkpoint.
  """
  workdir = os.path.abspath(workdir)
  config_path = os.path.join(workdir, ckpt_lib.CONFIG_FILE)
  if not os.path.exists(config_path):
    raise FileNotFoundError(f"{workdir}: not a training workdir (no {ckpt_lib.CONFIG_FILE})")
  with open(config_path) as f:
    config = json.load(f)
  directory = os.path.join(workdir, "checkpoints")
  steps = sorted(int(d) for d in os.listdir(directory) if d.isdigit()) \
      if os.path.isdir(directory) else []
  if not steps:
    raise FileNotFoundError(f"{directory}: holds no checkpoint")
  step = steps[-1] if step is None else int(step)
  if step not in steps:
    raise FileNotFoundError(f"{directory}: no checkpoint of step {step} (kept: "
                            f"{', '.join(map(str, steps))})")
  with ocp.StandardCheckpointer() as ckpt:
    state = ckpt.restore(os.path.join(directory, str(step), "default"))
  variables = predictor_lib.variables_from_state(state["params"], state["batch_stats"],
                                                 state["vfi"])
  return pretrained_io.save_pretrained(
      output, variables, {
          "backbone": config["model"]["backbone"],
          "height": config["data"]["height"],
          "width": config["data"]["width"],
          "vfi_size": config["teacher"]["size"],
          "config": config.get("name"),
          "step": step,
          "source": f"mono_vifi_jax.export_weights of {workdir}"
      })


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--workdir", required=True, help="a run directory of experiments/train.py")
  parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
  parser.add_argument("--output", required=True, help="the weights directory to write (new)")
  args = parser.parse_args(argv)
  try:
    path = export(args.workdir, args.output, args.step)
  except (FileNotFoundError, FileExistsError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(1)
  print(f"weights of {args.workdir} written to {path}")


if __name__ == "__main__":
  main()
