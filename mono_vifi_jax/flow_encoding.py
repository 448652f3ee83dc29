"""Fourier (positional) encoding of optical flow for the multi-frame fusion module.

The official ``Embedder`` concatenates, on the channel axis, the flow itself and
``sin``/``cos`` of the flow times frequencies ``2^0, 2^1, ..., 2^(L-1)``
(log-spaced, ``L = num_freqs``). The channel order is frequency-major, then
function (sin before cos), then flow component::

  [fx, fy, sin(1 fx), sin(1 fy), cos(1 fx), cos(1 fy), sin(2 fx), ..., cos(2^(L-1) fy)]

which is 2 + 4 L = 42 channels for the default L = 10. The official code has no
pi factor (NeRF write-ups, and the paper, multiply the frequencies by pi); the
default follows the code, since that is what the released checkpoints expect.
"""

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

NUM_FREQS = 10


def encoded_channels(num_freqs: int = NUM_FREQS, include_input: bool = True,
                     in_ch: int = 2) -> int:
  """Channel count of ``fourier_encode``: ``in_ch * (include_input + 2 * num_freqs)``."""
  return in_ch * (int(include_input) + 2 * num_freqs)


def frequencies(num_freqs: int = NUM_FREQS, use_pi: bool = False) -> np.ndarray:
  """``2 ** linspace(0, num_freqs - 1, num_freqs)`` (times pi if ``use_pi``), float32."""
  freqs = 2.0 ** np.linspace(0.0, num_freqs - 1.0, num_freqs)
  if use_pi:
    freqs = freqs * np.pi
  return freqs.astype(np.float32)


def fourier_encode(flow: Array, num_freqs: int = NUM_FREQS, include_input: bool = True,
                   use_pi: bool = False) -> Array:
  """Encodes each flow component with sines and cosines of octave frequencies.

  Args:
    flow: ``[..., 2]`` flow in pixels, ``(x, y)`` on the last axis (channels last;
      any number of components works).
    num_freqs: number of frequencies ``L``; the highest is ``2^(L-1)``.
    include_input: put the raw flow first.
    use_pi: multiply the frequencies by pi (the paper's formula); False matches the
      official code and checkpoints.

  Returns:
    ``[..., encoded_channels(num_freqs, include_input, flow.shape[-1])]``, in the
    channel order of the module docstring.
  """
  flow = jnp.asarray(flow)
  if not jnp.issubdtype(flow.dtype, jnp.floating):
    flow = flow.astype(jnp.float32)
  freqs = jnp.asarray(frequencies(num_freqs, use_pi), flow.dtype)
  # [..., L, C]: the argument of every periodic term, one row per frequency.
  args = flow[..., None, :] * freqs[:, None]
  # [..., L, 2, C] -> [..., L * 2 * C]: frequency-major, then sin/cos, then component.
  periodic = jnp.stack([jnp.sin(args), jnp.cos(args)], axis=-2)
  periodic = periodic.reshape(flow.shape[:-1] + (-1,))
  if include_input:
    return jnp.concatenate([flow, periodic], axis=-1)
  return periodic
