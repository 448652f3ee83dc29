"""The full job behind ``experiments/train.py``: teacher, training, evaluation, pictures.

1. The frozen teacher: ``config.teacher.weights``, or (``config.teacher.pretrain``) an
   IFRNet pre-trained first in ``<workdir>/vfi`` on the same data.
2. ``trainer.train_and_evaluate`` (resumable), evaluating at epoch ends.
3. The trained weights as a ``pretrained_io`` directory ``<workdir>/weights``
   (what ``experiments/evaluate.py`` and ``predict.py`` load).
4. The benchmarks of ``config.evals.benchmarks`` (any of ``evaluation.evaluators``,
   e.g. ``kitti_eigen=STORE``), scored at every evaluation and at the end
   (``<workdir>/benchmarks.json``).
5. On a test split with ground truth: single- and multi-frame metrics next to
   two baselines (the untrained network, and a constant depth after median
   scaling), printed and written to ``<workdir>/results.json``, with the same
   models on the static and the dynamic pixels where the split marks them (the
   synthetic world); depth and Abs-Rel error pictures and the loss curves in
   ``<workdir>/pictures``.
"""

import json
import os
import shutil
from typing import Any, Dict, Mapping, Optional

import jax
import ml_collections
import numpy as np

from mono_vifi_jax import checkpoint as ckpt_lib
from mono_vifi_jax import metric_writer, pretrained_io, trainer, visualize
from mono_vifi_jax.data import frame_store, samples
from mono_vifi_jax.evaluation import evaluators as evaluators_lib
from mono_vifi_jax.evaluation import metrics as metrics_lib
from mono_vifi_jax.evaluation import predictor as predictor_lib
from mono_vifi_jax.evaluation import protocols, sources

WEIGHTS_DIR = "weights"
PICTURES_DIR = "pictures"


VFI_DIR = "vfi"
RESULTS_FILE = "results.json"
BENCHMARKS_FILE = "benchmarks.json"  # the config.evals.benchmarks tables at the end
DEPTH_BINS_FILE = "depth_bins.json"  # the trained models' Abs Rel by GT depth (by_depth)


def teacher_config(config: ml_collections.ConfigDict, workdir: str,
                   vfi_base: Optional[ml_collections.ConfigDict] = None):
  """``(config, vfi_config)``: with ``config.teacher.pretrain`` and no ``teacher.weights``, the
  config pointing at the teacher that ``<workdir>/vfi`` will hold, and the teacher's
  pre-training config (``vfi_base``, e.g. ``configs/vfi.py:synthetic``, fitted to
  the depth run's data and size); otherwise ``(config, None)``. Nothing is written."""
  if config.teacher.weights or not config.teacher.pretrain:
    return config, None
  if vfi_base is None:
    raise ValueError("config.teacher.pretrain needs the teacher's pre-training config: pass "
                     "vfi_base (experiments/train.py passes configs/vfi.py:synthetic)")
  from mono_vifi_jax import vfi_training  # pylint: disable=import-outside-toplevel
  vfi_config = ml_collections.ConfigDict(vfi_base.to_dict())
  with vfi_config.unlocked():
    vfi_config.model.size = config.teacher.size
    # Train the teacher at the depth network's input size, with crops that keep
    # IFRNet's half-width internal size a multiple of 16.
    vfi_config.data.height, vfi_config.data.width = config.data.height, config.data.width
    vfi_config.data.crop_height = config.data.height - 16
    vfi_config.data.crop_width = config.data.width - 32
    vfi_config.seed = config.seed
    if config.teacher.pretrain_steps > 0:
      vfi_config.optim.total_steps = config.teacher.pretrain_steps
    vfi_config.data.exact_midframes = config.teacher.pretrain_exact_midframes
    vfi_config.loss.flow_weight = config.teacher.pretrain_flow_weight
    vfi_config.data.time_reversal = config.teacher.pretrain_time_reversal
    if config.data.name == "synthetic":
      vfi_config.data.name = "synthetic"
      vfi_config.data.synthetic_config = config.data.synthetic_config
      vfi_config.data.synthetic_family = config.data.synthetic_family
      vfi_config.data.data_dir = config.data.data_dir or os.path.join(workdir, "data")
    else:
      if not config.data.store_dir:
        raise ValueError(f"data.name={config.data.name!r} needs --config.data.store_dir="
                         "<the frame store experiments/build_dataset.py printed>")
      vfi_config.data.name = config.data.name
      vfi_config.data.data_dir = config.data.store_dir
      vfi_config.data.train_split = config.data.train_split
      # The teacher's PSNR evaluation needs a held-out split; a store without one skips it.
      if vfi_config.data.eval_split not in frame_store.store_splits(config.data.store_dir):
        vfi_config.data.eval_split = ""
  config = ml_collections.ConfigDict(config.to_dict())
  config.teacher.weights = os.path.join(workdir, VFI_DIR, vfi_training.WEIGHTS_DIR)
  return config, vfi_config


