"""Camera intrinsics: the one place that scales, pads and inverts them.

Conventions (docs/conventions.md §1):

* ``K``: ``[..., 3, 3]`` float32 **pixel** intrinsics ``[[fx, 0, cx], [0, fy,
  cy], [0, 0, 1]]`` of an image of the network size H×W, pixel centres at
  integer coordinates (as ``warp`` and ``geometry``).
* Normalised intrinsics: row 0 divided by the image width and row 1 by its
  height, as the official loaders store ``K`` (KITTI's
  ``[[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]``). Pixel intrinsics at H×W are
  ``diag(W, H, 1)·K_norm``.
* The official code's 4×4 form ``[[K, 0], [0, 1]]`` and its inverse, which the
  reference dataset computes on the host with ``np.linalg.pinv`` in float32;
  the device's pinv differs from it by ~2e-7, which moves the photometric terms
  by ~1e-5, so the host batch carries numpy's (``inverse_4x4``) and the step
  prefers it (``device_4x4`` otherwise).
"""

from typing import Tuple

import jax
import jax.numpy as jnp
import numpy as np


def to_pixels(k_norm: np.ndarray, height: int, width: int) -> np.ndarray:
  """``[..., 3, 3]`` (or ``[..., 4, 4]``) normalised K → pixel K at H×W (float32, host).

  Row 0 is multiplied by W and row 1 by H (not W − 1, H − 1), in float32, as
  the reference dataset scales its ``K``.
  """
  k = np.array(k_norm, np.float32, copy=True)
  k[..., 0, :] *= np.float32(width)
  k[..., 1, :] *= np.float32(height)
  return k


def as_4x4(k3: np.ndarray) -> np.ndarray:
  """``[..., 3, 3]`` → ``[..., 4, 4]`` float32 ``[[K, 0], [0, 1]]`` (host)."""
  k3 = np.asarray(k3, np.float32)
  k4 = np.zeros(k3.shape[:-2] + (4, 4), np.float32)
  k4[..., :3, :3] = k3[..., :3, :3]
  k4[..., 3, 3] = 1.0
  return k4


def inverse_4x4(k3: np.ndarray) -> np.ndarray:
  """``[..., 3, 3]`` pixel K → ``[..., 4, 4]`` K⁻¹ exactly as the official dataset computes it.

  ``np.linalg.pinv`` of the float32 ``as_4x4(K)``. A K that is not finite (a
  split without intrinsics) gives an all-NaN inverse.
  """
  k4 = as_4x4(k3)
  finite = np.all(np.isfinite(k4), axis=(-2, -1), keepdims=True)
  inv = np.linalg.pinv(np.where(finite, k4, np.eye(4, dtype=np.float32))).astype(np.float32)
  return np.where(finite, inv, np.float32(np.nan))


def device_4x4(k3: jax.Array) -> Tuple[jax.Array, jax.Array]:
  """``[B, 3, 3]`` pixel K → (K, K⁻¹) as ``[B, 4, 4]`` on the device (``jnp.linalg.pinv``)."""
  b = k3.shape[0]
  k = jnp.tile(jnp.eye(4, dtype=jnp.float32), (b, 1, 1)).at[:, :3, :3].set(k3.astype(jnp.float32))
  return k, jnp.linalg.pinv(k)
