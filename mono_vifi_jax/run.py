"""The full job behind ``experiments/train.py``: teacher, training, evaluation, pictures.

1. The frozen teacher: ``config.vfi_weights``, or (``config.pretrain_vfi``) an
   IFRNet pre-trained first in ``<workdir>/vfi`` on the same data.
2. ``trainer.train_and_evaluate`` (resumable), evaluating at epoch ends.
3. The trained weights as a ``pretrained_io`` directory ``<workdir>/weights``
   (what ``experiments/evaluate.py`` and ``predict.py`` load).
4. On a test split with ground truth: single- and multi-frame metrics next to
   two baselines (the untrained network, and a constant depth after median
   scaling), printed and written to ``<workdir>/results.json``; depth and
   Abs-Rel error pictures and the loss curves in ``<workdir>/pictures``.
"""

import os
import shutil
from typing import Any, Dict, Mapping, Optional

import jax
import ml_collections
import numpy as np

from mono_vifi_jax import metric_writer, pretrained_io, trainer, visualize
from mono_vifi_jax.data import pipeline as data_pipeline
from mono_vifi_jax.evaluation import metrics as metrics_lib
from mono_vifi_jax.evaluation import predictor as predictor_lib
from mono_vifi_jax.evaluation import protocols

WEIGHTS_DIR = "weights"
PICTURES_DIR = "pictures"


def ensure_teacher(config: ml_collections.ConfigDict, workdir: str) -> ml_collections.ConfigDict:
  """Returns the config with ``vfi_weights`` set, pre-training IFRNet first if asked."""
  if config.vfi_weights or not config.pretrain_vfi:
    return config
  from configs import vfi as vfi_configs  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax import vfi_training  # pylint: disable=import-outside-toplevel
  vfi_workdir = os.path.join(workdir, "vfi")
  vfi_config = vfi_configs.get_config("synthetic")
  with vfi_config.unlocked():
    vfi_config.vfi_size = config.vfi_size
    # Train the teacher at the depth network's input size, with crops that keep
    # IFRNet's half-width internal size a multiple of 16.
    vfi_config.height, vfi_config.width = config.height, config.width
    vfi_config.crop_height, vfi_config.crop_width = config.height - 16, config.width - 32
    vfi_config.seed = config.seed
    if config.pretrain_vfi_steps > 0:
      vfi_config.total_steps = config.pretrain_vfi_steps
    if config.dataset.name == "synthetic":
      vfi_config.dataset = "synthetic"
      vfi_config.synthetic_config = config.dataset.synthetic_config
      vfi_config.data_dir = config.dataset.data_dir or os.path.join(workdir, "data")
    else:
      vfi_config.dataset = config.dataset.name
      vfi_config.data_dir = config.dataset.store_dir
  weights = vfi_training.train_vfi(vfi_config, vfi_workdir)["weights_dir"]
  config = ml_collections.ConfigDict(config.to_dict())
  config.vfi_weights = weights
  return config