def ensure_teacher(
    config: ml_collections.ConfigDict,
    workdir: str,
    vfi_base: Optional[ml_collections.ConfigDict] = None) -> ml_collections.ConfigDict:
  """Returns the config with ``vfi_weights`` set, pre-training IFRNet first if asked
  (a no-op when ``<workdir>/vfi`` already holds the finished teacher)."""
  config, vfi_config = teacher_config(config, workdir, vfi_base)
  if vfi_config is not None:
    from mono_vifi_jax import vfi_training  # pylint: disable=import-outside-toplevel
    weights = vfi_training.train_vfi(vfi_config, os.path.join(workdir, VFI_DIR),
                                     root=workdir)["weights_dir"]
    assert os.path.samefile(weights, config.teacher.weights), (weights, config.teacher.weights)
  return config


def check_workdir(config: ml_collections.ConfigDict, workdir: str,
                  vfi_base: Optional[ml_collections.ConfigDict] = None) -> None:
  """Refuses (``ValueError``) a network size that is not a multiple of 32, and a
  config that the workdir's run, or its teacher's, would refuse on resume, before
  anything is written."""
  samples.check_size(config.data.height, config.data.width)
  config, vfi_config = teacher_config(config, workdir, vfi_base)
  ckpt_lib.config_changes(workdir, config.to_dict())
  if vfi_config is not None:
    ckpt_lib.config_changes(os.path.join(workdir, VFI_DIR), vfi_config.to_dict(), root=workdir)


def finished_run(config: ml_collections.ConfigDict, workdir: str) -> Optional[Dict[str, Any]]:
  """The saved results of a run in ``workdir`` that has reached its last step, or None."""
  path = os.path.join(workdir, RESULTS_FILE)
  if not os.path.exists(path) or not os.path.isdir(os.path.join(workdir, WEIGHTS_DIR)):
    return None
  with open(os.path.join(workdir, ckpt_lib.CONFIG_FILE)) as f:
    saved = json.load(f)
  optim = saved.get("optim", {})
  if (optim.get("total_steps"), optim.get("num_epochs")) != (config.optim.total_steps,
                                                             config.optim.num_epochs):
    return None  # a longer run: train on
  with open(path) as f:
    return json.load(f)


