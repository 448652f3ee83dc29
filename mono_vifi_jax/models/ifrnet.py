"""IFRNet (large and small) as modified by Mono-ViFI, in NHWC.

IFRNet interpolates the frame at time ``embt`` between ``img0`` and ``img1``
with a 4-level feature pyramid and a coarse-to-fine decoder that predicts the
intermediate-to-input flows ``t→0``, ``t→1``, a merge mask and the intermediate
features. Mono-ViFI changes the original (``ltkong218/IFRNet``) in four ways
that matter numerically:

* the shifted inputs are always resized to an internal size,
  ``(int(H·sf_h), int(W·sf_w))`` with ``(sf_h, sf_w) = (1.0, 0.5)``, or
  ``(0.6, 0.3125)`` for 320×1024 inputs (bilinear, ``align_corners=False``, no
  antialias), and the full-resolution flows are rescaled per axis (x by
  ``1/sf_w``, y by ``1/sf_h``);
* the residual channels of the last decoder are ignored;
* the mean is added back after merging, and the VFI loss uses the unclamped,
  mean-shifted merge;
* there is a flow-only path (``IFRNet.flows``).

Module names mirror the PyTorch attributes (``encoder.pyramid1.0.0`` is the first
conv, ``decoder4.convblock.1.conv2.1`` a PReLU inside a ResBlock), so a PyTorch
state dict converts with ``weights.torch_to_flax``; see ``ifrnet_from_torch``.

Flows are in pixels of the full-resolution input, channel 0 horizontal (x),
channel 1 vertical (y), and are *backward* flows: ``flow0[i, j]`` points from
pixel ``(i, j)`` of the intermediate frame to its match in ``img0``.
"""

from typing import Any, Dict, Mapping, NamedTuple, Optional, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mono_vifi_jax import weights
from mono_vifi_jax.models.layers import Conv2d, ConvTranspose2d, PReLU
from mono_vifi_jax.warp import flow_warp, resize_bilinear

# The time of the frame Mono-ViFI interpolates: the middle of its two neighbours
# (``embt`` of every call, in training, in the depth step and at evaluation).
EMBT = 0.5

Array = jax.Array

DEFAULT_SCALE_FACTOR = (1.0, 0.5)
# Mono-ViFI special-cases the 1024×320 KITTI resolution so that the internal
# size (192, 320) equals the one used at 640×192.
SPECIAL_SIZE = (320, 1024)
SPECIAL_SCALE_FACTOR = (0.6, 0.3125)
# Every decoder level doubles the resolution and the encoder has four stride-2
# levels, so the internal size must be a multiple of 16.
INTERNAL_MULTIPLE = 16


class _Decoder(NamedTuple):
  features: int  # channels of the convrelu and the ResBlock
  side: int  # ResBlock side channels
  out: int  # ConvTranspose2d output: 4 flow channels + features (or mask + residual)


class _Config(NamedTuple):
  # (out channels, kernel size, padding) of each pyramid level's stride-2 conv.
  encoder: Tuple[Tuple[int, int, int], ...]
  decoders: Tuple[_Decoder, ...]  # decoder4, decoder3, decoder2, decoder1


CONFIGS = {
    "large": _Config(
        encoder=((64, 7, 3), (96, 3, 1), (144, 3, 1), (192, 3, 1)),
        decoders=(_Decoder(384, 64, 148), _Decoder(432, 64, 100), _Decoder(288, 64, 68),
                  _Decoder(192, 64, 8))),
    "small": _Config(
        encoder=((24, 3, 1), (36, 3, 1), (54, 3, 1), (72, 3, 1)),
        decoders=(_Decoder(144, 24, 58), _Decoder(162, 24, 40), _Decoder(108, 24, 28),
                  _Decoder(72, 24, 8))),
}


def scale_factor_for(height: int, width: int) -> Tuple[float, float]:
  """The internal ``(sf_h, sf_w)`` Mono-ViFI uses for an ``H×W`` input."""
  if (int(height), int(width)) == SPECIAL_SIZE:
    return SPECIAL_SCALE_FACTOR
  return DEFAULT_SCALE_FACTOR


def internal_size(height: int, width: int) -> Tuple[int, int]:
  """``(int(H·sf_h), int(W·sf_w))``: the size the pyramid runs at (floor, as Python's int)."""
  sf_h, sf_w = scale_factor_for(height, width)
  return int(height * sf_h), int(width * sf_w)


