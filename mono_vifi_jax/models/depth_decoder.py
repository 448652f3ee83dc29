"""Depth decoders: encoder features -> sigmoid disparity at full resolution.

Only the ResNet (monodepth2) decoder lives here for now. Mono-ViFI trains with
``num_scales=1``, so every decoder produces scale 0 only; the other heads of
the original monodepth2 decoder are never built and have no keys.
"""

from typing import Any, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mono_vifi_jax.models.layers import Conv3x3, ConvBlock
from mono_vifi_jax.models.resnet import NUM_CH_ENC as RESNET_NUM_CH_ENC
from mono_vifi_jax.warp import upsample_nearest

Array = jax.Array

RESNET_NUM_CH_DEC = (16, 32, 64, 128, 256)


class DepthDecoder(nn.Module):
  """monodepth2's U-Net decoder for the ResNet encoders (``networks/monodepth2.py``).

  Starting from ``f4``, for ``i = 4 … 0``: ``ConvBlock(→ dec[i])``, nearest ×2
  upsampling, concatenation with ``f[i−1]`` (for ``i > 0``) along channels, and
  ``ConvBlock(→ dec[i])``; then ``sigmoid(Conv3x3(dec[0] → 1))``. Every
  ConvBlock is a reflection-padded 3×3 conv with bias followed by ELU.

  PyTorch keys: ``decoder.{2k, 2k+1}.conv.conv.{weight,bias}`` are the two
  ConvBlocks of level ``i = 4 − k`` (k = 0…4) and ``decoder.10.conv.*`` is the
  disparity conv. The decoder has no BatchNorm, so there is no ``train`` flag.

  Attributes:
    num_ch_enc: channels of ``f0 … f4`` (checked against the input).
    num_ch_dec: decoder channels per level, ``dec[0] … dec[4]``.
    num_output_channels: channels of the output disparity.
    dtype: computation dtype (the sigmoid output is float32).
  """
  num_ch_enc: Sequence[int] = RESNET_NUM_CH_ENC
  num_ch_dec: Sequence[int] = RESNET_NUM_CH_DEC
  num_output_channels: int = 1
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, features: Sequence[Array]) -> Array:
    """Decodes five encoder features into a disparity map.

    Args:
      features: ``[f0, …, f4]``, ``f_i`` of shape ``[B, H/2^(i+1), W/2^(i+1),
        num_ch_enc[i]]`` (the output of ``ResNetEncoder``).

    Returns:
      ``[B, H, W, num_output_channels]`` sigmoid disparity in ``(0, 1)`` at the
      encoder's input resolution (``H = 2·height(f0)``); not yet scaled to
      depth (see ``geometry.disp_to_depth``).
    """
    levels = len(self.num_ch_dec)
    got = tuple(f.shape[-1] for f in features)
    if got != tuple(self.num_ch_enc):
      raise ValueError(f"expected feature channels {tuple(self.num_ch_enc)}, got {got}")
    x = features[-1]
    for k, i in enumerate(range(levels - 1, -1, -1)):
      x = ConvBlock(self.num_ch_dec[i], dtype=self.dtype, name=f"decoder.{2 * k}")(x)
      x = upsample_nearest(x, 2)
      if i > 0:
        x = jnp.concatenate([x, features[i - 1].astype(x.dtype)], axis=-1)
      x = ConvBlock(self.num_ch_dec[i], dtype=self.dtype, name=f"decoder.{2 * k + 1}")(x)
    logits = Conv3x3(self.num_output_channels, dtype=self.dtype, name=f"decoder.{2 * levels}")(x)
    return nn.sigmoid(logits.astype(jnp.float32))
