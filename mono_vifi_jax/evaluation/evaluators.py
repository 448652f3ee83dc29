"""One evaluator per benchmark: its samples, split and protocol, callable again and again.

An ``Evaluator`` is built from plain arguments (a data directory, a split, a GT
file, the network size, how many images) and checks its data at once (a
directory that is no store, a split it lacks, GT that does not match raise
``DataError`` before anything is predicted). ``evaluate(predictor or
variables)`` predicts and scores every sample and returns ``{table key:
MetricAccumulator}``; it can be called repeatedly (during training), and reads
the samples only once when they fit in ``CACHE_BYTES``.

=================  ===================  ===============  =======================================
name               protocol             default split    samples (``sources``)
=================  ===================  ===============  =======================================
``synthetic``      ``synthetic``        ``test``         rendered at the network size without a
                                                         data dir, else a ``synthetic_tfds``
                                                         build; also the ``static`` and
                                                         ``dynamic`` region tables
``kitti_eigen``    ``kitti_eigen``      ``eigen``        frame store (``data.kitti``)
``kitti_benchmark`` ``kitti_benchmark`` ``eigen_benchmark`` frame store (``data.kitti``)
``cityscapes``     ``cityscapes``       ``test``         frame store (``data.cityscapes``)
``make3d``         ``make3d``           ``test``         frame store (``data.make3d``)
``folder``         ``folder``           ``test`` or the  frame store (``data.folder``)
                                        only split
=================  ===================  ===============  =======================================

Table keys are ``"<table>/<model>"``: ``<table>`` is the benchmark's name, or
``<name>/static``, ``<name>/dynamic`` (where samples have regions: the synthetic
world, rendered, built or in a store) and ``<name>/metric``
(with ``camera_height``: each image scaled by its own ground-plane fit instead
of median scaling); ``<model>`` is ``single`` or ``multi``. Each accumulator's
``name`` is its key. ``table_and_model`` splits a key; ``summarize`` turns the
results into ``results.json``'s tables; ``flat_means`` into ``{key/metric:
mean}`` for a training log.

A compact spec string names the benchmarks a training run evaluates on::

  "kitti_eigen=/stores/kitti,cityscapes=/stores/cs,synthetic"

``parse_spec`` reads it into ``[(name, data_dir or None)]`` and
``build_evaluators`` into evaluators.
"""

import os
import sys
from typing import (Any, ClassVar, Dict, Iterable, Iterator, List, Mapping, Optional, Sequence,
                    Tuple, Type, Union)

import numpy as np
from tqdm import tqdm

from mono_vifi_jax import visualize
from mono_vifi_jax.evaluation import metric_scale, metrics, protocols, sources
from mono_vifi_jax.evaluation.sources import Sample

MODEL_OF_OUTPUT = {"disp": "single", "disp_mf": "multi"}
# Samples are read once and kept (frames, GT) when they take at most this much memory.
CACHE_BYTES = 1 << 30


# ----------------------------------------------------------------------------
# Scoring
# ----------------------------------------------------------------------------

def _chunks(items: Iterable[Sample], size: int) -> Iterator[List[Sample]]:
  chunk = []
  for item in items:
    chunk.append(item)
    if len(chunk) == size:
      yield chunk
      chunk = []
  if chunk:
    yield chunk


def table_and_model(key: str) -> Tuple[str, str]:
  """``"kitti_eigen/metric/single"`` → ``("kitti_eigen/metric", "single")``."""
  table, _, model = key.rpartition("/")
  return table, model


def vis_error(protocol: str, disp: np.ndarray, gt: np.ndarray, ratio: Optional[float],
              scale: Optional[float], align_corners: bool) -> np.ndarray:
  """Abs-Rel map ``[H, W]`` at the GT size, of the prediction as the protocol scales it.

  Args:
    protocol: a ``protocols.PROTOCOLS`` name (Make3D resizes nearest and caps
      at 70 m; the others resize the scaled disparity bilinear, 1e-3–80 m).
    disp: ``[h, w]`` sigmoid disparity at the network size.
    gt: ``[H, W]`` GT depth in metres.
    ratio: the image's median ratio, used when ``scale`` is None (1 if None too).
    scale: a fixed scale.
    align_corners: the bilinear resize's convention.
  """
  scaled, depth = protocols.disp_to_depth(disp)
  if protocol == "make3d":
    pred = protocols.resize_nearest(depth, gt.shape)
    cap, floor = protocols.MAKE3D_MAX_DEPTH, 0.0
  else:
    pred = 1.0 / protocols.resize_bilinear(scaled, gt.shape, align_corners)
    cap, floor = protocols.KITTI_MAX_DEPTH, protocols.KITTI_MIN_DEPTH
  factor = scale if scale is not None else (ratio if ratio is not None else 1.0)
  pred = np.clip(pred * factor, floor, cap)
  return visualize.abs_rel_map(gt, pred, mask=(gt > floor) & (gt < cap))


