"""Lite-Mono encoder and decoder against PyTorch references written here from primitives.

The references keep the official module tree (``downsample_layers``, ``stem2``,
``stages.<i>.<j>`` with ``ddwconv.conv``/``bn1``/``norm``/``pwconv1``/...,
``xca.temperature``, ``pos_embd.token_projection``; the decoder's ``decoder``
ModuleList of ConvBlock{conv: Conv3x3{pad, conv}}, torch_modules.TDepthDecoder
with Lite-Mono's bilinear upsampling), so their state dicts have the official
key layout. Weights are random, with layer scales, LayerNorm
affines, BN statistics and XCA temperatures away from their initial values
(layer scales at 1e-6 would hide almost any bug). Errors are relative to the
largest magnitude of the reference: max|jax − torch| / max|torch|.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util
from torch_modules import (TDepthDecoder, assert_parameter_counts_match, assert_round_trip,
                           assert_state_dict_equal, rand_images, state_dict_np,
                           without_bn_counters)
from torch_ref import F, max_rel_err, to_nhwc, torch

from mono_vifi_jax import weights
from mono_vifi_jax.models import backbones, litemono

REL_TOL = 1e-5
DIMS, DEPTHS, HEADS = (48, 80, 128), (4, 4, 10), 8
SCHEDULES = {192: ((1, 2, 3), (1, 2, 3), (1, 2, 3, 1, 2, 3, 2, 4, 6)),
             320: ((1, 2, 5), (1, 2, 5), (1, 2, 5, 1, 2, 5, 2, 4, 10))}
DEC_CH = tuple(c // 2 for c in DIMS)
BACKBONE = backbones.get_backbone("litemono")

tnn = torch.nn


# --- PyTorch reference --------------------------------------------------------


class TConv(tnn.Module):
  """3×3 conv without bias, optionally BN + exact GELU (keys conv.*, bn_gelu.bn.*)."""

  def __init__(self, cin, cout, stride, bn_act):
    super().__init__()
    self.conv = tnn.Conv2d(cin, cout, 3, stride, 1, bias=False)
    self.bn_act = bn_act
    if bn_act:
      self.bn_gelu = tnn.Module()
      self.bn_gelu.bn = tnn.BatchNorm2d(cout)

  def forward(self, x):
    x = self.conv(x)
    return F.gelu(self.bn_gelu.bn(x)) if self.bn_act else x


def t_drop_path(x, rate, training):
  if rate == 0.0 or not training:
    return x
  keep = 1.0 - rate
  mask = torch.empty(x.shape[0], 1, 1, 1).bernoulli_(keep)
  return x * mask / keep


class TDilatedConv(tnn.Module):

  def __init__(self, dim, dilation, rate):
    super().__init__()
    self.ddwconv = tnn.Module()
    self.ddwconv.conv = tnn.Conv2d(dim, dim, 3, padding=dilation, dilation=dilation, groups=dim,
                                   bias=False)
    self.bn1 = tnn.BatchNorm2d(dim)
    self.norm = tnn.LayerNorm(dim, eps=1e-6)  # present in the state dict, never used
    self.pwconv1 = tnn.Linear(dim, 6 * dim)
    self.pwconv2 = tnn.Linear(6 * dim, dim)
    self.gamma = tnn.Parameter(torch.full((dim,), 1e-6))
    self.rate = rate

  def forward(self, x):
    y = self.bn1(self.ddwconv.conv(x)).permute(0, 2, 3, 1)
    y = self.gamma * self.pwconv2(F.gelu(self.pwconv1(y)))
    return x + t_drop_path(y.permute(0, 3, 1, 2), self.rate, self.training)


def t_fourier_positions(h, w):
  """[64, H, W]: 32 row features then 32 column features, sin/cos interleaved."""
  rows = torch.arange(1, h + 1, dtype=torch.float32) / (h + 1e-6) * (2 * math.pi)
  cols = torch.arange(1, w + 1, dtype=torch.float32) / (w + 1e-6) * (2 * math.pi)
  k = torch.arange(32)
  dim_t = 10000.0 ** ((2 * torch.div(k, 2, rounding_mode="floor")).float() / 32)

  def enc(p):
    a = p[:, None] / dim_t
    return torch.where(k % 2 == 0, torch.sin(a), torch.cos(a))  # [n, 32]

  ey = enc(rows)[:, None, :].expand(h, w, 32)
  ex = enc(cols)[None, :, :].expand(h, w, 32)
  return torch.cat([ey, ex], -1).permute(2, 0, 1)


class TXCA(tnn.Module):

  def __init__(self, dim):
    super().__init__()
    self.temperature = tnn.Parameter(torch.ones(HEADS, 1, 1))
    self.qkv = tnn.Linear(dim, 3 * dim)
    self.proj = tnn.Linear(dim, dim)

  def forward(self, t):
    b, n, c = t.shape
    q, k, v = self.qkv(t).reshape(b, n, 3, HEADS, c // HEADS).permute(2, 0, 3, 4, 1)  # [b,h,d,n]
    q, k = F.normalize(q, dim=-1), F.normalize(k, dim=-1)
    attn = torch.softmax(q @ k.transpose(-2, -1) * self.temperature, dim=-1)
    return self.proj((attn @ v).permute(0, 3, 1, 2).reshape(b, n, c))


class TLGFI(tnn.Module):

  def __init__(self, dim, use_pos, rate):
    super().__init__()
    if use_pos:
      self.pos_embd = tnn.Module()
      self.pos_embd.token_projection = tnn.Conv2d(64, dim, 1)
    self.use_pos = use_pos
    self.norm_xca = tnn.LayerNorm(dim, eps=1e-6)
    self.gamma_xca = tnn.Parameter(torch.full((dim,), 1e-6))
    self.xca = TXCA(dim)
    self.norm = tnn.LayerNorm(dim, eps=1e-6)
    self.pwconv1 = tnn.Linear(dim, 6 * dim)
    self.pwconv2 = tnn.Linear(6 * dim, dim)
    self.gamma = tnn.Parameter(torch.full((dim,), 1e-6))
    self.rate = rate

  def forward(self, x):
    b, c, h, w = x.shape
    t = x.flatten(2).transpose(1, 2)
    if self.use_pos:
      pe = self.pos_embd.token_projection(t_fourier_positions(h, w)[None])
      t = t + pe.flatten(2).transpose(1, 2)
    t = t + self.gamma_xca * self.xca(self.norm_xca(t))
    y = self.gamma * self.pwconv2(F.gelu(self.pwconv1(self.norm(t.reshape(b, h, w, c)))))
    return x + t_drop_path(y.permute(0, 3, 1, 2), self.rate, self.training)


class TEncoder(tnn.Module):

  def __init__(self, height=192, drop_path_rate=0.2):
    super().__init__()
    rates = torch.linspace(0, drop_path_rate, sum(DEPTHS)).tolist()
    self.downsample_layers = tnn.ModuleList([
        tnn.Sequential(TConv(3, 48, 2, True), TConv(48, 48, 1, True), TConv(48, 48, 1, True)),
        tnn.Sequential(TConv(2 * 48 + 3, 80, 2, False)),
        tnn.Sequential(TConv(2 * 80 + 3, 128, 2, False))])
    self.stem2 = tnn.Sequential(TConv(48 + 3, 48, 2, False))
    stages, cur = [], 0
    for i, (dim, depth) in enumerate(zip(DIMS, DEPTHS)):
      blocks = [TDilatedConv(dim, SCHEDULES[height][i][j], rates[cur + j]) for j in range(depth - 1)]
      blocks.append(TLGFI(dim, i == 0, rates[cur + depth - 1]))
      stages.append(tnn.Sequential(*blocks))
      cur += depth
    self.stages = tnn.ModuleList(stages)

  def forward(self, x):
    x = (x - 0.45) / 0.225
    pooled = [x]
    for _ in range(3):
      pooled.append(F.avg_pool2d(pooled[-1], 3, 2, 1))
    s = self.stem2(torch.cat([self.downsample_layers[0](x), pooled[1]], 1))
    feats = [self.stages[0](s)]
    for i in (1, 2):
      s = self.downsample_layers[i](torch.cat([s, feats[-1], pooled[i + 1]], 1))
      feats.append(self.stages[i](s))
    return feats


def t_decoder():
  """Lite-Mono's DepthDecoder: bilinear ×2 upsampling, and once more on the disparity."""
  return TDepthDecoder(DIMS, DEC_CH, upsample="bilinear", upsample_disp=True)


