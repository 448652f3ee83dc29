"""IFRNet (Mono-ViFI variant) against a PyTorch reference written here from torch primitives.

The reference uses the official state-dict layout (``encoder.pyramidL.i.j``,
``decoderK.convblock.{0,1,2}`` with the ResBlock's ``conv1..conv5``/``prelu``),
random weights with random PReLU slopes, and is converted with
``weights.torch_to_flax``.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from torch_modules import (assert_close, assert_state_dict_equal, random_biases_and_slopes,
                           state_dict_np, t_bilinear, t_warp)
from torch_ref import F, to_nchw, to_nhwc, torch

from mono_vifi_jax import weights
from mono_vifi_jax.models import ifrnet
from mono_vifi_jax.models.layers import ConvTranspose2d

# (out channels, kernel, padding) of each encoder level's stride-2 conv, and
# (channels, side channels, transposed-conv outputs) of decoder4..decoder1.
T_ENC = {
    "large": ((64, 7, 3), (96, 3, 1), (144, 3, 1), (192, 3, 1)),
    "small": ((24, 3, 1), (36, 3, 1), (54, 3, 1), (72, 3, 1)),
}
T_DEC = {
    "large": ((384, 64, 148), (432, 64, 100), (288, 64, 68), (192, 64, 8)),
    "small": ((144, 24, 58), (162, 24, 40), (108, 24, 28), (72, 24, 8)),
}


tnn = torch.nn

# ----------------------------------------------------------------------------- torch reference


def t_conv_prelu(cin, cout, k=3, s=1, p=1):
  return tnn.Sequential(tnn.Conv2d(cin, cout, k, s, p), tnn.PReLU(cout))


class TResBlock(tnn.Module):

  def __init__(self, c, side):
    super().__init__()
    self.side = side
    self.conv1 = t_conv_prelu(c, c)
    self.conv2 = t_conv_prelu(side, side)
    self.conv3 = t_conv_prelu(c, c)
    self.conv4 = t_conv_prelu(side, side)
    self.conv5 = tnn.Conv2d(c, c, 3, 1, 1)
    self.prelu = tnn.PReLU(c)

  def forward(self, x):
    c = x.shape[1]
    a = self.conv1(x)
    a = torch.cat([a[:, :c - self.side], self.conv2(a[:, c - self.side:])], 1)
    a = self.conv3(a)
    a = torch.cat([a[:, :c - self.side], self.conv4(a[:, c - self.side:])], 1)
    return self.prelu(x + self.conv5(a))


class TDecoder(tnn.Module):

  def __init__(self, cin, c, side, cout):
    super().__init__()
    self.convblock = tnn.Sequential(t_conv_prelu(cin, c), TResBlock(c, side),
                                    tnn.ConvTranspose2d(c, cout, 4, 2, 1))

  def forward(self, x):
    return self.convblock(x)


class TEncoder(tnn.Module):

  def __init__(self, levels):
    super().__init__()
    cin = 3
    for i, (c, k, p) in enumerate(levels):
      setattr(self, f"pyramid{i + 1}", tnn.Sequential(t_conv_prelu(cin, c, k, 2, p), t_conv_prelu(c, c)))
      cin = c

  def forward(self, x):
    out = []
    for i in range(4):
      x = getattr(self, f"pyramid{i + 1}")(x)
      out.append(x)
    return out


class TIFRNet(tnn.Module):

  def __init__(self, size):
    super().__init__()
    enc, dec = T_ENC[size], T_DEC[size]
    self.encoder = TEncoder(enc)
    ins = [2 * enc[3][0] + 1] + [dec[i - 1][2] - 4 + 2 * enc[3 - i][0] + 4 for i in (1, 2, 3)]
    for k, cin, (c, side, cout) in zip((4, 3, 2, 1), ins, dec):
      setattr(self, f"decoder{k}", TDecoder(cin, c, side, cout))

  def forward(self, img0, img1, embt, imgt=None, only_flow=False):
    _, _, h, w = img0.shape
    sf = (0.6, 0.3125) if (h, w) == (320, 1024) else (1.0, 0.5)
    mean = torch.cat([img0, img1], 2).mean(dim=(1, 2, 3), keepdim=True)
    img0, img1 = img0 - mean, img1 - mean
    size = (int(h * sf[0]), int(w * sf[1]))
    f0 = self.encoder(t_bilinear(img0, size))
    f1 = self.encoder(t_bilinear(img1, size))
    out = {}
    if imgt is not None:
      out["imgt_feats"] = self.encoder(t_bilinear(imgt - mean, size))[:3]
    x = self.decoder4(torch.cat([f0[3], f1[3], embt.repeat(1, 1, *f0[3].shape[2:])], 1))
    flow0, flow1, ft = x[:, 0:2], x[:, 2:4], x[:, 4:]
    out["ft_3"] = ft
    for k, level in ((3, 2), (2, 1), (1, 0)):
      x = getattr(self, f"decoder{k}")(torch.cat(
          [ft, t_warp(f0[level], flow0), t_warp(f1[level], flow1), flow0, flow1], 1))
      flow0 = x[:, 0:2] + 2.0 * t_bilinear(flow0, scale_factor=2.0)
      flow1 = x[:, 2:4] + 2.0 * t_bilinear(flow1, scale_factor=2.0)
      ft = x[:, 4:]
      if k > 1:
        out[f"ft_{k - 1}"] = ft
    mask = t_bilinear(torch.sigmoid(x[:, 4:5]), (h, w))
    axis = torch.tensor([1.0 / sf[1], 1.0 / sf[0]]).view(1, 2, 1, 1)
    flow0 = t_bilinear(flow0, (h, w)) * axis
    flow1 = t_bilinear(flow1, (h, w)) * axis
    if only_flow:
      return flow0, flow1, mask
    merge = mask * t_warp(img0, flow0) + (1 - mask) * t_warp(img1, flow1)
    out.update(pred=torch.clamp(merge + mean, 0, 1), merge=merge, flow0=flow0, flow1=flow1, mask=mask)
    return out


# ----------------------------------------------------------------------------- helpers


@functools.lru_cache(maxsize=None)
def reference(size):
  torch.manual_seed(0)
  model = random_biases_and_slopes(TIFRNet(size), seed=1 if size == "large" else 2)
  return model, ifrnet.ifrnet_from_torch(state_dict_np(model), size)


def frames(batch, h, w, seed):
  """Three smooth frames ``[B, H, W, 3]`` in [0, 1]: crops of one canvas, 3 px apart.

  Smooth content matters: the official warp goes through ``linspace(-1, 1, W)``
  and back, which rounds sample positions by up to ~(W/2)·6e-8 px in float32, so
  on white noise (gradients ~1/px) PyTorch itself is only good to ~1e-5.
  """
  rng = np.random.default_rng(seed)
  coarse = torch.from_numpy(rng.uniform(0, 1, (batch, 3, h // 8 + 2, w // 8 + 3)).astype(np.float32))
  canvas = to_nhwc(F.interpolate(coarse, scale_factor=8.0, mode="bilinear", align_corners=False))
  return [np.ascontiguousarray(canvas[:, 4:4 + h, 4 + dx:4 + dx + w]) for dx in (0, 3, 6)]


@functools.lru_cache(maxsize=None)
def apply_fns(size):
  model = ifrnet.IFRNet(size)
  full = jax.jit(lambda v, a, b, t, g: model.apply(v, a, b, t, g))
  flows = jax.jit(lambda v, a, b, t: model.apply(v, a, b, t, method=model.flows))
  return full, flows


def check_against_torch(size, batch, h, w, seed, check_flows_method):
  t_model, variables = reference(size)
  img0, imgt, img1 = frames(batch, h, w, seed)
  embt = np.full((batch, 1, 1, 1), 0.5, np.float32)
  with torch.no_grad():
    want = t_model(to_nchw(img0), to_nchw(img1), torch.from_numpy(embt), to_nchw(imgt))
  full, flows = apply_fns(size)
  got = full(variables, img0, img1, embt, imgt)
  # Flows of a few pixels make the test exercise the warps.
  assert np.max(np.abs(to_nhwc(want["flow0"]))) > 0.5
  for key in ("pred", "merge", "flow0", "flow1", "mask", "ft_1", "ft_2", "ft_3"):
    assert_close(f"{size} {key}", got[key], to_nhwc(want[key]))
  for i, (g, t) in enumerate(zip(got["imgt_feats"], want["imgt_feats"])):
    assert_close(f"{size} imgt_feats[{i}]", g, to_nhwc(t))
  mean = np.concatenate([img0, img1], 1).mean(axis=(1, 2, 3), keepdims=True)
  np.testing.assert_allclose(got["mean"], mean, rtol=1e-6)
  assert got["pred"].shape == (batch, h, w, 3) and got["mask"].shape == (batch, h, w, 1)
  if check_flows_method:  # one more compile, so only where asked
    with torch.no_grad():
      want_flows = t_model(to_nchw(img0), to_nchw(img1), torch.from_numpy(embt), only_flow=True)
    got_flows = flows(variables, img0, img1, embt)
    for name, g, t in zip(("flow0", "flow1", "mask"), got_flows, want_flows):
      assert_close(f"{size} flows() {name}", g, to_nhwc(t))


# ----------------------------------------------------------------------------- tests


def test_conv_transpose_k4_s2_p1_matches_torch():
  rng = np.random.default_rng(0)
  x = rng.standard_normal((2, 5, 7, 6)).astype(np.float32)
  t = tnn.ConvTranspose2d(6, 4, 4, 2, 1)
  layer = ConvTranspose2d(4, 4, 2, 1)
  variables = weights.torch_to_flax(state_dict_np(t), layer.init(jax.random.PRNGKey(0), x))
  got = layer.apply(variables, x)
  with torch.no_grad():
    want = to_nhwc(t(to_nchw(x)))
  assert got.shape == (2, 10, 14, 4)
  assert_close("conv_transpose", got, want)


@pytest.mark.parametrize("hw, sf, internal", [
    ((320, 1024), (0.6, 0.3125), (192, 320)),
    ((192, 640), (1.0, 0.5), (192, 320)),
    ((192, 512), (1.0, 0.5), (192, 256)),
    ((160, 576), (1.0, 0.5), (160, 288)),
    ((176, 480), (1.0, 0.5), (176, 240)),
    ((320, 1000), (1.0, 0.5), (320, 500)),
])
def test_scale_factor_rule(hw, sf, internal):
  assert ifrnet.scale_factor_for(*hw) == sf
  assert ifrnet.internal_size(*hw) == internal


def test_internal_size_must_be_multiple_of_16():
  x = jnp.zeros((1, 40, 64, 3))
  with pytest.raises(ValueError, match="multiple of 16"):
    jax.eval_shape(ifrnet.IFRNet("small").init, jax.random.PRNGKey(0), x, x, jnp.zeros((1, 1, 1, 1)))


def test_small_matches_torch():
  # The flow-only path of the small model is checked at 320×1024 below.
  check_against_torch("small", batch=2, h=64, w=192, seed=3, check_flows_method=False)


def test_large_matches_torch():
  check_against_torch("large", batch=1, h=64, w=192, seed=4, check_flows_method=True)


def test_small_flows_at_320x1024_match_torch():
  """The (0.6, 0.3125) special case end to end: 192×320 internally, flows ×(3.2, 1/0.6)."""
  t_model, variables = reference("small")
  img0, _, img1 = frames(1, 320, 1024, seed=5)
  embt = np.full((1, 1, 1, 1), 0.5, np.float32)
  with torch.no_grad():
    want = t_model(to_nchw(img0), to_nchw(img1), torch.from_numpy(embt), only_flow=True)
  _, flows = apply_fns("small")
  got = flows(variables, img0, img1, embt)
  for name, g, t in zip(("flow0", "flow1", "mask"), got, want):
    assert_close(f"320x1024 {name}", g, to_nhwc(t))


@pytest.mark.parametrize("size", ["small", "large"])
def test_round_trip_and_key_layout(size):
  t_model, variables = reference(size)
  sd = state_dict_np(t_model)
  back = weights.flax_to_torch(variables)
  assert_state_dict_equal(back, sd)
  # A few keys spelled out, so a renamed module fails loudly here.
  for k in ("encoder.pyramid1.0.0.weight", "encoder.pyramid4.1.1.weight",
            "decoder4.convblock.1.conv2.1.weight", "decoder1.convblock.1.conv5.bias",
            "decoder1.convblock.1.prelu.weight", "decoder2.convblock.2.weight"):
    assert k in back


def test_checkpoint_formats_and_errors():
  t_model, variables = reference("small")
  sd = {k: v for k, v in t_model.state_dict().items()}  # torch tensors, as torch.load gives
  from_ckpt = ifrnet.ifrnet_from_torch({"VFI": sd, "height": 192, "width": 640, "vfi_scale": "small"},
                                       "small")
  from_bare = ifrnet.ifrnet_from_torch(sd, "small")
  for a, b, c in zip(jax.tree_util.tree_leaves(from_ckpt), jax.tree_util.tree_leaves(from_bare),
                     jax.tree_util.tree_leaves(variables)):
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
  from_ddp = ifrnet.ifrnet_from_torch({"module." + k: v for k, v in sd.items()}, "small")
  assert jax.tree_util.tree_structure(from_ddp) == jax.tree_util.tree_structure(from_bare)

  broken = dict(sd)
  del broken["decoder3.convblock.1.conv4.0.weight"]
  broken["decoder3.convblock.1.conv6.weight"] = sd["decoder3.convblock.1.conv5.weight"]
  with pytest.raises(weights.ConversionError) as info:
    ifrnet.ifrnet_from_torch({"VFI": broken}, "small")
  assert "decoder3.convblock.1.conv4.0.weight" in str(info.value)
  assert "decoder3.convblock.1.conv6.weight" in str(info.value)
  # A large checkpoint does not fit the small model: shapes are reported.
  with pytest.raises(weights.ConversionError, match="mis-shaped"):
    ifrnet.ifrnet_from_torch(state_dict_np(reference("large")[0]), "small")