def write_vis(out_dir: str, tag: str, sample: Sample, disp: np.ndarray, err: np.ndarray) -> None:
  """``<tag>_disp.png`` (coloured disparity), ``<tag>_error.png`` and ``<tag>_panel.png``."""
  disp_png = visualize.colorize_disparity(protocols.disp_to_depth(disp)[0])
  err_png = visualize.colorize_error(err)
  visualize.save_png(os.path.join(out_dir, f"{tag}_disp.png"), disp_png)
  visualize.save_png(os.path.join(out_dir, f"{tag}_error.png"), err_png)
  image = sample["frames"][1]
  width = visualize.to_uint8_image(image).shape[1]
  visualize.save_png(os.path.join(out_dir, f"{tag}_panel.png"), visualize.panels([
      visualize.titled(image, "input frame"),
      visualize.titled(disp_png, "predicted disparity"),
      visualize.titled(err_png, "Abs Rel error"),
      visualize.depth_colorbar(width), visualize.error_colorbar(width)], axis=0, gap=2))


def metric_result(fn, disp: np.ndarray, gt: np.ndarray, K: np.ndarray, camera_height: float,
                  **kw) -> Tuple[metric_scale.MetricScale, Optional[protocols.Result]]:
  """Scores one prediction with its own ground-plane scale instead of median scaling.

  Args:
    fn: a protocol function (``protocols.get_protocol``).
    disp: ``[h, w]`` sigmoid disparity at the network size.
    gt: the GT depth, as the protocol takes it.
    K: ``[3, 3]`` pixel intrinsics at ``[h, w]``.
    camera_height: metres.
    **kw: protocol options (``align_corners``); ``scale`` is replaced.

  Returns:
    ``(fit, result)``: the ``MetricScale`` of the depth ``1 / scaled disparity``
    and the protocol's result with ``scale=fit.scale``; ``result`` is None when
    the fit failed (or no pixel is valid).
  """
  fit = metric_scale.scale_from_camera_height(protocols.disp_to_depth(disp)[1], K, camera_height)
  if not fit.ok:
    return fit, None
  return fit, fn(disp, gt, **{**kw, "scale": fit.scale})


