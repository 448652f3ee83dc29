"""DepthDecoder against a PyTorch monodepth2 decoder written here from primitives.

The reference keeps monodepth2's module tree (``decoder`` ModuleList of
ConvBlock{conv: Conv3x3{pad, conv}}, ``decoder.10`` a bare Conv3x3) so its
state dict has Mono-ViFI's ``depth`` key layout. Errors are relative to the
largest magnitude of the reference: max|jax − torch| / max|torch|.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn as tnn

from mono_vifi_jax import weights
from mono_vifi_jax.models.depth_decoder import DepthDecoder

B, H, W = 2, 64, 192
REL_TOL = 1e-5
NUM_CH_ENC = (64, 64, 128, 256, 512)
NUM_CH_DEC = (16, 32, 64, 128, 256)


class TorchConv3x3(tnn.Module):

  def __init__(self, cin, cout):
    super().__init__()
    self.pad = tnn.ReflectionPad2d(1)
    self.conv = tnn.Conv2d(cin, cout, 3)

  def forward(self, x):
    return self.conv(self.pad(x))


class TorchConvBlock(tnn.Module):

  def __init__(self, cin, cout):
    super().__init__()
    self.conv = TorchConv3x3(cin, cout)
    self.nonlin = tnn.ELU()

  def forward(self, x):
    return self.nonlin(self.conv(x))


class TorchDepthDecoder(tnn.Module):
  """monodepth2's decoder with scales=[0]."""

  def __init__(self):
    super().__init__()
    blocks = []
    for i in range(4, -1, -1):
      cin = NUM_CH_ENC[-1] if i == 4 else NUM_CH_DEC[i + 1]
      blocks.append(TorchConvBlock(cin, NUM_CH_DEC[i]))
      cin = NUM_CH_DEC[i] + (NUM_CH_ENC[i - 1] if i > 0 else 0)
      blocks.append(TorchConvBlock(cin, NUM_CH_DEC[i]))
    blocks.append(TorchConv3x3(NUM_CH_DEC[0], 1))
    self.decoder = tnn.ModuleList(blocks)

  def forward(self, feats):
    x = feats[-1]
    for k, i in enumerate(range(4, -1, -1)):
      x = F.interpolate(self.decoder[2 * k](x), scale_factor=2, mode="nearest")
      if i > 0:
        x = torch.cat([x, feats[i - 1]], 1)
      x = self.decoder[2 * k + 1](x)
    return torch.sigmoid(self.decoder[10](x))


def torch_features(seed=1):
  g = torch.Generator().manual_seed(seed)
  # Non-negative like the encoder's post-ReLU features.
  return [torch.rand(B, c, H // 2 ** (i + 1), W // 2 ** (i + 1), generator=g)
          for i, c in enumerate(NUM_CH_ENC)]


def nhwc(t):
  return t.detach().numpy().transpose(0, 2, 3, 1)


def rel_err(got, want):
  got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
  return float(np.max(np.abs(got - want)) / np.max(np.abs(want)))


def template():
  feats = [jax.ShapeDtypeStruct((1, H // 2 ** (i + 1), W // 2 ** (i + 1), c), jnp.float32)
           for i, c in enumerate(NUM_CH_ENC)]
  return jax.eval_shape(lambda f: DepthDecoder().init(jax.random.PRNGKey(0), f), feats)


@functools.cache
def jitted_apply():
  return jax.jit(DepthDecoder().apply)


def test_matches_torch():
  torch.manual_seed(0)
  model = TorchDepthDecoder()
  feats = torch_features()
  with torch.no_grad():
    want = nhwc(model(feats))
  variables = weights.torch_to_flax(model.state_dict(), template(), what="depth")
  got = jitted_apply()(variables, [jnp.asarray(nhwc(f)) for f in feats])
  assert got.shape == (B, H, W, 1) and got.dtype == jnp.float32
  assert rel_err(got, want) <= REL_TOL
  # Sigmoid output: strictly inside (0, 1) and not constant.
  assert 0 < float(got.min()) < float(got.max()) < 1


def test_key_layout_and_channels():
  zeros = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), template())
  flat = weights.flax_to_torch(zeros)
  want = {f"decoder.{i}.conv.conv.{leaf}" for i in range(10) for leaf in ("weight", "bias")}
  want |= {"decoder.10.conv.weight", "decoder.10.conv.bias"}
  assert set(flat) == want
  assert set(flat) == set(TorchDepthDecoder().state_dict())
  # Input channels of upconv(i, 1), i = 4..0: dec[i] + enc[i-1].
  assert [flat[f"decoder.{2 * k + 1}.conv.conv.weight"].shape[1] for k in range(5)] == [
      512, 256, 128, 96, 16]
  assert flat["decoder.10.conv.weight"].shape == (1, 16, 3, 3)


def test_round_trip_and_parameter_count():
  torch.manual_seed(0)
  sd = {k: v.numpy().copy() for k, v in TorchDepthDecoder().state_dict().items()}
  back = weights.flax_to_torch(weights.torch_to_flax(sd, template()))
  assert set(back) == set(sd)
  for k, v in sd.items():
    np.testing.assert_array_equal(back[k], v, err_msg=k)
  count = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(template()))
  assert count == sum(v.size for v in sd.values()) == 3_150_705


def test_rejects_wrong_feature_channels():
  feats = [jax.ShapeDtypeStruct((1, 32 // 2 ** (i + 1), 32 // 2 ** (i + 1), 8), jnp.float32)
           for i in range(5)]
  with pytest.raises(ValueError, match="feature channels"):
    jax.eval_shape(lambda f: DepthDecoder().init(jax.random.PRNGKey(0), f), feats)
