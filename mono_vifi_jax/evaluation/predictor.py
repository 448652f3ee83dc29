"""Jitted single- and multi-frame depth prediction from converted or trained weights.

``Predictor`` wraps the networks of ``mono_vifi.Networks`` (any backbone:
``resnet18``, ``litemono``, ``dhrnet``, from the weights' metadata) at one fixed
network size ``h × w``:

* single-frame: ``depth(encoder(c0))`` (``evaluate_depth.py``, ``test_simple.py``);
* multi-frame: IFRNet's flow-only path between the neighbours
  ``flows(c−1, c+1, t=½)`` gives the backward flows centre→prev, centre→next and
  the merge mask; the encoder runs on all three frames; ``fusion_module`` fuses
  them and ``depth_mf`` decodes (``evaluate_depth_mf.py``, ``test_video.py``).
  The official depth configs share one encoder (``encoder_mf`` is a copy of
  ``encoder``, stored once by ``convert``), so the multi-frame path uses
  ``encoder``; weights that do hold a separate ``encoder_mf`` use it there, as
  ``evaluate_depth_mf.py`` does.

Outputs are the decoders' **sigmoid disparities** ``[N, h, w]`` at the network
size: the input of ``evaluation.protocols``. ``to_size`` resizes them to any
output size (bilinear, ``align_corners=False``, as ``test_video.py``) and
``protocols.disp_to_depth`` turns them into (relative) depth.

Frames of any size are resized to ``h × w`` on the host first: ``"lanczos"``
(default; PIL LANCZOS on the uint8 image, as every official loader) or
``"bilinear"`` (PIL's antialiased bilinear). uint8 inputs are divided by 255
after resizing, float inputs must be in [0, 1].

Batches are padded to a fixed ``batch_size`` (repeating the last frame), so each
predict function compiles once. Weights come from a ``pretrained_io`` directory
(written by ``convert`` or by training) or a ``{network: variables}`` dict
(``variables_from_state`` builds one from a ``TrainState``). Every network a
mode needs is checked against the architecture's parameter shapes first; a
mismatch is one ``CheckpointError`` naming the file and each offending array.
"""

import functools
import os
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util
from PIL import Image

from mono_vifi_jax import pretrained_io, xla_options
from mono_vifi_jax.evaluation import protocols
from mono_vifi_jax.mono_vifi import EMBT, Networks
from mono_vifi_jax.models import backbones as backbones_lib
from mono_vifi_jax.models import ifrnet

MODELS = ("single", "multi", "both")
RESIZE_METHODS = {"lanczos": Image.LANCZOS, "bilinear": Image.BILINEAR}
SUPPORTED_BACKBONES = tuple(backbones_lib.BACKBONES)
VFI_SIZES = ("large", "small")
OUTPUTS = {"single": ("disp",), "multi": ("disp_mf",), "both": ("disp", "disp_mf")}
SINGLE_NETWORKS = ("encoder", "depth")
MULTI_NETWORKS = ("encoder", "fusion_module", "depth_mf", "vfi")
# Network sizes must be multiples of this (five stride-2 stages; IFRNet's
# half-width internal size must be a multiple of 16).
SIZE_MULTIPLE = 32

PathLike = Union[str, os.PathLike]


class CheckpointError(ValueError):
  """The weights do not fit the architecture (missing network, key or shape)."""


def needed_networks(model: str) -> Tuple[str, ...]:
  if model not in MODELS:
    raise ValueError(f"model must be one of {MODELS}, got {model!r}")
  names = {"single": SINGLE_NETWORKS, "multi": MULTI_NETWORKS,
           "both": SINGLE_NETWORKS + MULTI_NETWORKS}[model]
  return tuple(dict.fromkeys(names))


def network_templates(nets: Networks, names: Sequence[str],
                      size: Optional[Tuple[int, int]] = None) -> Dict[str, Any]:
  """Parameter shapes (``jax.ShapeDtypeStruct`` trees) of the named networks, no compute.

  ``size`` is a network size the encoder accepts (default: the backbone's
  first supported size, or 64×64); parameter shapes do not depend on it.
  """
  out = dict(_depth_templates(nets, tuple(size or nets.backbone.template_size())))
  if "vfi" in names:
    out["vfi"] = _vfi_template(nets.vfi.size)
  return {n: out[n] for n in names}