def evaluate_samples(predictor, name: str, protocol: str, samples: Iterable[Sample], total: int,
                     *, scale: Optional[float] = None, align_corners: bool = True,
                     ratio_from: str = "region", num_vis: int = 0, vis_dir: Optional[str] = None,
                     camera_height: Optional[float] = None,
                     intrinsics: Optional[np.ndarray] = None,
                     progress: bool = True) -> Dict[str, metrics.MetricAccumulator]:
  """Predicts and scores every sample; returns ``{"<table>/<model>": accumulator}``.

  Args:
    predictor: a ``Predictor`` (or any object with ``batch_size`` and
      ``predict([N, 3, h, w, 3]) -> {"disp" and/or "disp_mf": [N, h, w]}``).
    name: the main table's name (the benchmark's).
    protocol: the ``protocols.PROTOCOLS`` name that scores each image.
    samples: ``sources`` samples.
    total: their number (the progress bar's length).
    scale: a fixed scale instead of median scaling.
    align_corners: the protocol's bilinear resize (not Make3D's).
    ratio_from: the region tables' median ratio (``protocols.RATIO_FROM``).
    num_vis: pictures of the first ``num_vis`` samples go to ``vis_dir``
      (``<name>_<model>_<sample>_{disp,error,panel}.png``) when it is set.
    vis_dir: an existing directory, or None for no pictures.
    camera_height: metres; also the table ``<name>/metric``, each image scaled
      by ``metric_result`` (the sample's ``K``, else ``intrinsics``). Its
      entries carry the fit (``fit_*``) and the main table's ratio and Abs Rel
      of the image (``median_ratio``, ``median_abs_rel``); frames whose fit
      failed are in its ``skipped`` list as dicts with ``fit_reason``.
    intrinsics: ``[3, 3]`` pixel K at the network size for samples without one.
    progress: a progress bar on stderr.

  Returns:
    the accumulators, in the order their tables first appear (per model: the
    main table, the regions, the metric table); entry ``index`` = sample number.
  """
  fn = protocols.get_protocol(protocol)
  kw: Dict[str, Any] = {"scale": scale}
  if protocol != "make3d":
    kw["align_corners"] = align_corners
  if vis_dir is not None and num_vis > 0:
    os.makedirs(vis_dir, exist_ok=True)
  accs: Dict[str, metrics.MetricAccumulator] = {}

  def acc(table, model):
    key = f"{table}/{model}"
    if key not in accs:
      accs[key] = metrics.MetricAccumulator(key)
    return accs[key]

  done = 0
  with tqdm(total=total, desc=name, unit="img", file=sys.stderr, disable=not progress) as bar:
    for chunk in _chunks(samples, predictor.batch_size):
      out = predictor.predict(np.stack([s["frames"] for s in chunk]))
      for j, sample in enumerate(chunk):
        for key, disps in out.items():
          model = MODEL_OF_OUTPUT[key]
          res = fn(disps[j], sample["depth"], **kw)
          table = acc(name, model)
          if res is None:
            table.skip(sample["name"])
          else:
            table.add(res, index=done + j, name=sample["name"])
          for region, mask in sample.get("regions", {}).items():
            r = fn(disps[j], sample["depth"], region=mask, ratio_from=ratio_from, **kw)
            t = acc(f"{name}/{region}", model)
            if r is None:
              t.skip(sample["name"])
            else:
              t.add(r, index=done + j, name=sample["name"])
          if camera_height is not None:
            fit, r = metric_result(fn, disps[j], sample["depth"], sample.get("K", intrinsics),
                                   camera_height, **kw)
            info = {f"fit_{k}": v for k, v in fit.to_dict().items() if k != "camera_height"}
            t = acc(f"{name}/metric", model)
            if not fit.ok:
              t.skip({"name": sample["name"], **info})
            elif r is None:
              t.skip(sample["name"])
            else:
              t.add(r, index=done + j, name=sample["name"],
                    median_ratio=None if res is None else res["ratio"],
                    median_abs_rel=None if res is None else res["abs_rel"], **info)
          if vis_dir is not None and done + j < num_vis:
            err = vis_error(protocol, disps[j], sample["depth"],
                            None if res is None else res["ratio"], scale, align_corners)
            write_vis(vis_dir, f"{name}_{model}_{sample['name']}", sample, disps[j], err)
      done += len(chunk)
      bar.update(len(chunk))
  return accs


# ----------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------

def sequence_of(name: str) -> str:
  """The sequence of a sample named ``<sequence>_<frame>`` (synthetic); ``"all"`` otherwise."""
  seq, sep, _ = name.rpartition("_")
  return seq if sep else "all"


def metric_summary(acc: metrics.MetricAccumulator) -> Dict[str, Any]:
  """Scale statistics of a ``<name>/metric`` table (``evaluate_samples``).

  Returns:
    ``{"scale": scale_statistics over all frames, "scale_per_sequence": {sequence:
    statistics}, "scale_over_median_ratio": {"mean", "std"}, "fit_failures":
    [{"name", "reason"}], "failed_frames": what happened to them}``.
  """
  failures = [s for s in acc.skipped if isinstance(s, dict)]
  frames = [(e["name"], e["fit_scale"]) for e in acc.per_image]
  frames += [(f["name"], np.nan) for f in failures]
  by_seq: Dict[str, List[float]] = {}
  for name, value in frames:
    by_seq.setdefault(sequence_of(name), []).append(value)
  rel = np.asarray([e["fit_scale"] / e["median_ratio"] for e in acc.per_image
                    if e.get("median_ratio")], np.float64)
  return {"scale": metric_scale.scale_statistics([v for _, v in frames]),
          "scale_per_sequence": {k: metric_scale.scale_statistics(v) for k, v in by_seq.items()},
          "scale_over_median_ratio": {
              "mean": float(rel.mean()) if rel.size else np.nan,
              "std": float(rel.std(ddof=1)) if rel.size > 1 else np.nan},
          "fit_failures": [{"name": f["name"], "reason": f["fit_reason"]} for f in failures],
          "failed_frames": "excluded from the metric table (no fallback scale)"}


def format_metric_summary(summary: Mapping[str, Any], camera_height: float,
                          max_failures: int = 10) -> str:
  """The printout of ``metric_summary``: scale statistics, per sequence, and the failures."""
  lines = [f" Metric scale (camera height {camera_height:g} m) | "
           + metric_scale.format_statistics(summary["scale"])]
  rel = summary["scale_over_median_ratio"]
  if np.isfinite(rel["mean"]):
    lines.append(f" Metric scale / median ratio | mean {rel['mean']:.3f} | std {rel['std']:.3f}")
  per_seq = summary["scale_per_sequence"]
  if len(per_seq) > 1:
    for seq, stats in per_seq.items():
      lines.append(f"   sequence {seq}: {metric_scale.format_statistics(stats)}")
  failures = summary["fit_failures"]
  for f in failures[:max_failures]:
    lines.append(f"   {f['name']}: ground-plane fit failed, frame excluded: {f['reason']}")
  if len(failures) > max_failures:
    lines.append(f"   ... {len(failures) - max_failures} more failed frames (see the JSON)")
  return "\n".join(lines)