def variables_from_state(state, vfi: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
  """``{network: variables}`` of a train state (host arrays), optionally with the teacher."""
  host = jax.device_get({"params": state.params, "batch_stats": state.batch_stats})
  return predictor_lib.variables_from_state(host["params"], host["batch_stats"],
                                            None if vfi is None else jax.device_get(vfi))


def export_weights(workdir: str, variables: Mapping[str, Any], config) -> str:
  """Writes the trained networks to ``<workdir>/weights`` (replacing an older export)."""
  path = os.path.join(workdir, WEIGHTS_DIR)
  if jax.process_index() == 0:
    if os.path.exists(path):
      shutil.rmtree(path)
    pretrained_io.save_pretrained(path, variables, {
        "backbone": config.model.backbone, "height": config.data.height, "width": config.data.width,
        "vfi_size": config.teacher.size, "source": "mono_vifi_jax training", "config": config.name})
  return path


# Pixel regions scored on their own in the final table when the test split's records mark
# the pixels that move (``dynamic``: the synthetic world's moving cars and pedestrians; its
# backdrop lies outside every protocol's depth mask).
REGIONS = ("static", "dynamic")


class TestSetEvaluator:
  """Single- and multi-frame metrics on a test split with ground truth.

  The split is read once (network-size frames, native ground truth, and the
  ``REGIONS`` masks where its records have ``dynamic`` masks: ``sources.store_samples``),
  so evaluating several models costs only their forward passes.
  """

  def __init__(self, config, workdir: str, protocol: Optional[str] = None,
               split: Optional[frame_store.FrameSplit] = None):
    """Reads the test split (``config.data.test_split``, or ``split`` when already open)."""
    self.config = config
    if split is None:
      split = trainer.open_dataset(config, workdir, config.data.test_split)
    if split.depth_shape is None:
      raise ValueError(f"the test split of {config.data.name!r} has no ground-truth depth")
    self.protocol = protocol or ("synthetic" if config.data.name == "synthetic" else "folder")
    frames, gts, regions = [], [], []
    for sample in sources.store_samples(split, None, config.data.height, config.data.width,
                                        batch_size=8):
      frames.append(sample["frames"])
      gts.append(sample["depth"])
      regions.append(sample.get("regions"))
    self.frames = np.stack(frames)
    self.gts = gts
    self.regions = None  # {region: [bool [H, W]] of the scored frames}, or None
    if regions and all(r is not None for r in regions):
      self.regions = {name: [r[name] for r in regions] for name in REGIONS}

  def disparities(self, variables: Mapping[str, Any], model: str = "both") -> Dict[str, np.ndarray]:
    pred = predictor_lib.Predictor(
        variables, model=model, height=self.config.data.height, width=self.config.data.width,
        vfi_size=self.config.teacher.eval_size, batch_size=4,
        metadata={"backbone": self.config.model.backbone})
    return pred.predict(self.frames)

  def score(self, disps: np.ndarray, region: Optional[str] = None) -> metrics_lib.MetricAccumulator:
    """The metrics of ``disps`` (one per scored frame), on all pixels, or on those of
    ``region`` (a ``REGIONS`` name) with the whole image's median ratio: each region's
    share of the whole image's error, a wrong depth of the moving objects relative to the
    static scene included (``protocols``' ``ratio_from="full"``)."""
    if region is None:
      return protocols.evaluate_split(self.protocol, list(disps), self.gts)
    if self.regions is None:
      raise ValueError(f"the test split has no {region!r} masks (records without 'dynamic')")
    return protocols.evaluate_split(self.protocol, list(disps), self.gts, self.regions[region],
                                    ratio_from="full")

  def by_depth(self, disps: Mapping[str, np.ndarray]) -> Dict[str, Any]:
    """Where each model's Abs Rel comes from (``protocols.evaluate_by_depth``), and the share
    of its pixels at the network's near limit (``protocols.near_limit_share``), for the
    ``disp`` and ``disp_mf`` of ``disparities``."""
    out = {"edges": list(protocols.DEPTH_BINS)}
    for model, key in (("single", "disp"), ("multi", "disp_mf")):
      out[model] = {"bins": protocols.evaluate_by_depth(self.protocol, list(disps[key]), self.gts),
                    "near_limit_share": protocols.near_limit_share(disps[key])}
    return out

  def evaluate(self, variables: Mapping[str, Any]):
    """``({"single", "multi"}: accumulators, the disparities they score)``."""
    out = self.disparities(variables)
    return {"single": self.score(out["disp"]), "multi": self.score(out["disp_mf"])}, out


def test_set_evaluator(config, workdir: str) -> Optional[TestSetEvaluator]:
  """The end-of-run evaluator: the synthetic world's test split, or a folder store's
  test split when it has one with depth (None, said in one line, when it has not).
  KITTI and Cityscapes are scored by ``experiments/evaluate.py`` with their protocols."""
  name = config.data.name
  if name == "folder":
    store, split = config.data.store_dir, config.data.test_split
    if split not in frame_store.store_splits(store):
      print(
          f"{store}: no {split!r} split, so the run ends without an evaluation (build the store "
          f"with --split train=SEQ,... --split {split}=SEQ,... to hold sequences out)",
          flush=True)
      return None
    opened = frame_store.open_split(store, split)
    if opened.depth_shape is None:
      print(f"{store}: the {split!r} split has no depth, so the run ends without an evaluation",
            flush=True)
      return None
    return TestSetEvaluator(config, workdir, split=opened)
  if name != "synthetic":
    return None
  return TestSetEvaluator(config, workdir)


def benchmark_evaluators(config) -> Dict[str, Any]:
  """The benchmarks of ``config.evals.benchmarks`` (``evaluators.parse_spec``), opened and
  checked before training starts; ``{}`` when it is empty."""
  if not config.evals.benchmarks:
    return {}
  return evaluators_lib.build_evaluators(config.evals.benchmarks, config.data.height,
                                         config.data.width)


def evaluate_benchmarks(benchmarks, variables, config) -> Dict[str, float]:
  """``{"<benchmark table>/<model>/<metric>": mean}`` of every benchmark (a log's scalars)."""
  if not benchmarks:
    return {}
  return evaluators_lib.flat_means(evaluators_lib.evaluate_all(
      benchmarks, variables, vfi_size=config.teacher.eval_size,
      metadata={"backbone": config.model.backbone}, progress=False))


def eval_variables(variables: Mapping[str, Any], config, train_vfi=None) -> Dict[str, Any]:
  """The networks evaluation needs, with the evaluation teacher.

  Officially IFRNet-S (``eval_vfi_weights``); without one configured, the
  training teacher when its size is ``eval_vfi_size``.
  """
  out = dict(variables)
  if config.teacher.eval_weights:
    out["vfi"] = pretrained_io.load_pretrained(config.teacher.eval_weights)[0]["vfi"]
  elif config.teacher.eval_size == config.teacher.size and train_vfi is not None:
    out["vfi"] = jax.device_get(train_vfi)
  else:
    raise ValueError(
        f"config.teacher.eval_weights is empty and the training teacher is IFRNet-"
        f"{config.teacher.size}, not teacher.eval_size={config.teacher.eval_size!r}: pass "
        "--config.teacher.eval_weights")
  return out


def write_pictures(workdir: str, evaluator: TestSetEvaluator, disps: Mapping[str, np.ndarray],
                   num: int) -> None:
  """Frame, GT, then each model's median-scaled depth and Abs-Rel error (fixed scale)."""
  out_dir = os.path.join(workdir, PICTURES_DIR)
  os.makedirs(out_dir, exist_ok=True)
  for i in range(min(num, len(evaluator.gts))):
    gt = evaluator.gts[i]
    width = evaluator.frames.shape[-2]
    column = [visualize.titled(evaluator.frames[i, 1], "input frame"),
              visualize.titled(visualize.colorize_depth(gt, gt > 0), "ground truth")]
    for key, model in (("disp", "single-frame"), ("disp_mf", "multi-frame")):
      # As the protocols do: resize the scaled disparity to the GT size, then invert.
      scaled = protocols.disp_to_depth(disps[key][i])[0]
      depth = 1.0 / protocols.resize_bilinear(scaled, gt.shape, align_corners=True)
      mask = (gt > protocols.KITTI_MIN_DEPTH) & (gt < protocols.KITTI_MAX_DEPTH)
      depth = depth * metrics_lib.median_ratio(gt[mask], depth[mask])
      column.append(visualize.titled(visualize.colorize_depth(depth),
                                     f"{model} depth (median-scaled)"))
      column.append(
          visualize.titled(
              visualize.colorize_error(visualize.abs_rel_map(gt, depth, mask)),
              f"{model} Abs Rel error"))
    column += [visualize.depth_colorbar(width), visualize.error_colorbar(width)]
    visualize.save_png(os.path.join(out_dir, f"test_{i:03d}.png"),
                       visualize.panels(column, axis=0, gap=2))


def plot_losses(workdir: str) -> None:
  rows = metric_writer.read_jsonl(os.path.join(workdir, metric_writer.JSONL))
  curves = {}
  for k in ("loss", "loss_base", "loss_dc"):
    by_step = {r["step"]: r[k] for r in rows if k in r}  # the last row of a step wins
    curves[k] = sorted(by_step.items())
  visualize.plot_curves(os.path.join(workdir, PICTURES_DIR, "loss_curves.png"), curves)


def format_by_depth(by_depth: Mapping[str, Any]) -> str:
  """``TestSetEvaluator.by_depth`` as lines: per GT depth bin, its share of the pixels and each
  model's Abs Rel there (contribution to the whole, share predicted too far)."""
  lines = ["", "Abs Rel by ground-truth depth, with the whole image's median scaling "
           "(contribution to the Abs Rel; share of the bin predicted too far):"]
  for b, row in enumerate(by_depth["single"]["bins"]):
    parts = []
    for model in ("single", "multi"):
      r = by_depth[model]["bins"][b]
      parts.append(f"{model} {r['abs_rel']:.3f} ({r['contribution']:.3f}; {r['too_far']:.0%})")
    lines.append(f"  {row['from']:g}-{row['to']:g} m, {row['share']:.0%} of the pixels: "
                 + ", ".join(parts))
  lines.append("  at the network's near limit (depth <= 1.01 x "
               f"{protocols.NETWORK_MIN_DEPTH:g}): single "
               f"{by_depth['single']['near_limit_share']:.1%}, multi "
               f"{by_depth['multi']['near_limit_share']:.1%} of the pixels")
  return "\n".join(lines)


def format_table(summary: Mapping[str, Mapping[str, Any]]) -> str:
  """The final table (one row per model) of a ``results.json``-style summary."""
  lines = ["", f"{'model':<26}" + "".join(f"{k:>9}" for k in metrics_lib.METRIC_NAMES)]
  for name, entry in summary.items():
    means = entry["metrics"]
    lines.append(f"{name:<26}" + "".join(
        f"{float('nan') if means[k] is None else means[k]:9.3f}" for k in metrics_lib.METRIC_NAMES))
  return "\n".join(lines)


def main(config: ml_collections.ConfigDict, workdir: str, reevaluate: bool = False,
         vfi_base: Optional[ml_collections.ConfigDict] = None) -> Dict[str, Any]:
  """Runs (or resumes) the whole job in ``workdir``; returns the final table as JSON.

  A run that has already finished is left as it is (its saved table is
  printed and returned) unless ``reevaluate``. ``vfi_base``: the teacher's
  pre-training config, needed with ``config.teacher.pretrain`` (``teacher_config``).
  """
  workdir = os.path.abspath(workdir)
  check_workdir(config, workdir, vfi_base)
  done = None if reevaluate else finished_run(config, workdir)
  if done is not None:
    print(f"{workdir}: this run is complete (results.json, weights/); nothing was changed. "
          "Pass --reevaluate to evaluate it again.\n" + format_table(done), flush=True)
    print(f"trained weights: {os.path.join(workdir, WEIGHTS_DIR)}", flush=True)
    return done
  config = ensure_teacher(config, workdir, vfi_base)
  evaluator = test_set_evaluator(config, workdir)
  benchmarks = benchmark_evaluators(config)

  last_eval = {}  # {step: the trained model's test disparities} of the latest evaluation

  def evaluate_fn(state, nets, step):
    del nets
    variables = eval_variables(variables_from_state(state), config, state.vfi)
    out = {}
    if evaluator is not None:
      res, disps = evaluator.evaluate(variables)
      last_eval.clear()
      last_eval[int(step)] = disps
      out.update({f"{m}/{k}": v for m, acc in res.items() for k, v in acc.means().items()})
    out.update(evaluate_benchmarks(benchmarks, variables, config))
    return out

  state, _ = trainer.train_and_evaluate(
      config, workdir, evaluate_fn=evaluate_fn if evaluator or benchmarks else None)
  trained = variables_from_state(state, vfi=state.vfi)
  weights = export_weights(workdir, trained, config)
  print(f"trained weights: {weights}", flush=True)
  if benchmarks and jax.process_index() == 0:
    res = evaluators_lib.evaluate_all(
        benchmarks, eval_variables(variables_from_state(state), config, state.vfi),
        vfi_size=config.teacher.eval_size, metadata={"backbone": config.model.backbone},
        progress=False)
    metrics_lib.dump_json(evaluators_lib.summarize(res), os.path.join(workdir, BENCHMARKS_FILE))
    for key, acc in res.items():
      print(f"{key}: " + ", ".join(f"{k} {v:.3f}" for k, v in acc.means().items()), flush=True)
  if evaluator is None:
    return {}

  # Final table: the trained model next to the two baselines.
  print(f"\nevaluating on the held-out {config.data.test_split!r} split: its "
        f"{len(evaluator.gts)} interior frames (a frame is scored when it has a previous and a "
        "next one, which the multi-frame model needs) ...", flush=True)
  disps = last_eval.get(int(jax.device_get(state.step)))  # the end-of-training evaluation's
  if disps is None:
    disps = evaluator.disparities(eval_variables(variables_from_state(state), config, state.vfi))
  results = {"single-frame (trained)": evaluator.score(disps["disp"]),
             "multi-frame (trained)": evaluator.score(disps["disp_mf"])}
  nets = trainer.build_networks(config)
  fresh = nets.init(jax.random.split(jax.random.PRNGKey(config.seed))[0], config.data.height,
                    config.data.width)
  fresh = eval_variables({k: v for k, v in fresh.items() if k != "vfi"}, config, state.vfi)
  results["single-frame (untrained)"] = evaluator.score(
      evaluator.disparities(fresh, "single")["disp"])
  constant = np.full((len(evaluator.gts), config.data.height, config.data.width), 0.5, np.float32)
  results["constant depth"] = evaluator.score(constant)
  if evaluator.regions is not None:
    for region in REGIONS:
      for name, disp in (("single-frame", disps["disp"]), ("multi-frame", disps["disp_mf"]),
                         ("constant depth", constant)):
        results[f"{name}, {region}"] = evaluator.score(disp, region)
  summary = {name: acc.to_json() for name, acc in results.items()}
  by_depth = evaluator.by_depth(disps)
  print(format_table(summary) + format_by_depth(by_depth), flush=True)
  if jax.process_index() == 0:
    metrics_lib.dump_json(summary, os.path.join(workdir, RESULTS_FILE))
    metrics_lib.dump_json(by_depth, os.path.join(workdir, DEPTH_BINS_FILE))
    write_pictures(workdir, evaluator, disps, config.evals.num_vis)
    plot_losses(workdir)
  return summary