@functools.lru_cache(maxsize=4)
def _depth_templates(nets: Networks, size: Tuple[int, int]) -> Dict[str, Any]:
  # Tracing the networks takes seconds; the shapes depend on the modules only.
  h, w = size

  def init(key):
    img = jnp.zeros((1, h, w, 3), jnp.float32)
    enc = nets.encoder.init(key, img, train=False)
    feats = nets.encoder.apply(enc, img, train=False)
    flow = jnp.zeros((1, h, w, 2), jnp.float32)
    mask = jnp.zeros((1, h, w, 1), jnp.float32)
    return {"encoder": enc, "encoder_mf": enc, "depth": nets.depth.init(key, feats),
            "depth_mf": nets.depth_mf.init(key, feats),
            "fusion_module": nets.fusion_module.init(key, feats, feats, feats, flow, flow, mask)}
  return jax.eval_shape(init, jax.random.PRNGKey(0))


@functools.lru_cache(maxsize=2)
def _vfi_template(size: str) -> Dict[str, Any]:
  return ifrnet.init_template(size)


def _flat(tree: Mapping[str, Any]) -> Dict[str, Tuple[int, ...]]:
  flat = traverse_util.flatten_dict(dict(tree), sep="/") if tree else {}
  return {k: tuple(np.shape(v)) for k, v in flat.items()}


def check_network(variables: Optional[Mapping[str, Any]], template: Mapping[str, Any], name: str,
                  source: str, arch: str) -> None:
  """Raises ``CheckpointError`` listing every missing, unexpected or mis-shaped array."""
  if variables is None:
    raise CheckpointError(f"{source}: has no network {name!r}, which {arch} needs")
  got, want = _flat(variables), _flat(template)
  problems = [f"missing {k} {want[k]}" for k in sorted(set(want) - set(got))]
  problems += [f"unexpected {k} {got[k]}" for k in sorted(set(got) - set(want))]
  problems += [f"{k} has shape {got[k]}, expected {want[k]}" for k in sorted(set(want) & set(got))
               if got[k] != want[k]]
  if problems:
    shown = "; ".join(problems[:8])
    if len(problems) > 8:
      shown += f"; ... ({len(problems) - 8} more)"
    raise CheckpointError(f"{source}: network {name!r} does not fit {arch}: {shown}")


def _infer_vfi_size(variables: Mapping[str, Any]) -> Optional[str]:
  got = _flat(variables)
  for size in VFI_SIZES:
    if _flat(_vfi_template(size)) == got:
      return size
  return None


