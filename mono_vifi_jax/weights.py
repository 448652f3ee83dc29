"""PyTorch state dict <-> Flax variables, by one naming rule.

Every Flax module in this package is named after the PyTorch attribute it
replaces, so the dotted path of a Flax module (``layer1.0.conv1``) is the key
prefix of the PyTorch module. A PyTorch key ``<prefix>.<leaf>`` then maps to:

==================  ==============================================================
PyTorch leaf        Flax leaf at ``<prefix>``
==================  ==============================================================
``weight``          ``kernel`` (conv: [O,I,kh,kw] → [kh,kw,I,O]; linear: transpose),
                    ``transpose_kernel`` ([I,O,kh,kw] → [kh,kw,I,O]),
                    ``scale`` (BatchNorm / LayerNorm), ``alpha`` (PReLU),
                    or a leaf literally called ``weight``
``bias``            ``bias``
``running_mean``    ``batch_stats`` ``mean``
``running_var``     ``batch_stats`` ``var``
anything else       the leaf of the same name (``gamma``, ``temperature``, ...)
==================  ==============================================================

Conversion is strict: a key with no place in the template, a template leaf that
no key fills, and a shape that does not fit are all collected and reported
together in one ``ConversionError``. Only keys matched by ``ignore`` (by
default BatchNorm's ``num_batches_tracked``) are skipped.
"""

import re
from typing import Any, Dict, Iterable, Mapping, Optional, Tuple

import numpy as np
from flax import traverse_util

Variables = Dict[str, Any]

DEFAULT_IGNORE = (r"(^|\.)num_batches_tracked$",)
_WEIGHT_LEAVES = ("kernel", "transpose_kernel", "scale", "alpha", "weight")


class ConversionError(ValueError):
  """Raised with every missing, unexpected and mis-shaped key listed."""


def flat_variables(variables: Mapping[str, Any]) -> Dict[Tuple[str, str, str], Tuple[Tuple[str, ...], Any]]:
  """{(collection, dotted module path, leaf): (nested Flax path, array)}.

  Module names may themselves contain dots (``"decoder.0"``); the dotted path
  is the same either way, and the nested path is kept to rebuild the tree.
  """
  out = {}
  for collection, tree in variables.items():
    for path, value in traverse_util.flatten_dict(dict(tree)).items():
      out[(collection, ".".join(path[:-1]), path[-1])] = (path, value)
  return out


def _to_flax(leaf: str, torch_value: np.ndarray) -> np.ndarray:
  if leaf == "kernel":
    if torch_value.ndim == 4:
      return torch_value.transpose(2, 3, 1, 0)
    if torch_value.ndim == 2:
      return torch_value.T
  if leaf == "transpose_kernel":
    return torch_value.transpose(2, 3, 0, 1)
  return torch_value


def _to_torch(leaf: str, flax_value: np.ndarray) -> np.ndarray:
  if leaf == "kernel":
    if flax_value.ndim == 4:
      return flax_value.transpose(3, 2, 0, 1)
    if flax_value.ndim == 2:
      return flax_value.T
  if leaf == "transpose_kernel":
    return flax_value.transpose(2, 3, 0, 1)
  return flax_value


def _torch_leaf(collection: str, leaf: str) -> str:
  if collection == "batch_stats":
    return {"mean": "running_mean", "var": "running_var"}[leaf]
  return "weight" if leaf in _WEIGHT_LEAVES else leaf


def torch_key(collection: str, module_path: str, leaf: str) -> str:
  """The PyTorch state-dict key of one Flax leaf."""
  t = _torch_leaf(collection, leaf)
  return f"{module_path}.{t}" if module_path else t


def to_numpy(value: Any) -> np.ndarray:
  """A torch tensor, jax array or numpy array as a float32/int numpy array."""
  if hasattr(value, "detach"):  # torch.Tensor, without importing torch.
    value = value.detach().cpu().numpy()
  arr = np.asarray(value)
  return arr.astype(np.float32) if arr.dtype.kind == "f" else arr


