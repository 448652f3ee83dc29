"""Official Mono-ViFI / IFRNet / torchvision ``.pth`` files -> a pretrained directory.

Run::

  python -m mono_vifi_jax.convert --kind depth  model_19.pth        --output out/depth
  python -m mono_vifi_jax.convert --kind vfi    IFRNet_S_KITTI.pth  --output out/vfi_s \
      --vfi_size small
  python -m mono_vifi_jax.convert --kind imagenet resnet18-f37072fd.pth --output out/imagenet

The output is written with ``pretrained_io.save_pretrained`` and read back with
``pretrained_io.load_pretrained``: ``{network name: Flax variables}`` plus a
``metadata.json``. Network names are those of the official checkpoints and of
``mono_vifi.Networks``:

===========  ===============================================================
kind         networks written
===========  ===============================================================
``depth``    those present of ``encoder``, ``depth``, ``depth_mf``,
             ``fusion_module``, ``pose_encoder``, ``pose`` (``encoder_mf``
             must be a copy of ``encoder``: every official config shares it)
``vfi``      ``vfi`` (IFRNet large or small)
``imagenet`` ``encoder`` and ``pose_encoder`` (6-channel rule: the 3-channel
             ``conv1`` kernel tiled twice along its inputs and halved)
===========  ===============================================================

Conversion is strict (``weights.torch_to_flax``): every missing, unexpected or
mis-shaped key of every network is collected and reported in one
``ConversionError`` naming the file and the network. Only BatchNorm's
``num_batches_tracked`` and the unused ResNet classifier ``fc.*`` are skipped,
plus the non-network entries the official trainers write (``height``,
``width``, ``use_stereo``, ``vfi_scale`` become metadata; ``epoch``,
``optimizer``, ... of resume files are ignored and listed in the summary).

Depth backbones are those of the one registry, ``models.backbones.BACKBONES``;
``get_backbone`` gives the converter's view of each (the template builders of
its encoder, decoder and fusion module, and the keys they skip).

PyTorch is imported only inside ``load_torch_file``; the other functions take
already-loaded dicts of tensors or arrays.
"""

import argparse
import dataclasses
import functools
import math
import os
import pickle
import re
import sys
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from mono_vifi_jax import pretrained_io, weights
from mono_vifi_jax.models import backbones as model_backbones
from mono_vifi_jax.models import ifrnet, pretrained
from mono_vifi_jax.models.pose import PoseDecoder
from mono_vifi_jax.models.resnet import NUM_CH_ENC

ConversionError = weights.ConversionError
Variables = weights.Variables
Networks = Dict[str, Variables]
# (height, width) of the network input -> abstract variables (ShapeDtypeStruct leaves).
TemplateFn = Callable[[int, int], Mapping[str, Any]]

# Bumped whenever the converted layout or the conversion rules change.
CONVERTER_VERSION = "1"
KINDS = ("depth", "vfi", "imagenet")
VFI_SIZES = tuple(sorted(ifrnet.CONFIGS))
# Networks of a depth checkpoint (train.py:save_model), in the order they are reported.
DEPTH_NETWORKS = ("encoder", "depth", "encoder_mf", "depth_mf", "fusion_module", "pose_encoder",
                  "pose")
DEPTH_SCALARS = ("height", "width", "use_stereo")
VFI_SCALARS = ("height", "width", "vfi_scale")
# What a resume file (ckpt.pth) holds besides the weights; not needed for inference.
TRAINING_STATE = ("epoch", "step_in_total", "batch_idx", "optimizer", "lr_scheduler")
# The training resolution of every KITTI config, used when neither the file nor the caller says.
DEFAULT_SIZE = (192, 640)
DATA_PARALLEL_PREFIX = "module."


# --------------------------------------------------------------------------- templates


def _abstract_init(module, *args) -> Mapping[str, Any]:
  """Shapes of ``module.init(key, *args)`` without computing anything."""
  return jax.eval_shape(lambda *a: module.init(jax.random.PRNGKey(0), *a), *args)


def pose_encoder_template(height: int, width: int) -> Mapping[str, Any]:
  del height, width
  return pretrained.encoder_template(18, 2)