def variables_from_state(state, vfi: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
  """``{network: variables}`` of a train state (host arrays), optionally with the teacher."""
  host = jax.device_get({"params": state.params, "batch_stats": state.batch_stats})
  out = {}
  for name, params in host["params"].items():
    out[name] = {"params": params}
    if name in host["batch_stats"]:
      out[name]["batch_stats"] = host["batch_stats"][name]
  if vfi is not None:
    out["vfi"] = jax.device_get(vfi)
  return out


def export_weights(workdir: str, variables: Mapping[str, Any], config) -> str:
  """Writes the trained networks to ``<workdir>/weights`` (replacing an older export)."""
  path = os.path.join(workdir, WEIGHTS_DIR)
  if jax.process_index() == 0:
    if os.path.exists(path):
      shutil.rmtree(path)
    pretrained_io.save_pretrained(path, variables, {
        "backbone": config.backbone, "height": config.height, "width": config.width,
        "vfi_size": config.vfi_size, "source": "mono_vifi_jax training", "config": config.name})
  return path


class TestSetEvaluator:
  """Single- and multi-frame metrics on a test split with ground truth.

  The split is read once (network-size frames, native ground truth), so
  evaluating several models costs only their forward passes.
  """

  def __init__(self, config, workdir: str, protocol: Optional[str] = None):
    self.config = config
    split = trainer.open_dataset(config, workdir, config.dataset.test_split)
    if split.depth_shape is None:
      raise ValueError(f"the test split of {config.dataset.name!r} has no ground-truth depth")
    self.protocol = protocol or ("synthetic" if config.dataset.name == "synthetic" else "folder")
    frames, gts = [], []
    for batch in data_pipeline.eval_batches(split, height=config.height, width=config.width,
                                            global_batch_size=8, num_workers=1):
      for i in np.flatnonzero(batch["_mask"]):
        frames.append(batch["frames"][i])
        h, w = batch["depth_hw"][i]
        gts.append(batch["depth"][i, :h, :w])
    self.frames = np.stack(frames)
    self.gts = gts

  def disparities(self, variables: Mapping[str, Any], model: str = "both") -> Dict[str, np.ndarray]:
    pred = predictor_lib.Predictor(
        variables, model=model, height=self.config.height, width=self.config.width,
        vfi_size=self.config.eval_vfi_size, batch_size=4,
        metadata={"backbone": self.config.backbone})
    return pred.predict(self.frames)

  def score(self, disps: np.ndarray) -> metrics_lib.MetricAccumulator:
    return protocols.evaluate_split(self.protocol, list(disps), self.gts)

  def evaluate(self, variables: Mapping[str, Any]) -> Dict[str, metrics_lib.MetricAccumulator]:
    out = self.disparities(variables)
    return {"single": self.score(out["disp"]), "multi": self.score(out["disp_mf"])}


def eval_variables(variables: Mapping[str, Any], config, train_vfi=None) -> Dict[str, Any]:
  """The networks evaluation needs, with the evaluation teacher.

  Officially IFRNet-S (``eval_vfi_weights``); without one configured, the
  training teacher when its size is ``eval_vfi_size``.
  """
  out = dict(variables)
  if config.eval_vfi_weights:
    out["vfi"] = pretrained_io.load_pretrained(config.eval_vfi_weights)[0]["vfi"]
  elif config.eval_vfi_size == config.vfi_size and train_vfi is not None:
    out["vfi"] = jax.device_get(train_vfi)
  else:
    raise ValueError(f"config.eval_vfi_weights is empty and the training teacher is IFRNet-"
                     f"{config.vfi_size}, not eval_vfi_size={config.eval_vfi_size!r}: pass "
                     "--config.eval_vfi_weights")
  return out


def write_pictures(workdir: str, evaluator: TestSetEvaluator, disps: Mapping[str, np.ndarray],
                   num: int) -> None:
  """Frame, GT, then each model's median-scaled depth and Abs-Rel error (fixed scale)."""
  out_dir = os.path.join(workdir, PICTURES_DIR)
  os.makedirs(out_dir, exist_ok=True)
  for i in range(min(num, len(evaluator.gts))):
    gt = evaluator.gts[i]
    row = [visualize.to_uint8_image(evaluator.frames[i, 1])]
    for key in ("disp", "disp_mf"):
      # As the protocols do: resize the scaled disparity to the GT size, then invert.
      scaled = protocols.disp_to_depth(disps[key][i])[0]
      depth = 1.0 / protocols.resize_bilinear(scaled, gt.shape, align_corners=True)
      mask = (gt > 1e-3) & (gt < 80)
      depth = depth * metrics_lib.median_ratio(gt[mask], depth[mask])
      row.append(visualize.colorize_depth(depth))
      row.append(visualize.colorize_error(visualize.abs_rel_map(gt, depth, mask)))
    row.insert(1, visualize.colorize_depth(gt, gt > 0))
    # Stacked: frame, GT, single-frame depth and error, multi-frame depth and error.
    visualize.save_png(os.path.join(out_dir, f"test_{i:03d}.png"),
                       visualize.panels(row, axis=0, gap=2))


def plot_losses(workdir: str) -> None:
  rows = metric_writer.read_jsonl(os.path.join(workdir, "metrics.jsonl"))
  curves = {k: [(r["step"], r[k]) for r in rows if k in r]
            for k in ("loss", "loss_base", "loss_dc")}
  visualize.plot_curves(os.path.join(workdir, PICTURES_DIR, "loss_curves.png"), curves)


def main(config: ml_collections.ConfigDict, workdir: str) -> Dict[str, Any]:
  workdir = os.path.abspath(workdir)
  config = ensure_teacher(config, workdir)
  evaluator = None
  if config.dataset.name in ("synthetic", "folder"):
    evaluator = TestSetEvaluator(config, workdir)

  def evaluate_fn(state, nets, step):
    del nets, step
    res = evaluator.evaluate(eval_variables(variables_from_state(state), config, state.vfi))
    return {f"{m}/{k}": v for m, acc in res.items() for k, v in acc.means().items()}

  state, _ = trainer.train_and_evaluate(config, workdir,
                                        evaluate_fn=evaluate_fn if evaluator else None)
  trained = variables_from_state(state, vfi=state.vfi)
  export_weights(workdir, trained, config)
  if evaluator is None:
    return {}

  # Final table: the trained model next to the two baselines.
  print("\nevaluating on the held-out test split ...", flush=True)
  trained_eval = eval_variables(variables_from_state(state), config, state.vfi)
  disps = evaluator.disparities(trained_eval)
  results = {"single-frame (trained)": evaluator.score(disps["disp"]),
             "multi-frame (trained)": evaluator.score(disps["disp_mf"])}
  nets = trainer.build_networks(config)
  fresh = nets.init(jax.random.split(jax.random.PRNGKey(config.seed))[0], config.height,
                    config.width)
  fresh = eval_variables({k: v for k, v in fresh.items() if k != "vfi"}, config, state.vfi)
  results["single-frame (untrained)"] = evaluator.score(evaluator.disparities(fresh, "single")["disp"])
  results["constant depth"] = evaluator.score(np.full((len(evaluator.gts), config.height,
                                                       config.width), 0.5, np.float32))
  lines = ["", f"{'model':<26}" + "".join(f"{k:>9}" for k in metrics_lib.METRIC_NAMES)]
  for name, acc in results.items():
    means = acc.means()
    lines.append(f"{name:<26}" + "".join(f"{means[k]:9.3f}" for k in metrics_lib.METRIC_NAMES))
  print("\n".join(lines), flush=True)
  summary = {name: acc.to_json() for name, acc in results.items()}
  if jax.process_index() == 0:
    metrics_lib.dump_json(summary, os.path.join(workdir, "results.json"))
    write_pictures(workdir, evaluator, disps, config.num_vis)
    plot_losses(workdir)
  return summary