def variables_from_state(params: Mapping[str, Any], batch_stats: Mapping[str, Any],
                         vfi: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
  """A train state's pieces → the ``{network: variables}`` dict ``Predictor`` takes.

  Args:
    params: ``{name: params}`` (``TrainState.params``).
    batch_stats: ``{name: batch_stats}`` of the networks with BatchNorm.
    vfi: the frozen IFRNet's variables (``TrainState.vfi``), if any.
  """
  out = {}
  for name, p in params.items():
    out[name] = {"params": p}
    if name in batch_stats:
      out[name]["batch_stats"] = batch_stats[name]
  if vfi is not None:
    out["vfi"] = dict(vfi)
  return out


def multi_frame_disparity(variables: Mapping[str, Any], prev: jax.Array, nxt: jax.Array,
                          f_prev, f_centre, f_next, *, nets: Networks) -> jax.Array:
  """The multi-frame model after its encoder: ``[n, h, w]`` sigmoid disparity.

  IFRNet's flow-only path on the neighbours ``prev``, ``nxt`` (``[n, h, w, 3]``,
  t = ½) gives the flows centre→prev, centre→next and the merge mask; the
  fusion module aligns and blends the neighbours' features ``f_prev``,
  ``f_next`` with them onto the centre's ``f_centre``; ``depth_mf`` decodes.
  """
  embt = jnp.full((prev.shape[0], 1, 1, 1), EMBT, jnp.float32)
  flow_prev, flow_next, mask = nets.vfi.apply(variables["vfi"], prev, nxt, embt,
                                              method=nets.vfi.flows)
  fused = nets.fusion_module.apply(variables["fusion_module"], f_prev, f_centre, f_next,
                                   flow_prev, flow_next, mask)
  return nets.depth_mf.apply(variables["depth_mf"], fused)[..., 0]


@xla_options.jit(static_argnames=("nets", "single", "multi", "post_process"))
def forward(variables: Mapping[str, Any], frames: jax.Array, *, nets: Networks, single: bool,
            multi: bool, post_process: bool = False) -> Dict[str, jax.Array]:
  """Sigmoid disparities of a batch of frame triplets.

  Args:
    variables: ``{network: Flax variables}`` for the networks the mode uses.
    frames: ``[B, T, h, w, 3]`` float32 in [0, 1] at the network size, frames
      (−1, 0, +1) for ``T = 3``; with ``T = 1`` only single-frame works.
    nets: the modules (static).
    single, multi: which outputs to compute.
    post_process: also run the horizontally flipped batch and blend
      (``protocols.post_process_disparity``); with ``multi`` all three frames
      are flipped, as ``evaluate_depth_mf.py``.

  Returns:
    ``{"disp": [B, h, w]}`` and/or ``{"disp_mf": [B, h, w]}``.
  """
  x = frames.astype(jnp.float32)
  if post_process:
    x = jnp.concatenate([x, x[:, :, :, ::-1]], axis=0)
  b, t = x.shape[:2]
  centre = x[:, t // 2]

  def encode(img, name="encoder"):
    return nets.encoder.apply(variables[name], img, train=False)

  out = {}
  mf_encoder = "encoder_mf" if "encoder_mf" in variables else "encoder"
  if multi:
    if t != 3:
      raise ValueError(f"multi-frame prediction needs frame triplets, got {t} frames per sample")
    prev, nxt = x[:, 0], x[:, 2]
    # Eval-mode BatchNorm uses running statistics, so one call on the stacked
    # frames equals three separate calls.
    feats = encode(jnp.concatenate([prev, centre, nxt], axis=0), mf_encoder)
    f_prev, f_centre, f_next = ([f[i * b:(i + 1) * b] for f in feats] for i in range(3))
    out["disp_mf"] = multi_frame_disparity(variables, prev, nxt, f_prev, f_centre, f_next,
                                           nets=nets)
  if single:
    if not multi or mf_encoder != "encoder":
      f_centre = encode(centre)
    out["disp"] = nets.depth.apply(variables["depth"], f_centre)[..., 0]
  if post_process:
    n = b // 2
    out = {k: protocols.post_process_disparity(v[:n], v[n:, :, ::-1]) for k, v in out.items()}
  return out


def resize_image(image: np.ndarray, height: int, width: int, method: str = "lanczos") -> np.ndarray:
  """One RGB frame (uint8, or float in [0, 1]) → float32 ``[height, width, 3]`` in [0, 1]."""
  if method not in RESIZE_METHODS:
    raise ValueError(f"resize method must be one of {sorted(RESIZE_METHODS)}, got {method!r}")
  img = np.asarray(image)
  if img.ndim != 3 or img.shape[-1] != 3:
    raise ValueError(f"expected an RGB image [H, W, 3], got shape {img.shape}")
  same = img.shape[:2] == (height, width)
  if img.dtype == np.uint8:
    if not same:
      img = np.asarray(Image.fromarray(img).resize((width, height), RESIZE_METHODS[method]))
    return img.astype(np.float32) / np.float32(255.0)
  img = img.astype(np.float32)
  if same:
    return img
  chans = [np.asarray(Image.fromarray(np.ascontiguousarray(img[..., c]), "F").resize(
      (width, height), RESIZE_METHODS[method])) for c in range(3)]
  return np.stack(chans, -1).astype(np.float32)


def to_size(disp: np.ndarray, size: Sequence[int]) -> np.ndarray:
  """Resizes ``[..., h, w]`` disparities to ``size`` (bilinear, ``align_corners=False``)."""
  return protocols.resize_bilinear(disp, size, align_corners=False)


class Predictor:
  """Depth prediction with Mono-ViFI (any backbone) at a fixed network size.

  Attributes:
    height, width: network input size.
    model: ``"single"``, ``"multi"`` or ``"both"``.
    vfi_size: IFRNet size of the multi-frame path (None for single only).
    metadata: the weights' metadata (``pretrained_io``) or ``{}``.
    source: where the weights came from (for messages).
  """

  def __init__(self, weights: Union[PathLike, Mapping[str, Any]], *, model: str = "both",
               height: Optional[int] = None, width: Optional[int] = None,
               vfi_size: Optional[str] = None, vfi_weights: Union[PathLike, Mapping, None] = None,
               batch_size: int = 4, post_process: bool = False, resize: str = "lanczos",
               metadata: Optional[Mapping[str, Any]] = None):
    """Loads and checks the weights.

    Args:
      weights: a ``pretrained_io`` directory or ``{network: variables}``.
      model: which outputs ``predict`` computes.
      height, width: network size; default the metadata's ``height``/``width``.
      vfi_size: ``"large"`` / ``"small"``; default the metadata's ``vfi_size``
        or whichever size the ``vfi`` arrays fit.
      vfi_weights: a separate directory (or dict) holding ``vfi`` when
        ``weights`` has none.
      batch_size: frames per device call (the last batch is padded).
      post_process: blend with the flipped prediction (protocols §11).
      resize: host resize of inputs that are not at the network size.
      metadata: metadata to use with a dict of variables.
    """
    if isinstance(weights, (str, os.PathLike)):
      self.source = os.path.join(os.path.abspath(os.fspath(weights)), pretrained_io.VARIABLES_DIR)
      networks, meta = pretrained_io.load_pretrained(os.fspath(weights))
    else:
      self.source = "<variables dict>"
      networks, meta = dict(weights), {}
    self.metadata = dict(meta)
    self.metadata.update(metadata or {})
    self.model = model
    names = needed_networks(model)
    if batch_size < 1:
      raise ValueError(f"batch_size must be positive, got {batch_size}")
    if resize not in RESIZE_METHODS:
      raise ValueError(f"resize must be one of {sorted(RESIZE_METHODS)}, got {resize!r}")
    self.batch_size, self.post_process, self.resize = int(batch_size), bool(post_process), resize
    try:
      self.backbone = backbones_lib.get_backbone(str(self.metadata.get("backbone") or "resnet18"))
    except ValueError as e:
      raise CheckpointError(f"{self.source}: {e}") from None
    self.height, self.width = self._size(height, width)

    vfi_source = self.source
    if "vfi" in names and "vfi" not in networks and vfi_weights is not None:
      if isinstance(vfi_weights, (str, os.PathLike)):
        vfi_source = os.path.join(os.path.abspath(os.fspath(vfi_weights)),
                                  pretrained_io.VARIABLES_DIR)
        extra, vfi_meta = pretrained_io.load_pretrained(os.fspath(vfi_weights))
        vfi_size = vfi_size or vfi_meta.get("vfi_size")
      else:
        vfi_source, extra = "<vfi variables dict>", dict(vfi_weights)
      if "vfi" not in extra:
        raise CheckpointError(f"{vfi_source}: has no network 'vfi'")
      networks["vfi"] = extra["vfi"]
    self.vfi_size = None
    if "vfi" in names:
      if "vfi" not in networks:
        raise CheckpointError(f"{self.source}: has no network 'vfi', which multi-frame "
                              "prediction needs; pass vfi_weights (--vfi_weights) or use "
                              "model='single'")
      vfi_size = vfi_size or self.metadata.get("vfi_size") or self.metadata.get("vfi_scale")
      if vfi_size is None:
        vfi_size = _infer_vfi_size(networks["vfi"])
        if vfi_size is None:
          raise CheckpointError(f"{vfi_source}: network 'vfi' fits neither IFRNet-large nor "
                                "IFRNet-small")
      if vfi_size not in VFI_SIZES:
        raise ValueError(f"vfi_size must be one of {VFI_SIZES}, got {vfi_size!r}")
      self.vfi_size = vfi_size
    self.nets = Networks.build(self.backbone.name, height=self.height, width=self.width,
                               vfi_size=self.vfi_size or "small")
    if "encoder_mf" in networks and "vfi" in names:
      names = names + ("encoder_mf",)
    templates = network_templates(self.nets, names, (self.height, self.width))
    for name in names:
      src = vfi_source if name == "vfi" else self.source
      arch = (f"IFRNet-{self.vfi_size}" if name == "vfi" else f"Mono-ViFI {self.backbone.name}")
      check_network(networks.get(name), templates[name], name, src, arch)
    self.variables = jax.device_put({n: dict(networks[n]) for n in names})

  def _size(self, height, width) -> Tuple[int, int]:
    h = height if height is not None else self.metadata.get("height")
    w = width if width is not None else self.metadata.get("width")
    if h is None or w is None:
      raise ValueError(f"{self.source}: the network size is unknown (no height/width in the "
                       "metadata); pass height and width (--height/--width)")
    h, w = int(h), int(w)
    if h <= 0 or w <= 0 or h % SIZE_MULTIPLE or w % SIZE_MULTIPLE:
      raise ValueError(f"network size {h}x{w} must be positive multiples of {SIZE_MULTIPLE}")
    self.backbone.check_size(h, w)  # Lite-Mono: only its training sizes
    return h, w

  @property
  def outputs(self) -> Tuple[str, ...]:
    return OUTPUTS[self.model]

  def prepare(self, image: np.ndarray) -> np.ndarray:
    """One frame of any size → float32 ``[h, w, 3]`` network input."""
    return resize_image(image, self.height, self.width, self.resize)

  def _run(self, frames: np.ndarray, model: str) -> Dict[str, np.ndarray]:
    n = frames.shape[0]
    single, multi = model in ("single", "both"), model in ("multi", "both")
    # Only the networks the mode uses: predictors of one mode share compilations.
    variables = {k: self.variables[k] for k in needed_networks(model)}
    if "encoder_mf" in self.variables and model != "single":
      variables["encoder_mf"] = self.variables["encoder_mf"]
    outs: Dict[str, list] = {}
    for start in range(0, n, self.batch_size):
      chunk = frames[start:start + self.batch_size]
      valid = chunk.shape[0]
      if valid < self.batch_size:  # pad with the last sample: one compiled shape
        pad = np.repeat(chunk[-1:], self.batch_size - valid, axis=0)
        chunk = np.concatenate([chunk, pad], axis=0)
      res = forward(variables, jnp.asarray(chunk), nets=self.nets, single=single,
                    multi=multi, post_process=self.post_process)
      for k, v in res.items():
        outs.setdefault(k, []).append(np.asarray(v)[:valid])
    return {k: np.concatenate(v, axis=0) for k, v in outs.items()}

  def predict(self, frames, model: Optional[str] = None) -> Dict[str, np.ndarray]:
    """Sigmoid disparities of N samples at the network size.

    Args:
      frames: ``[N, 3, H, W, 3]`` triplets (−1, 0, +1), or ``[N, H, W, 3]``
        single frames (single-frame outputs only), any H×W (resized on the
        host), uint8 or float in [0, 1]. A list of such samples of different
        sizes also works.
      model: override of the predictor's mode (its networks must be loaded).

    Returns:
      ``{"disp": [N, h, w]}`` and/or ``{"disp_mf": [N, h, w]}`` float32.
    """
    model = model or self.model
    loaded = set(self.variables)
    if not set(needed_networks(model)) <= loaded:
      raise ValueError(f"this predictor was built for model={self.model!r}; it cannot "
                       f"predict model={model!r}")
    samples = [np.asarray(s) for s in frames]
    if not samples:
      return {k: np.zeros((0, self.height, self.width), np.float32) for k in OUTPUTS[model]}
    if samples[0].ndim == 3:
      if model != "single":
        raise ValueError("single frames [N, H, W, 3] allow only model='single'; pass "
                         "[N, 3, H, W, 3] triplets for multi-frame depth")
      batch = np.stack([self.prepare(s) for s in samples])[:, None]
    elif samples[0].ndim == 4:
      if any(s.shape[0] != 3 for s in samples):
        raise ValueError("each sample must hold 3 frames (−1, 0, +1)")
      batch = np.stack([np.stack([self.prepare(f) for f in s]) for s in samples])
    else:
      raise ValueError(f"frames must be [N, H, W, 3] or [N, 3, H, W, 3], got {samples[0].shape} "
                       "per sample")
    return self._run(batch, model)

  def predict_single(self, images) -> np.ndarray:
    """``[N, H, W, 3]`` frames → ``[N, h, w]`` single-frame sigmoid disparity."""
    return self.predict(images, model="single")["disp"]

  def predict_multi(self, prev, centre, nxt) -> np.ndarray:
    """Three ``[N, H, W, 3]`` frame stacks → ``[N, h, w]`` multi-frame sigmoid disparity."""
    trip = [np.stack([p, c, n]) for p, c, n in zip(prev, centre, nxt)]
    return self.predict(trip, model="multi")["disp_mf"]