def table_of(acc: metrics.MetricAccumulator) -> Dict[str, Any]:
  """One table of ``results.json``: ``acc.table()``, and for a metric table (name ending
  in ``/metric/<model>``) also ``metric_summary`` and ``median_abs_rel_same_images`` (the
  median-scaled Abs Rel over the images whose fit succeeded)."""
  table = acc.table()
  if table_and_model(acc.name)[0].endswith("/metric"):
    table.update(metric_summary(acc))
    same = [e["median_abs_rel"] for e in acc.per_image if e.get("median_abs_rel") is not None]
    table["median_abs_rel_same_images"] = float(np.mean(same)) if same else np.nan
  return table


def summarize(results: Mapping[str, metrics.MetricAccumulator]
              ) -> Dict[str, Dict[str, Dict[str, Any]]]:
  """``{table: {model: table_of(accumulator)}}`` of ``evaluate``'s results, in their order."""
  out: Dict[str, Dict[str, Dict[str, Any]]] = {}
  for key, acc in results.items():
    table, model = table_and_model(key)
    out.setdefault(table, {})[model] = table_of(acc)
  return out


def flat_means(results: Mapping[str, metrics.MetricAccumulator]) -> Dict[str, float]:
  """``{"<table>/<model>/<metric>": mean}`` (a training log's scalars), NaN for an empty table."""
  return {f"{key}/{k}": v for key, acc in results.items() for k, v in acc.means().items()}


# ----------------------------------------------------------------------------
# Evaluators
# ----------------------------------------------------------------------------

def _is_predictor(obj) -> bool:
  return hasattr(obj, "predict") and hasattr(obj, "batch_size") and hasattr(obj, "height")


