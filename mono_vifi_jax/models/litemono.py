"""Lite-Mono: the depth encoder (CDC blocks + LGFI) and its decoder, in NHWC.

The port follows ``networks/LiteMono.py`` with ``model="lite-mono"``:
channels ``(48, 80, 128)``, ``(4, 4, 10)`` blocks per stage, 8 attention
heads, inverted-bottleneck expansion 6, layer scale, drop path 0.2. The
features are ``[f0 48@H/4, f1 80@H/8, f2 128@H/16]``.

Parameter names mirror the official state dict, which has **no** ``encoder.``
prefix: ``downsample_layers.0.1.bn_gelu.bn.weight``, ``stem2.0.conv.weight``,
``stages.2.9.xca.temperature``, ``stages.0.3.pos_embd.token_projection.bias``.
PyTorch wrappers without parameters become dotted Flax names
(``bn_gelu.bn``, ``ddwconv.conv``), so ``weights.torch_to_flax`` maps them
mechanically.

The ``norm`` LayerNorm of every DilatedConv block is built but never used by
the official forward pass. It is created here too (and its output discarded),
so official and ImageNet state dicts load strictly, ``flax_to_torch`` gives
back a state dict that the official loaders accept, and parameter counts
agree. It gets zero gradients; the official AdamW never touches it (its grad
is ``None``), so a trainer should keep it out of the optimizer:
``unused_param_paths`` lists it.

Drop path (stochastic depth) is active in training only and draws from the
``"dropout"`` RNG stream: ``apply(..., train=True, rngs={"dropout": key})``.
``drop_path_rate=0.0`` turns it off, which makes training-mode outputs
deterministic (used to check BatchNorm's training mode against PyTorch).
"""

import math
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mono_vifi_jax.models.layers import (BatchNorm, Conv2d, Conv3x3, ConvBlock, avg_pool_3x3_s2,
                                         kaiming_normal_fan_out, normalize_image, torch_uniform_init)
from mono_vifi_jax.warp import resize_bilinear

Array = jax.Array

