"""Evaluation: depth metrics, the benchmark protocols and the jitted predictor.

* ``metrics``: ``compute_depth_errors``, ``lower_median`` (torch.median), median
  scaling and ``MetricAccumulator`` (NumPy, host).
* ``protocols``: one pure function per benchmark (KITTI Eigen / benchmark,
  Cityscapes, Make3D, synthetic and folders) from a sigmoid disparity and GT.
* ``predictor``: ``Predictor`` builds single- and multi-frame predict
  functions from converted or trained weights (imported lazily: it pulls in
  JAX and the networks).
"""

from mono_vifi_jax.evaluation import metrics, protocols
from mono_vifi_jax.evaluation.metrics import (METRIC_NAMES, MetricAccumulator, compute_depth_errors,
                                              format_table, lower_median, median_scale)
from mono_vifi_jax.evaluation.protocols import PROTOCOLS, evaluate_split, get_protocol

__all__ = ["metrics", "protocols", "METRIC_NAMES", "MetricAccumulator", "compute_depth_errors",
           "format_table", "lower_median", "median_scale", "PROTOCOLS", "evaluate_split",
           "get_protocol"]
