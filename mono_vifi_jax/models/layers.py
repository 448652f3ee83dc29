"""Layers with PyTorch's exact semantics, in NHWC.

Parameter names follow a fixed rule so that ``mono_vifi_jax.weights`` can map a
PyTorch state dict onto a Flax variable tree mechanically:

=====================  ==========================  ===============================
layer                  Flax leaves                 PyTorch keys
=====================  ==========================  ===============================
``Conv2d``             ``kernel`` [kh,kw,I/g,O],   ``weight`` [O,I/g,kh,kw],
                       ``bias`` [O]                ``bias``
``ConvTranspose2d``    ``transpose_kernel``        ``weight`` [I,O,kh,kw], ``bias``
                       [kh,kw,I,O], ``bias``
``nn.Dense``           ``kernel`` [I,O], ``bias``  ``weight`` [O,I], ``bias``
``BatchNorm``          params ``scale``, ``bias``; ``weight``, ``bias``,
                       batch_stats ``mean``,       ``running_mean``,
                       ``var``                     ``running_var``
``PReLU``              ``alpha`` [C]               ``weight`` [C]
=====================  ==========================  ===============================

Module names mirror the PyTorch attribute names, so the dotted path of a Flax
module equals the key prefix of the corresponding PyTorch module.
"""

import contextlib
import contextvars
import functools
import math
from typing import Any, Optional, Sequence, Tuple, Union

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from mono_vifi_jax import warp

Array = jax.Array
Dtype = Any
IntPair = Union[int, Tuple[int, int]]


def _pair(v: IntPair) -> Tuple[int, int]:
  return (v, v) if isinstance(v, int) else (int(v[0]), int(v[1]))


def torch_uniform_init(fan_in: int):
  """PyTorch's default Conv/Linear init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).

  (``kaiming_uniform_(a=sqrt(5))`` for weights reduces to this bound, and so
  does the default bias init.)
  """
  bound = 1.0 / math.sqrt(max(fan_in, 1))

  def init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, -bound, bound)

  return init


def kaiming_normal_fan_out(key, shape, dtype=jnp.float32):
  """torchvision ResNet's conv init: N(0, 2 / fan_out) for an HWIO kernel."""
  kh, kw, _, out = shape
  std = math.sqrt(2.0 / (kh * kw * out))
  return std * jax.random.normal(key, shape, dtype)