def pose_decoder_template(height: int, width: int) -> Mapping[str, Any]:
  del height, width
  last = jax.ShapeDtypeStruct((1, 2, 2, NUM_CH_ENC[-1]), jnp.float32)
  return _abstract_init(PoseDecoder(num_frames_to_predict_for=2), last)


@dataclasses.dataclass(frozen=True)
class Backbone:
  """How the depth networks of one backbone are shaped and which keys they skip.

  Attributes:
    encoder: template builder of the depth encoder (``encoder``/``encoder_mf``).
    decoder: template builder of the depth decoders (``depth`` and ``depth_mf``).
    fusion: template builder of the fusion module for this encoder's levels.
    encoder_ignore: regexes of encoder keys to skip (relative to the network).
    decoder_ignore: the same for the decoders.
    fusion_ignore: the same for the fusion module.
  """
  encoder: TemplateFn
  decoder: TemplateFn
  fusion: TemplateFn
  encoder_ignore: Tuple[str, ...] = weights.DEFAULT_IGNORE
  decoder_ignore: Tuple[str, ...] = weights.DEFAULT_IGNORE
  fusion_ignore: Tuple[str, ...] = weights.DEFAULT_IGNORE


# The pose network is a ResNet18 in every official config, whatever the depth backbone.
POSE_TEMPLATES = {"pose_encoder": (pose_encoder_template, pretrained.RESNET_IGNORE),
                  "pose": (pose_decoder_template, weights.DEFAULT_IGNORE)}


def _from_model_registry(name: str) -> Backbone:
  """A converter entry for a backbone of ``models.backbones``."""
  b = model_backbones.get_backbone(name)

  def fusion_template(height: int, width: int) -> Mapping[str, Any]:
    del height, width  # 1×1 convs only: the shapes do not depend on the size
    h, w = b.template_size()
    feats = model_backbones._abstract_features(b.num_ch_enc, b.first_level_scale, h, w)  # pylint: disable=protected-access
    flow = jax.ShapeDtypeStruct((1, h, w, 2), jnp.float32)
    mask = jax.ShapeDtypeStruct((1, h, w, 1), jnp.float32)
    return _abstract_init(b.fusion(), feats, feats, feats, flow, flow, mask)

  return Backbone(encoder=lambda h, w: b.encoder_template(),
                  decoder=lambda h, w: b.decoder_template(), fusion=fusion_template,
                  encoder_ignore=b.encoder_ignore)


@functools.lru_cache(maxsize=None)
def _converter_of(name: str) -> Backbone:
  return _from_model_registry(name)


def get_backbone(name: str) -> Backbone:
  """The converter's view of ``models.backbones``' entry ``name`` (case-insensitive): the
  registry there is the only one."""
  key = name.lower()
  if key not in model_backbones.BACKBONES:
    raise ConversionError(f"unknown backbone {name!r}; known: "
                          f"{', '.join(sorted(model_backbones.BACKBONES))}")
  return _converter_of(key)


def _state_dict_keys(state_dict: Mapping[str, Any], ignore: Sequence[str]) -> set:
  prefix = _strip_data_parallel(state_dict)
  patterns = [re.compile(p) for p in ignore]
  keys = {k[len(prefix):] for k in state_dict if k.startswith(prefix)}
  return {k for k in keys if not any(p.search(k) for p in patterns)}


def _key_overlap(obj: Mapping[str, Any], height: int, width: int) -> Dict[str, float]:
  """``{backbone: Jaccard overlap}`` of the checkpoint encoder's keys with each
  backbone's encoder (1.0: exactly its keys); empty without an encoder."""
  encoder = obj.get("encoder", obj.get("encoder_mf")) if isinstance(obj, Mapping) else None
  if not isinstance(encoder, Mapping):
    return {}
  out = {}
  for name in sorted(model_backbones.BACKBONES):
    spec = get_backbone(name)
    try:
      template = spec.encoder(height, width)
    except ValueError:
      continue
    patterns = [re.compile(p) for p in spec.encoder_ignore]
    want = {weights.torch_key(c, p, l) for (c, p, l) in weights.flat_variables(template)}
    want = {k for k in want if not any(p.search(k) for p in patterns)}
    got = _state_dict_keys(encoder, spec.encoder_ignore)
    out[name] = len(got & want) / max(len(got | want), 1)
  return out


