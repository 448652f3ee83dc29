"""Small PyTorch reference modules and helpers shared by the parity tests.

Every module here is written for the tests from torch.nn primitives; nothing
is imported from the official Mono-ViFI, monodepth2, torchvision-model or
IFRNet code. The attribute names follow the official module trees (so a
module's ``state_dict()`` has the checkpoint key layout that the converters
read), and the forward passes follow the official dataflow, so the outputs are
an independent reference for the Flax models. Only the tests import this file.

Tensors are NCHW here, as in PyTorch; ``torch_ref.to_nchw``/``to_nhwc`` move
arrays across to the NHWC Flax side.
"""

import jax
import numpy as np
from torch_ref import F, max_rel_err, torch

from mono_vifi_jax import weights

tnn = torch.nn

RESNET18_NUM_CH_ENC = (64, 64, 128, 256, 512)
MONODEPTH2_NUM_CH_DEC = (16, 32, 64, 128, 256)

# ----------------------------------------------------------------------------- ResNet encoder


class TBasicBlock(tnn.Module):
  """torchvision's BasicBlock (``conv1``, ``bn1``, ``conv2``, ``bn2``, ``downsample.{0,1}``).

  ``downsample`` (1×1 conv + BN) exists only when the stride or the channel
  count changes, as in torchvision.
  """

  def __init__(self, cin, cout, stride):
    super().__init__()
    self.conv1 = tnn.Conv2d(cin, cout, 3, stride, 1, bias=False)
    self.bn1 = tnn.BatchNorm2d(cout)
    self.relu = tnn.ReLU()
    self.conv2 = tnn.Conv2d(cout, cout, 3, 1, 1, bias=False)
    self.bn2 = tnn.BatchNorm2d(cout)
    self.downsample = None
    if stride != 1 or cin != cout:
      self.downsample = tnn.Sequential(tnn.Conv2d(cin, cout, 1, stride, bias=False),
                                       tnn.BatchNorm2d(cout))

  def forward(self, x):
    y = self.bn2(self.conv2(self.relu(self.bn1(self.conv1(x)))))
    return self.relu(y + (x if self.downsample is None else self.downsample(x)))


class TResNet18(tnn.Module):
  """torchvision's resnet18 layout (``conv1``, ``bn1``, ``layer1..4``, ``fc``).

  ``fc`` is built for the key layout of an ImageNet file; ``features`` does not
  use it.
  """

  def __init__(self, in_channels=3):
    super().__init__()
    self.conv1 = tnn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
    self.bn1 = tnn.BatchNorm2d(64)
    self.relu = tnn.ReLU()
    self.maxpool = tnn.MaxPool2d(3, 2, 1)
    chans = RESNET18_NUM_CH_ENC  # the stem's 64, then layer1..4
    for s in range(4):
      stride = 1 if s == 0 else 2
      setattr(self, f"layer{s + 1}", tnn.Sequential(TBasicBlock(chans[s], chans[s + 1], stride),
                                                    TBasicBlock(chans[s + 1], chans[s + 1], 1)))
    self.avgpool = tnn.AdaptiveAvgPool2d(1)
    self.fc = tnn.Linear(512, 1000)

  def features(self, x):
    """The five feature maps [B, C, H/2^k, W/2^k], k = 1..5: the stem, then layer1..4."""
    x = self.relu(self.bn1(self.conv1(x)))
    out = [x]
    x = self.maxpool(x)
    for s in range(4):
      x = getattr(self, f"layer{s + 1}")(x)
      out.append(x)
    return out


class TResNetEncoder(tnn.Module):
  """Mono-ViFI's ResNet depth / pose encoder: the ResNet sits in ``encoder``.

  Input [B, 3·num_input_images, H, W] in [0, 1], normalised by (x − 0.45) / 0.225.
  """

  def __init__(self, num_input_images=1):
    super().__init__()
    self.encoder = TResNet18(3 * num_input_images)

  def forward(self, x):
    return self.encoder.features((x - 0.45) / 0.225)


# ----------------------------------------------------------------------------- decoder blocks


class TConv3x3(tnn.Module):
  """monodepth2's Conv3x3: reflection padding by 1, then a 3×3 conv (keys ``conv.*``)."""

  def __init__(self, cin, cout):
    super().__init__()
    self.pad = tnn.ReflectionPad2d(1)
    self.conv = tnn.Conv2d(cin, cout, 3)

  def forward(self, x):
    return self.conv(self.pad(x))


class TConvBlock(tnn.Module):
  """monodepth2's ConvBlock: Conv3x3 then ELU (keys ``conv.conv.*``)."""

  def __init__(self, cin, cout):
    super().__init__()
    self.conv = TConv3x3(cin, cout)
    self.nonlin = tnn.ELU()

  def forward(self, x):
    return self.nonlin(self.conv(x))


class TConv1x1(tnn.Module):
  """A 1×1 conv with bias, wrapped like Conv3x3 (keys ``conv.*``)."""

  def __init__(self, cin, cout):
    super().__init__()
    self.conv = tnn.Conv2d(cin, cout, 1)

  def forward(self, x):
    return self.conv(x)