def randomise(model, seed):
  g = torch.Generator().manual_seed(seed)
  u = lambda p, lo, hi: p.copy_(lo + (hi - lo) * torch.rand(p.shape, generator=g))
  with torch.no_grad():
    for name, p in model.named_parameters():
      leaf = name.rsplit(".", 1)[-1]
      if leaf in ("gamma", "gamma_xca"):
        u(p, 0.25, 0.75)
      elif leaf == "temperature":
        u(p, 0.5, 2.0)
      elif leaf == "weight" and p.ndim == 1:  # BN and LayerNorm scales
        u(p, 0.5, 1.5)
      elif leaf == "bias" and ("bn" in name or "norm" in name):
        u(p, -0.1, 0.1)
    for m in model.modules():
      if isinstance(m, tnn.BatchNorm2d):
        u(m.running_mean, -0.1, 0.1)
        u(m.running_var, 0.5, 1.5)
  return model


@functools.cache
def torch_encoder(height=192, drop_path_rate=0.2):
  torch.manual_seed(0)
  return randomise(TEncoder(height, drop_path_rate), 1)


# --- Flax side ----------------------------------------------------------------


@functools.cache
def jitted_encoder(height, width, train):
  model = litemono.LiteMonoEncoder(height, width, drop_path_rate=0.0 if train else 0.2)
  if train:
    return jax.jit(lambda v, x: model.apply(v, x, train=True, mutable=["batch_stats"]))
  return jax.jit(lambda v, x: model.apply(v, x, train=False))