def backbones_fitting(obj: Mapping[str, Any], height: int = DEFAULT_SIZE[0],
                      width: int = DEFAULT_SIZE[1]) -> List[str]:
  """The backbones (``models.backbones.BACKBONES``) whose depth encoder has exactly the keys of
  the checkpoint's
  ``encoder`` (or ``encoder_mf``); empty when there is no encoder or none fits."""
  return [name for name, overlap in _key_overlap(obj, height, width).items() if overlap == 1.0]


def resolve_backbone(obj: Mapping[str, Any], backbone: Optional[str], source: str,
                     height: int = DEFAULT_SIZE[0], width: int = DEFAULT_SIZE[1]) -> str:
  """``backbone`` checked against the encoder's keys; when None, the backbone they fit
  (or, when they fit none exactly, the closest, whose conversion then lists every
  key at fault; ``resnet18`` without an encoder).

  Raises:
    ConversionError: in one line, when the keys fit another backbone than ``backbone``.
  """
  overlap = _key_overlap(obj, height, width)
  fits = [name for name, o in overlap.items() if o == 1.0]
  if backbone is None:
    if fits:
      return fits[0]
    return max(overlap, key=overlap.get) if overlap else "resnet18"
  name = backbone.lower()
  get_backbone(name)
  if fits and name not in fits:
    raise ConversionError(f"{source}: the encoder's keys fit --backbone {fits[0]}, not "
                          f"--backbone {name}")
  return name


# --------------------------------------------------------------------------- reading files


def _why(error: Exception) -> str:
  """The informative line of a torch.load error (its messages span many lines)."""
  text = re.sub(r"\x1b\[[0-9;]*m", "", str(error))
  lines = [line.strip() for line in text.splitlines() if line.strip()]
  for line in lines:
    if "Unsupported global" in line or "WeightsUnpickler error" in line:
      return line
  return lines[0] if lines else type(error).__name__


def _looks_like_torch_file(path: str) -> bool:
  """A zip archive (``torch.save`` since 1.6) or a pickle (legacy format, protocol 2+)."""
  try:
    with open(path, "rb") as f:
      head = f.read(4)
  except OSError as e:
    raise ConversionError(f"{path}: cannot be read ({e.strerror})") from None
  return head.startswith(b"PK") or head[:1] == b"\x80"


def load_torch_file(path: str, allow_pickle: bool = False) -> Any:
  """Reads a ``.pth`` file onto the CPU.

  The file is first read with ``weights_only=True``, which accepts tensors and
  plain Python containers and scalars (all an official checkpoint holds) and
  never runs code from the file. A file that needs arbitrary unpickling (e.g.
  numpy scalars or custom classes) is refused unless ``allow_pickle``, which
  should only be set for trusted files.

  Raises:
    ConversionError: one message naming the file when it is missing, a folder,
      unreadable or not a PyTorch file.
  """
  if not os.path.exists(path):
    raise ConversionError(f"{path}: no such file")
  if os.path.isdir(path):
    raise ConversionError(f"{path}: is a directory, not a .pth file")
  if not _looks_like_torch_file(path):
    raise ConversionError(f"{path}: is not a PyTorch file (neither a torch.save zip archive nor a "
                          "legacy pickle)")
  import torch  # pylint: disable=import-outside-toplevel  (only the converter needs torch)
  try:
    return torch.load(path, map_location="cpu", weights_only=True)
  except pickle.UnpicklingError as e:
    if not allow_pickle:
      raise ConversionError(
          f"{path}: holds objects that torch.load(weights_only=True) refuses ({_why(e)}); if "
          "you trust the file, pass --allow_pickle") from None
  except Exception as e:  # noqa: BLE001  torch raises RuntimeError, EOFError, ... for bad files
    raise ConversionError(f"{path}: cannot be read as a PyTorch file ({type(e).__name__}: "
                          f"{_why(e)})") from None
  try:
    return torch.load(path, map_location="cpu", weights_only=False)
  except Exception as e:  # noqa: BLE001
    raise ConversionError(f"{path}: cannot be unpickled ({type(e).__name__}: {e})") from None


# --------------------------------------------------------------------------- conversion