def torch_to_flax(state_dict: Mapping[str, Any], template: Mapping[str, Any],
                  ignore: Iterable[str] = DEFAULT_IGNORE, prefix: str = "",
                  what: str = "checkpoint") -> Variables:
  """Builds Flax variables shaped like ``template`` from a PyTorch state dict.

  Args:
    state_dict: ``{key: tensor or array}`` with PyTorch layouts.
    template: Flax variables (``{"params": ..., "batch_stats": ...}``) giving
      the tree and shapes, e.g. from ``module.init`` or ``jax.eval_shape``.
    ignore: regexes of keys to skip (searched, after ``prefix`` is removed).
    prefix: only keys starting with ``prefix`` are read; it is stripped first
      (e.g. ``"module."`` for DataParallel checkpoints).
    what: a name for the checkpoint, used in error messages.

  Returns:
    Variables with the template's structure, as float32 numpy arrays.

  Raises:
    ConversionError: listing every missing, unexpected or mis-shaped key.
  """
  patterns = [re.compile(p) for p in ignore]
  flat_t = flat_variables(template)
  by_key = {}
  for (collection, path, leaf), (_, value) in flat_t.items():
    key = torch_key(collection, path, leaf)
    if key in by_key:
      raise ConversionError(f"template maps two leaves onto PyTorch key {key!r}")
    by_key[key] = (collection, path, leaf, tuple(np.shape(value)))
  out = {}
  unexpected, misshaped, misshaped_keys = [], [], set()
  for raw_key, value in state_dict.items():
    if not raw_key.startswith(prefix):
      continue
    key = raw_key[len(prefix):]
    if any(p.search(key) for p in patterns):
      continue
    if key not in by_key:
      unexpected.append(key)
      continue
    collection, path, leaf, shape = by_key[key]
    arr = _to_flax(leaf, to_numpy(value))
    if tuple(arr.shape) != shape:
      misshaped.append(f"{key}: checkpoint {tuple(to_numpy(value).shape)} -> {tuple(arr.shape)}, "
                       f"model expects {shape} (as {collection}/{path}/{leaf})")
      misshaped_keys.add(key)
      continue
    out[(collection, path, leaf)] = arr
  missing = sorted(k for k, (c, p, l, _) in by_key.items()
                   if (c, p, l) not in out and k not in misshaped_keys)
  if unexpected or missing or misshaped:
    lines = [f"{what}: the state dict does not fit the model."]
    for title, items in (("missing keys", missing), ("unexpected keys", sorted(unexpected)),
                         ("mis-shaped keys", misshaped)):
      if items:
        lines.append(f"  {len(items)} {title}:")
        lines.extend(f"    {k}" for k in items)
    raise ConversionError("\n".join(lines))
  result: Dict[str, Dict] = {}
  for flat_key, arr in out.items():
    collection = flat_key[0]
    result.setdefault(collection, {})[flat_t[flat_key][0]] = arr
  return {c: traverse_util.unflatten_dict(flat) for c, flat in result.items()}


def flax_to_torch(variables: Mapping[str, Any], prefix: str = "") -> Dict[str, np.ndarray]:
  """The inverse of ``torch_to_flax``: a state dict with PyTorch layouts (numpy)."""
  return {prefix + torch_key(c, p, l): np.ascontiguousarray(_to_torch(l, to_numpy(v)))
          for (c, p, l), (_, v) in flat_variables(variables).items()}


def merge(*variable_dicts: Optional[Mapping[str, Any]]) -> Variables:
  """Merges ``{"params": ..., "batch_stats": ...}`` dicts collection by collection."""
  out: Dict[str, Dict] = {}
  for v in variable_dicts:
    for c, tree in (v or {}).items():
      out.setdefault(c, {}).update(dict(tree))
  return out