DIMS = (48, 80, 128)
DEPTHS = (4, 4, 10)
HEADS = (8, 8, 8)
EXPAND_RATIO = 6
LAYER_SCALE_INIT = 1e-6
DROP_PATH_RATE = 0.2
NUM_CH_ENC = DIMS
NUM_CH_DEC = tuple(c // 2 for c in DIMS)
LN_EPS = 1e-6
PE_HIDDEN = 32
PE_TEMPERATURE = 10000.0
# Dilation rates of the DilatedConv blocks of each stage (the LGFI block that
# ends every stage has none). The official encoder knows only these input
# sizes, keyed by (height, width).
_DILATIONS_192 = ((1, 2, 3), (1, 2, 3), (1, 2, 3, 1, 2, 3, 2, 4, 6))
_DILATIONS_320 = ((1, 2, 5), (1, 2, 5), (1, 2, 5, 1, 2, 5, 2, 4, 10))
DILATIONS = {(192, 640): _DILATIONS_192, (192, 512): _DILATIONS_192, (320, 1024): _DILATIONS_320}
SIZES = tuple(DILATIONS)
_HIGHEST = lax.Precision.HIGHEST


def dilation_schedule(height: int, width: int) -> Tuple[Tuple[int, ...], ...]:
  """The per-stage dilation rates the official encoder picks for a training size.

  Args:
    height, width: the size the encoder is built for (``opt.height``, ``opt.width``).

  Returns:
    Three tuples, one rate per DilatedConv block of each stage.

  Raises:
    ValueError: for sizes other than 192×640, 192×512 and 320×1024 (the
      official code leaves the schedule undefined there and crashes).
  """
  key = (int(height), int(width))
  if key not in DILATIONS:
    known = ", ".join(f"{h}x{w}" for h, w in SIZES)
    raise ValueError(f"Lite-Mono has dilation schedules only for height x width in {{{known}}}, "
                     f"got {height}x{width}")
  return DILATIONS[key]


def drop_path_rates(rate: float = DROP_PATH_RATE, depths: Sequence[int] = DEPTHS) -> List[float]:
  """``torch.linspace(0, rate, sum(depths))`` as float32 values, one per block in order."""
  return [float(r) for r in np.linspace(0.0, rate, sum(depths)).astype(np.float32)]


def unused_param_paths(depths: Sequence[int] = DEPTHS) -> List[str]:
  """Dotted module paths of the parameters the forward pass never reads.

  These are the ``norm`` LayerNorms of the DilatedConv blocks
  (``stages.<i>.<j>.norm`` for every block but the last of each stage).
  """
  return [f"stages.{i}.{j}.norm" for i, d in enumerate(depths) for j in range(d - 1)]


def _dense(features: int, fan_in: int, name: str, dtype=None) -> nn.Dense:
  # Lite-Mono initialises Linear weights with kaiming_normal_(fan_out, relu);
  # the bias keeps PyTorch's default U(±1/sqrt(fan_in)).
  def kernel_init(key, shape, dtype=jnp.float32):
    return math.sqrt(2.0 / shape[1]) * jax.random.normal(key, shape, dtype)

  return nn.Dense(features, kernel_init=kernel_init, bias_init=torch_uniform_init(fan_in),
                  precision=_HIGHEST, dtype=dtype, name=name)


def _layer_norm(name: str, dtype=None) -> nn.LayerNorm:
  return nn.LayerNorm(epsilon=LN_EPS, use_fast_variance=False, dtype=dtype, name=name)


def _gelu(x: Array) -> Array:
  return nn.gelu(x, approximate=False)  # nn.GELU() is the exact erf form.


class DropPath(nn.Module):
  """timm's ``DropPath``: drop each sample's residual branch with probability ``rate``.

  Survivors are divided by ``1 − rate``. Identity when ``deterministic`` or
  ``rate == 0``; otherwise one Bernoulli draw per sample from the
  ``"dropout"`` RNG stream.
  """
  rate: float

  @nn.compact
  def __call__(self, x: Array, *, deterministic: bool) -> Array:
    if deterministic or self.rate == 0.0:
      return x
    keep = 1.0 - self.rate
    mask = jax.random.bernoulli(self.make_rng("dropout"), keep, (x.shape[0],) + (1,) * (x.ndim - 1))
    return x / keep * mask.astype(x.dtype)


class LiteMonoConv(nn.Module):
  """Lite-Mono's ``Conv``: a conv without bias, then optionally BN + exact GELU.

  PyTorch keys: ``<name>.conv.weight`` and, with ``bn_act``,
  ``<name>.bn_gelu.bn.{weight,bias,running_mean,running_var}``.
  """
  features: int
  stride: int = 1
  bn_act: bool = False
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, x: Array, *, train: bool) -> Array:
    x = Conv2d(self.features, 3, stride=self.stride, padding=1, use_bias=False,
               kernel_init=kaiming_normal_fan_out, dtype=self.dtype, name="conv")(x)
    if self.bn_act:
      x = BatchNorm(use_running_average=not train, dtype=self.dtype, name="bn_gelu.bn")(x)
      x = _gelu(x)
    return x


class DilatedConv(nn.Module):
  """One block of a Consecutive Dilated Convolutions stage.

  ``y = BN(depthwise 3×3 conv, dilation d, zero padding d)``, then per pixel
  ``γ · Linear(6C→C)(GELU(Linear(C→6C)(y)))`` and ``out = x + DropPath(·)``.
  The ``norm`` LayerNorm exists only for the state dict (see module docstring).
  """
  dim: int
  dilation: int
  drop_path: float
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, x: Array, *, train: bool) -> Array:
    """``[B, H, W, dim] -> [B, H, W, dim]``."""
    d = self.dilation
    y = Conv2d(self.dim, 3, padding=d, dilation=d, groups=self.dim, use_bias=False,
               kernel_init=kaiming_normal_fan_out, dtype=self.dtype, name="ddwconv.conv")(x)
    y = BatchNorm(use_running_average=not train, dtype=self.dtype, name="bn1")(y)
    # Unused in the official forward; built for the parameters only (XLA drops it).
    _layer_norm("norm", self.dtype)(y)
    y = _gelu(_dense(EXPAND_RATIO * self.dim, self.dim, "pwconv1", self.dtype)(y))
    y = _dense(self.dim, EXPAND_RATIO * self.dim, "pwconv2", self.dtype)(y)
    gamma = self.param("gamma", nn.initializers.constant(LAYER_SCALE_INIT), (self.dim,))
    y = gamma.astype(y.dtype) * y
    return x + DropPath(self.drop_path)(y, deterministic=not train)


