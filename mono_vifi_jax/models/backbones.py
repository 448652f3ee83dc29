"""The three depth backbones by name, and their PyTorch weight conversion.

``get_backbone(name)`` accepts ``"resnet18"``, ``"litemono"`` and ``"dhrnet"``
(the official ``--backbone`` values ``ResNet18``, ``LiteMono``, ``DHRNet``
too, case-insensitively) and returns a ``Backbone`` that builds the encoder,
its depth decoder and the matching ``FusionModule``, and converts official
and ImageNet state dicts:

===========  =====================  ==================  ========  ==============
backbone     features (finest ...)  encoder keys        fusion    ImageNet file
===========  =====================  ==================  ========  ==============
resnet18     64,64,128,256,512      ``encoder.*``       H/2 ...   torchvision
             (H/2 ... H/32)                                       resnet18
litemono     48,80,128              no prefix           H/4 ...   lite-mono-
             (H/4, H/8, H/16)       (``stages.*`` ...)            pretrain.pth
dhrnet       64,18,36,72,144        ``encoder.*``       H/2 ...   HRNet_W18_C_...
             (H/2 ... H/32)                                       .pth.tar
===========  =====================  ==================  ========  ==============

Official checkpoint entries (``ckpt["encoder"]``, ``ckpt["depth"]``,
``ckpt["depth_mf"]``) convert strictly: only BatchNorm's ``num_batches_tracked``
(and the ResNet's unused ``encoder.fc.*``) are skipped; every other key must
fit. ``weights.flax_to_torch`` gives back state dicts that the official
loaders accept.
"""

import dataclasses
import functools
from typing import Any, Callable, Mapping, Optional, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from mono_vifi_jax import weights
from mono_vifi_jax.models import hrnet, litemono, pretrained
from mono_vifi_jax.models.depth_decoder import DepthDecoder
from mono_vifi_jax.models.fusion import FusionModule
from mono_vifi_jax.models.resnet import NUM_CH_ENC as RESNET_NUM_CH_ENC
from mono_vifi_jax.models.resnet import ResNetEncoder

Variables = weights.Variables


def _abstract_features(num_ch_enc, first_level_scale, height, width):
  return [jax.ShapeDtypeStruct((1, height // (first_level_scale * 2 ** i),
                                width // (first_level_scale * 2 ** i), c), jnp.float32)
          for i, c in enumerate(num_ch_enc)]


def _model_keys(template: Mapping[str, Any]) -> Mapping[str, Tuple[int, ...]]:
  """{PyTorch key: shape} of every leaf of an (abstract) variable tree."""
  zeros = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, np.float32), template)
  return {k: v.shape for k, v in weights.flax_to_torch(zeros).items()}


def fill_from_torch(state_dict: Mapping[str, Any], template: Mapping[str, Any],
                    keep: Callable[[str], bool] = lambda k: True,
                    base: Optional[Mapping[str, Any]] = None,
                    what: str = "checkpoint") -> Variables:
  """PyTorch's ``model_dict.update(filtered checkpoint); load_state_dict(model_dict)``.

  Keys of ``state_dict`` that the model has and ``keep`` accepts are read;
  all other keys are dropped. Model entries the checkpoint does not supply
  come from ``base`` (fresh variables); without ``base`` they are an error,
  as is a mis-shaped key (``weights.ConversionError`` lists them all).
  """
  model_keys = _model_keys(template)
  merged = {} if base is None else dict(weights.flax_to_torch(base))
  for key, value in state_dict.items():
    if key in model_keys and keep(key):
      merged[key] = weights.to_numpy(value)
  return weights.torch_to_flax(merged, template, what=what)