class ConvPReLU(nn.Module):
  """``convrelu``: Conv2d with bias (child ``"0"``) + per-channel PReLU (child ``"1"``)."""
  features: int
  kernel_size: int = 3
  stride: int = 1
  padding: int = 1

  @nn.compact
  def __call__(self, x: Array) -> Array:
    x = Conv2d(self.features, self.kernel_size, self.stride, self.padding, name="0")(x)
    return PReLU(name="1")(x)


class Pyramid(nn.Module):
  """One encoder level: a stride-2 ``convrelu`` then a stride-1 3×3 one."""
  features: int
  kernel_size: int = 3
  padding: int = 1

  @nn.compact
  def __call__(self, x: Array) -> Array:
    x = ConvPReLU(self.features, self.kernel_size, 2, self.padding, name="0")(x)
    return ConvPReLU(self.features, 3, 1, 1, name="1")(x)


class Encoder(nn.Module):
  """The 4-level pyramid: ``[B, H, W, 3] -> (f1, f2, f3, f4)`` at ``H/2 … H/16``."""
  levels: Tuple[Tuple[int, int, int], ...]

  @nn.compact
  def __call__(self, img: Array) -> Tuple[Array, ...]:
    feats = []
    x = img
    for i, (features, kernel, padding) in enumerate(self.levels):
      x = Pyramid(features, kernel, padding, name=f"pyramid{i + 1}")(x)
      feats.append(x)
    return tuple(feats)


class ResBlock(nn.Module):
  """IFRNet's residual block whose last ``side`` channels get extra convolutions.

  ``a = conv1(x)``; the last ``side`` channels of ``a`` are replaced by
  ``conv2`` of themselves; the same with ``conv3``/``conv4``; the output is
  ``prelu(x + conv5(·))``. conv1..conv4 are ``convrelu``s, conv5 a bare conv.
  """
  side: int

  @nn.compact
  def __call__(self, x: Array) -> Array:
    c = x.shape[-1]
    s = self.side
    a = ConvPReLU(c, name="conv1")(x)
    a = jnp.concatenate([a[..., :c - s], ConvPReLU(s, name="conv2")(a[..., c - s:])], axis=-1)
    a = ConvPReLU(c, name="conv3")(a)
    a = jnp.concatenate([a[..., :c - s], ConvPReLU(s, name="conv4")(a[..., c - s:])], axis=-1)
    return PReLU(name="prelu")(x + Conv2d(c, 3, 1, 1, name="conv5")(a))


class ConvBlock(nn.Module):
  """A decoder's ``convblock``: convrelu (``"0"``), ResBlock (``"1"``), ConvTranspose2d(4, 2, 1) (``"2"``)."""
  cfg: _Decoder

  @nn.compact
  def __call__(self, x: Array) -> Array:
    x = ConvPReLU(self.cfg.features, name="0")(x)
    x = ResBlock(self.cfg.side, name="1")(x)
    return ConvTranspose2d(self.cfg.out, 4, 2, 1, name="2")(x)


class Decoder(nn.Module):
  """One decoder level; its output is at twice the resolution of its inputs.

  The coarsest level (``first=True``) reads ``cat[f0, f1, embt]``; the others
  read ``cat[ft, warp(f0, flow0), warp(f1, flow1), flow0, flow1]`` where the
  flows are the previous level's (already at this level's resolution).
  """
  cfg: _Decoder
  first: bool = False

  @nn.compact
  def __call__(self, f0: Array, f1: Array, embt: Optional[Array] = None,
               ft: Optional[Array] = None, flow0: Optional[Array] = None,
               flow1: Optional[Array] = None) -> Array:
    if self.first:
      b, h, w, _ = f0.shape
      t = jnp.broadcast_to(jnp.reshape(embt, (-1, 1, 1, 1)).astype(f0.dtype), (b, h, w, 1))
      x = jnp.concatenate([f0, f1, t], axis=-1)
    else:
      x = jnp.concatenate([ft, flow_warp(f0, flow0), flow_warp(f1, flow1), flow0, flow1], axis=-1)
    return ConvBlock(self.cfg, name="convblock")(x)


