"""Mono-ViFI's multi-frame feature fusion module, in NHWC.

At every encoder level, in the paper's two steps:

* **MAFA**, motion-aware feature alignment (``mafa``): the previous and next
  frames' features are warped to the centre frame with IFRNet's flows
  (centre→prev, centre→next), and each is tagged with a Fourier encoding of
  its flow;
* **OAFF**, occlusion-alleviated feature fusion (``oaff``): the two aligned
  neighbours are blended with IFRNet's merge mask, ``m·prev + (1 − m)·next``,
  so that a pixel occluded in one neighbour is taken from the other;

then a 1×1 ConvBlock maps ``cat[centre, its zero-flow encoding, blended]``
back to the encoder's channel count.

Two different downsampled flows are used on purpose, as in the official code:

* the *warping* flow of a level is the full-resolution flow resized straight to
  the level's size (bilinear, ``align_corners=False``, no antialias) with x
  scaled by ``w/W`` and y by ``h/H``;
* the *embedding* flow is halved progressively, level after level: each step is
  a ×0.5 bilinear resize (the mean of every 2×2 block) followed by ×0.5 on both
  components. A first level at ``H/s`` takes ``log2(s)`` such steps.

Parameter names mirror the PyTorch state dict: ``fusion_conv.<k>.conv.conv.*``
with ``k = L − 1 − level`` (the official ModuleList is built from the deepest
level up).
"""

from typing import Callable, List, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mono_vifi_jax.flow_encoding import encoded_channels, fourier_encode
from mono_vifi_jax.models.layers import ConvBlock1x1
from mono_vifi_jax.models.resnet import NUM_CH_ENC as RESNET_NUM_CH_ENC
from mono_vifi_jax.warp import flow_warp, resize_bilinear

Array = jax.Array