class Evaluator:
  """The benchmark ``name``: its samples (``sources``), default split and protocol.

  Subclasses set the class attributes and ``_open``, ``_samples``, ``describe``.

  Attributes:
    name: the registry key and main table's name.
    protocol: the ``protocols.PROTOCOLS`` name.
    default_split: the split read when none is given (None: the store's ``test``
      split, else its only one).
    needs_data_dir: whether a data directory is required.
    data_dir, split, gt_file, height, width, max_images, batch_size, scale,
      align_corners, ratio_from, camera_height, cache: as given.
    num_samples: the samples the source holds (before ``max_images``).
  """

  name: ClassVar[str] = ""
  protocol: ClassVar[str] = ""
  default_split: ClassVar[Optional[str]] = None
  needs_data_dir: ClassVar[bool] = True

  def __init__(self, data_dir: Optional[str] = None, *, split: Optional[str] = None,
               gt_file: Optional[str] = None, height: Optional[int] = None,
               width: Optional[int] = None, max_images: Optional[int] = None,
               batch_size: int = 4, scale: Optional[float] = None, align_corners: bool = True,
               ratio_from: str = "region", camera_height: Optional[float] = None,
               cache: Optional[bool] = None):
    """Checks the arguments and opens the data (``DataError`` when it is unusable).

    Args:
      data_dir: a frame store (``experiments/build_dataset.py``), or for
        ``synthetic`` a ``synthetic_tfds`` build (None: rendered on the fly).
      split: the split to score (default ``default_split``).
      gt_file: a ``gt_depths.npz`` replacing the store's GT (one map per
        sample, in split order).
      height, width: the network size the samples are read at; None takes
        the predictor's at the first ``evaluate`` (then fixed).
      max_images: score only the first N samples.
      batch_size: samples decoded together, and the prediction batch when
        ``evaluate`` is given variables.
      scale: a fixed depth scale instead of median scaling (stereo: 5.4).
      align_corners: the bilinear resize of the prediction to the GT size
        (``evaluate_depth.py``: True; the official ``train.py``: False).
      ratio_from: median ratio of the region tables (``protocols.RATIO_FROM``).
      camera_height: metres; also the ``<name>/metric`` tables
        (``evaluate_samples``).
      cache: keep the samples in memory after the first ``evaluate``; None
        (default) does when they take at most ``CACHE_BYTES``.
    """
    if self.needs_data_dir and not data_dir:
      raise ValueError(f"{self.name}: needs a data directory (a frame store built by "
                       "experiments/build_dataset.py)")
    if (height is None) != (width is None):
      raise ValueError(f"{self.name}: give both height and width, or neither")
    if max_images is not None and max_images < 0:
      raise ValueError(f"{self.name}: max_images must be >= 0, got {max_images}")
    if batch_size < 1:
      raise ValueError(f"{self.name}: batch_size must be positive, got {batch_size}")
    if ratio_from not in protocols.RATIO_FROM:
      raise ValueError(f"{self.name}: ratio_from must be one of {protocols.RATIO_FROM}, got "
                       f"{ratio_from!r}")
    if camera_height is not None and not camera_height > 0:
      raise ValueError(f"{self.name}: camera_height must be a height > 0 in metres, got "
                       f"{camera_height}")
    self.data_dir = None if data_dir is None else os.fspath(data_dir)
    self.split = split
    self.gt_file = gt_file
    self.height = None if height is None else int(height)
    self.width = None if width is None else int(width)
    self.max_images = max_images
    self.batch_size = int(batch_size)
    self.scale = scale
    self.align_corners = align_corners
    self.ratio_from = ratio_from
    self.camera_height = camera_height
    self.cache = cache
    self._cached: Optional[List[Sample]] = None
    self.num_samples = self._open()

  # -- what subclasses provide ------------------------------------------------

  def _open(self) -> int:
    """Opens and checks the source; returns its number of samples."""
    raise NotImplementedError

  def _samples(self, height: int, width: int) -> Iterator[Sample]:
    """A fresh iterator over all samples (``sources``) at the network size."""
    raise NotImplementedError

  def _sample_bytes(self, height: int, width: int) -> int:
    """About how much memory one sample takes."""
    return 3 * height * width * 3 * 4 + 2 * height * width * 4

  def describe(self, height: int, width: int) -> str:
    """One line saying what is scored."""
    raise NotImplementedError

  def intrinsics(self, height: int, width: int) -> Optional[np.ndarray]:
    """``[3, 3]`` pixel K at the network size for samples that carry none (metric scale)."""
    del height, width
    return None

  # -- shared -----------------------------------------------------------------

  @property
  def total(self) -> int:
    """The number of samples scored (``max_images`` applied)."""
    return self.num_samples if self.max_images is None else min(self.num_samples, self.max_images)

  def size(self, height: Optional[int] = None, width: Optional[int] = None) -> Tuple[int, int]:
    """The network size: the evaluator's, else the given one (which then becomes its own)."""
    if self.height is None:
      if height is None or width is None:
        raise ValueError(f"{self.name}: the network size is unknown; pass height and width to "
                         "the evaluator, or evaluate a Predictor")
      self.height, self.width = int(height), int(width)
    elif height is not None and (int(height), int(width)) != (self.height, self.width):
      raise ValueError(f"{self.name}: the evaluator reads samples at {self.height}x{self.width}, "
                       f"the predictor runs at {height}x{width}")
    return self.height, self.width

  def samples(self, height: Optional[int] = None,
              width: Optional[int] = None) -> Iterable[Sample]:
    """The scored samples (the first ``total``), from memory once cached."""
    h, w = self.size(height, width)
    if self._cached is not None:
      return self._cached
    it = self._samples(h, w)
    if self.max_images is not None:
      it = (s for _, s in zip(range(self.max_images), it))
    cache = self.cache
    if cache is None:
      cache = self.total * self._sample_bytes(h, w) <= CACHE_BYTES
    if cache:
      self._cached = list(it)
      return self._cached
    return it

  def protocol_options(self) -> Dict[str, Any]:
    """The scoring options ``evaluate_samples`` takes (but the pictures)."""
    return {"scale": self.scale, "align_corners": self.align_corners,
            "ratio_from": self.ratio_from, "camera_height": self.camera_height}

  def predictor(self, predictor_or_variables, *, model: str = "both",
                vfi_size: Optional[str] = None, metadata: Optional[Mapping[str, Any]] = None,
                post_process: bool = False):
    """The given predictor, or a ``Predictor`` of ``{network: variables}`` at the evaluator's size."""
    if _is_predictor(predictor_or_variables):
      return predictor_or_variables
    from mono_vifi_jax.evaluation import predictor as predictor_lib  # pylint: disable=import-outside-toplevel
    h, w = self.size()
    return predictor_lib.Predictor(predictor_or_variables, model=model, height=h, width=w,
                                   vfi_size=vfi_size, batch_size=self.batch_size,
                                   post_process=post_process, metadata=metadata)

  def evaluate(self, predictor_or_variables, *, model: str = "both",
               vfi_size: Optional[str] = None, metadata: Optional[Mapping[str, Any]] = None,
               post_process: bool = False, num_vis: int = 0, vis_dir: Optional[str] = None,
               progress: bool = True) -> Dict[str, metrics.MetricAccumulator]:
    """Predicts and scores the samples.

    Args:
      predictor_or_variables: a ``Predictor`` (its size must be the
        evaluator's, if it has one; its ``model`` says which tables), or
        ``{network: variables}`` (host arrays, ``predictor.variables_from_state``).
      model, vfi_size, metadata, post_process: the ``Predictor`` made of
        variables (``metadata`` e.g. ``{"backbone": "resnet18"}``); ignored
        with a predictor.
      num_vis, vis_dir: pictures of the first ``num_vis`` samples
        (``evaluate_samples``).
      progress: a progress bar on stderr.

    Returns:
      ``{"<table>/<model>": MetricAccumulator}`` (module docstring).
    """
    pred = self.predictor(predictor_or_variables, model=model, vfi_size=vfi_size,
                          metadata=metadata, post_process=post_process)
    h, w = self.size(pred.height, pred.width)
    return evaluate_samples(pred, self.name, self.protocol, self.samples(h, w), self.total,
                            num_vis=num_vis, vis_dir=vis_dir,
                            intrinsics=(None if self.camera_height is None
                                        else self.intrinsics(h, w)),
                            progress=progress, **self.protocol_options())

  def __repr__(self) -> str:
    return (f"{type(self).__name__}(data_dir={self.data_dir!r}, split={self.split!r}, "
            f"size={self.height}x{self.width}, samples={self.total})")


