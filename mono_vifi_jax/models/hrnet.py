"""D-HRNet: the HRNet-W18 depth encoder and the D-HRNet depth decoder, in NHWC.

Encoder (``networks/hrnet_encoder.py`` + ``DHRNet.py:DepthEncoder``): the
HRNet-W18 trunk with its stem output prepended, giving
``[f0 64@H/2, 18@H/4, 36@H/8, 72@H/16, 144@H/32]``. Every conv has no bias and
PyTorch's default init, and is followed by BatchNorm. Unlike the original
HRNet, the fuse layers upsample with **bilinear, align_corners=True**.

Parameter names mirror the official state dict, ``encoder.<HRNet name>``:

* stem ``conv1, bn1, conv2, bn2``; ``layer1.<b>`` Bottlenecks (``conv1..3``,
  ``bn1..3``, ``downsample.{0,1}`` in block 0);
* ``transition1.0.{0,1}`` (256→18, stride 1), ``transition1.1.0.{0,1}``
  (256→36, stride 2), ``transition2.2.0.{0,1}``, ``transition3.3.0.{0,1}``;
* ``stage<s>.<m>.branches.<b>.<k>.{conv1,bn1,conv2,bn2}`` and
  ``stage<s>.<m>.fuse_layers.<i>.<j>.{0,1}`` for ``j > i`` (1×1 conv + BN),
  ``stage<s>.<m>.fuse_layers.<i>.<j>.<k>.{0,1}`` for ``j < i`` (stride-2 3×3
  conv + BN, ReLU between them).

Every block's and module's output passes through ``layers.materialize`` (the
identity, exactly): without it XLA's CPU fusion recomputes each branch's
residual chain in every consumer, and the step compiles 1.5× and runs 1.45×
slower (docs/performance.md).

The decoder (``DHRNet.py:DepthDecoder``) keys are ``decoder.0`` … ``decoder.24``
in the order of ``DECODER_ORDER``.
"""

import functools
from typing import Any, List, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mono_vifi_jax.models.layers import (BatchNorm, Conv2d, Conv3x3, ConvBlock, ConvBlock1x1, normalize_image,
                                         materialize)
from mono_vifi_jax.warp import resize_bilinear, upsample_nearest

Array = jax.Array

STEM_CHANNELS = 64
LAYER1_BLOCKS = 4
LAYER1_PLANES = 64  # Bottleneck width; the output has 4× as many channels.
# (branch channels, modules) of stages 2, 3, 4 of HRNet-W18; 4 BasicBlocks per branch.
STAGES = (((18, 36), 1), ((18, 36, 72), 4), ((18, 36, 72, 144), 3))
BRANCH_BLOCKS = 4
NUM_CH_ENC = (STEM_CHANNELS,) + STAGES[-1][0]

# decoder.N: (kind, level, target or (source, target) branch), in the
# official ModuleList order. "pc" = ConvBlock C→C ("parallel_conv"),
# "c1" = ConvBlock1x1 from branch s to branch t's channels ("conv1x1").
DECODER_ORDER = (
    ("pc", 0, 1), ("pc", 0, 2), ("pc", 0, 3), ("pc", 0, 4),
    ("c1", 0, (2, 1)), ("c1", 0, (3, 2)), ("c1", 0, (3, 1)),
    ("c1", 0, (4, 3)), ("c1", 0, (4, 2)), ("c1", 0, (4, 1)),
    ("pc", 1, 1), ("pc", 1, 2), ("pc", 1, 3),
    ("c1", 1, (2, 1)), ("c1", 1, (3, 2)), ("c1", 1, (3, 1)),
    ("pc", 2, 1), ("pc", 2, 2), ("c1", 2, (2, 1)),
    ("pc", 3, 0), ("pc", 3, 1), ("c1", 3, (1, 0)),
    ("pc", 4, 0), ("pc", 5, 0), ("dispconv", 0, 0),
)


def _conv(features: int, kernel_size: int, stride: int, name: str, dtype) -> Conv2d:
  # HRNet convs: no bias, zero padding k//2, PyTorch's default init.
  return Conv2d(features, kernel_size, stride=stride, padding=kernel_size // 2, use_bias=False,
                dtype=dtype, name=name)


class HRBasicBlock(nn.Module):
  """HRNet's ``BasicBlock`` (stride 1, no projection): two 3×3 conv+BN, residual, ReLU."""
  features: int
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, x: Array, *, train: bool) -> Array:
    norm = functools.partial(BatchNorm, use_running_average=not train, dtype=self.dtype)
    y = nn.relu(norm(name="bn1")(_conv(self.features, 3, 1, "conv1", self.dtype)(x)))
    y = norm(name="bn2")(_conv(self.features, 3, 1, "conv2", self.dtype)(y))
    return materialize(nn.relu(y + x), self)