def halve_flow(flow: Array) -> Array:
  """``F.interpolate(scale_factor=0.5, bilinear, align_corners=False)`` then ×0.5.

  With a scale factor of 0.5 PyTorch samples at ``2·dst + 0.5``, so every output
  is the mean of one 2×2 block (an odd last row/column is dropped, as
  ``floor(in/2)`` outputs are made). The flow values are halved too, since they
  are in pixels of the new resolution.

  The four taps are summed in PyTorch's CPU order, ``((¼a + ¼b) + ¼c) + ¼d``
  (a, b the top pair), which makes the result bit-identical to it. That matters
  here: the flow is then multiplied by up to 2^9 inside sin/cos, so one ulp of
  difference would already move the highest-frequency channels by ~1e-4.

  Args:
    flow: ``[B, H, W, C]``.

  Returns:
    ``[B, H // 2, W // 2, C]``.
  """
  _, h, w, _ = flow.shape
  x = flow[:, :2 * (h // 2), :2 * (w // 2)]
  top, bottom = x[:, 0::2], x[:, 1::2]
  q = 0.25
  x = ((q * top[:, :, 0::2] + q * top[:, :, 1::2]) + q * bottom[:, :, 0::2]) + q * bottom[:, :, 1::2]
  return 0.5 * x


def resize_flow(flow: Array, size: Tuple[int, int]) -> Array:
  """Resizes a pixel flow ``[B, H, W, 2]`` to ``size = (h, w)``, scaling x by ``w/W`` and y by ``h/H``."""
  _, hh, ww, _ = flow.shape
  h, w = int(size[0]), int(size[1])
  scale = jnp.asarray([w / ww, h / hh], jnp.float32)
  return resize_bilinear(flow, (h, w)) * scale


def embedding_flows(flow: Array, num_levels: int, first_level_scale: int = 2) -> List[Array]:
  """The progressively halved flows that get Fourier-encoded, finest level first.

  Args:
    flow: ``[B, H, W, 2]`` full-resolution flow in pixels.
    num_levels: number of encoder levels L.
    first_level_scale: downsampling of level 0 (2 for ResNet/HRNet, 4 for Lite-Mono);
      a power of two. Level ``i`` is at ``H / (first_level_scale · 2^i)``.

  Returns:
    L flows ``[B, h_i, w_i, 2]`` in pixels of their level.
  """
  steps = _log2(first_level_scale)
  out = []
  x = flow
  for level in range(num_levels):
    for _ in range(steps if level == 0 else 1):
      x = halve_flow(x)
    out.append(x)
  return out


def mafa(feats: Array, flow: Array, embedding_flow: Array,
         embed: Callable[[Array], Array]) -> Tuple[Array, Array]:
  """Motion-aware feature alignment of one neighbour at one level.

  Args:
    feats: ``[B, h, w, C]`` the neighbour's features at this level.
    flow: ``[B, H, W, 2]`` the backward flow centre→neighbour at full
      resolution, in pixels, (x, y); resized to ``h × w`` for the warp
      (``resize_flow``).
    embedding_flow: ``[B, h, w, 2]`` the progressively halved flow of this
      level (``embedding_flows``), which is encoded.
    embed: the Fourier encoding, ``[..., 2] → [..., 2 + 4·num_freqs]``.

  Returns:
    ``(aligned, embedding)``: the features bilinearly warped to the centre frame
    (``warp.flow_warp``, border clamp), ``[B, h, w, C]``, and the flow's
    encoding, ``[B, h, w, 2 + 4·num_freqs]``.
  """
  h, w = feats.shape[1:3]
  return flow_warp(feats, resize_flow(flow, (h, w))), embed(embedding_flow)


def oaff(mask: Array, prev_parts: Sequence[Array], next_parts: Sequence[Array]) -> List[Array]:
  """Occlusion-alleviated feature fusion: the neighbours blended by IFRNet's merge mask.

  ``m·prev + (1 − m)·next`` for each part (the aligned features, the flow
  encodings), with ``m`` the mask resized to the parts' level (bilinear,
  ``align_corners=False``). Blending part by part gives the values of blending
  their concatenation; XLA's CPU fusion of one blend over a concatenation of
  gathers and sines ran 3× slower.

  Args:
    mask: ``[B, H, W, 1]`` the weight of the previous frame, full resolution.
    prev_parts, next_parts: matching lists of ``[B, h, w, C_k]``.

  Returns:
    The blended parts.
  """
  h, w = prev_parts[0].shape[1:3]
  m = resize_bilinear(mask, (h, w))
  return [m * p + (1.0 - m) * n for p, n in zip(prev_parts, next_parts)]


def _log2(scale: int) -> int:
  steps = int(scale).bit_length() - 1
  if scale < 2 or (1 << steps) != scale:
    raise ValueError(f"first_level_scale must be a power of two >= 2, got {scale}")
  return steps


class _FusionConvs(nn.Module):
  """``fusion_conv``: one ConvBlock1x1 per level, named ``L − 1 − level``."""
  num_ch_enc: Tuple[int, ...]

  @nn.compact
  def __call__(self, feats: Sequence[Array]) -> List[Array]:
    n = len(self.num_ch_enc)
    return [ConvBlock1x1(self.num_ch_enc[level], name=str(n - 1 - level))(x)
            for level, x in enumerate(feats)]


class FusionModule(nn.Module):
  """Fuses the features of three frames into features of the centre frame.

  Attributes:
    num_ch_enc: channels of each encoder level, finest first
      (ResNet18 ``(64, 64, 128, 256, 512)``; Lite-Mono ``(48, 80, 128)``).
    first_level_scale: downsampling of level 0 relative to the flows' resolution
      (2 for ResNet/HRNet, 4 for Lite-Mono).
    num_freqs: Fourier frequencies ``2^0 … 2^(num_freqs−1)``; ``2 + 4·num_freqs``
      embedding channels.
    use_pi: multiply the frequencies by π (the paper's formula); False is the
      official code and what its checkpoints expect.
  """
  num_ch_enc: Tuple[int, ...] = RESNET_NUM_CH_ENC
  first_level_scale: int = 2
  num_freqs: int = 10
  use_pi: bool = False

  def _embed(self, flow: Array) -> Array:
    return fourier_encode(flow, num_freqs=self.num_freqs, include_input=True, use_pi=self.use_pi)

  @nn.compact
  def __call__(self, feats_prev: Sequence[Array], feats_centre: Sequence[Array],
               feats_next: Sequence[Array], flow_prev: Array, flow_next: Array,
               mask: Array) -> List[Array]:
    """Fuses one level at a time.

    Args:
      feats_prev, feats_centre, feats_next: L features ``[B, h_i, w_i, C_i]`` of the
        previous, centre and next frames, finest first.
      flow_prev, flow_next: ``[B, H, W, 2]`` backward flows centre→prev and
        centre→next in pixels of the full resolution, (x, y) order (IFRNet's
        ``flow0``, ``flow1`` with ``img0`` = prev, ``img1`` = next).
      mask: ``[B, H, W, 1]`` IFRNet's merge mask, the weight of the *previous*
        frame.

    Returns:
      L fused features ``[B, h_i, w_i, C_i]``.
    """
    n = len(self.num_ch_enc)
    if not len(feats_prev) == len(feats_centre) == len(feats_next) == n:
      raise ValueError(f"FusionModule expects {n} feature levels per frame, got "
                       f"{len(feats_prev)}, {len(feats_centre)}, {len(feats_next)}")
    emb_prev = embedding_flows(flow_prev, n, self.first_level_scale)
    emb_next = embedding_flows(flow_next, n, self.first_level_scale)
    fused = []
    for level in range(n):
      f_c = feats_centre[level]
      b, h, w, _ = f_c.shape
      if emb_prev[level].shape[1:3] != (h, w):
        raise ValueError(f"FusionModule level {level}: features are {h}x{w} but the embedding "
                         f"flow is {emb_prev[level].shape[1]}x{emb_prev[level].shape[2]}; check "
                         f"first_level_scale={self.first_level_scale} and the flow size "
                         f"{flow_prev.shape[1]}x{flow_prev.shape[2]}")
      # The centre frame's flow to itself is zero: input and sin terms 0, cos terms 1.
      centre_emb = jnp.broadcast_to(self._embed(jnp.zeros((1, 1, 1, 2), f_c.dtype)),
                                    (b, h, w, encoded_channels(self.num_freqs)))
      aligned_prev = mafa(feats_prev[level], flow_prev, emb_prev[level], self._embed)
      aligned_next = mafa(feats_next[level], flow_next, emb_next[level], self._embed)
      warped, embedded = oaff(mask, aligned_prev, aligned_next)
      fused.append(jnp.concatenate([f_c, centre_emb, warped, embedded], axis=-1))
    return _FusionConvs(tuple(self.num_ch_enc), name="fusion_conv")(fused)


def fused_in_channels(ch: int, num_freqs: int = 10) -> int:
  """Input channels of one level's ConvBlock1x1: ``2·(C + 2 + 4·num_freqs)``."""
  return 2 * (ch + encoded_channels(num_freqs))
