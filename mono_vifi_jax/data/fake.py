"""A random training batch with every key of the pipeline (benchmarks, tests, smoke runs)."""

from typing import Dict

import numpy as np

from mono_vifi_jax import intrinsics
from mono_vifi_jax.data import affine_params


def random_batch(height: int, width: int, batch_size: int, seed: int = 0) -> Dict[str, np.ndarray]:
  """Random smooth frames (8×8 blocks) plus KITTI-like K and sampled affine entries.

  The keys, shapes and dtypes are those of ``data.batching.TrainPipeline``'s
  training batches (see ``mono_vifi_jax.mono_vifi``), so a step compiled on it
  runs on real batches too.
  """
  rng = np.random.default_rng(seed)
  h, w = height, width
  coarse = rng.random((batch_size, 3, h // 8 + 1, w // 8 + 1, 3)).astype(np.float32)
  frames = np.repeat(np.repeat(coarse, 8, axis=2), 8, axis=3)[:, :, :h, :w]
  k3 = np.tile(np.array([[0.58 * w, 0, 0.5 * w], [0, 1.92 * h, 0.5 * h], [0, 0, 1]], np.float32),
               (batch_size, 1, 1))
  params = affine_params.sample_affine_params(rng, batch_size, h, w)
  entries = affine_params.host_affine_entries(params, k3, h, w)
  aug = np.clip(frames * 1.1 - 0.02, 0.0, 1.0).astype(np.float32)
  inv_k = intrinsics.inverse_4x4(k3)
  return dict(frames=frames, frames_aug=aug, frames_affine=frames[:, :, ::-1].copy(),
              frame_affine_aug=aug[:, 1, ::-1].copy(), K=k3, inv_K=inv_k, **entries)