@functools.cache
def eval_outputs():
  """(reference features, Flax features, variables) at 192×640, batch 1."""
  model = torch_encoder().eval()
  variables = BACKBONE.encoder_from_torch(model.state_dict())
  x = rand_images(1, 192, 640, 2)
  with torch.no_grad():
    want = [to_nhwc(f) for f in model(x)]
  got = jitted_encoder(192, 640, False)(variables, jnp.asarray(to_nhwc(x)))
  return want, got, variables


# --- tests --------------------------------------------------------------------


def test_encoder_eval_matches_torch_at_192x640():
  want, got, _ = eval_outputs()
  assert [g.shape for g in got] == [(1, 48, 160, 48), (1, 24, 80, 80), (1, 12, 40, 128)]
  errs = [max_rel_err(g, w) for g, w in zip(got, want)]
  print("Lite-Mono eval max rel errors", errs)
  assert max(errs) <= REL_TOL, errs
  # The branches matter: at γ = 0.25..0.75 the output is far from the stem.
  assert min(float(np.std(w)) for w in want) > 0.1


def test_encoder_train_matches_torch_with_running_stats_at_192x512():
  model = randomise(TEncoder(192, drop_path_rate=0.0), 1).train()
  old = state_dict_np(model)
  variables = BACKBONE.encoder_from_torch(old)
  x = rand_images(1, 192, 512, 3)
  with torch.no_grad():
    want = [to_nhwc(f) for f in model(x)]  # Updates the running stats in place.
  got, updates = jitted_encoder(192, 512, True)(variables, jnp.asarray(to_nhwc(x)))
  errs = [max_rel_err(g, w) for g, w in zip(got, want)]
  print("Lite-Mono train max rel errors", errs)
  assert max(errs) <= REL_TOL, errs
  new = state_dict_np(model)
  stats = weights.flax_to_torch({"batch_stats": updates["batch_stats"]})
  assert len(stats) == 2 * (3 + 15)  # 3 stem BNs + 15 DilatedConv BNs, mean and var
  for key, value in stats.items():
    assert not np.allclose(value, old[key]), key
    assert max_rel_err(value, new[key]) <= REL_TOL, key


