"""D-HRNet (HRNet-W18 encoder + decoder) against PyTorch references written here.

The references are built from torch.nn primitives with the official module
tree: an ``encoder`` attribute holding HRNet's ``conv1``/``bn1``/``layer1``/
``transition<k>`` (with ``None`` entries)/``stage<k>.<m>.branches``/
``fuse_layers``, and the decoder's flat ``decoder`` ModuleList in the order of
the official ``convs`` OrderedDict. The shared pieces (torchvision's
BasicBlock, the decoder's ConvBlock / ConvBlock1x1 / Conv3x3) come from
torch_modules.py. Errors are relative to the largest magnitude of the
reference: max|jax − torch| / max|torch|.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from torch_modules import (TBasicBlock, TConv3x3, TConvBlock, TConvBlock1x1,
                           assert_parameter_counts_match, assert_round_trip,
                           assert_state_dict_equal, rand_features, rand_images, state_dict_np,
                           without_bn_counters)
from torch_ref import F, max_rel_err, to_nhwc, torch

from mono_vifi_jax import weights
from mono_vifi_jax.models import backbones, hrnet

B, H, W = 2, 64, 192
REL_TOL = 1e-5
CH = (64, 18, 36, 72, 144)
BACKBONE = backbones.get_backbone("dhrnet")
FEATURE_SHAPES = [(B, H // 2 ** (i + 1), W // 2 ** (i + 1), c) for i, c in enumerate(CH)]

tnn = torch.nn


# --- PyTorch reference: HRNet-W18 --------------------------------------------


def conv_bn(cin, cout, k, stride, relu):
  layers = [tnn.Conv2d(cin, cout, k, stride, k // 2, bias=False), tnn.BatchNorm2d(cout)]
  return tnn.Sequential(*layers, *([tnn.ReLU()] if relu else []))


class TBottleneck(tnn.Module):

  def __init__(self, cin, planes):
    super().__init__()
    self.conv1, self.bn1 = tnn.Conv2d(cin, planes, 1, bias=False), tnn.BatchNorm2d(planes)
    self.conv2, self.bn2 = tnn.Conv2d(planes, planes, 3, 1, 1, bias=False), tnn.BatchNorm2d(planes)
    self.conv3 = tnn.Conv2d(planes, 4 * planes, 1, bias=False)
    self.bn3 = tnn.BatchNorm2d(4 * planes)
    self.downsample = conv_bn(cin, 4 * planes, 1, 1, False) if cin != 4 * planes else None

  def forward(self, x):
    y = F.relu(self.bn1(self.conv1(x)))
    y = F.relu(self.bn2(self.conv2(y)))
    y = self.bn3(self.conv3(y))
    return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class TModule(tnn.Module):
  """HighResolutionModule: branches of 4 BasicBlocks, then all-to-all fusion."""

  def __init__(self, chs):
    super().__init__()
    self.branches = tnn.ModuleList([tnn.Sequential(*[TBasicBlock(c, c, 1) for _ in range(4)])
                                    for c in chs])
    fuse = []
    for i, ci in enumerate(chs):
      row = []
      for j, cj in enumerate(chs):
        if j > i:
          row.append(conv_bn(cj, ci, 1, 1, False))
        elif j == i:
          row.append(None)
        else:
          row.append(tnn.Sequential(*[conv_bn(cj, ci if k == i - j - 1 else cj, 3, 2, k < i - j - 1)
                                      for k in range(i - j)]))
      fuse.append(tnn.ModuleList(row))
    self.fuse_layers = tnn.ModuleList(fuse)

  def forward(self, xs):
    xs = [b(x) for b, x in zip(self.branches, xs)]
    out = []
    for i, row in enumerate(self.fuse_layers):
      y = None
      for j, layer in enumerate(row):
        if j == i:
          z = xs[j]
        elif j > i:
          z = F.interpolate(layer(xs[j]), size=xs[i].shape[-2:], mode="bilinear", align_corners=True)
        else:
          z = layer(xs[j])
        y = z if y is None else y + z
      out.append(F.relu(y))
    return out


class THRNet(tnn.Module):

  def __init__(self):
    super().__init__()
    self.conv1, self.bn1 = tnn.Conv2d(3, 64, 3, 2, 1, bias=False), tnn.BatchNorm2d(64)
    self.conv2, self.bn2 = tnn.Conv2d(64, 64, 3, 2, 1, bias=False), tnn.BatchNorm2d(64)
    self.layer1 = tnn.Sequential(TBottleneck(64, 64), *[TBottleneck(256, 64) for _ in range(3)])
    self.transition1 = tnn.ModuleList([conv_bn(256, 18, 3, 1, True),
                                       tnn.Sequential(conv_bn(256, 36, 3, 2, True))])
    self.stage2 = tnn.Sequential(TModule([18, 36]))
    self.transition2 = tnn.ModuleList([None, None, tnn.Sequential(conv_bn(36, 72, 3, 2, True))])
    self.stage3 = tnn.Sequential(*[TModule([18, 36, 72]) for _ in range(4)])
    self.transition3 = tnn.ModuleList([None, None, None,
                                       tnn.Sequential(conv_bn(72, 144, 3, 2, True))])
    self.stage4 = tnn.Sequential(*[TModule([18, 36, 72, 144]) for _ in range(3)])

  def forward(self, x):
    x = F.relu(self.bn1(self.conv1(x)))
    outputs = [x]
    x = self.layer1(F.relu(self.bn2(self.conv2(x))))
    ys = [t(x) for t in self.transition1]
    for stage in self.stage2:
      ys = stage(ys)
    ys = ys + [self.transition2[2](ys[-1])]
    for stage in self.stage3:
      ys = stage(ys)
    ys = ys + [self.transition3[3](ys[-1])]
    for stage in self.stage4:
      ys = stage(ys)
    return outputs + ys


class TEncoder(tnn.Module):

  def __init__(self):
    super().__init__()
    self.encoder = THRNet()

  def forward(self, x):
    return self.encoder((x - 0.45) / 0.225)


# --- PyTorch reference: D-HRNet decoder ---------------------------------------


# The official OrderedDict: ("pc", level, branch) and ("c1", level, src, dst).
T_ORDER = ([("pc", 0, k) for k in (1, 2, 3, 4)]
           + [("c1", 0, 2, 1), ("c1", 0, 3, 2), ("c1", 0, 3, 1), ("c1", 0, 4, 3), ("c1", 0, 4, 2),
              ("c1", 0, 4, 1)]
           + [("pc", 1, k) for k in (1, 2, 3)]
           + [("c1", 1, 2, 1), ("c1", 1, 3, 2), ("c1", 1, 3, 1)]
           + [("pc", 2, 1), ("pc", 2, 2), ("c1", 2, 2, 1)]
           + [("pc", 3, 0), ("pc", 3, 1), ("c1", 3, 1, 0), ("pc", 4, 0), ("pc", 5, 0), ("disp",)])


class TDecoder(tnn.Module):

  def __init__(self):
    super().__init__()
    mods = []
    for spec in T_ORDER:
      if spec[0] == "pc" and spec[1] == 4:
        mods.append(TConvBlock(64, 32))
      elif spec[0] == "pc" and spec[1] == 5:
        mods.append(TConvBlock(32, 16))
      elif spec[0] == "pc":
        mods.append(TConvBlock(CH[spec[2]], CH[spec[2]]))
      elif spec[0] == "c1":
        mods.append(TConvBlock1x1(CH[spec[2]], CH[spec[3]]))
      else:
        mods.append(TConv3x3(16, 1))
    self.decoder = tnn.ModuleList(mods)
    self.at = {spec: n for n, spec in enumerate(T_ORDER)}

  def forward(self, e):
    pc = lambda lvl, k, x: self.decoder[self.at[("pc", lvl, k)]](x)
    up = lambda x, s: F.interpolate(x, scale_factor=s, mode="nearest")
    c1 = lambda lvl, s, t, x: self.decoder[self.at[("c1", lvl, s, t)]](up(x, 2 ** (s - t)))
    d1, d2, d3, d4 = (pc(0, k, e[k]) for k in (1, 2, 3, 4))
    m1 = d1 + c1(0, 2, 1, d2) + c1(0, 3, 1, d3) + c1(0, 4, 1, d4)
    m2 = d2 + c1(0, 3, 2, d3) + c1(0, 4, 2, d4)
    m3 = d3 + c1(0, 4, 3, d4)
    d1, d2, d3 = pc(1, 1, m1), pc(1, 2, m2), pc(1, 3, m3)
    n1 = d1 + c1(1, 2, 1, d2) + c1(1, 3, 1, d3)
    n2 = d2 + c1(1, 3, 2, d3)
    p1 = pc(2, 1, n1) + c1(2, 2, 1, pc(2, 2, n2))
    q0 = pc(3, 0, e[0]) + c1(3, 1, 0, pc(3, 1, p1))
    x = pc(5, 0, up(pc(4, 0, q0), 2))
    return torch.sigmoid(self.decoder[self.at[("disp",)]](x))


def randomise(model, seed):
  g = torch.Generator().manual_seed(seed)
  with torch.no_grad():
    for m in model.modules():
      if isinstance(m, tnn.BatchNorm2d):
        m.weight.copy_(0.5 + torch.rand(m.weight.shape, generator=g))
        m.bias.copy_(0.2 * torch.rand(m.bias.shape, generator=g) - 0.1)
        m.running_mean.copy_(0.2 * torch.rand(m.running_mean.shape, generator=g) - 0.1)
        m.running_var.copy_(0.5 + torch.rand(m.running_var.shape, generator=g))
  return model


@functools.cache
def torch_encoder_sd():
  torch.manual_seed(0)
  return state_dict_np(randomise(TEncoder(), 1))


def fresh_torch_encoder():
  model = TEncoder()
  model.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in torch_encoder_sd().items()})
  return model


def run_encoder(variables, x, train):
  # Eagerly, op by op: HRNet repeats a few conv shapes hundreds of times, so
  # this compiles ~5x faster on CPU than one jit of the whole trunk.
  model = hrnet.DHRNetEncoder()
  if train:
    return model.apply(variables, x, train=True, mutable=["batch_stats"])
  return model.apply(variables, x, train=False)


@functools.cache
def eval_outputs():
  model = fresh_torch_encoder().eval()
  variables = BACKBONE.encoder_from_torch(model.state_dict())
  with torch.no_grad():
    want = [to_nhwc(f) for f in model(rand_images(B, H, W, 2))]
  got = run_encoder(variables, jnp.asarray(to_nhwc(rand_images(B, H, W, 2))), False)
  return want, got


# --- tests --------------------------------------------------------------------


def test_encoder_eval_matches_torch():
  want, got = eval_outputs()
  assert [g.shape for g in got] == FEATURE_SHAPES
  errs = [max_rel_err(g, w) for g, w in zip(got, want)]
  print("HRNet eval max rel errors", errs)
  assert max(errs) <= REL_TOL, errs


def test_encoder_train_matches_torch_with_running_stats():
  """Training mode, against a float64 run of the reference.

  ~100 BatchNorms on batch statistics make this network ill-conditioned in
  float32: PyTorch's own float32 result is ~2e-5 (relative) away from its
  float64 result here, at any input size tried (64×192 … 128×384). So the
  JAX float32 result is held to the float64 answer, within 2× PyTorch's own
  float32 error (and never worse than 5e-5); 1e-5 holds in eval mode.
  """
  model = fresh_torch_encoder().train()
  model64 = fresh_torch_encoder().double().train()
  old = torch_encoder_sd()
  variables = BACKBONE.encoder_from_torch(old)
  x = rand_images(B, H, W, 3)
  with torch.no_grad():  # Both update their running stats in place.
    want32 = [to_nhwc(f) for f in model(x)]
    want = [to_nhwc(f) for f in model64(x.double())]
  got, updates = run_encoder(variables, jnp.asarray(to_nhwc(x)), True)
  errs = [max_rel_err(g, w) for g, w in zip(got, want)]
  torch_errs = [max_rel_err(g, w) for g, w in zip(want32, want)]
  print("HRNet train max rel errors vs float64 reference: JAX", errs, "PyTorch float32", torch_errs)
  assert max(errs) <= min(max(REL_TOL, 2 * max(torch_errs)), 5e-5), (errs, torch_errs)
  new = state_dict_np(model64)
  stats = weights.flax_to_torch({"batch_stats": updates["batch_stats"]})
  n_bn = sum(isinstance(m, tnn.BatchNorm2d) for m in model.modules())
  assert len(stats) == 2 * n_bn
  new32 = state_dict_np(model)
  stat_errs, torch_stat_errs = [], []
  for key, value in stats.items():
    assert not np.allclose(value, old[key]), key
    stat_errs.append(max_rel_err(value, new[key]))
    torch_stat_errs.append(max_rel_err(new32[key], new[key]))
  print("HRNet running-stat max rel error vs float64: JAX", max(stat_errs), "PyTorch float32",
        max(torch_stat_errs))
  # As for the features: float32 summation order alone moves a few variances by
  # ~1e-5 relative (observed 1.02e-5 on one CPU), so the bound is PyTorch's own.
  assert max(stat_errs) <= min(max(REL_TOL, 2 * max(torch_stat_errs)), 5e-5)


def test_decoder_matches_torch():
  torch.manual_seed(4)
  model = TDecoder().eval()
  with torch.no_grad():  # non-zero biases
    for name, p in model.named_parameters():
      if name.endswith("bias"):
        p.uniform_(-0.1, 0.1)
  variables = BACKBONE.decoder_from_torch(model.state_dict())
  feats = rand_features(B, H, W, CH, 5)
  with torch.no_grad():
    want = to_nhwc(model(feats))
  got = jax.jit(hrnet.DHRNetDecoder().apply)(variables, [jnp.asarray(to_nhwc(f)) for f in feats])
  assert got.shape == (B, H, W, 1) and got.dtype == jnp.float32
  err = max_rel_err(got, want)
  print("D-HRNet decoder max rel error", err)
  assert err <= REL_TOL
  # Order of decoder.N: spot-check shapes against the listed ModuleList order.
  sd = model.state_dict()
  assert sd["decoder.6.conv.conv.weight"].shape == (18, 72, 1, 1)  # c1(0, 3→1)
  assert sd["decoder.21.conv.conv.weight"].shape == (64, 18, 1, 1)  # c1(3, 1→0)
  assert sd["decoder.22.conv.conv.weight"].shape == (32, 64, 3, 3)
  assert sd["decoder.24.conv.weight"].shape == (1, 16, 3, 3)
  assert len(hrnet.DECODER_ORDER) == 25


def test_parameter_counts():
  enc, dec = assert_parameter_counts_match("D-HRNet", BACKBONE, TEncoder(), TDecoder(),
                                          "paper ~10M")
  assert 9.9e6 < enc + dec < 10.1e6


def test_state_dict_round_trip_and_strictness():
  sd = torch_encoder_sd()
  back = assert_round_trip(BACKBONE.encoder_from_torch, sd)
  for key in ("encoder.transition1.1.0.0.weight", "encoder.transition3.3.0.1.running_var",
              "encoder.stage4.2.fuse_layers.3.0.2.0.weight", "encoder.stage3.0.fuse_layers.0.2.1.bias",
              "encoder.layer1.0.downsample.0.weight"):
    assert key in back, key
  bad = dict(sd)
  del bad["encoder.stage2.0.fuse_layers.1.0.0.1.weight"]
  with pytest.raises(weights.ConversionError, match="stage2.0.fuse_layers.1.0.0.1.weight"):
    BACKBONE.encoder_from_torch(bad)
  assert_round_trip(BACKBONE.decoder_from_torch, state_dict_np(TDecoder()))


def test_imagenet_rule():
  sd = torch_encoder_sd()
  file = {k[len("encoder."):]: v for k, v in sd.items()}
  file.update({"incre_modules.0.0.conv1.weight": np.zeros((32, 18, 1, 1), np.float32),
               "downsamp_modules.0.0.weight": np.zeros((256, 128, 3, 3), np.float32),
               "final_layer.0.weight": np.zeros((2048, 1024, 1, 1), np.float32),
               "classifier.weight": np.zeros((1000, 2048), np.float32),
               "classifier.bias": np.zeros(1000, np.float32)})
  back = weights.flax_to_torch(backbones.hrnet_imagenet_to_encoder(file))
  assert_state_dict_equal(back, without_bn_counters(sd))
  del file["stage4.0.branches.3.0.conv2.weight"]
  with pytest.raises(weights.ConversionError, match="stage4.0.branches.3.0.conv2.weight"):
    backbones.hrnet_imagenet_to_encoder(file)


def test_fusion_module_runs_on_hrnet_features():
  _, feats = eval_outputs()
  fusion = BACKBONE.fusion()
  assert fusion.num_ch_enc == CH and fusion.first_level_scale == 2
  rng = np.random.default_rng(0)
  flow = jnp.asarray(rng.uniform(-3, 3, (B, H, W, 2)).astype(np.float32))
  mask = jnp.full((B, H, W, 1), 0.5)
  args = (feats, feats, feats, flow, flow, mask)
  # Numerics of the fusion module are test_fusion.py's; here only that the
  # HRNet feature list (5 levels from H/2) goes through it and into the decoder.
  fused, fv = jax.eval_shape(fusion.init_with_output, jax.random.PRNGKey(0), *args)
  assert [o.shape for o in fused] == FEATURE_SHAPES
  assert fv["params"]["fusion_conv"]["0"]["conv"]["conv"]["kernel"].shape == (1, 1, 2 * (144 + 42), 144)
  disp = jax.eval_shape(lambda f: BACKBONE.decoder().init_with_output(jax.random.PRNGKey(0), f)[0],
                        fused)
  assert disp.shape == (B, H, W, 1)


def test_registry():
  assert backbones.get_backbone("DHRNet") is BACKBONE
  assert backbones.get_backbone("LiteMono").first_level_scale == 4
  assert backbones.get_backbone("ResNet18").num_ch_enc == (64, 64, 128, 256, 512)
  with pytest.raises(ValueError, match="unknown backbone"):
    backbones.get_backbone("resnet50")
  with pytest.raises(ValueError, match="divisible by 32"):
    BACKBONE.encoder(200, 640)
  assert not BACKBONE.uses_dropout_rng and BACKBONE.unused_params == ()
  assert isinstance(BACKBONE.encoder(192, 640), hrnet.DHRNetEncoder)
  assert isinstance(BACKBONE.decoder(), hrnet.DHRNetDecoder)
  # The ResNet entry converts with the existing rules (fc dropped).
  resnet = backbones.get_backbone("resnet18")
  template = resnet.encoder_template()
  assert "fc" not in template["params"]["encoder"]