class Bottleneck(nn.Module):
  """ResNet's ``Bottleneck`` (expansion 4, stride 1) with an optional 1×1 conv+BN projection."""
  planes: int
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, x: Array, *, train: bool) -> Array:
    norm = functools.partial(BatchNorm, use_running_average=not train, dtype=self.dtype)
    out_ch = 4 * self.planes
    y = nn.relu(norm(name="bn1")(_conv(self.planes, 1, 1, "conv1", self.dtype)(x)))
    y = nn.relu(norm(name="bn2")(_conv(self.planes, 3, 1, "conv2", self.dtype)(y)))
    y = norm(name="bn3")(_conv(out_ch, 1, 1, "conv3", self.dtype)(y))
    if x.shape[-1] != out_ch:
      x = norm(name="downsample.1")(_conv(out_ch, 1, 1, "downsample.0", self.dtype)(x))
    return materialize(nn.relu(y + x), self)


class HighResolutionModule(nn.Module):
  """One HRNet module: parallel branches, then every output fuses every branch.

  Output branch i sums ``x_i`` and, for each other branch j,
  * j > i: ``resize_ac(BN(conv1×1(x_j)))`` to branch i's size, bilinear with
    ``align_corners=True``;
  * j < i: ``i − j`` stride-2 3×3 conv+BN, with ReLU after all but the last;
  then applies ReLU. Branch 0's own input is used without a layer.
  """
  channels: Tuple[int, ...]
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, xs: Sequence[Array], *, train: bool) -> List[Array]:
    norm = functools.partial(BatchNorm, use_running_average=not train, dtype=self.dtype)
    xs = list(xs)
    for b, ch in enumerate(self.channels):
      for k in range(BRANCH_BLOCKS):
        xs[b] = HRBasicBlock(ch, dtype=self.dtype, name=f"branches.{b}.{k}")(xs[b], train=train)
    out = []
    for i, ch_i in enumerate(self.channels):
      terms = []
      for j, ch_j in enumerate(self.channels):
        name = f"fuse_layers.{i}.{j}"
        z = xs[j]
        if j > i:
          z = norm(name=f"{name}.1")(_conv(ch_i, 1, 1, f"{name}.0", self.dtype)(z))
          z = resize_bilinear(z, xs[i].shape[1:3], align_corners=True)
        elif j < i:
          for k in range(i - j):
            last = k == i - j - 1
            z = _conv(ch_i if last else ch_j, 3, 2, f"{name}.{k}.0", self.dtype)(z)
            z = norm(name=f"{name}.{k}.1")(z)
            if not last:
              z = nn.relu(z)
        terms.append(z)
      # Summed in branch order, as the official loop does.
      y = terms[0]
      for z in terms[1:]:
        y = y + z
      out.append(materialize(nn.relu(y), self))
    return out


class HighResolutionNet(nn.Module):
  """The HRNet-W18 trunk, returning the stem output and the four stage-4 branches."""
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, x: Array, *, train: bool) -> List[Array]:
    """``[B, H, W, 3]`` (normalised) -> the five features of ``DHRNetEncoder``."""
    norm = functools.partial(BatchNorm, use_running_average=not train, dtype=self.dtype)
    dt = self.dtype

    def conv_bn_relu(z, features, stride, name):
      return nn.relu(norm(name=f"{name}.1")(_conv(features, 3, stride, f"{name}.0", dt)(z)))

    x = nn.relu(norm(name="bn1")(_conv(STEM_CHANNELS, 3, 2, "conv1", dt)(x)))
    outputs = [x]
    x = nn.relu(norm(name="bn2")(_conv(STEM_CHANNELS, 3, 2, "conv2", dt)(x)))
    for b in range(LAYER1_BLOCKS):
      x = Bottleneck(LAYER1_PLANES, dtype=dt, name=f"layer1.{b}")(x, train=train)

    # transition1 turns the 256-channel layer1 output into the first two branches.
    first_channels = STAGES[0][0]
    ys = [conv_bn_relu(x, first_channels[0], 1, "transition1.0"),
          conv_bn_relu(x, first_channels[1], 2, "transition1.1.0")]
    for s, (channels, modules) in enumerate(STAGES):
      if s > 0:
        # transition<s+1>: the existing branches pass through unchanged; a new
        # one is made from the lowest-resolution branch by one stride-2 conv.
        new = len(channels) - 1
        ys.append(conv_bn_relu(ys[-1], channels[new], 2, f"transition{s + 1}.{new}.0"))
      for m in range(modules):
        ys = HighResolutionModule(channels, dtype=dt, name=f"stage{s + 2}.{m}")(ys, train=train)
    return outputs + ys


