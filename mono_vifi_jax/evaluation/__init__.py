"""Evaluation: depth metrics, the benchmark protocols and the jitted predictor.

* ``metrics``: ``compute_depth_errors``, ``lower_median`` (torch.median), median
  scaling and ``MetricAccumulator`` (NumPy, host).
* ``protocols``: one pure function per benchmark (KITTI Eigen / benchmark,
  Cityscapes, Make3D, synthetic and folders) from a sigmoid disparity and GT.
* ``predictor``: ``Predictor`` builds single- and multi-frame predict
  functions from converted or trained weights (imported lazily: it pulls in
  JAX and the networks).
* ``sources``: the evaluation samples (synthetic world rendered or from its
  TFDS build, frame stores), their keys, shapes and units.
* ``evaluators``: one ``Evaluator`` per benchmark (registry ``EVALUATORS``),
  each with its default split, protocol and source; ``evaluate(predictor or
  variables)`` → ``{"<table>/<model>": MetricAccumulator}``, callable again and
  again; ``parse_spec`` / ``build_evaluators`` for ``"kitti_eigen=DIR,synthetic"``.
* ``metric_scale``, ``streaming``, ``inputs``: metric depth from the camera
  height, frame-by-frame video prediction, image/video/intrinsics readers.
"""

from mono_vifi_jax.evaluation import metrics, protocols
from mono_vifi_jax.evaluation.metrics import (METRIC_NAMES, MetricAccumulator, compute_depth_errors,
                                              format_table, lower_median, median_scale)
from mono_vifi_jax.evaluation.protocols import PROTOCOLS, evaluate_split, get_protocol

__all__ = ["metrics", "protocols", "METRIC_NAMES", "MetricAccumulator", "compute_depth_errors",
           "format_table", "lower_median", "median_scale", "PROTOCOLS", "evaluate_split",
           "get_protocol"]