def test_decoder_matches_torch():
  torch.manual_seed(4)
  model = randomise(t_decoder(), 5).eval()
  variables = BACKBONE.decoder_from_torch(model.state_dict())
  g = torch.Generator().manual_seed(6)
  feats = [torch.randn(2, c, 192 // 2 ** (i + 2), 640 // 2 ** (i + 2), generator=g)
           for i, c in enumerate(DIMS)]
  with torch.no_grad():
    want = to_nhwc(model(feats))
  got = jax.jit(litemono.LiteMonoDecoder().apply)(variables,
                                                  [jnp.asarray(to_nhwc(f)) for f in feats])
  assert got.shape == (2, 192, 640, 1) and got.dtype == jnp.float32
  err = max_rel_err(got, want)
  print("Lite-Mono decoder max rel error", err)
  assert err <= REL_TOL
  assert sorted({k.split(".")[1] for k in model.state_dict()}, key=int) == [str(i) for i in range(7)]


def test_fourier_positions_match_torch():
  got = litemono.fourier_positions(12, 40)
  want = t_fourier_positions(12, 40).permute(1, 2, 0).numpy()
  assert got.shape == (12, 40, 64)
  np.testing.assert_allclose(got, want, atol=2e-6)
  # Channel 0 is sin of the row angle, channel 33 cos of the column angle / dim_t[1].
  np.testing.assert_allclose(got[:, 0, 0], np.sin(np.arange(1, 13) / 12 * 2 * np.pi), atol=1e-5)
  dim_t1 = 10000 ** 0.0
  np.testing.assert_allclose(got[0, :, 33], np.cos(np.arange(1, 41) / 40 * 2 * np.pi / dim_t1),
                             atol=1e-5)


def test_dilation_schedule_rule():
  for size in ((192, 640), (192, 512)):
    assert litemono.dilation_schedule(*size) == SCHEDULES[192]
  assert litemono.dilation_schedule(320, 1024) == SCHEDULES[320]
  for bad in ((192, 576), (320, 640), (256, 832), (96, 320)):
    with pytest.raises(ValueError, match="dilation schedules only for"):
      litemono.dilation_schedule(*bad)
    with pytest.raises(ValueError, match="supports only"):
      BACKBONE.encoder(*bad)
    with pytest.raises(ValueError, match="dilation schedules only for"):
      jax.eval_shape(lambda x, m=litemono.LiteMonoEncoder(*bad): m.init(
          jax.random.PRNGKey(0), x, train=False), jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32))


@pytest.mark.parametrize("height,width", [(192, 640), (320, 1024)])
def test_depthwise_convs_use_the_schedule(height, width):
  """The traced encoder's depthwise convs carry the schedule's dilations, in block order."""
  model = litemono.LiteMonoEncoder(height, width)
  x = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
  template = jax.eval_shape(lambda inp: model.init(jax.random.PRNGKey(0), inp, train=False), x)
  jaxpr = jax.make_jaxpr(lambda v, inp: model.apply(v, inp, train=False))(template, x)
  dilations, paddings = [], []

  def walk(jp):
    for eqn in jp.eqns:
      if eqn.primitive.name == "conv_general_dilated" and eqn.params["feature_group_count"] > 1:
        dilations.append(eqn.params["rhs_dilation"][0])
        paddings.append(eqn.params["padding"][0][0])
      for sub in jax.core.jaxprs_in_params(eqn.params):
        walk(sub)

  walk(jaxpr.jaxpr)
  flat = [d for stage in SCHEDULES[height] for d in stage]
  assert dilations == flat and paddings == flat


def test_drop_path_rates_are_torch_linspace():
  want = torch.linspace(0, 0.2, 18).tolist()
  got = litemono.drop_path_rates()
  assert len(got) == 18 and got[0] == 0.0
  np.testing.assert_allclose(got, want, rtol=1e-6)


