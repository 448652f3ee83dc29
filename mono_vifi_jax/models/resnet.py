"""The ResNet depth and pose encoders (torchvision ResNet18/34 trunks), NHWC.

Mono-ViFI wraps a torchvision ResNet in a module whose attribute is called
``encoder``, both for depth (``networks/monodepth2.py``) and for pose
(``networks/posenet.py``, with ``3·n`` input channels). Every parameter key
therefore reads ``encoder.<torchvision name>``, e.g.
``encoder.layer1.0.conv1.weight`` or ``encoder.layer2.0.downsample.1.running_var``.
The Flax tree below reproduces those paths: a submodule ``encoder`` holding
``conv1``, ``bn1`` and the blocks ``layer<s>.<b>`` (dotted module names), each
block holding ``conv1``, ``bn1``, ``conv2``, ``bn2`` and, where the shape
changes, ``downsample.0`` (1×1 conv) and ``downsample.1`` (BatchNorm).

The ImageNet classifier ``fc`` is never used by the encoder and is not built;
its keys are dropped at conversion.
"""

import functools
from typing import Any, List, Optional, Sequence

import flax.linen as nn
import jax

from mono_vifi_jax.models.layers import (BatchNorm, Conv2d, kaiming_normal_fan_out, max_pool_3x3_s2,
                                         normalize_image)

Array = jax.Array

# Blocks per stage of the BasicBlock ResNets (torchvision's ``resnet18/34``).
STAGE_SIZES = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}
# Output channels of the stem and of the four stages: the encoder's num_ch_enc.
NUM_CH_ENC = (64, 64, 128, 256, 512)


def _conv(features: int, kernel_size: int, stride: int, padding: int, dtype, name: str) -> Conv2d:
  # torchvision ResNet convs have no bias and use kaiming_normal_(fan_out, relu).
  return Conv2d(features, kernel_size, stride=stride, padding=padding, use_bias=False,
                kernel_init=kaiming_normal_fan_out, dtype=dtype, name=name)


class BasicBlock(nn.Module):
  """torchvision's ``BasicBlock``: two 3×3 conv+BN with a residual, then ReLU.

  Attributes:
    features: output channels (``planes``).
    stride: stride of the first 3×3 conv (and of the projection shortcut).
    dtype: computation dtype (parameters and BN statistics stay float32).
  """
  features: int
  stride: int = 1
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, x: Array, *, train: bool) -> Array:
    """``[B, H, W, C] -> [B, H/stride, W/stride, features]``."""
    norm = functools.partial(BatchNorm, use_running_average=not train, dtype=self.dtype)
    y = _conv(self.features, 3, self.stride, 1, self.dtype, "conv1")(x)
    y = nn.relu(norm(name="bn1")(y))
    y = _conv(self.features, 3, 1, 1, self.dtype, "conv2")(y)
    y = norm(name="bn2")(y)
    # torchvision adds the projection exactly when the shape changes.
    if self.stride != 1 or x.shape[-1] != self.features:
      x = _conv(self.features, 1, self.stride, 0, self.dtype, "downsample.0")(x)
      x = norm(name="downsample.1")(x)
    return nn.relu(y + x)


class ResNetTrunk(nn.Module):
  """The torchvision ResNet body without ``avgpool``/``fc``, returning every stage.

  Attributes:
    stage_sizes: blocks per stage, e.g. ``(2, 2, 2, 2)`` for ResNet18.
    dtype: computation dtype.
  """
  stage_sizes: Sequence[int]
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, x: Array, *, train: bool) -> List[Array]:
    """``[B, H, W, C]`` (already normalised) -> the five features of ``ResNetEncoder``."""
    # 7×7 s2 p3: explicit symmetric padding (Flax "SAME" would pad 2/3 here).
    x = _conv(NUM_CH_ENC[0], 7, 2, 3, self.dtype, "conv1")(x)
    x = BatchNorm(use_running_average=not train, dtype=self.dtype, name="bn1")(x)
    features = [nn.relu(x)]
    x = max_pool_3x3_s2(features[0])
    for stage, num_blocks in enumerate(self.stage_sizes):
      for block in range(num_blocks):
        stride = 2 if stage > 0 and block == 0 else 1
        x = BasicBlock(NUM_CH_ENC[stage + 1], stride, dtype=self.dtype,
                       name=f"layer{stage + 1}.{block}")(x, train=train)
      features.append(x)
    return features


class ResNetEncoder(nn.Module):
  """Mono-ViFI's ResNet depth encoder (``n=1``) or pose encoder (``n=2``).

  BatchNorm runs on batch statistics with ``train=True`` (pass
  ``mutable=["batch_stats"]`` to get the updated running statistics, PyTorch
  momentum 0.1, unbiased running variance) and on the running statistics with
  ``train=False``. Each call is its own batch: Mono-ViFI calls its encoders
  separately per frame, so callers must not merge calls into one batch.

  Attributes:
    num_layers: 18 or 34 (BasicBlock ResNets).
    num_input_images: number of RGB images stacked along channels (the pose
      encoder uses 2: ``concat([frame_a, frame_b], -1)``).
    dtype: computation dtype (parameters stay float32).
  """
  num_layers: int = 18
  num_input_images: int = 1
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, x: Array, *, train: bool) -> List[Array]:
    """Encodes images into five feature maps.

    Args:
      x: ``[B, H, W, 3·num_input_images]`` RGB in ``[0, 1]``; H and W multiples
        of 32.
      train: use (and update) batch statistics in BatchNorm.

    Returns:
      ``[f0, f1, f2, f3, f4]`` with shapes ``[B, H/2, W/2, 64]``,
      ``[B, H/4, W/4, 64]``, ``[B, H/8, W/8, 128]``, ``[B, H/16, W/16, 256]``,
      ``[B, H/32, W/32, 512]``.
    """
    if self.num_layers not in STAGE_SIZES:
      raise ValueError(f"num_layers must be one of {sorted(STAGE_SIZES)}, got {self.num_layers}")
    if x.shape[-1] != 3 * self.num_input_images:
      raise ValueError(f"expected {3 * self.num_input_images} input channels "
                       f"({self.num_input_images} RGB images), got shape {x.shape}")
    return ResNetTrunk(STAGE_SIZES[self.num_layers], dtype=self.dtype, name="encoder")(
        normalize_image(x), train=train)