def fourier_positions(height: int, width: int) -> np.ndarray:
  """The 64 raw channels of ``PositionalEncodingFourier`` before its 1×1 projection.

  Row and column indices ``1..H`` and ``1..W`` are divided by the last index
  (+1e-6) and multiplied by 2π (no other π factor), then divided by
  ``dim_t[k] = 10000^(2·floor(k/2)/32)``; even k take sin and odd k take cos.
  Channels ``[0, 32)`` encode the row, ``[32, 64)`` the column. Computed in
  float32 in PyTorch's operation order.

  Returns:
    ``[H, W, 64]`` float32.
  """
  f32 = np.float32
  two_pi = f32(2 * math.pi)
  rows = np.arange(1, height + 1, dtype=f32)
  cols = np.arange(1, width + 1, dtype=f32)
  rows = rows / (rows[-1] + f32(1e-6)) * two_pi
  cols = cols / (cols[-1] + f32(1e-6)) * two_pi
  k = np.arange(PE_HIDDEN, dtype=f32)
  dim_t = np.power(f32(PE_TEMPERATURE), f32(2) * np.floor(k / f32(2)) / f32(PE_HIDDEN)).astype(f32)

  def encode(pos):  # [n] -> [n, 32], interleaved sin/cos
    p = pos[:, None] / dim_t
    out = np.empty_like(p)
    out[:, 0::2] = np.sin(p[:, 0::2])
    out[:, 1::2] = np.cos(p[:, 1::2])
    return out

  enc_y = np.broadcast_to(encode(rows)[:, None, :], (height, width, PE_HIDDEN))
  enc_x = np.broadcast_to(encode(cols)[None, :, :], (height, width, PE_HIDDEN))
  return np.concatenate([enc_y, enc_x], axis=-1).astype(f32)


class PositionalEncodingFourier(nn.Module):
  """Fourier features of the pixel position, projected by a 1×1 conv (``token_projection``)."""
  dim: int
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, height: int, width: int) -> Array:
    """Returns ``[1, H, W, dim]`` (the same for every image)."""
    pos = jnp.asarray(fourier_positions(height, width))[None]
    return Conv2d(self.dim, 1, kernel_init=kaiming_normal_fan_out, dtype=self.dtype,
                  name="token_projection")(pos)


class XCA(nn.Module):
  """Cross-covariance attention: a (C/h × C/h) attention over channels per head.

  ``qkv`` is split as ``[q | k | v]``, each into ``heads`` groups of ``C/h``
  consecutive channels. q and k are L2-normalised along the *token* axis
  (norm clamped at 1e-12), ``attn = softmax(q kᵀ · τ_h)`` over channels, the
  output ``attn · v`` is put back in head-major channel order and projected.
  """
  dim: int
  heads: int
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, t: Array) -> Array:
    """``[B, N, C] -> [B, N, C]``."""
    b, n, c = t.shape
    hd = c // self.heads
    temperature = self.param("temperature", nn.initializers.ones, (self.heads, 1, 1))
    qkv = _dense(3 * c, c, "qkv", self.dtype)(t).reshape(b, n, 3, self.heads, hd)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # [B, N, h, d]

    def l2_over_tokens(z):
      norm = jnp.sqrt(jnp.sum(jnp.square(z.astype(jnp.float32)), axis=1, keepdims=True))
      return z / jnp.maximum(norm, 1e-12).astype(z.dtype)

    q, k = l2_over_tokens(q), l2_over_tokens(k)
    logits = jnp.einsum("bnhi,bnhj->bhij", q, k, precision=_HIGHEST)
    logits = logits * temperature[None].astype(logits.dtype)
    attn = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(v.dtype)
    out = jnp.einsum("bhij,bnhj->bnhi", attn, v, precision=_HIGHEST).reshape(b, n, c)
    return _dense(c, c, "proj", self.dtype)(out)