class TConvBlock1x1(tnn.Module):
  """ConvBlock1x1: Conv1x1 then ELU (keys ``conv.conv.*``)."""

  def __init__(self, cin, cout):
    super().__init__()
    self.conv = TConv1x1(cin, cout)

  def forward(self, x):
    return F.elu(self.conv(x))


class TDepthDecoder(tnn.Module):
  """The one-scale (scales=[0]) U-Net disparity decoder: ``decoder`` ModuleList.

  ``decoder.{2k, 2k+1}`` are the two ConvBlocks of level i = n−1−k (deepest
  first, the second one after the ×2 upsampling and the skip concatenation),
  ``decoder.{2n}`` the bare Conv3x3 giving the disparity through a sigmoid.
  With the defaults this is monodepth2's decoder on ResNet18 features (nearest
  upsampling); Lite-Mono's decoder is ``upsample="bilinear"`` (align_corners
  False) with ``upsample_disp=True``, which upsamples the disparity logits ×2
  once more before the sigmoid.

  Input: features [B, num_ch_enc[i], H_i, W_i], finest first. Output
  [B, 1, H, W], H = 2·H_0 (4·H_0 with upsample_disp).
  """

  def __init__(self, num_ch_enc=RESNET18_NUM_CH_ENC, num_ch_dec=MONODEPTH2_NUM_CH_DEC,
               upsample="nearest", upsample_disp=False):
    super().__init__()
    if upsample not in ("nearest", "bilinear"):
      raise ValueError(f"upsample must be 'nearest' or 'bilinear', got {upsample!r}")
    self.num_levels = n = len(num_ch_enc)
    self.upsample, self.upsample_disp = upsample, upsample_disp
    blocks = []
    for i in reversed(range(n)):
      blocks.append(TConvBlock(num_ch_enc[-1] if i == n - 1 else num_ch_dec[i + 1], num_ch_dec[i]))
      blocks.append(TConvBlock(num_ch_dec[i] + (num_ch_enc[i - 1] if i > 0 else 0), num_ch_dec[i]))
    blocks.append(TConv3x3(num_ch_dec[0], 1))
    self.decoder = tnn.ModuleList(blocks)

  def up(self, x):
    if self.upsample == "nearest":
      return F.interpolate(x, scale_factor=2, mode="nearest")
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)

  def forward(self, feats):
    x = feats[-1]
    for k, i in enumerate(reversed(range(self.num_levels))):
      x = self.up(self.decoder[2 * k](x))
      if i > 0:
        x = torch.cat([x, feats[i - 1]], 1)
      x = self.decoder[2 * k + 1](x)
    x = self.decoder[2 * self.num_levels](x)
    return torch.sigmoid(self.up(x) if self.upsample_disp else x)


class TPoseDecoder(tnn.Module):
  """monodepth2's PoseDecoder(num_input_features=1): ``net.0..3``, ReLU after net.0-2.

  Input: the encoder's feature list (only the last, [B, 512, h, w], is read) or
  that feature map alone. Output (axisangle, translation), each
  [B, num_frames, 1, 3], scaled by 0.01 as in the official code.
  """

  def __init__(self, num_frames=2):
    super().__init__()
    self.num_frames = num_frames
    self.net = tnn.ModuleList([
        tnn.Conv2d(512, 256, 1), tnn.Conv2d(256, 256, 3, 1, 1), tnn.Conv2d(256, 256, 3, 1, 1),
        tnn.Conv2d(256, 6 * num_frames, 1)])

  def forward(self, feats):
    x = feats[-1] if isinstance(feats, (list, tuple)) else feats
    for conv in self.net[:3]:
      x = F.relu(conv(x))
    out = 0.01 * self.net[3](x).mean(3).mean(2).view(-1, self.num_frames, 1, 6)
    return out[..., :3], out[..., 3:]


# ----------------------------------------------------------------------------- operators


def t_bilinear(x, size=None, scale_factor=None):
  """F.interpolate bilinear, align_corners=False (no antialias), on [B, C, H, W]."""
  return F.interpolate(x, size=size, scale_factor=scale_factor, mode="bilinear",
                       align_corners=False)


def t_warp(img, flow):
  """IFRNet's backward warp: img [B, C, H, W] at pixel + flow [B, 2, H, W] ((x, y) pixels).

  Through a normalised ``linspace(-1, 1)`` grid and grid_sample (bilinear,
  border, align_corners=True), as the official code does it.
  """
  b, _, h, w = flow.shape
  gx = torch.linspace(-1.0, 1.0, w).view(1, 1, w).expand(b, h, w)
  gy = torch.linspace(-1.0, 1.0, h).view(1, h, 1).expand(b, h, w)
  grid = torch.stack([gx + flow[:, 0] / ((w - 1.0) / 2.0), gy + flow[:, 1] / ((h - 1.0) / 2.0)], -1)
  return F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=True)


# ----------------------------------------------------------------------------- random values