class Conv2d(nn.Module):
  """``torch.nn.Conv2d`` in NHWC with symmetric explicit padding.

  Attributes:
    features: output channels.
    kernel_size, stride, padding, dilation: as in PyTorch (ints or pairs).
      ``padding`` is applied symmetrically (never Flax's asymmetric ``SAME``).
    groups: ``feature_group_count`` (``groups == in_channels`` is depthwise).
    use_bias: whether a bias is added.
    padding_mode: ``"zeros"`` or ``"reflect"`` (numpy ``reflect``: the edge pixel
      is not repeated, as ``nn.ReflectionPad2d``).
    kernel_init: defaults to PyTorch's uniform init.
    dtype: computation dtype (parameters stay float32).
  """
  features: int
  kernel_size: IntPair = 3
  stride: IntPair = 1
  padding: IntPair = 0
  dilation: IntPair = 1
  groups: int = 1
  use_bias: bool = True
  padding_mode: str = "zeros"
  kernel_init: Optional[Any] = None
  dtype: Optional[Dtype] = None

  @nn.compact
  def __call__(self, x: Array) -> Array:
    kh, kw = _pair(self.kernel_size)
    ph, pw = _pair(self.padding)
    in_ch = x.shape[-1]
    if in_ch % self.groups:
      raise ValueError(f"{self.name}: {in_ch} input channels not divisible by groups={self.groups}")
    fan_in = (in_ch // self.groups) * kh * kw
    init = self.kernel_init or torch_uniform_init(fan_in)
    kernel = self.param("kernel", init, (kh, kw, in_ch // self.groups, self.features))
    dtype = self.dtype or x.dtype
    if self.padding_mode == "reflect" and (ph or pw):
      x = warp.reflect_pad(x, ph, pw)
      pads = ((0, 0), (0, 0))
    elif self.padding_mode in ("zeros", "reflect"):
      pads = ((ph, ph), (pw, pw))
    else:
      raise ValueError(f"unknown padding_mode {self.padding_mode!r}")
    y = lax.conv_general_dilated(
        x.astype(dtype), kernel.astype(dtype), window_strides=_pair(self.stride), padding=pads,
        rhs_dilation=_pair(self.dilation), dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=self.groups, precision=lax.Precision.HIGHEST)
    if self.use_bias:
      bias = self.param("bias", torch_uniform_init(fan_in), (self.features,))
      y = y + bias.astype(dtype)
    return y


class ConvTranspose2d(nn.Module):
  """``torch.nn.ConvTranspose2d`` (``output_padding=0``, ``groups=1``) in NHWC.

  The transposed convolution is a stride-1 convolution of the input dilated by
  ``stride``, padded by ``dilation·(k−1)−padding`` per side, with the spatially
  flipped kernel. For k=4, s=2, p=1 the output is exactly 2× the input.

  That setting (IFRNet's upsampler) is computed without the dilated zeros, as
  a sub-pixel convolution (``subpixel_transpose_conv``): the same products
  and sums, a quarter of the multiplications, and a much faster backward pass.

  The ``transpose_kernel`` leaf is PyTorch's ``[I, O, kh, kw]`` weight transposed
  to ``[kh, kw, I, O]`` (not flipped: the flip happens here).
  """
  features: int
  kernel_size: IntPair = 4
  stride: IntPair = 2
  padding: IntPair = 1
  use_bias: bool = True
  dtype: Optional[Dtype] = None

  @nn.compact
  def __call__(self, x: Array) -> Array:
    kh, kw = _pair(self.kernel_size)
    ph, pw = _pair(self.padding)
    in_ch = x.shape[-1]
    # PyTorch computes fan_in from weight.size(1) * kh * kw = out_channels * k * k.
    fan_in = self.features * kh * kw
    kernel = self.param("transpose_kernel", torch_uniform_init(fan_in), (kh, kw, in_ch, self.features))
    dtype = self.dtype or x.dtype
    if (kh, kw, ph, pw) == (4, 4, 1, 1) and _pair(self.stride) == (2, 2):
      y = subpixel_transpose_conv(x.astype(dtype), kernel.astype(dtype))
    else:
      y = lax.conv_general_dilated(
          x.astype(dtype), jnp.flip(kernel, (0, 1)).astype(dtype), window_strides=(1, 1),
          padding=((kh - 1 - ph, kh - 1 - ph), (kw - 1 - pw, kw - 1 - pw)),
          lhs_dilation=_pair(self.stride), dimension_numbers=("NHWC", "HWIO", "NHWC"),
          precision=lax.Precision.HIGHEST)
    if self.use_bias:
      y = y + self.param("bias", torch_uniform_init(fan_in), (self.features,)).astype(dtype)
    return y


# Sub-pixel taps of a k=4, s=2, p=1 transposed convolution along one axis:
# output row 2m+a reads input rows m−1, m, m+1 (window position 0, 1, 2) with
# kernel taps _SUBPIXEL_TAPS[a][position] (−1: no tap). From o = 2i − 1 + k.
_SUBPIXEL_TAPS = ((3, 1, -1), (-1, 2, 0))


def _subpixel_selector(dtype) -> Array:
  """One-hot ``[2 (parity), 3 (window position), 4 (kernel tap)]``."""
  sel = [[[1.0 if tap == k else 0.0 for k in range(4)] for tap in row] for row in _SUBPIXEL_TAPS]
  return jnp.asarray(sel, dtype)


def subpixel_transpose_conv(x: Array, kernel: Array) -> Array:
  """``conv_transpose2d(k=4, stride=2, padding=1)`` (no bias) as one 3×3 convolution.

  Each of the four output parities (a, b) ∈ {0,1}² is a 3×3 convolution of the
  1-padded input whose taps are the matching entries of the 4×4 kernel; the
  four are one convolution with 4·O output channels, interleaved into the 2×
  grid (depth-to-space). Equal to the dilated form up to summation order.

  Args:
    x: ``[N, H, W, I]``.
    kernel: ``[4, 4, I, O]`` (PyTorch's ``[I, O, 4, 4]`` transposed, unflipped).
  Returns:
    ``[N, 2H, 2W, O]``.
  """
  n, h, w, _ = x.shape
  i, o = kernel.shape[2:]
  sel = _subpixel_selector(kernel.dtype)
  # k3[p, q, I, a, b, O] = Σ_{k,l} sel[a, p, k] · sel[b, q, l] · kernel[k, l, I, O]
  k3 = jnp.einsum("apk,bql,klio->pqiabo", sel, sel, kernel,
                  precision=lax.Precision.HIGHEST).reshape(3, 3, i, 4 * o)
  y = lax.conv_general_dilated(x, k3, window_strides=(1, 1), padding=((1, 1), (1, 1)),
                               dimension_numbers=("NHWC", "HWIO", "NHWC"),
                               precision=lax.Precision.HIGHEST)
  y = y.reshape(n, h, w, 2, 2, o).transpose(0, 1, 3, 2, 4, 5)
  return y.reshape(n, 2 * h, 2 * w, o)


_SYNC_AXIS = contextvars.ContextVar("mono_vifi_batch_norm_axis", default=None)


@contextlib.contextmanager
def batch_norm_over(axis_name: str):
  """BatchNorm statistics inside take the mean over the mapped axis ``axis_name`` too.

  For a batch split into shards along a ``jax.vmap`` (or ``shard_map``) axis
  named ``axis_name``: every shard normalises with the statistics of the whole
  batch, ``pmean`` of the per-shard means (the shards are equally sized), as
  one call on the unsplit batch would (SyncBatchNorm). Trace-time only.
  """
  token = _SYNC_AXIS.set(axis_name)
  try:
    yield
  finally:
    _SYNC_AXIS.reset(token)


class BatchNorm(nn.Module):
  """``torch.nn.BatchNorm2d`` over the channel (last) axis.

  Training mode (``use_running_average=False``) normalises with the biased batch
  variance and updates ``running = (1 − momentum)·running + momentum·batch`` where
  the variance fed to the update is the *unbiased* one (×n/(n−1)), as PyTorch
  does and Flax's ``nn.BatchNorm`` does not. Under ``jax.jit`` with a batch
  sharded over devices, or inside ``batch_norm_over(axis)``, the statistics are
  those of the global batch (SyncBatchNorm semantics). Statistics are computed
  in float32.
  """
  use_running_average: Optional[bool] = None
  momentum: float = 0.1
  epsilon: float = 1e-5
  dtype: Optional[Dtype] = None

  @nn.compact
  def __call__(self, x: Array, use_running_average: Optional[bool] = None) -> Array:
    use_ra = nn.merge_param("use_running_average", self.use_running_average, use_running_average)
    c = x.shape[-1]
    scale = self.param("scale", nn.initializers.ones, (c,))
    bias = self.param("bias", nn.initializers.zeros, (c,))
    ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
    ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
    xf = x.astype(jnp.float32)
    if use_ra:
      mean, var = ra_mean.value, ra_var.value
    else:
      axes = tuple(range(x.ndim - 1))
      sync = _SYNC_AXIS.get()
      over = (lambda v: lax.pmean(v, sync)) if sync else (lambda v: v)
      mean = over(jnp.mean(xf, axes))
      var = over(jnp.mean(jnp.square(xf - mean), axes))
      if not self.is_initializing():
        n = xf.size // c * (lax.psum(1, sync) if sync else 1)
        unbiased = var * (n / max(n - 1, 1))
        ra_mean.value = (1 - self.momentum) * ra_mean.value + self.momentum * mean
        ra_var.value = (1 - self.momentum) * ra_var.value + self.momentum * unbiased
    y = (xf - mean) * lax.rsqrt(var + self.epsilon) * scale + bias
    return y.astype(self.dtype or x.dtype)


class PReLU(nn.Module):
  """Per-channel ``torch.nn.PReLU(C)``: ``max(0, x) + alpha_c · min(0, x)``."""
  init_value: float = 0.25

  @nn.compact
  def __call__(self, x: Array) -> Array:
    alpha = self.param("alpha", nn.initializers.constant(self.init_value), (x.shape[-1],))
    return jnp.where(x >= 0, x, alpha.astype(x.dtype) * x)


class Conv3x3(nn.Module):
  """Reflection pad 1 + 3×3 conv with bias (monodepth2's ``Conv3x3``).

  PyTorch keys: ``<name>.conv.{weight,bias}``.
  """
  features: int
  dtype: Optional[Dtype] = None

  @nn.compact
  def __call__(self, x: Array) -> Array:
    return Conv2d(self.features, 3, padding=1, padding_mode="reflect", dtype=self.dtype, name="conv")(x)


class ConvBlock(nn.Module):
  """``Conv3x3`` + ELU (monodepth2's ``ConvBlock``). Keys ``<name>.conv.conv.*``."""
  features: int
  dtype: Optional[Dtype] = None

  @nn.compact
  def __call__(self, x: Array) -> Array:
    return nn.elu(Conv3x3(self.features, dtype=self.dtype, name="conv")(x))


class ConvBlock1x1(nn.Module):
  """1×1 conv with bias + ELU. Keys ``<name>.conv.conv.*`` (a ``Conv1x1`` wrapper)."""
  features: int
  dtype: Optional[Dtype] = None

  @nn.compact
  def __call__(self, x: Array) -> Array:
    return nn.elu(Conv1x1(self.features, dtype=self.dtype, name="conv")(x))


class Conv1x1(nn.Module):
  """1×1 conv with bias. Keys ``<name>.conv.{weight,bias}``."""
  features: int
  dtype: Optional[Dtype] = None

  @nn.compact
  def __call__(self, x: Array) -> Array:
    return Conv2d(self.features, 1, dtype=self.dtype, name="conv")(x)


_POOL_PAD = ((0, 0), (1, 1), (1, 1), (0, 0))


# Set (by ``portable_ops``) while a program is traced for export: ops then take
# the form that exporters translate, with the same values.
_PORTABLE = contextvars.ContextVar("mono_vifi_portable_ops", default=False)


@contextlib.contextmanager
def portable_ops():
  """Traces inside use export-friendly forms of a few ops, bit-identical in value.

  The max-pool becomes the maximum of its nine strided taps instead of a
  ``reduce_window`` (ONNX converters turn an NHWC ``reduce_window`` into a
  pooling kernel over all four axes, which onnxruntime refuses). The taps form
  is 2.5× slower on the CPU, so training keeps ``reduce_window``.
  """
  token = _PORTABLE.set(True)
  try:
    yield
  finally:
    _PORTABLE.reset(token)


def _max_pool_3x3_s2(x: Array) -> Array:
  return lax.reduce_window(x, -jnp.inf, lax.max, (1, 3, 3, 1), (1, 2, 2, 1), _POOL_PAD)


def max_pool_3x3_s2(x: Array) -> Array:
  """``nn.MaxPool2d(3, stride=2, padding=1)`` on ``[N, H, W, C]``: the padding is −inf.

  The gradient is PyTorch's: each output's gradient goes to the *first*
  maximum of its window in row-major order, and an input shared by several
  windows sums their gradients in output order, so values and gradients are
  bit-identical to ``max_pool2d``. (Written out because JAX's generic rule
  for ``reduce_window`` max is 2.5–3× slower on the CPU.)

  The forward pass records which tap won in each window (a running strict
  ``>`` over the taps), and the backward pass routes by that index. It must
  not find the winner by comparing the input with the output again: inside a
  jitted step XLA may recompute the input (BatchNorm, ReLU) in two fusions
  whose roundings differ by an ulp, and an equality test then misses the
  maximum and drops its gradient.

  Inside ``portable_ops`` it is the maximum of the nine strided taps (the same
  values, and JAX's own gradient).
  """
  if _PORTABLE.get():
    return functools.reduce(jnp.maximum, _pool_taps(x))
  return _max_pool_vjp(x)


@jax.custom_vjp
def _max_pool_vjp(x: Array) -> Array:
  return _max_pool_3x3_s2(x)


def _pool_taps(x: Array):
  """The 9 taps ``[N, Ho, Wo, C]`` of the −inf-padded input; tap k is offset ``divmod(k, 3)``."""
  n, h, w, c = x.shape
  ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
  xp = jnp.pad(x, _POOL_PAD, constant_values=-jnp.inf)
  return [lax.slice(xp, (0, dy, dx, 0), (n, dy + 2 * ho - 1, dx + 2 * wo - 1, c), (1, 2, 2, 1))
          for dy in range(3) for dx in range(3)]


def _max_pool_fwd(x):
  taps = _pool_taps(x)
  best, winner = taps[0], jnp.zeros(taps[0].shape, jnp.int8)
  for k, tap in enumerate(taps[1:], start=1):
    better = tap > best  # strict: the first maximum keeps the gradient
    best = jnp.where(better, tap, best)
    winner = jnp.where(better, jnp.int8(k), winner)
  return _max_pool_3x3_s2(x), (winner, x.shape)


def _max_pool_bwd(res, g):
  winner, (n, h, w, c) = res
  _, ho, wo, _ = winner.shape
  # Input (py, px) is tap (dy, dx) of output ((py + 1 − dy)/2, (px + 1 − dx)/2):
  # the reversed tap order is PyTorch's output (row-major) accumulation order.
  zero = jnp.zeros((), g.dtype)
  gx = jnp.zeros((n, h + 2, w + 2, c), g.dtype)
  for k in reversed(range(9)):
    dy, dx = divmod(k, 3)
    gx = gx + lax.pad(jnp.where(winner == k, g, zero), zero,
                      ((0, 0, 0), (dy, h + 2 - dy - (2 * ho - 1), 1),
                       (dx, w + 2 - dx - (2 * wo - 1), 1), (0, 0, 0)))
  return (gx[:, 1:-1, 1:-1],)


_max_pool_vjp.defvjp(_max_pool_fwd, _max_pool_bwd)


def avg_pool_3x3_s2(x: Array) -> Array:
  """``nn.AvgPool2d(3, stride=2, padding=1)`` with ``count_include_pad=True`` (÷9)."""
  s = lax.reduce_window(x, 0.0, lax.add, (1, 3, 3, 1), (1, 2, 2, 1),
                        ((0, 0), (1, 1), (1, 1), (0, 0)))
  return s / 9.0


def normalize_image(x: Array) -> Array:
  """The depth and pose encoders' input normalisation ``(x − 0.45) / 0.225``."""
  return (x - 0.45) / 0.225


def seq_names(prefix: str, n: int) -> Sequence[str]:
  """``prefix.0 … prefix.(n−1)``: names of an ``nn.Sequential``/``ModuleList``."""
  return [f"{prefix}.{i}" for i in range(n)]


def materialize(x: Array, module: nn.Module) -> Array:
  """``x``, exactly, as a buffer that XLA's fusion does not recompute in each consumer.

  XLA's loop fusion copies a cheap elementwise producer into every consumer, so
  a residual chain (``relu(bn(conv(...)) + x)`` block after block) is
  recomputed from the convolution outputs of all earlier blocks in each of its
  consumers, forward and backward: the fusions, and the compile, grow with the
  depth. A division is "expensive" to XLA and is never duplicated, so
  ``x / 1`` is computed once and read by every consumer. The 1 is ``1 + 0·p``
  of one of ``module``'s parameters ``p``, so that the algebraic simplifier
  cannot remove the division; dividing by exactly 1 is the identity in IEEE
  arithmetic, and so is its gradient. (A no-op while initialising.)
  """
  params = jax.tree_util.tree_leaves(module.variables.get("params", {})) if not module.is_initializing() else []
  if not params:
    return x
  one = 1.0 + 0.0 * lax.stop_gradient(params[0].reshape(-1)[0].astype(x.dtype))
  return x / one