EVALUATORS: Dict[str, Type[Evaluator]] = {}


def register(cls: Type[Evaluator]) -> Type[Evaluator]:
  """Class decorator: adds an ``Evaluator`` subclass to ``EVALUATORS`` under its ``name``."""
  if not cls.name or cls.name in EVALUATORS:
    raise ValueError(f"evaluator name {cls.name!r} is empty or taken")
  EVALUATORS[cls.name] = cls
  return cls


@register
class SyntheticEvaluator(Evaluator):
  """The synthetic world's test split, rendered on the fly or read from its TFDS build.

  Every frame of every sequence is scored (the ends with the centre frame as
  both neighbours), also on its static and dynamic pixels. Metric scale uses
  the world's intrinsics: the rendered family's, or each record's of a build.
  """

  name = "synthetic"
  protocol = "synthetic"
  default_split = "test"
  needs_data_dir = False

  def __init__(self, data_dir: Optional[str] = None, *,
               num_sequences: int = sources.SYNTHETIC_SEQUENCES,
               num_frames: int = sources.SYNTHETIC_FRAMES, seed_offset: int = 0,
               family: str = "city", **kwargs):
    """``Evaluator``'s arguments, and without ``data_dir`` the rendered split's size:
    ``num_sequences`` sequences of ``num_frames`` frames from seed
    ``TEST_SEED_OFFSET + seed_offset`` on of the world ``family`` (a
    ``synthetic.FAMILIES`` name; ``sources.synthetic_rendered``). A build's
    records carry their own world."""
    if kwargs.get("gt_file"):
      raise ValueError("synthetic: has its own ground truth; gt_file is for frame stores")
    if num_sequences < 0 or num_frames < 0:
      raise ValueError(f"synthetic: num_sequences and num_frames must be >= 0, got "
                       f"{num_sequences} and {num_frames}")
    from mono_vifi_jax.data import synthetic  # pylint: disable=import-outside-toplevel
    if data_dir is not None and family != "city":
      raise ValueError(f"synthetic: family={family!r} is for rendered sequences; the build "
                       f"{data_dir} holds its own world")
    self.world = synthetic.family(family)
    self.num_sequences, self.num_frames, self.seed_offset = num_sequences, num_frames, seed_offset
    self.family = family
    super().__init__(data_dir, **kwargs)

  def _open(self) -> int:
    if self.data_dir is None:
      return self.num_sequences * self.num_frames
    total, _ = sources.synthetic_from_tfds(self.data_dir, self.split or self.default_split)
    return total

  def _samples(self, height, width):
    if self.data_dir is None:
      return sources.synthetic_rendered(self.num_sequences, self.num_frames, height, width,
                                        self.seed_offset, family=self.family)
    return sources.synthetic_from_tfds(self.data_dir, self.split or self.default_split, height,
                                       width)[1]

  def _sample_bytes(self, height, width):
    return 3 * height * width * 3 + height * width * 6  # uint8 frames, depth, two regions

  def describe(self, height, width):
    if self.data_dir is None:
      world = "" if self.family == "city" else f"{self.family} "
      return (f" synthetic: rendering {self.num_sequences} {world}test sequences of "
              f"{self.num_frames} frames at {height}x{width}; {sources.ENDS_NOTE}")
    return f" synthetic: {self.num_samples} frames from {self.data_dir}; {sources.ENDS_NOTE}"

  def intrinsics(self, height, width):
    """The rendered family's K at ``height x width`` (samples of a build carry their own)."""
    from mono_vifi_jax.data import synthetic  # pylint: disable=import-outside-toplevel
    return synthetic.intrinsics(height, width, self.world.focal_norm)[0]


