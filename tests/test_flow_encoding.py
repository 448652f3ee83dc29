"""Tests for mono_vifi_jax.flow_encoding (Fourier flow embedding of the fusion module)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from mono_vifi_jax import flow_encoding as fe


def _torch_embed(flow_nchw, num_freqs=10, include_input=True):
  """PyTorch reference: the NeRF-style embedder the fusion module uses (log-sampled
  octaves, sin then cos per frequency, concatenated on dim 1, no pi)."""
  bands = 2.0 ** torch.linspace(0.0, num_freqs - 1.0, steps=num_freqs)
  pieces = [flow_nchw] if include_input else []
  for freq in bands:
    for fn in (torch.sin, torch.cos):
      pieces.append(fn(flow_nchw * freq))
  return torch.cat(pieces, 1)


def test_encoded_channels():
  assert fe.encoded_channels() == 42
  assert fe.encoded_channels(10, include_input=False) == 40
  assert fe.encoded_channels(4, True, in_ch=3) == 27
  assert fe.fourier_encode(jnp.zeros((3, 2))).shape == (3, 42)
  assert fe.fourier_encode(jnp.zeros((1, 4, 5, 2)), 4, include_input=False).shape == (1, 4, 5, 16)


def test_frequencies_are_octaves():
  np.testing.assert_array_equal(fe.frequencies(), 2.0 ** np.arange(10, dtype=np.float32))
  np.testing.assert_allclose(fe.frequencies(3, use_pi=True), np.pi * np.array([1.0, 2.0, 4.0]),
                             rtol=1e-7)


def test_hand_computed_channel_order():
  # float32-representable inputs, so the float64 expectation sees the same arguments.
  fx, fy = float(np.float32(0.3)), float(np.float32(-1.7))
  out = np.asarray(fe.fourier_encode(jnp.array([fx, fy], jnp.float32)))
  expected = [fx, fy]
  for k in range(10):
    f = 2.0 ** k
    expected += [np.sin(f * fx), np.sin(f * fy), np.cos(f * fx), np.cos(f * fy)]
  np.testing.assert_allclose(out, np.array(expected), atol=2e-6)
  # Spot checks by index: channel 2 + 4k + {0: sin fx, 1: sin fy, 2: cos fx, 3: cos fy}.
  np.testing.assert_allclose(out[2 + 4 * 3 + 3], np.cos(8.0 * fy), atol=1e-6)
  np.testing.assert_allclose(out[41], np.cos(512.0 * fy), atol=1e-6)


def test_zero_flow_embeds_to_zeros_and_ones():
  out = np.asarray(fe.fourier_encode(jnp.zeros((2, 3, 4, 2))))
  expected = np.array([0.0, 0.0] + [0.0, 0.0, 1.0, 1.0] * 10, np.float32)
  np.testing.assert_array_equal(out, np.broadcast_to(expected, out.shape))


def test_use_pi_variant():
  flow = np.array([[0.125, -0.4]], np.float32)
  out = np.asarray(fe.fourier_encode(jnp.asarray(flow), num_freqs=3, use_pi=True))
  f = np.pi * np.array([1.0, 2.0, 4.0])
  expected = [0.125, -0.4]
  for q in f:
    expected += [np.sin(q * 0.125), np.sin(q * -0.4), np.cos(q * 0.125), np.cos(q * -0.4)]
  np.testing.assert_allclose(out[0], np.array(expected), atol=2e-6)


@pytest.mark.parametrize("include_input", [True, False])
def test_matches_torch_embedder(include_input):
  rng = np.random.default_rng(0)
  flow = (rng.standard_normal((2, 2, 8, 12)) * 20.0).astype(np.float32)  # NCHW, pixels
  ref = _torch_embed(torch.from_numpy(flow), include_input=include_input).numpy()
  out = fe.fourier_encode(jnp.asarray(flow.transpose(0, 2, 3, 1)), include_input=include_input)
  out = np.asarray(out).transpose(0, 3, 1, 2)
  assert out.shape == ref.shape
  assert np.abs(out - ref).max() <= 1e-6


def test_jit_and_vmap():
  rng = np.random.default_rng(1)
  flow = jnp.asarray(rng.standard_normal((3, 2, 4, 5, 2)).astype(np.float32))
  eager = fe.fourier_encode(flow)
  jitted = jax.jit(fe.fourier_encode, static_argnames=("num_freqs", "include_input", "use_pi"))
  np.testing.assert_allclose(jitted(flow), eager, atol=1e-6)
  np.testing.assert_allclose(jax.vmap(fe.fourier_encode)(flow), eager, atol=1e-6)
  assert eager.dtype == jnp.float32