def _is_array(value: Any) -> bool:
  return hasattr(value, "shape") and hasattr(value, "dtype")


def _is_state_dict(value: Any) -> bool:
  return isinstance(value, Mapping) and bool(value) and all(_is_array(v) for v in value.values())


def _strip_data_parallel(state_dict: Mapping[str, Any]) -> str:
  """The ``module.`` prefix when every key has it (a DataParallel wrapper), else ``""``."""
  keys = list(state_dict)
  if keys and all(k.startswith(DATA_PARALLEL_PREFIX) for k in keys):
    return DATA_PARALLEL_PREFIX
  return ""


def _convert(state_dict: Any, template: Mapping[str, Any], ignore: Sequence[str],
             what: str) -> Variables:
  if not isinstance(state_dict, Mapping):
    raise ConversionError(f"{what}: expected a state dict, got {type(state_dict).__name__}")
  return weights.torch_to_flax(state_dict, template, ignore=ignore,
                               prefix=_strip_data_parallel(state_dict), what=what)


def _raise_all(errors: List[str]) -> None:
  if errors:
    raise ConversionError("\n".join(errors))


def _size(obj: Mapping[str, Any], height: Optional[int], width: Optional[int],
          source: str) -> Tuple[int, int]:
  """The input size: the file's ``height``/``width``, else the caller's, else 192×640."""
  out = []
  for name, given, default in (("height", height, DEFAULT_SIZE[0]),
                               ("width", width, DEFAULT_SIZE[1])):
    stored = obj.get(name) if isinstance(obj, Mapping) else None
    if stored is not None and given is not None and int(stored) != int(given):
      raise ConversionError(f"{source}: the file says {name}={int(stored)} but {given} was asked "
                            "for; leave it out to use the file's value")
    out.append(int(stored if stored is not None else given if given is not None else default))
  return out[0], out[1]


def _diff_state_dicts(a: Mapping[str, Any], b: Mapping[str, Any],
                      ignore: Sequence[str]) -> List[str]:
  """Keys only in ``a`` or ``b``, or with different values; keys matching ``ignore`` aside."""
  patterns = [re.compile(p) for p in ignore]
  a = {k: v for k, v in a.items() if not any(p.search(k) for p in patterns)}
  b = {k: v for k, v in b.items() if not any(p.search(k) for p in patterns)}
  out = [f"{k}: only in encoder" for k in sorted(set(a) - set(b))]
  out += [f"{k}: only in encoder_mf" for k in sorted(set(b) - set(a))]
  for k in sorted(set(a) & set(b)):
    x, y = weights.to_numpy(a[k]), weights.to_numpy(b[k])
    if x.shape != y.shape:
      out.append(f"{k}: shape {x.shape} in encoder, {y.shape} in encoder_mf")
    elif not np.array_equal(x, y):
      out.append(f"{k}: values differ (max |diff| {np.max(np.abs(x.astype(np.float64) - y)):.3g})")
  return out