class StoreEvaluator(Evaluator):
  """A benchmark read from a frame store: frames LANCZOS-resized, GT native, K per sample."""

  def _open(self) -> int:
    self.frame_split, self.gts = sources.open_store(self.data_dir, self.split or self.default_split,
                                                    self.gt_file)
    return len(self.frame_split)

  def _samples(self, height, width):
    return sources.store_samples(self.frame_split, self.gts, height, width, self.batch_size)

  def _sample_bytes(self, height, width):
    gt = self.frame_split.depth_shape or (height, width)
    return 3 * height * width * 3 * 4 + int(np.prod(gt)) * 6 + 9 * 4  # frames, GT, two regions

  def describe(self, height, width):
    del height, width
    return f" {self.name}: {self.num_samples} samples of {self.frame_split.name}"


@register
class KittiEigenEvaluator(StoreEvaluator):
  """KITTI, Eigen split (697 images): Garg crop, 1e-3–80 m (``protocols.eval_kitti_eigen``)."""
  name = protocol = "kitti_eigen"
  default_split = "eigen"


@register
class KittiBenchmarkEvaluator(StoreEvaluator):
  """KITTI, Eigen-benchmark split (improved GT, 652 images): every pixel with GT."""
  name = protocol = "kitti_benchmark"
  default_split = "eigen_benchmark"


@register
class CityscapesEvaluator(StoreEvaluator):
  """Cityscapes test (1525 images): GT's top 75 %, ManyDepth's crop."""
  name = protocol = "cityscapes"
  default_split = "test"


@register
class Make3DEvaluator(StoreEvaluator):
  """Make3D test (134 images): nearest resize, 70 m cap, log10."""
  name = protocol = "make3d"
  default_split = "test"


@register
class FolderEvaluator(StoreEvaluator):
  """A folder store with GT: its ``test`` split, or its only split; KITTI-like mask, no crop."""
  name = protocol = "folder"
  default_split = None


BENCHMARKS = tuple(EVALUATORS)


def get_evaluator(name: str) -> Type[Evaluator]:
  """The ``Evaluator`` class registered as ``name`` (``ValueError`` naming the choices)."""
  if name not in EVALUATORS:
    raise ValueError(f"unknown benchmark {name!r}; the benchmarks are {', '.join(EVALUATORS)}")
  return EVALUATORS[name]


def make_evaluator(name: str, data_dir: Optional[str] = None, **kwargs) -> Evaluator:
  """``get_evaluator(name)(data_dir, **kwargs)``."""
  return get_evaluator(name)(data_dir, **kwargs)


# ----------------------------------------------------------------------------
# Spec strings
# ----------------------------------------------------------------------------

Spec = List[Tuple[str, Optional[str]]]


def parse_spec(spec: str, *, check_dirs: bool = True) -> Spec:
  """Reads a spec string ``"NAME[=DIR],NAME[=DIR],..."`` into ``[(name, dir or None)]``.

  Entries are separated by commas (so a directory cannot hold one), a name
  from its directory by the first ``=``; spaces around either are ignored. An
  empty or blank spec is ``[]``. ``synthetic`` alone is rendered on the fly
  (``synthetic=DIR``: a ``synthetic_tfds`` build); every other benchmark needs
  its frame store.

  Args:
    spec: e.g. ``"kitti_eigen=/stores/kitti,cityscapes=/stores/cs,synthetic"``.
    check_dirs: also require each directory to exist.

  Returns:
    the entries in order, e.g. ``[("kitti_eigen", "/stores/kitti"),
    ("cityscapes", "/stores/cs"), ("synthetic", None)]``.

  Raises:
    ValueError: naming the entry: an empty entry, an unknown benchmark, one
      listed twice, a store benchmark without a directory, a missing directory.
  """
  if not spec or not spec.strip():
    return []
  out: Spec = []
  for i, raw in enumerate(spec.split(",")):
    entry = raw.strip()
    where = f"evaluation spec {spec!r}, entry {i + 1} {entry!r}"
    if not entry:
      raise ValueError(f"evaluation spec {spec!r}: entry {i + 1} is empty (write "
                       "NAME=DIR or NAME, separated by single commas)")
    name, sep, data_dir = (p.strip() for p in entry.partition("="))
    if name not in EVALUATORS:
      raise ValueError(f"{where}: unknown benchmark {name!r}; the benchmarks are "
                       f"{', '.join(EVALUATORS)}")
    if any(n == name for n, _ in out):
      raise ValueError(f"{where}: {name} is listed twice")
    if sep and not data_dir:
      raise ValueError(f"{where}: no directory after '='")
    if not data_dir and EVALUATORS[name].needs_data_dir:
      raise ValueError(f"{where}: {name} reads a frame store; write {name}=STORE_DIR (the "
                       "directory experiments/build_dataset.py printed)")
    if data_dir and check_dirs and not os.path.isdir(data_dir):
      raise ValueError(f"{where}: no directory {data_dir!r}")
    out.append((name, data_dir or None))
  return out