def _up2(flow: Array) -> Array:
  """``2 · bilinear ×2 upsampling`` of a flow (``align_corners=False``)."""
  _, h, w, _ = flow.shape
  return 2.0 * resize_bilinear(flow, (2 * h, 2 * w))


class IFRNet(nn.Module):
  """Mono-ViFI's IFRNet.

  Attributes:
    size: ``"large"`` (IFRNet_L) or ``"small"`` (IFRNet_S).

  The internal size ``internal_size(H, W)`` must be a multiple of 16 on both
  sides (e.g. 192×640 → 192×320).
  """
  size: str = "large"

  def setup(self):
    if self.size not in CONFIGS:
      raise ValueError(f"IFRNet size must be one of {sorted(CONFIGS)}, got {self.size!r}")
    cfg = CONFIGS[self.size]
    self.encoder = Encoder(cfg.encoder)
    self.decoder4 = Decoder(cfg.decoders[0], first=True)
    self.decoder3 = Decoder(cfg.decoders[1])
    self.decoder2 = Decoder(cfg.decoders[2])
    self.decoder1 = Decoder(cfg.decoders[3])

  def _run(self, img0: Array, img1: Array, embt: Array, imgt: Optional[Array],
           only_flow: bool) -> Dict[str, Any]:
    b, hh, ww, _ = img0.shape
    sf_h, sf_w = scale_factor_for(hh, ww)
    fh, fw = internal_size(hh, ww)
    if fh % INTERNAL_MULTIPLE or fw % INTERNAL_MULTIPLE or fh <= 0 or fw <= 0:
      raise ValueError(f"IFRNet: input {hh}x{ww} gives internal size {fh}x{fw}, which must be "
                       f"a positive multiple of {INTERNAL_MULTIPLE} on both sides")
    img0 = img0.astype(jnp.float32)
    img1 = img1.astype(jnp.float32)
    # One scalar per sample, over both frames and all channels.
    mean = jnp.mean(jnp.concatenate([img0, img1], axis=1), axis=(1, 2, 3), keepdims=True)
    img0 = img0 - mean
    img1 = img1 - mean
    inputs = [img0, img1]
    if imgt is not None:
      imgt = imgt.astype(jnp.float32) - mean
      inputs.append(imgt)
    # The encoder has no batch statistics, so one call on the stacked frames is
    # exactly three separate calls.
    small = resize_bilinear(jnp.concatenate(inputs, axis=0), (fh, fw))
    pyramid = [jnp.split(f, len(inputs), axis=0) for f in self.encoder(small)]
    f0 = [p[0] for p in pyramid]
    f1 = [p[1] for p in pyramid]

    out4 = self.decoder4(f0[3], f1[3], embt=embt)
    flow0, flow1, ft_3 = out4[..., 0:2], out4[..., 2:4], out4[..., 4:]
    out3 = self.decoder3(f0[2], f1[2], ft=ft_3, flow0=flow0, flow1=flow1)
    flow0 = out3[..., 0:2] + _up2(flow0)
    flow1 = out3[..., 2:4] + _up2(flow1)
    ft_2 = out3[..., 4:]
    out2 = self.decoder2(f0[1], f1[1], ft=ft_2, flow0=flow0, flow1=flow1)
    flow0 = out2[..., 0:2] + _up2(flow0)
    flow1 = out2[..., 2:4] + _up2(flow1)
    ft_1 = out2[..., 4:]
    out1 = self.decoder1(f0[0], f1[0], ft=ft_1, flow0=flow0, flow1=flow1)
    flow0 = out1[..., 0:2] + _up2(flow0)
    flow1 = out1[..., 2:4] + _up2(flow1)
    mask = jax.nn.sigmoid(out1[..., 4:5])
    # out1[..., 5:8] is IFRNet's residual, which Mono-ViFI drops.

    axis_scale = jnp.asarray([1.0 / sf_w, 1.0 / sf_h], jnp.float32)
    flow0 = resize_bilinear(flow0, (hh, ww)) * axis_scale
    flow1 = resize_bilinear(flow1, (hh, ww)) * axis_scale
    mask = resize_bilinear(mask, (hh, ww))
    if only_flow:
      return {"flow0": flow0, "flow1": flow1, "mask": mask}

    merge = mask * flow_warp(img0, flow0) + (1.0 - mask) * flow_warp(img1, flow1)
    out = {
        "pred": jnp.clip(merge + mean, 0.0, 1.0),
        "flow0": flow0,
        "flow1": flow1,
        "mask": mask,
        "merge": merge,
        "mean": mean,
        "ft_1": ft_1,
        "ft_2": ft_2,
        "ft_3": ft_3,
    }
    if imgt is not None:
      out["imgt_feats"] = tuple(p[2] for p in pyramid[:3])
    return out

  def __call__(self, img0: Array, img1: Array, embt: Array,
               imgt: Optional[Array] = None) -> Dict[str, Any]:
    """Interpolates the frame at time ``embt`` between ``img0`` and ``img1``.

    Args:
      img0, img1: ``[B, H, W, 3]`` frames in ``[0, 1]``.
      embt: ``[B, 1, 1, 1]`` (or broadcastable) time of the intermediate frame,
        0.5 in Mono-ViFI.
      imgt: optional ``[B, H, W, 3]`` ground-truth intermediate frame; only its
        encoder features are computed (for the geometry loss).

    Returns:
      A dict with
        ``pred``: ``[B, H, W, 3]`` ``clip(merge + mean, 0, 1)``;
        ``flow0``, ``flow1``: ``[B, H, W, 2]`` flows t→0 and t→1 in pixels, (x, y);
        ``mask``: ``[B, H, W, 1]`` weight of the warped ``img0``;
        ``merge``: ``[B, H, W, 3]`` unclamped, mean-shifted merge (VFI loss input);
        ``mean``: ``[B, 1, 1, 1]`` the per-sample mean subtracted from every frame;
        ``ft_1``, ``ft_2``, ``ft_3``: predicted intermediate features at the
          internal ``1/2``, ``1/4``, ``1/8`` resolutions (geometry loss);
        ``imgt_feats`` (only with ``imgt``): encoder features ``(f1, f2, f3)`` of
          the mean-shifted, resized ``imgt``, matching ``ft_1..ft_3``.
    """
    return self._run(img0, img1, embt, imgt, only_flow=False)

  def flows(self, img0: Array, img1: Array, embt: Array) -> Tuple[Array, Array, Array]:
    """The flow-only path (``onlyFlow=True``): ``(flow0 [B,H,W,2], flow1 [B,H,W,2], mask [B,H,W,1])``."""
    out = self._run(img0, img1, embt, None, only_flow=True)
    return out["flow0"], out["flow1"], out["mask"]