@dataclasses.dataclass(frozen=True)
class Backbone:
  """One depth backbone: its modules, feature layout and weight rules.

  Attributes:
    name: ``"resnet18"``, ``"litemono"`` or ``"dhrnet"``.
    num_ch_enc: channels of the encoder features, finest first.
    first_level_scale: downsampling of the finest feature (2 or 4); the
      ``FusionModule``'s ``first_level_scale``.
    sizes: the only (height, width) training sizes the encoder supports, or
      None for any multiple of ``size_multiple``.
    size_multiple: H and W must be multiples of it.
    uses_dropout_rng: training-mode encoder calls need ``rngs={"dropout": key}``
      (Lite-Mono's drop path).
    unused_params: dotted module paths of encoder parameters the forward pass
      never reads; they get no gradient, and the official optimiser leaves
      them untouched, so keep them out of weight decay (``trainable_mask``).
    imagenet_file: the file the official code initialises the encoder from.
    decoder_param_init: maps fresh decoder params and a PRNG key to the
      official decoder init where it differs from PyTorch's default
      (Lite-Mono: ``litemono.torch_style_init``); None otherwise.
  """
  name: str
  num_ch_enc: Tuple[int, ...]
  first_level_scale: int
  size_multiple: int
  make_encoder: Callable[..., nn.Module] = dataclasses.field(repr=False)
  make_decoder: Callable[..., nn.Module] = dataclasses.field(repr=False)
  imagenet_fn: Callable[..., Variables] = dataclasses.field(repr=False)
  encoder_ignore: Tuple[str, ...] = weights.DEFAULT_IGNORE
  sizes: Optional[Tuple[Tuple[int, int], ...]] = None
  uses_dropout_rng: bool = False
  unused_params: Tuple[str, ...] = ()
  imagenet_file: str = ""
  decoder_param_init: Optional[Callable[[Any, jax.Array], Any]] = dataclasses.field(
      default=None, repr=False)

  def check_size(self, height: int, width: int) -> None:
    """Raises ValueError if the encoder cannot be built for ``height × width``."""
    if self.sizes is not None and (int(height), int(width)) not in self.sizes:
      known = ", ".join(f"{h}x{w}" for h, w in self.sizes)
      raise ValueError(f"{self.name} supports only height x width in {{{known}}}, "
                       f"got {height}x{width}")
    if height % self.size_multiple or width % self.size_multiple:
      raise ValueError(f"{self.name} needs height and width divisible by {self.size_multiple}, "
                       f"got {height}x{width}")

  def encoder(self, height: int, width: int, dtype=None, **kwargs) -> nn.Module:
    """The encoder for a training size; ``apply(v, x [B,H,W,3], train=...) -> features``."""
    self.check_size(height, width)
    return self.make_encoder(height=height, width=width, dtype=dtype, **kwargs)

  def decoder(self, dtype=None, **kwargs) -> nn.Module:
    """The depth decoder; ``apply(v, features) -> [B, H, W, 1]`` sigmoid disparity."""
    return self.make_decoder(dtype=dtype, **kwargs)

  def fusion(self, **kwargs) -> FusionModule:
    """The multi-frame ``FusionModule`` for this backbone's features."""
    return FusionModule(self.num_ch_enc, first_level_scale=self.first_level_scale, **kwargs)

  def template_size(self) -> Tuple[int, int]:
    return self.sizes[0] if self.sizes else (2 * 32, 2 * 32)

  def encoder_template(self) -> Mapping[str, Any]:
    """Abstract (shape-only) encoder variables; parameter shapes do not depend on the size."""
    return _template(self, "encoder")

  def decoder_template(self) -> Mapping[str, Any]:
    """Abstract decoder variables."""
    return _template(self, "decoder")

  def encoder_from_torch(self, state_dict: Mapping[str, Any], prefix: str = "") -> Variables:
    """Converts an official encoder state dict (``ckpt["encoder"]``/``["encoder_mf"]``)."""
    return weights.torch_to_flax(state_dict, self.encoder_template(), ignore=self.encoder_ignore,
                                 prefix=prefix, what=f"{self.name} encoder")

  def decoder_from_torch(self, state_dict: Mapping[str, Any], prefix: str = "") -> Variables:
    """Converts an official decoder state dict (``ckpt["depth"]``/``["depth_mf"]``)."""
    return weights.torch_to_flax(state_dict, self.decoder_template(), prefix=prefix,
                                 what=f"{self.name} decoder")

  def imagenet_to_encoder(self, state_dict: Mapping[str, Any], **kwargs) -> Variables:
    """Encoder variables from the backbone's ImageNet weights (see ``imagenet_file``)."""
    return self.imagenet_fn(state_dict, **kwargs)

  def trainable_mask(self, encoder_params: Mapping[str, Any]) -> Any:
    """A pytree of bools like ``encoder_params``: False for the ``unused_params``."""
    flat = traverse_util.flatten_dict(dict(encoder_params))
    unused = tuple(p + "." for p in self.unused_params)
    mask = {path: not (".".join(path[:-1]) + ".").startswith(unused) for path in flat}
    return traverse_util.unflatten_dict(mask)


@functools.lru_cache(maxsize=None)
def _template(backbone: Backbone, which: str) -> Mapping[str, Any]:
  # Tracing a whole encoder takes seconds; the (immutable) abstract result is reused.
  h, w = backbone.template_size()
  if which == "encoder":
    model = backbone.encoder(h, w)
    x = jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32)
    return jax.eval_shape(lambda inp: model.init(jax.random.PRNGKey(0), inp, train=False), x)
  feats = _abstract_features(backbone.num_ch_enc, backbone.first_level_scale, h, w)
  return jax.eval_shape(lambda f: backbone.decoder().init(jax.random.PRNGKey(0), f), feats)


