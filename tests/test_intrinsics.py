"""The intrinsics helpers: scaling, the 4×4 form and its host and device inverses."""

import jax.numpy as jnp
import numpy as np

from mono_vifi_jax import intrinsics

K_KITTI = np.array([[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]], np.float32)


def test_to_pixels_scales_rows_by_width_and_height():
  k = intrinsics.to_pixels(K_KITTI, 192, 640)
  np.testing.assert_allclose(k, [[0.58 * 640, 0, 320], [0, 1.92 * 192, 96], [0, 0, 1]], rtol=1e-6)
  assert k.dtype == np.float32
  # Batched and 4x4 inputs: the same rows scaled, the rest untouched.
  k4 = intrinsics.to_pixels(np.stack([np.eye(4, dtype=np.float32)] * 2), 10, 20)
  np.testing.assert_array_equal(k4[:, 0, 0], 20)
  np.testing.assert_array_equal(k4[:, 1, 1], 10)
  np.testing.assert_array_equal(k4[:, 3], [[0, 0, 0, 1]] * 2)


def test_inverse_is_numpy_pinv_of_the_4x4_form_batched_or_not():
  rng = np.random.default_rng(0)
  ks = np.stack([intrinsics.to_pixels(K_KITTI * rng.uniform(0.8, 1.2), 192, 640) for _ in range(5)])
  inv = intrinsics.inverse_4x4(ks)
  assert inv.shape == (5, 4, 4) and inv.dtype == np.float32
  for k, got in zip(ks, inv):
    want = np.eye(4, dtype=np.float32)
    want[:3, :3] = k
    np.testing.assert_array_equal(got, np.linalg.pinv(want))  # bit for bit, as the reference
    np.testing.assert_array_equal(intrinsics.inverse_4x4(k), got)
  np.testing.assert_allclose(inv @ intrinsics.as_4x4(ks), np.broadcast_to(np.eye(4), (5, 4, 4)),
                             atol=1e-5)
  # A frame without intrinsics (NaN K) gets an all-NaN inverse, not an error.
  bad = intrinsics.inverse_4x4(np.stack([ks[0], np.full((3, 3), np.nan, np.float32)]))
  assert np.all(np.isfinite(bad[0])) and np.all(np.isnan(bad[1]))


def test_device_inverse_agrees_with_the_host_one():
  k3 = intrinsics.to_pixels(np.stack([K_KITTI] * 2), 192, 640)
  k, inv = intrinsics.device_4x4(jnp.asarray(k3))
  np.testing.assert_array_equal(np.asarray(k), intrinsics.as_4x4(k3))
  np.testing.assert_allclose(np.asarray(inv), intrinsics.inverse_4x4(k3), rtol=1e-5, atol=1e-7)