def format_spec(entries: Sequence[Tuple[str, Optional[str]]]) -> str:
  """The spec string of ``[(name, dir or None)]`` (``parse_spec``'s inverse)."""
  return ",".join(name if not d else f"{name}={d}" for name, d in entries)


def build_evaluators(spec: Union[str, Sequence[Tuple[str, Optional[str]]]],
                     height: Optional[int], width: Optional[int], *,
                     splits: Optional[Mapping[str, str]] = None,
                     gt_files: Optional[Mapping[str, str]] = None,
                     per_benchmark: Optional[Mapping[str, Mapping[str, Any]]] = None,
                     **options) -> Dict[str, Evaluator]:
  """The evaluators of a spec, in its order, each with its data opened and checked.

  Args:
    spec: a spec string (``parse_spec``) or its ``[(name, dir or None)]``.
    height, width: the network size (None: each predictor's, at its first
      ``evaluate``).
    splits: ``{name: split}`` overrides of the default splits.
    gt_files: ``{name: gt_depths.npz}``.
    per_benchmark: ``{name: {argument: value}}`` for one evaluator only (e.g.
      ``{"synthetic": {"num_sequences": 2}}``).
    **options: ``Evaluator`` arguments for all (``max_images``, ``batch_size``,
      ``scale``, ``align_corners``, ``ratio_from``, ``camera_height``, ``cache``).

  Returns:
    ``{name: Evaluator}``.

  Raises:
    ValueError: a bad spec, or overrides for a benchmark the spec lacks;
      ``DataError`` (a ``ValueError``) for unusable data.
  """
  entries = parse_spec(spec) if isinstance(spec, str) else list(spec)
  names = [n for n, _ in entries]
  for what, given in (("splits", splits), ("gt_files", gt_files),
                      ("per_benchmark", per_benchmark)):
    extra = sorted(set(given or {}) - set(names))
    if extra:
      raise ValueError(f"{what} given for {extra}, which the evaluation spec "
                       f"{format_spec(entries)!r} does not list")
  out: Dict[str, Evaluator] = {}
  for name, data_dir in entries:
    kwargs = dict(options)
    if splits and name in splits:
      kwargs["split"] = splits[name]
    if gt_files and name in gt_files:
      kwargs["gt_file"] = gt_files[name]
    kwargs.update((per_benchmark or {}).get(name, {}))
    out[name] = make_evaluator(name, data_dir, height=height, width=width, **kwargs)
  return out


def evaluate_all(evaluators: Mapping[str, Evaluator], predictor_or_variables, *,
                 model: str = "both", vfi_size: Optional[str] = None,
                 metadata: Optional[Mapping[str, Any]] = None, post_process: bool = False,
                 **kwargs) -> Dict[str, metrics.MetricAccumulator]:
  """Every evaluator's ``evaluate`` merged (table keys start with the benchmark's name).

  Variables are made into one ``Predictor`` when all evaluators share a network
  size (one set of compiled functions), else one per evaluator. ``kwargs``:
  ``evaluate``'s ``num_vis``, ``vis_dir``, ``progress``.
  """
  pred = predictor_or_variables
  sizes = {(ev.height, ev.width) for ev in evaluators.values()}
  if not _is_predictor(pred) and len(sizes) == 1 and None not in next(iter(sizes)):
    pred = next(iter(evaluators.values())).predictor(
        pred, model=model, vfi_size=vfi_size, metadata=metadata, post_process=post_process)
  out: Dict[str, metrics.MetricAccumulator] = {}
  for ev in evaluators.values():
    out.update(ev.evaluate(pred, model=model, vfi_size=vfi_size, metadata=metadata,
                           post_process=post_process, **kwargs))
  return out
