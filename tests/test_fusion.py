"""The multi-frame fusion module against a PyTorch reference written here from torch primitives.

The reference keeps the official layout (``fusion_conv.<k>.conv.conv.*`` with
the ModuleList built from the deepest level) and dataflow: progressively halved
embedding flows, directly resized warping flows, a zero-flow centre branch and a
mask that weights the previous frame.
"""

import functools
import math

import jax
import numpy as np
import pytest
from torch_modules import (TConvBlock1x1, assert_close, assert_state_dict_equal,
                           random_biases_and_slopes, state_dict_np, t_bilinear, t_warp)
from torch_ref import to_nchw, to_nhwc, torch

from mono_vifi_jax import weights
from mono_vifi_jax.models import fusion

LITEMONO_NUM_CH_ENC = (48, 80, 128)


tnn = torch.nn

# ----------------------------------------------------------------------------- torch reference


def t_embed(x, num_freqs=10, use_pi=False):
  """[x, sin(f1 x), cos(f1 x), sin(f2 x), ...] on dim 1, f = 2^0 .. 2^(L-1) (times pi if asked)."""
  freqs = 2.0 ** torch.linspace(0.0, num_freqs - 1.0, num_freqs)
  if use_pi:
    freqs = freqs * math.pi
  parts = [x]
  for f in freqs:
    parts += [torch.sin(x * f), torch.cos(x * f)]
  return torch.cat(parts, 1)


class TFusion(tnn.Module):

  def __init__(self, num_ch_enc, first_level_scale=2, num_freqs=10, use_pi=False):
    super().__init__()
    self.num_ch_enc = num_ch_enc
    self.first_halvings = int(math.log2(first_level_scale))
    self.num_freqs, self.use_pi = num_freqs, use_pi
    emb = 2 + 4 * num_freqs
    self.fusion_conv = tnn.ModuleList(
        [TConvBlock1x1(2 * (c + emb), c) for c in reversed(num_ch_enc)])

  def embedding_flows(self, flow):
    out = []
    for level in range(len(self.num_ch_enc)):
      for _ in range(self.first_halvings if level == 0 else 1):
        flow = t_bilinear(flow, scale_factor=0.5) * 0.5
      out.append(t_embed(flow, self.num_freqs, self.use_pi))
    return out

  def forward(self, feats_prev, feats_centre, feats_next, flow_prev, flow_next, mask):
    _, _, hh, ww = flow_prev.shape
    emb_zero = self.embedding_flows(0.0 * flow_prev)
    emb_prev = self.embedding_flows(flow_prev)
    emb_next = self.embedding_flows(flow_next)
    n = len(self.num_ch_enc)
    out = []
    for level in range(n):
      h, w = feats_centre[level].shape[2:]
      axis = torch.tensor([w / ww, h / hh]).view(1, 2, 1, 1)
      prev = torch.cat([t_warp(feats_prev[level], t_bilinear(flow_prev, (h, w)) * axis),
                        emb_prev[level]], 1)
      nxt = torch.cat([t_warp(feats_next[level], t_bilinear(flow_next, (h, w)) * axis),
                       emb_next[level]], 1)
      m = t_bilinear(mask, (h, w))
      x = torch.cat([feats_centre[level], emb_zero[level], m * prev + (1 - m) * nxt], 1)
      out.append(self.fusion_conv[n - 1 - level](x))
    return out


# ----------------------------------------------------------------------------- helpers