def convert_depth_checkpoint(obj: Mapping[str, Any], backbone: str = "resnet18",
                             height: Optional[int] = None, width: Optional[int] = None,
                             source: str = "checkpoint",
                             separate_encoder_mf: bool = False) -> Networks:
  """Converts an official depth checkpoint (``train.py:save_model``) to Flax variables.

  Args:
    obj: the loaded file, ``{"encoder": state_dict, "depth": ..., "height": 192, ...}``;
      any subset of ``DEPTH_NETWORKS`` may be present.
    backbone: a key of ``models.backbones.BACKBONES`` (case-insensitive, e.g.
      ``"ResNet18"``).
    height, width: input size, needed only where it fixes parameter shapes;
      defaults to the file's ``height``/``width``, else 192×640.
    source: the file's name, for messages.
    separate_encoder_mf: keep an ``encoder_mf`` that differs from ``encoder``
      (``fuse_model_type=separate_all``) as its own network instead of failing.

  Returns:
    ``{name: {"params": ..., ["batch_stats": ...]}}`` with numpy float32 leaves.
    A shared ``encoder_mf`` is not repeated: it is ``encoder``. A file with only
    ``encoder_mf`` gives it as ``encoder``.

  Raises:
    ConversionError: listing every problem of every network (missing,
      unexpected, mis-shaped keys, a differing ``encoder_mf``, unknown entries).
  """
  if _is_state_dict(obj):
    raise ConversionError(f"{source}: is a bare state dict, not a Mono-ViFI depth checkpoint "
                          f"(expected entries among {', '.join(DEPTH_NETWORKS)})")
  if not isinstance(obj, Mapping):
    raise ConversionError(f"{source}: expected a dict of networks, got {type(obj).__name__}")
  spec = get_backbone(backbone)
  h, w = _size(obj, height, width, source)
  unknown = sorted(str(k) for k in obj
                   if k not in DEPTH_NETWORKS + DEPTH_SCALARS + TRAINING_STATE)
  errors = []
  if unknown:
    errors.append(f"{source}: unexpected entries {unknown} (a depth checkpoint holds "
                  f"{', '.join(DEPTH_NETWORKS)} and the scalars {', '.join(DEPTH_SCALARS)})")
  present = [n for n in DEPTH_NETWORKS if n in obj]
  if not present:
    errors.append(f"{source}: no network found (expected at least one of "
                  f"{', '.join(DEPTH_NETWORKS)})")
  _raise_all(errors)

  jobs = []  # (output name, checkpoint entry, template builder, ignore)
  encoder_entry = "encoder" if "encoder" in obj else "encoder_mf" if "encoder_mf" in obj else None
  if encoder_entry:
    jobs.append(("encoder", encoder_entry, spec.encoder, spec.encoder_ignore))
  if isinstance(obj.get("encoder"), Mapping) and isinstance(obj.get("encoder_mf"), Mapping):
    diff = _diff_state_dicts(obj["encoder"], obj["encoder_mf"], spec.encoder_ignore)
    if diff and separate_encoder_mf:
      jobs.append(("encoder_mf", "encoder_mf", spec.encoder, spec.encoder_ignore))
    elif diff:
      errors.append(f"{source}, network 'encoder_mf': differs from 'encoder', but every "
                    f"official config shares one encoder ({len(diff)} keys differ; pass "
                    "--separate_encoder_mf to keep both):\n" + "\n".join(f"    {d}" for d in diff))
  for name in ("depth", "depth_mf"):
    jobs.append((name, name, spec.decoder, spec.decoder_ignore))
  jobs.append(("fusion_module", "fusion_module", spec.fusion, spec.fusion_ignore))
  for name, (template_fn, ignore) in POSE_TEMPLATES.items():
    jobs.append((name, name, template_fn, ignore))

  out = {}
  for name, entry, template_fn, ignore in jobs:
    if entry not in obj:
      continue
    try:
      template = template_fn(h, w)
    except ValueError as e:  # e.g. a size the backbone cannot take
      errors.append(f"{source}, network {entry!r}: no {backbone} template for {h}x{w} ({e})")
      continue
    try:
      out[name] = _convert(obj[entry], template, ignore, what=f"{source}, network {entry!r}")
    except ConversionError as e:
      errors.append(str(e))
  _raise_all(errors)
  return out


def convert_vfi_checkpoint(obj: Mapping[str, Any], size: Optional[str] = None,
                           source: str = "checkpoint") -> Networks:
  """Converts an IFRNet checkpoint: ``{"VFI": state_dict, ...}`` or a bare state dict.

  Args:
    obj: a Mono-ViFI VFI checkpoint (``train_vfi.py:save_model``) or a bare
      IFRNet state dict (e.g. the original ``IFRNet_{L,S}_Vimeo90K.pth``); a
      ``module.`` prefix on every key is stripped.
    size: ``"large"`` or ``"small"``; defaults to the file's ``vfi_scale``.
    source: the file's name, for messages.

  Returns:
    ``{"vfi": {"params": ...}}`` for ``IFRNet(size)``.
  """
  if isinstance(obj, Mapping) and "VFI" in obj:
    state_dict = obj["VFI"]
    unknown = sorted(str(k) for k in obj if k not in ("VFI",) + VFI_SCALARS + TRAINING_STATE)
    if unknown:
      raise ConversionError(f"{source}: unexpected entries {unknown} beside 'VFI'")
    stored = obj.get("vfi_scale")
    if stored is not None and size is not None and stored != size:
      raise ConversionError(f"{source}: the file holds an IFRNet-{stored} (vfi_scale), but "
                            f"--vfi_size {size} was asked for")
    size = size or stored
  elif _is_state_dict(obj):
    state_dict = obj
  else:
    raise ConversionError(f"{source}: neither {{'VFI': state_dict, ...}} nor a bare IFRNet "
                          "state dict")
  if size not in ifrnet.CONFIGS:
    raise ConversionError(f"{source}: the IFRNet size is not recorded in the file; pass "
                          f"--vfi_size ({' or '.join(VFI_SIZES)})" if size is None else
                          f"{source}: unknown IFRNet size {size!r} ({' or '.join(VFI_SIZES)})")
  return {"vfi": _convert(state_dict, ifrnet.init_template(size), weights.DEFAULT_IGNORE,
                          what=f"{source}, network 'vfi' (IFRNet-{size})")}