class LGFI(nn.Module):
  """Local-Global Features Interaction: the last block of every stage.

  With tokens ``t = x`` flattened row-major to ``[B, HW, C]``:
  ``t ← t + PE`` (stage 0 only), ``t ← t + γ_xca · XCA(LN_xca(t))``, then
  ``out = x + DropPath(γ · MLP(LN(t)))``. The residual adds the MLP to the
  block's *input* ``x``: the attention and the positional encoding reach the
  output only through the MLP.
  """
  dim: int
  heads: int
  use_pos_emb: bool
  drop_path: float
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, x: Array, *, train: bool) -> Array:
    """``[B, H, W, dim] -> [B, H, W, dim]``."""
    b, h, w, c = x.shape
    t = x.reshape(b, h * w, c)
    if self.use_pos_emb:
      pe = PositionalEncodingFourier(c, dtype=self.dtype, name="pos_embd")(h, w)
      t = t + pe.reshape(1, h * w, c).astype(t.dtype)
    gamma_xca = self.param("gamma_xca", nn.initializers.constant(LAYER_SCALE_INIT), (c,))
    xca = XCA(c, self.heads, dtype=self.dtype, name="xca")(_layer_norm("norm_xca", self.dtype)(t))
    t = t + gamma_xca.astype(t.dtype) * xca
    y = _layer_norm("norm", self.dtype)(t.reshape(b, h, w, c))
    y = _gelu(_dense(EXPAND_RATIO * c, c, "pwconv1", self.dtype)(y))
    y = _dense(c, EXPAND_RATIO * c, "pwconv2", self.dtype)(y)
    gamma = self.param("gamma", nn.initializers.constant(LAYER_SCALE_INIT), (c,))
    y = gamma.astype(y.dtype) * y
    return x + DropPath(self.drop_path)(y, deterministic=not train)


class LiteMonoEncoder(nn.Module):
  """The Lite-Mono depth encoder (``LiteMono.py:DepthEncoder``, ``model="lite-mono"``).

  Attributes:
    height, width: the training size, which selects the dilation schedule
      (192×640, 192×512 or 320×1024; see ``dilation_schedule``). Any input
      size runs, as in PyTorch; the schedule is fixed by these attributes.
    drop_path_rate: the largest stochastic-depth rate; block ``n`` of the 18
      uses ``linspace(0, rate, 18)[n]``. 0 disables drop path.
    dtype: computation dtype (parameters and BN statistics stay float32).
  """
  height: int = 192
  width: int = 640
  drop_path_rate: float = DROP_PATH_RATE
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, x: Array, *, train: bool) -> List[Array]:
    """Encodes images into three feature maps.

    Args:
      x: ``[B, H, W, 3]`` RGB in ``[0, 1]``; H and W multiples of 16.
      train: BatchNorm on batch statistics (updating the running ones, pass
        ``mutable=["batch_stats"]``) and drop path on (needs a ``"dropout"``
        RNG when ``drop_path_rate > 0``).

    Returns:
      ``[f0, f1, f2]``: ``[B, H/4, W/4, 48]``, ``[B, H/8, W/8, 80]``,
      ``[B, H/16, W/16, 128]``.
    """
    dilations = dilation_schedule(self.height, self.width)
    if x.shape[-1] != 3:
      raise ValueError(f"Lite-Mono expects [B, H, W, 3] RGB input, got shape {x.shape}")
    rates = drop_path_rates(self.drop_path_rate, DEPTHS)
    dt = self.dtype
    x = normalize_image(x)
    # Average-pooled copies of the normalised input at H/2, H/4, H/8 (the
    # official code also makes an H/16 one that it never uses).
    x_down = [avg_pool_3x3_s2(x)]
    for _ in range(2):
      x_down.append(avg_pool_3x3_s2(x_down[-1]))

    s = x
    for j, stride in enumerate((2, 1, 1)):
      s = LiteMonoConv(DIMS[0], stride, bn_act=True, dtype=dt, name=f"downsample_layers.0.{j}")(
          s, train=train)
    s = LiteMonoConv(DIMS[0], 2, dtype=dt, name="stem2.0")(jnp.concatenate([s, x_down[0]], -1),
                                                           train=train)
    features = []
    cur = 0
    for i in range(3):
      if i > 0:
        # The stage input is concatenated with the previous stage's input and
        # output, and the pooled image.
        s = LiteMonoConv(DIMS[i], 2, dtype=dt, name=f"downsample_layers.{i}.0")(
            jnp.concatenate([s, features[-1], x_down[i]], -1), train=train)
      y = s
      for j in range(DEPTHS[i] - 1):
        y = DilatedConv(DIMS[i], dilations[i][j], rates[cur + j], dtype=dt,
                        name=f"stages.{i}.{j}")(y, train=train)
      j = DEPTHS[i] - 1
      y = LGFI(DIMS[i], HEADS[i], use_pos_emb=(i == 0), drop_path=rates[cur + j], dtype=dt,
               name=f"stages.{i}.{j}")(y, train=train)
      features.append(y)
      cur += DEPTHS[i]
    return features