def init_template(size: str) -> Dict[str, Any]:
  """Parameter shapes of ``IFRNet(size)`` (``jax.ShapeDtypeStruct`` leaves), without computing."""
  x = jnp.zeros((1, 16, 32, 3), jnp.float32)
  t = jnp.zeros((1, 1, 1, 1), jnp.float32)
  return jax.eval_shape(IFRNet(size).init, jax.random.PRNGKey(0), x, x, t)


def ifrnet_from_torch(checkpoint: Mapping[str, Any], size: str) -> Dict[str, Any]:
  """Converts a PyTorch IFRNet checkpoint into Flax variables for ``IFRNet(size)``.

  Args:
    checkpoint: a Mono-ViFI VFI checkpoint ``{"VFI": state_dict, "height": ...}``
      or a bare state dict (e.g. the original ``IFRNet_{L,S}_Vimeo90K.pth``);
      a ``module.`` prefix (DataParallel) on every key is stripped.
    size: ``"large"`` or ``"small"``.

  Returns:
    ``{"params": ...}`` with float32 numpy leaves.

  Raises:
    weights.ConversionError: listing every missing, unexpected or mis-shaped key.
  """
  state_dict = checkpoint["VFI"] if "VFI" in checkpoint else checkpoint
  keys = list(state_dict)
  prefix = "module." if keys and all(k.startswith("module.") for k in keys) else ""
  return weights.torch_to_flax(state_dict, init_template(size), prefix=prefix,
                               what=f"IFRNet-{size} checkpoint")


def ifrnet_to_torch(variables: Mapping[str, Any]) -> Dict[str, np.ndarray]:
  """The inverse of ``ifrnet_from_torch``: a PyTorch-layout state dict (numpy)."""
  return weights.flax_to_torch(variables)
