"""DepthDecoder against a PyTorch monodepth2 decoder written from primitives.

The reference (torch_modules.TDepthDecoder) keeps monodepth2's module tree
(``decoder`` ModuleList of ConvBlock{conv: Conv3x3{pad, conv}}, ``decoder.10``
a bare Conv3x3) so its state dict has Mono-ViFI's ``depth`` key layout. Errors are relative to the
largest magnitude of the reference: max|jax − torch| / max|torch|.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from torch_modules import TDepthDecoder, assert_state_dict_equal, rand_features, state_dict_np
from torch_ref import max_rel_err, to_nhwc, torch

from mono_vifi_jax import weights
from mono_vifi_jax.models.depth_decoder import DepthDecoder

B, H, W = 2, 64, 192
REL_TOL = 1e-5
NUM_CH_ENC = (64, 64, 128, 256, 512)


def template():
  feats = [jax.ShapeDtypeStruct((1, H // 2 ** (i + 1), W // 2 ** (i + 1), c), jnp.float32)
           for i, c in enumerate(NUM_CH_ENC)]
  return jax.eval_shape(lambda f: DepthDecoder().init(jax.random.PRNGKey(0), f), feats)


@functools.cache
def jitted_apply():
  return jax.jit(DepthDecoder().apply)


def test_matches_torch():
  torch.manual_seed(0)
  model = TDepthDecoder()
  feats = rand_features(B, H, W, NUM_CH_ENC, 1)
  with torch.no_grad():
    want = to_nhwc(model(feats))
  variables = weights.torch_to_flax(model.state_dict(), template(), what="depth")
  got = jitted_apply()(variables, [jnp.asarray(to_nhwc(f)) for f in feats])
  assert got.shape == (B, H, W, 1) and got.dtype == jnp.float32
  assert max_rel_err(got, want) <= REL_TOL
  # Sigmoid output: strictly inside (0, 1) and not constant.
  assert 0 < float(got.min()) < float(got.max()) < 1


def test_key_layout_and_channels():
  zeros = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), template())
  flat = weights.flax_to_torch(zeros)
  want = {f"decoder.{i}.conv.conv.{leaf}" for i in range(10) for leaf in ("weight", "bias")}
  want |= {"decoder.10.conv.weight", "decoder.10.conv.bias"}
  assert set(flat) == want
  assert set(flat) == set(TDepthDecoder().state_dict())
  # Input channels of upconv(i, 1), i = 4..0: dec[i] + enc[i-1].
  assert [flat[f"decoder.{2 * k + 1}.conv.conv.weight"].shape[1] for k in range(5)] == [
      512, 256, 128, 96, 16]
  assert flat["decoder.10.conv.weight"].shape == (1, 16, 3, 3)


def test_round_trip_and_parameter_count():
  torch.manual_seed(0)
  sd = state_dict_np(TDepthDecoder())
  back = weights.flax_to_torch(weights.torch_to_flax(sd, template()))
  assert_state_dict_equal(back, sd)
  count = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(template()))
  assert count == sum(v.size for v in sd.values()) == 3_150_705


def test_rejects_wrong_feature_channels():
  feats = [jax.ShapeDtypeStruct((1, 32 // 2 ** (i + 1), 32 // 2 ** (i + 1), 8), jnp.float32)
           for i in range(5)]
  with pytest.raises(ValueError, match="feature channels"):
    jax.eval_shape(lambda f: DepthDecoder().init(jax.random.PRNGKey(0), f), feats)