def convert_imagenet_resnet18(state_dict: Mapping[str, Any],
                              source: str = "checkpoint") -> Networks:
  """torchvision ``resnet18`` ImageNet weights -> ``encoder`` and ``pose_encoder``.

  The pose encoder gets ``conv1`` tiled over its 6 input channels and halved
  (``pretrained.imagenet_resnet18_to_encoder``). The classifier ``fc`` is dropped.
  """
  if not _is_state_dict(state_dict):
    raise ConversionError(f"{source}: expected a torchvision resnet18 state dict (conv1.weight, "
                          "layer1.0.conv1.weight, ...)")
  prefix = _strip_data_parallel(state_dict)
  sd = {k[len(prefix):]: v for k, v in state_dict.items()}
  out, errors = {}, []
  for name, n in (("encoder", 1), ("pose_encoder", 2)):
    try:
      out[name] = pretrained.imagenet_resnet18_to_encoder(sd, num_input_images=n)
    except ConversionError as e:
      # The message names keys as Mono-ViFI's (``encoder.<torchvision key>``).
      errors.append(f"{source}, network {name!r} ({n * 3} input channels, keys shown as "
                    f"encoder.<torchvision key>): {e}")
  _raise_all(errors)
  return out


# --------------------------------------------------------------------------- reporting


def parameter_counts(networks: Mapping[str, Mapping[str, Any]]) -> Dict[str, Dict[str, int]]:
  """``{network: {collection: number of scalars}}``.

  E.g. ``{"encoder": {"params": 11176512, "batch_stats": 9600}}``.
  """
  return {name: {c: int(sum(math.prod(np.shape(x)) for x in jax.tree_util.tree_leaves(tree)))
                 for c, tree in variables.items()}
          for name, variables in networks.items()}


def summary(networks: Mapping[str, Any], header: str) -> str:
  counts = parameter_counts(networks)
  lines = [header, f"  {'network':<15}{'params':>14}{'batch_stats':>14}"]
  total_p = total_b = 0
  for name in networks:
    p = counts[name].get("params", 0)
    b = counts[name].get("batch_stats", 0)
    total_p, total_b = total_p + p, total_b + b
    lines.append(f"  {name:<15}{p:>14,}{b:>14,}")
  lines.append(f"  {'total':<15}{total_p:>14,}{total_b:>14,}")
  return "\n".join(lines)


# --------------------------------------------------------------------------- command line