class LiteMonoDecoder(nn.Module):
  """Lite-Mono's depth decoder (``LiteMono.py:DepthDecoder``, scale 0 only).

  ``dec = enc // 2 = (24, 40, 64)``. Starting from ``f2``, for ``i = 2, 1, 0``:
  ``ConvBlock(→ dec[i])``, **bilinear** ×2 upsampling (``align_corners=False``),
  concatenation with ``f[i−1]`` for ``i > 0``, ``ConvBlock(→ dec[i])``. Then a
  ``Conv3x3(dec[0] → 1)`` at H/2, a bilinear ×2 upsampling to H, and the
  sigmoid (applied *after* the upsampling).

  PyTorch keys: ``decoder.{2k, 2k+1}.conv.conv.*`` for level ``i = 2 − k``;
  ``decoder.6.conv.*`` is the disparity conv. No BatchNorm, no ``train`` flag.

  The official decoder initialises its convs with ``trunc_normal_(std=0.02)``
  and zero biases; ``init`` here gives PyTorch's default init instead, and
  ``torch_style_init`` converts a fresh set of parameters to the official one.

  Attributes:
    num_ch_enc: channels of ``f0, f1, f2`` (checked against the input).
    num_output_channels: channels of the output disparity.
    dtype: computation dtype (the sigmoid output is float32).
  """
  num_ch_enc: Sequence[int] = NUM_CH_ENC
  num_output_channels: int = 1
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, features: Sequence[Array]) -> Array:
    """Decodes ``[f0, f1, f2]`` into ``[B, H, W, num_output_channels]`` sigmoid disparity.

    ``H = 4·height(f0)``: the encoder's input resolution. Not yet scaled to
    depth (see ``geometry.disp_to_depth``).
    """
    got = tuple(f.shape[-1] for f in features)
    if got != tuple(self.num_ch_enc):
      raise ValueError(f"expected feature channels {tuple(self.num_ch_enc)}, got {got}")
    dec = [c // 2 for c in self.num_ch_enc]
    x = features[-1]
    levels = len(dec)
    for k, i in enumerate(range(levels - 1, -1, -1)):
      x = ConvBlock(dec[i], dtype=self.dtype, name=f"decoder.{2 * k}")(x)
      x = resize_bilinear(x, (2 * x.shape[1], 2 * x.shape[2]))
      if i > 0:
        x = jnp.concatenate([x, features[i - 1].astype(x.dtype)], axis=-1)
      x = ConvBlock(dec[i], dtype=self.dtype, name=f"decoder.{2 * k + 1}")(x)
    logits = Conv3x3(self.num_output_channels, dtype=self.dtype, name=f"decoder.{2 * levels}")(x)
    logits = resize_bilinear(logits, (2 * logits.shape[1], 2 * logits.shape[2]))
    return nn.sigmoid(logits.astype(jnp.float32))


def torch_style_init(params: Mapping[str, Any], rng: Array) -> Dict[str, Any]:
  """The official decoder init: every conv kernel ~ N(0, 0.02²) truncated at ±2, biases 0.

  ``timm.trunc_normal_(std=0.02)`` truncates at the absolute values ±2 (±100σ),
  so it is a plain normal in practice. One normal draw is cut into the
  kernels (a single PRNG call keeps this cheap to compile).

  Args:
    params: fresh ``LiteMonoDecoder`` params (only their shapes are read).
    rng: PRNG key.

  Returns:
    params of the same structure, float32.
  """
  leaves, treedef = jax.tree_util.tree_flatten_with_path(params)
  is_kernel = [getattr(path[-1], "key", None) == "kernel" for path, _ in leaves]
  sizes = [int(np.prod(leaf.shape)) if k else 0 for (_, leaf), k in zip(leaves, is_kernel)]
  z = jnp.clip(0.02 * jax.random.normal(rng, (sum(sizes),), jnp.float32), -2.0, 2.0)
  offsets = np.cumsum([0] + sizes)
  out = [z[offsets[n]:offsets[n + 1]].reshape(leaf.shape) if is_kernel[n]
         else jnp.zeros(leaf.shape, jnp.float32) for n, (_, leaf) in enumerate(leaves)]
  return jax.tree_util.tree_unflatten(treedef, out)