class DHRNetEncoder(nn.Module):
  """D-HRNet's depth encoder: ``(x − 0.45)/0.225`` then HRNet-W18 (submodule ``encoder``).

  BatchNorm runs on batch statistics with ``train=True`` (pass
  ``mutable=["batch_stats"]``; PyTorch momentum, unbiased running variance)
  and on the running statistics otherwise.

  Attributes:
    dtype: computation dtype (parameters and BN statistics stay float32).
  """
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, x: Array, *, train: bool) -> List[Array]:
    """Encodes images into five feature maps.

    Args:
      x: ``[B, H, W, 3]`` RGB in ``[0, 1]``; H and W multiples of 32.
      train: use (and update) batch statistics in BatchNorm.

    Returns:
      ``[B, H/2, W/2, 64]``, ``[B, H/4, W/4, 18]``, ``[B, H/8, W/8, 36]``,
      ``[B, H/16, W/16, 72]``, ``[B, H/32, W/32, 144]``.
    """
    if x.shape[-1] != 3:
      raise ValueError(f"D-HRNet expects [B, H, W, 3] RGB input, got shape {x.shape}")
    return HighResolutionNet(dtype=self.dtype, name="encoder")(normalize_image(x), train=train)


class DHRNetDecoder(nn.Module):
  """D-HRNet's depth decoder (``DHRNet.py:DepthDecoder``, scale 0 only).

  With ``e0 … e4`` the encoder features, ``pc`` a ConvBlock C→C, ``c1`` a
  ConvBlock1x1 to the target branch's channels and ``up s`` nearest ×s:

  * level 0: ``d_k = pc(e_k)`` (k = 1…4); ``m1 = d1 + c1(up2 d2) + c1(up4 d3)
    + c1(up8 d4)``, ``m2 = d2 + c1(up2 d3) + c1(up4 d4)``, ``m3 = d3 + c1(up2 d4)``;
  * level 1: ``d_k = pc(m_k)`` (k = 1…3); ``n1 = d1 + c1(up2 d2) + c1(up4 d3)``,
    ``n2 = d2 + c1(up2 d3)``;
  * level 2: ``p1 = pc(n1) + c1(up2 pc(n2))``;
  * level 3: ``q0 = pc(e0) + c1(up2 pc(p1))`` (64 channels at H/2);
  * head: ``ConvBlock(64→32)``, nearest ×2 to H, ``ConvBlock(32→16)``,
    ``sigmoid(Conv3x3(16→1))``.

  The ``c1`` convs run *after* the upsampling, at the target resolution. Keys
  ``decoder.N`` follow ``DECODER_ORDER``. No BatchNorm, no ``train`` flag.

  Attributes:
    num_ch_enc: channels of ``e0 … e4`` (checked against the input).
    num_output_channels: channels of the output disparity.
    dtype: computation dtype (the sigmoid output is float32).
  """
  num_ch_enc: Sequence[int] = NUM_CH_ENC
  num_output_channels: int = 1
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, features: Sequence[Array]) -> Array:
    """Decodes ``[e0, …, e4]`` into ``[B, H, W, num_output_channels]`` sigmoid disparity.

    ``H = 2·height(e0)``. Not yet scaled to depth (see ``geometry.disp_to_depth``).
    """
    ch = tuple(self.num_ch_enc)
    got = tuple(f.shape[-1] for f in features)
    if got != ch:
      raise ValueError(f"expected feature channels {ch}, got {got}")
    index = {(kind, level, which): n for n, (kind, level, which) in enumerate(DECODER_ORDER)}
    dt = self.dtype

    def pc(level, k, x, out=None):
      return ConvBlock(ch[k] if out is None else out, dtype=dt,
                       name=f"decoder.{index[('pc', level, k)]}")(x)

    def c1(level, src, dst, x):
      """ConvBlock1x1 on ``x`` (branch ``src``) upsampled to branch ``dst``."""
      x = upsample_nearest(x, 2 ** (src - dst))
      return ConvBlock1x1(ch[dst], dtype=dt, name=f"decoder.{index[('c1', level, (src, dst))]}")(x)

    def fuse(level, d):
      """``m_t = d_t + Σ_{s>t} c1(up d_s)`` for every target t except the coarsest."""
      return {t: sum((c1(level, s, t, d[s]) for s in d if s > t), d[t]) for t in list(d)[:-1]}

    e = list(features)
    d = {k: pc(0, k, e[k]) for k in (1, 2, 3, 4)}
    m = fuse(0, d)
    d = {k: pc(1, k, m[k]) for k in (1, 2, 3)}
    n = fuse(1, d)
    d = {k: pc(2, k, n[k]) for k in (1, 2)}
    p1 = fuse(2, d)[1]
    q0 = pc(3, 0, e[0]) + c1(3, 1, 0, pc(3, 1, p1))
    x = pc(4, 0, q0, out=32)
    x = pc(5, 0, upsample_nearest(x, 2), out=16)
    logits = Conv3x3(self.num_output_channels, dtype=dt,
                     name=f"decoder.{index[('dispconv', 0, 0)]}")(x)
    return nn.sigmoid(logits.astype(jnp.float32))
