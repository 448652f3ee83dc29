"""Helpers for comparing against PyTorch (an optional test dependency)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
F = torch.nn.functional


def to_nchw(x: np.ndarray) -> "torch.Tensor":
  return torch.from_numpy(np.ascontiguousarray(x)).permute(0, 3, 1, 2)


def to_nhwc(t: "torch.Tensor") -> np.ndarray:
  return t.detach().permute(0, 2, 3, 1).numpy()


def max_rel_err(a, b) -> float:
  """max |a − b| / max |b| (robust to values near zero)."""
  a = np.asarray(a, np.float64)
  b = np.asarray(b, np.float64)
  return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12))