def smooth_field(rng, batch, ch, h, w, amplitude):
  """A smooth random ``[B, h, w, ch]`` field (bilinear ×8 upsampling of a coarse one)."""
  coarse = torch.from_numpy(rng.uniform(-1, 1, (batch, ch, h // 8 + 1, w // 8 + 1)).astype(np.float32))
  return amplitude * to_nhwc(t_bilinear(coarse, (h, w)))


def inputs(num_ch_enc, first_level_scale, batch, h, w, seed):
  rng = np.random.default_rng(seed)
  feats = [[rng.standard_normal((batch, h // (first_level_scale * 2 ** i),
                                 w // (first_level_scale * 2 ** i), c)).astype(np.float32)
            for i, c in enumerate(num_ch_enc)] for _ in range(3)]
  # Flows of up to ~6 px, so warps reach past the border at the coarse levels.
  flow_prev = smooth_field(rng, batch, 2, h, w, 6.0)
  flow_next = smooth_field(rng, batch, 2, h, w, 6.0)
  mask = 0.5 + 0.5 * smooth_field(rng, batch, 1, h, w, 0.95)
  return feats, flow_prev, flow_next, mask


@functools.lru_cache(maxsize=None)
def jitted(module):
  return jax.jit(module.apply)


def check_against_torch(module, batch, h, w, seed):
  torch.manual_seed(seed)
  t_model = random_biases_and_slopes(
      TFusion(module.num_ch_enc, module.first_level_scale, module.num_freqs, module.use_pi), seed)
  sd = state_dict_np(t_model)
  (fp, fc, fn), flow_prev, flow_next, mask = inputs(module.num_ch_enc, module.first_level_scale,
                                                    batch, h, w, seed)
  template = jax.eval_shape(module.init, jax.random.PRNGKey(0), fp, fc, fn, flow_prev, flow_next, mask)
  variables = weights.torch_to_flax(sd, template)
  got = jitted(module)(variables, fp, fc, fn, flow_prev, flow_next, mask)
  with torch.no_grad():
    want = t_model([to_nchw(f) for f in fp], [to_nchw(f) for f in fc], [to_nchw(f) for f in fn],
                   to_nchw(flow_prev), to_nchw(flow_next), to_nchw(mask))
  assert len(got) == len(want) == len(module.num_ch_enc)
  for level, (g, t) in enumerate(zip(got, want)):
    assert_close(f"{module.num_ch_enc} pi={module.use_pi} level {level}", g, to_nhwc(t))
  return sd, variables, got, t_model, (fp, fc, fn, flow_prev, flow_next, mask)


# ----------------------------------------------------------------------------- tests


def test_resnet_layout_matches_torch():
  module = fusion.FusionModule()
  assert module.use_pi is False and module.num_freqs == 10  # the official code's encoding
  sd, variables, *_ = check_against_torch(module, batch=2, h=64, w=96, seed=0)
  # fusion_conv.k is built from the deepest level: k=0 holds the 512-channel level.
  assert sd["fusion_conv.0.conv.conv.weight"].shape == (512, 2 * (512 + 42), 1, 1)
  assert sd["fusion_conv.4.conv.conv.weight"].shape == (64, 2 * (64 + 42), 1, 1)
  back = weights.flax_to_torch(variables)
  assert_state_dict_equal(back, sd)


def test_litemono_layout_first_level_at_quarter_resolution():
  check_against_torch(fusion.FusionModule(LITEMONO_NUM_CH_ENC, first_level_scale=4),
                      batch=2, h=64, w=96, seed=1)


def test_use_pi_is_plumbed_through():
  module = fusion.FusionModule(LITEMONO_NUM_CH_ENC, first_level_scale=4, use_pi=True)
  _, _, got, t_model, args = check_against_torch(module, batch=1, h=64, w=96, seed=2)
  # ...and it changes the result: the same weights without pi give other features.
  t_model.use_pi = False
  fp, fc, fn, *rest = args
  with torch.no_grad():
    official = t_model([to_nchw(f) for f in fp], [to_nchw(f) for f in fc], [to_nchw(f) for f in fn],
                       *[to_nchw(a) for a in rest])
  assert np.max(np.abs(np.asarray(got[0]) - to_nhwc(official[0]))) > 1e-2


@pytest.mark.parametrize("h, w", [(8, 12), (7, 9)])
def test_halve_flow_is_torch_scale_factor_half(h, w):
  rng = np.random.default_rng(3)
  x = rng.standard_normal((2, h, w, 2)).astype(np.float32)
  want = to_nhwc(t_bilinear(to_nchw(x), scale_factor=0.5) * 0.5)
  # Bit-identical (see halve_flow's docstring for why that is worth having).
  np.testing.assert_array_equal(fusion.halve_flow(x), want)


def test_resize_flow_scales_each_axis():
  rng = np.random.default_rng(4)
  x = rng.standard_normal((1, 16, 24, 2)).astype(np.float32)
  got = np.asarray(fusion.resize_flow(x, (4, 12)))
  want = to_nhwc(t_bilinear(to_nchw(x), (4, 12))) * np.array([12 / 24, 4 / 16], np.float32)
  assert_close("resize_flow", got, want, tol=1e-6)
  # A constant flow of (2, 4) px at 16×24 is (1, 1) px at 4×12.
  const = np.broadcast_to(np.array([2.0, 4.0], np.float32), (1, 16, 24, 2))
  np.testing.assert_allclose(fusion.resize_flow(const, (4, 12)), np.ones((1, 4, 12, 2)), rtol=1e-6)


def test_mismatched_level_scale_raises():
  module = fusion.FusionModule(LITEMONO_NUM_CH_ENC, first_level_scale=2)
  (fp, fc, fn), flow_prev, flow_next, mask = inputs(LITEMONO_NUM_CH_ENC, 4, 1, 64, 96, 5)
  with pytest.raises(ValueError, match="first_level_scale"):
    jax.eval_shape(module.init, jax.random.PRNGKey(0), fp, fc, fn, flow_prev, flow_next, mask)
  with pytest.raises(ValueError, match="power of two"):
    fusion.embedding_flows(flow_prev, 3, first_level_scale=3)