# --- ImageNet initialisation --------------------------------------------------


def litemono_imagenet_to_encoder(state_dict: Mapping[str, Any],
                                 base: Optional[Mapping[str, Any]] = None) -> Variables:
  """``LiteMonoEncoder`` variables from ``lite-mono-pretrain.pth``, as ``train.py`` loads it.

  The file's ``model`` entry is read (a bare state dict is accepted too).
  Keys that the encoder has and that do not start with ``norm`` (the
  classifier's final norm) are loaded; the classifier head is dropped.

  Args:
    state_dict: the loaded file (``{"model": ...}``) or its ``model`` entry.
    base: fresh encoder variables for any encoder key the file lacks; if
      None, the file must cover the whole encoder.
  """
  model = state_dict.get("model", state_dict)
  return fill_from_torch(model, BACKBONES["litemono"].encoder_template(),
                         keep=lambda k: not k.startswith("norm"), base=base,
                         what="lite-mono-pretrain.pth")


def hrnet_imagenet_to_encoder(state_dict: Mapping[str, Any]) -> Variables:
  """``DHRNetEncoder`` variables from ``HRNet_W18_C_cosinelr_cutmix_300epoch.pth.tar``.

  As ``hrnet_encoder.py:_hrnet``: keys not in the HRNet trunk (the
  classification head: ``incre_modules``, ``downsamp_modules``,
  ``final_layer``, ``classifier``) are dropped, and every trunk key must be
  present. The file's keys have no prefix; ``encoder.`` is added.
  """
  sd = {f"encoder.{k}": v for k, v in state_dict.items()}
  return fill_from_torch(sd, BACKBONES["dhrnet"].encoder_template(), what="HRNet_W18_C ImageNet")


def _resnet_imagenet(state_dict: Mapping[str, Any]) -> Variables:
  return pretrained.imagenet_resnet18_to_encoder(state_dict)


# --- the registry -------------------------------------------------------------


def _resnet_encoder(height, width, dtype=None, **kw):
  del height, width  # Any multiple of 32.
  return ResNetEncoder(18, dtype=dtype, **kw)


def _litemono_encoder(height, width, dtype=None, **kw):
  return litemono.LiteMonoEncoder(height=height, width=width, dtype=dtype, **kw)


def _dhrnet_encoder(height, width, dtype=None, **kw):
  del height, width
  return hrnet.DHRNetEncoder(dtype=dtype, **kw)


BACKBONES = {
    "resnet18": Backbone(
        name="resnet18", num_ch_enc=tuple(RESNET_NUM_CH_ENC), first_level_scale=2,
        size_multiple=32, make_encoder=_resnet_encoder, make_decoder=DepthDecoder,
        imagenet_fn=_resnet_imagenet, encoder_ignore=pretrained.RESNET_IGNORE,
        imagenet_file="torchvision resnet18 (ImageNet)"),
    "litemono": Backbone(
        name="litemono", num_ch_enc=tuple(litemono.NUM_CH_ENC), first_level_scale=4,
        size_multiple=16, make_encoder=_litemono_encoder, make_decoder=litemono.LiteMonoDecoder,
        imagenet_fn=litemono_imagenet_to_encoder, sizes=litemono.SIZES, uses_dropout_rng=True,
        unused_params=tuple(litemono.unused_param_paths()),
        imagenet_file="lite-mono-pretrain.pth", decoder_param_init=litemono.torch_style_init),
    "dhrnet": Backbone(
        name="dhrnet", num_ch_enc=tuple(hrnet.NUM_CH_ENC), first_level_scale=2,
        size_multiple=32, make_encoder=_dhrnet_encoder, make_decoder=hrnet.DHRNetDecoder,
        imagenet_fn=hrnet_imagenet_to_encoder,
        imagenet_file="HRNet_W18_C_cosinelr_cutmix_300epoch.pth.tar"),
}


def get_backbone(name: str) -> Backbone:
  """The backbone called ``name`` (``resnet18``/``litemono``/``dhrnet``, any case)."""
  key = name.lower().replace("-", "").replace("_", "")
  if key not in BACKBONES:
    raise ValueError(f"unknown backbone {name!r}; choose one of {sorted(BACKBONES)}")
  return BACKBONES[key]


def count_params(variables: Mapping[str, Any]) -> int:
  """Number of trainable scalars in ``variables["params"]`` (BN statistics excluded)."""
  return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(variables["params"]))