def test_drop_path_semantics():
  x = jnp.ones((4000, 2, 2, 3))
  dp = litemono.DropPath(0.25)
  np.testing.assert_array_equal(dp.apply({}, x, deterministic=True), x)
  np.testing.assert_array_equal(litemono.DropPath(0.0).apply({}, x, deterministic=False), x)
  y = np.asarray(dp.apply({}, x, deterministic=False, rngs={"dropout": jax.random.PRNGKey(0)}))
  per_sample = y.reshape(4000, -1)
  assert np.all(per_sample == per_sample[:, :1])  # one decision per sample
  vals = set(np.unique(per_sample).tolist())
  assert vals == {0.0, np.float32(1 / 0.75)}
  assert abs((per_sample[:, 0] > 0).mean() - 0.75) < 0.03
  with pytest.raises(Exception, match="dropout"):
    dp.apply({}, x, deterministic=False)


@pytest.mark.parametrize("block", ["dilated", "lgfi"])
def test_blocks_drop_their_branch_in_training(block):
  """With rate 0.5, each sample's output is either its input or input + 2·branch."""
  c, b = 16, 64
  make = {"dilated": lambda rate: litemono.DilatedConv(c, 2, rate),
          "lgfi": lambda rate: litemono.LGFI(c, 8, True, rate)}[block]
  rng = np.random.default_rng(1)
  x = jnp.asarray(rng.standard_normal((b, 4, 6, c)).astype(np.float32))
  template = jax.eval_shape(functools.partial(make(0.5).init, train=False), jax.random.PRNGKey(2), x)
  v = jax.tree_util.tree_map(lambda t: 0.3 * rng.standard_normal(t.shape).astype(np.float32),
                             template)
  v["batch_stats"] = jax.tree_util.tree_map(np.abs, v.get("batch_stats", {}))

  @jax.jit
  def run(v, x):
    # The same block without drop path gives the branch (BN on batch statistics).
    branch = make(0.0).apply(v, x, train=True, mutable=["batch_stats"])[0] - x
    out, _ = make(0.5).apply(v, x, train=True, rngs={"dropout": jax.random.PRNGKey(3)},
                             mutable=["batch_stats"])
    return out, branch

  out, branch = run(v, x)
  kept = np.asarray(jnp.any(out != x, axis=(1, 2, 3)))
  assert 0 < kept.sum() < b
  np.testing.assert_array_equal(np.asarray(out)[~kept], np.asarray(x)[~kept])
  np.testing.assert_allclose(np.asarray(out)[kept], np.asarray(x + 2 * branch)[kept],
                             rtol=1e-5, atol=1e-6)


def test_encoder_needs_dropout_rng_only_when_training():
  model = litemono.LiteMonoEncoder()
  x = jax.ShapeDtypeStruct((1, 192, 640, 3), jnp.float32)
  template = BACKBONE.encoder_template()
  jax.eval_shape(lambda v, inp: model.apply(v, inp, train=False), template, x)
  with pytest.raises(Exception, match="dropout"):
    jax.eval_shape(lambda v, inp: model.apply(v, inp, train=True, mutable=["batch_stats"]),
                   template, x)
  jax.eval_shape(lambda v, inp, k: model.apply(v, inp, train=True, mutable=["batch_stats"],
                                                rngs={"dropout": k}),
                 template, x, jax.random.PRNGKey(0))


def test_parameter_counts():
  enc, dec = assert_parameter_counts_match("Lite-Mono", BACKBONE, torch_encoder(), t_decoder(),
                                          "paper 3.1M")
  # The unused DilatedConv norms are part of it: 2·C each for 3 + 3 + 9 blocks.
  params = BACKBONE.encoder_template()["params"]
  masked = jax.tree_util.tree_map(lambda p, m: 0 if m else int(np.prod(p.shape)), params,
                                  BACKBONE.trainable_mask(params))
  assert sum(jax.tree_util.tree_leaves(masked)) == 2 * (48 * 3 + 80 * 3 + 128 * 9) == 3_072
  assert 3.0e6 < enc + dec < 3.15e6


def test_state_dict_round_trip_and_strictness():
  sd = state_dict_np(torch_encoder())
  back = assert_round_trip(BACKBONE.encoder_from_torch, sd)
  assert "stages.2.8.norm.weight" in back and "stages.2.9.pos_embd.token_projection.weight" not in back
  bad = dict(sd)
  del bad["stages.0.0.norm.bias"]
  bad["stages.0.3.xca.bogus"] = np.zeros(3, np.float32)
  with pytest.raises(weights.ConversionError, match="stages.0.0.norm.bias"):
    BACKBONE.encoder_from_torch(bad)
  assert_round_trip(BACKBONE.decoder_from_torch, state_dict_np(t_decoder()))