def convert_file(path: str, kind: str, backbone: Optional[str] = None, vfi_size: Optional[str] = None,
                 height: Optional[int] = None, width: Optional[int] = None,
                 separate_encoder_mf: bool = False,
                 allow_pickle: bool = False) -> Tuple[Networks, Dict[str, Any], List[str]]:
  """Reads and converts one file: ``(networks, metadata, notes for the user)``."""
  obj = load_torch_file(path, allow_pickle=allow_pickle)
  notes: List[str] = []
  meta: Dict[str, Any] = {"source": os.path.abspath(path), "kind": kind,
                          "converter_version": CONVERTER_VERSION, "backbone": None,
                          "height": None, "width": None, "vfi_size": None}
  if kind == "depth":
    backbone = resolve_backbone(obj, backbone, path, *_size(obj, height, width, path))
    networks = convert_depth_checkpoint(obj, backbone, height, width, source=path,
                                        separate_encoder_mf=separate_encoder_mf)
    h, w = _size(obj, height, width, path)
    meta.update(backbone=backbone.lower(), height=h, width=w)
    if "use_stereo" in obj:
      meta["use_stereo"] = bool(obj["use_stereo"])
    if obj.get("height") is None and height is None:
      notes.append(f"the file records no input size; assumed {h}x{w}")
    if "encoder_mf" in obj:
      meta["encoder_mf"] = "separate" if "encoder_mf" in networks else "shared"
      notes.append("encoder_mf kept as its own network" if "encoder_mf" in networks else
                   "encoder_mf is identical to encoder: stored once, as encoder"
                   if "encoder" in obj else "only encoder_mf is present: stored as encoder")
  elif kind == "vfi":
    networks = convert_vfi_checkpoint(obj, vfi_size, source=path)
    size = vfi_size or obj.get("vfi_scale")
    stored = obj if "VFI" in obj else {}
    meta.update(vfi_size=size, height=stored.get("height", height),
                width=stored.get("width", width))
  elif kind == "imagenet":
    if (backbone or "resnet18").lower() != "resnet18":
      raise ConversionError(f"--kind imagenet converts torchvision resnet18 weights; got "
                            f"--backbone {backbone}")
    networks = convert_imagenet_resnet18(obj, source=path)
    meta.update(backbone="resnet18")
  else:
    raise ConversionError(f"unknown kind {kind!r}; one of {', '.join(KINDS)}")
  ignored = sorted(k for k in obj if k in TRAINING_STATE) if isinstance(obj, Mapping) else []
  if ignored:
    notes.append(f"ignored training state: {', '.join(ignored)}")
  meta["parameter_counts"] = parameter_counts(networks)
  return networks, meta, notes


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
      prog="python -m mono_vifi_jax.convert",
      description="Convert official Mono-ViFI, IFRNet or torchvision ResNet18 .pth weights into "
                  "a pretrained directory (Orbax + metadata.json).")
  parser.add_argument("checkpoint", help="the .pth file to convert")
  parser.add_argument("--kind", required=True, choices=KINDS,
                      help="depth: a Mono-ViFI depth checkpoint; vfi: an IFRNet checkpoint; "
                           "imagenet: torchvision resnet18 ImageNet weights")
  parser.add_argument("--output", required=True, help="directory to create (must not hold weights)")
  parser.add_argument("--backbone", default=None, type=str.lower,
                      choices=sorted(model_backbones.BACKBONES),
                      help="depth backbone (official spellings such as ResNet18 work too); "
                           "default: the one the encoder's keys fit")
  parser.add_argument("--vfi_size", choices=VFI_SIZES,
                      help="IFRNet size for --kind vfi (default: the file's vfi_scale)")
  parser.add_argument("--height", type=int, help="input height, if the file does not record it")
  parser.add_argument("--width", type=int, help="input width, if the file does not record it")
  parser.add_argument("--separate_encoder_mf", action="store_true",
                      help="keep an encoder_mf that differs from encoder (separate_all models)")
  parser.add_argument("--allow_pickle", action="store_true",
                      help="allow full unpickling (torch.load weights_only=False); "
                           "for trusted files only")
  return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
  """The command line; returns the exit status (0 ok, 1 conversion error, 2 usage)."""
  args = build_parser().parse_args(argv)
  try:
    networks, meta, notes = convert_file(
        args.checkpoint, args.kind, backbone=args.backbone, vfi_size=args.vfi_size,
        height=args.height, width=args.width, separate_encoder_mf=args.separate_encoder_mf,
        allow_pickle=args.allow_pickle)
    out = pretrained_io.save_pretrained(args.output, networks, meta)
  except (ConversionError, FileExistsError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  desc = meta["backbone"] or ""
  if meta["vfi_size"]:
    desc = f"IFRNet-{meta['vfi_size']}"
  size = f", {meta['height']}x{meta['width']}" if meta.get("height") else ""
  print(summary(networks, f"converted {args.kind} weights from {args.checkpoint} ({desc}{size})"))
  for note in notes:
    print(f"note: {note}")
  print(f"wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