def random_batchnorm(module, seed=None, kaiming_convs=False):
  """Random BatchNorm affines and running statistics, in place; returns ``module``.

  Draws from torch's global generator (re-seeded with ``seed`` first when one
  is given), module by module: BN weight U(0.5, 1.5), bias N(0, 0.1²), running
  mean N(0, 0.1²), running var U(0.5, 1.5); with ``kaiming_convs`` every
  Conv2d weight is redrawn as torchvision initialises it (Kaiming normal,
  fan_out, ReLU gain) in the same pass.
  """
  if seed is not None:
    torch.manual_seed(seed)
  with torch.no_grad():
    for m in module.modules():
      if kaiming_convs and isinstance(m, tnn.Conv2d):
        tnn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
      elif isinstance(m, tnn.BatchNorm2d):
        m.weight.uniform_(0.5, 1.5)
        m.bias.normal_(0.0, 0.1)
        m.running_mean.normal_(0.0, 0.1)
        m.running_var.uniform_(0.5, 1.5)
  return module


def random_biases_and_slopes(model, seed):
  """Biases U(−0.1, 0.1) and 1-D weights (PReLU slopes) U(−0.25, 0.75); ``model.eval()``.

  Meant for networks without normalisation layers (their 1-D weights would
  be redrawn as slopes too). Drawn from a generator seeded with ``seed``.
  """
  g = torch.Generator().manual_seed(seed)
  with torch.no_grad():
    for name, p in model.named_parameters():
      if p.ndim == 1 and name.endswith("weight"):
        p.copy_(torch.rand(p.shape, generator=g) - 0.25)
      elif name.endswith("bias"):
        p.copy_((torch.rand(p.shape, generator=g) - 0.5) * 0.2)
  return model.eval()


def rand_images(b, h, w, seed, channels=3):
  """Uniform [0, 1) images [b, channels, h, w] from a generator seeded with ``seed``."""
  return torch.rand(b, channels, h, w, generator=torch.Generator().manual_seed(seed))


def rand_features(b, h, w, num_ch, seed):
  """Uniform [0, 1) feature maps [b, num_ch[i], h/2^(i+1), w/2^(i+1)], one generator.

  Non-negative, like an encoder's post-ReLU features.
  """
  g = torch.Generator().manual_seed(seed)
  return [torch.rand(b, c, h // 2 ** (i + 1), w // 2 ** (i + 1), generator=g)
          for i, c in enumerate(num_ch)]


# ----------------------------------------------------------------------------- comparisons


def state_dict_np(model):
  """``model.state_dict()`` as {key: numpy copy} (parameters and buffers)."""
  return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


def without_bn_counters(state_dict):
  """``state_dict`` less BatchNorm's ``num_batches_tracked`` (the converters drop them)."""
  return {k: v for k, v in state_dict.items() if not k.endswith("num_batches_tracked")}


def assert_state_dict_equal(got, want):
  """Exactly ``want``'s keys, each array bit-identical (the failure names the key)."""
  assert set(got) == set(want)
  for k, v in want.items():
    np.testing.assert_array_equal(got[k], v, err_msg=k)


def assert_round_trip(convert, state_dict):
  """``convert(state_dict)`` (torch -> Flax variables), exported back, is ``state_dict``.

  Exported with ``weights.flax_to_torch``; BatchNorm counters are not
  expected back. Returns the exported {key: array}.
  """
  back = weights.flax_to_torch(convert(state_dict))
  assert_state_dict_equal(back, without_bn_counters(state_dict))
  return back


def n_params(variables):
  """Number of scalars in a Flax variables dict's ``params`` collection."""
  return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(variables["params"]))


def assert_parameter_counts_match(label, backbone, t_encoder, t_decoder, note):
  """A backbone's Flax encoder and decoder have as many parameters as the torch references.

  ``backbone`` is a ``backbones.get_backbone`` entry; ``t_encoder`` and
  ``t_decoder`` the torch modules. Prints the counts (``note``: the paper's
  figure); returns the Flax (encoder, decoder) counts.
  """
  enc_t = sum(p.numel() for p in t_encoder.parameters())
  dec_t = sum(p.numel() for p in t_decoder.parameters())
  enc = n_params(backbone.encoder_template())
  dec = n_params(backbone.decoder_template())
  print(f"{label} parameters: encoder {enc:,} + decoder {dec:,} = {enc + dec:,} "
        f"(torch reference {enc_t + dec_t:,}; {note})")
  assert (enc, dec) == (enc_t, dec_t)
  return enc, dec


def assert_close(name, got, want, tol=1e-5):
  """Same shape and max|got − want| / max|want| <= tol; prints both errors."""
  got, want = np.asarray(got), np.asarray(want)
  assert got.shape == want.shape, (name, got.shape, want.shape)
  err = float(np.max(np.abs(got - want)))
  rel = max_rel_err(got, want)
  print(f"{name}: max abs {err:.3e}, rel {rel:.3e}")
  assert rel <= tol, f"{name}: max abs error {err:.3e}, relative {rel:.3e} > {tol}"