def test_trainable_mask_excludes_only_the_unused_norms():
  params = BACKBONE.encoder_template()["params"]
  mask = BACKBONE.trainable_mask(params)
  flat = {".".join(k): m for k, m in traverse_util.flatten_dict(mask).items()}
  assert set(flat) == {".".join(k) for k in traverse_util.flatten_dict(dict(params))}
  frozen = sorted(k for k, m in flat.items() if not m)
  assert len(frozen) == 2 * 15
  assert all(k.split(".")[3] == "norm" for k in frozen)
  assert flat["stages.0.3.norm.scale"] and flat["stages.0.2.pwconv1.kernel"]


def test_imagenet_rule():
  sd = state_dict_np(torch_encoder())
  file = {"model": {**sd, "norm.weight": np.ones(128, np.float32), "norm.bias": np.zeros(128, np.float32),
                    "head.weight": np.zeros((1000, 128), np.float32),
                    "head.bias": np.zeros(1000, np.float32)}}
  variables = backbones.litemono_imagenet_to_encoder(file)
  back = weights.flax_to_torch(variables)
  assert_state_dict_equal(back, without_bn_counters(sd))
  # A key missing from the file keeps the fresh value (model_dict.update), or
  # is an error when no fresh variables are given.
  partial = {k: v for k, v in file["model"].items() if not k.startswith("stages.1.0.pwconv1")}
  with pytest.raises(weights.ConversionError, match="stages.1.0.pwconv1.weight"):
    backbones.litemono_imagenet_to_encoder(partial)
  rng = np.random.default_rng(0)
  fresh = jax.tree_util.tree_map(lambda t: rng.standard_normal(t.shape).astype(np.float32),
                                 BACKBONE.encoder_template())
  mixed = weights.flax_to_torch(backbones.litemono_imagenet_to_encoder(partial, base=fresh))
  np.testing.assert_array_equal(mixed["stages.1.0.pwconv1.weight"],
                                np.asarray(fresh["params"]["stages.1.0"]["pwconv1"]["kernel"]).T)
  np.testing.assert_array_equal(mixed["stages.1.0.pwconv2.weight"], sd["stages.1.0.pwconv2.weight"])


def test_fusion_module_runs_on_litemono_features():
  _, feats, _ = eval_outputs()
  fusion = BACKBONE.fusion()
  assert fusion.num_ch_enc == (48, 80, 128) and fusion.first_level_scale == 4
  flow = jnp.asarray(np.random.default_rng(0).uniform(-3, 3, (1, 192, 640, 2)).astype(np.float32))
  mask = jnp.full((1, 192, 640, 1), 0.5)
  args = (feats, feats, feats, flow, flow, mask)
  template = jax.eval_shape(fusion.init, jax.random.PRNGKey(0), *args)
  rng = np.random.default_rng(1)
  fv = jax.tree_util.tree_map(lambda t: 0.05 * rng.standard_normal(t.shape).astype(np.float32),
                              template)
  fused = jax.jit(fusion.apply)(fv, *args)
  assert [o.shape for o in fused] == [f.shape for f in feats]
  assert all(bool(jnp.all(jnp.isfinite(o))) for o in fused)
  # The fused features fit the decoder.
  jax.eval_shape(BACKBONE.decoder().init, jax.random.PRNGKey(0), fused)


def test_decoder_torch_style_init():
  params = BACKBONE.decoder_template()["params"]
  p = BACKBONE.decoder_param_init(params, jax.random.PRNGKey(0))
  k = np.asarray(p["decoder.1"]["conv"]["conv"]["kernel"])
  assert abs(k.std() - 0.02) < 0.002
  assert all(np.all(np.asarray(b) == 0) for path, b in jax.tree_util.tree_leaves_with_path(p)
             if path[-1].key == "bias")
  assert jax.tree_util.tree_structure(p) == jax.tree_util.tree_structure(params)
