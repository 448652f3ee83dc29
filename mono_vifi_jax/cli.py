"""What the entry points in ``experiments/`` share: config overrides checked before
anything runs, ``--print_config``, and one-line errors for bad input.

* ``check_overrides(config, argv)``: every ``--config.<field>`` on the command
  line names a real field; a misspelled one is one line naming it and the
  closest real names (``UsageError``).
* ``describe_config(config, meanings)``: the resolved config, one field a line,
  with its meaning.
* ``main_with_clean_errors(fn)``: runs ``fn``; an error of the input (a bad
  value, a missing file, a NaN stop) is printed as one ``error:`` line and the
  process exits with status 1. ``MONO_VIFI_TRACEBACK=1`` shows the traceback.
"""

import difflib
import importlib.util
import os
import sys
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import ml_collections

# The errors of bad input: raised with a message that names the file or value at fault.
INPUT_ERRORS = (ValueError, FileNotFoundError, NotADirectoryError, FloatingPointError)


class UsageError(ValueError):
  """A command line that names something that does not exist."""


def config_fields(config: ml_collections.ConfigDict, prefix: str = "") -> Dict[str, Any]:
  """``{dotted.name: value}`` of every leaf field of ``config``, in definition order."""
  out = {}
  for key, value in config.items():
    name = prefix + key
    if isinstance(value, ml_collections.ConfigDict):
      out.update(config_fields(value, name + "."))
    else:
      out[name] = value
  return out


def override_names(argv: Sequence[str], flag: str = "config") -> List[str]:
  """The field names of the ``--<flag>.<field>[=value]`` arguments in ``argv``."""
  names = []
  for arg in argv:
    for dashes in ("--", "-"):
      head = f"{dashes}{flag}."
      if arg.startswith(head):
        names.append(arg[len(head):].split("=", 1)[0])
        break
  return names


# Names people reach for first, and the fields they mean.
ALIASES = {"learning_rate": "optim.lr", "lr": "optim.lr", "epochs": "optim.num_epochs",
           "steps": "optim.total_steps", "total_steps": "optim.total_steps",
           "lambda": "loss.lamda", "lamda": "loss.lamda", "num_steps": "optim.total_steps",
           "batch": "data.batch_size", "batch_size": "data.batch_size",
           "height": "data.height", "width": "data.width", "workers": "data.num_workers",
           "teacher_weights": "teacher.weights", "vfi_weights": "teacher.weights",
           "backbone": "model.backbone", "dataset": "data.name"}


def closest_fields(name: str, fields: Sequence[str], n: int = 3) -> List[str]:
  """The ``n`` real fields closest to a misspelled ``name`` (aliases first, then by
  spelling of the whole dotted name or of its last part)."""
  leaf = name.rsplit(".", 1)[-1]
  by_leaf: Dict[str, str] = {}
  for f in fields:
    by_leaf.setdefault(f.rsplit(".", 1)[-1], f)
  found = [ALIASES[leaf]] if ALIASES.get(leaf) in fields else []
  found += difflib.get_close_matches(name, list(fields), n=n, cutoff=0.5)
  found += [by_leaf[m] for m in difflib.get_close_matches(leaf, list(by_leaf), n=n, cutoff=0.4)]
  found += difflib.get_close_matches(name, list(fields), n=n, cutoff=0.0)
  return list(dict.fromkeys(found))[:n]


def check_overrides(config: ml_collections.ConfigDict, argv: Sequence[str],
                    flag: str = "config") -> None:
  """Raises ``UsageError`` for the first ``--<flag>.<field>`` whose field ``config`` lacks."""
  fields = config_fields(config)
  groups = {name.rsplit(".", 1)[0] for name in fields if "." in name}
  for name in override_names(argv, flag):
    if name in fields or name in groups:
      continue
    close = ", ".join(f"--{flag}.{c}" for c in closest_fields(name, list(fields)))
    raise UsageError(f"--{flag}.{name}: the config has no field {name!r}; the closest are "
                     f"{close} (--print_config lists every field with its meaning)")


def meaning_of(name: str, meanings: Mapping[str, str]) -> str:
  """The meaning of a dotted field: its own, or that of the closest group above it."""
  parts = name.split(".")
  for i in range(len(parts), 0, -1):
    if ".".join(parts[:i]) in meanings:
      return meanings[".".join(parts[:i])]
  return ""


def describe_config(config: ml_collections.ConfigDict,
                    meanings: Optional[Mapping[str, str]] = None) -> str:
  """The config, one ``name = value  # meaning`` line per field."""
  fields = config_fields(config)
  width = max(len(f"{k} = {v!r}") for k, v in fields.items())
  lines = []
  for name, value in fields.items():
    text = f"{name} = {value!r}"
    meaning = meaning_of(name, meanings or {})
    lines.append(f"{text:<{width}}  # {meaning}" if meaning else text)
  return "\n".join(lines)


def config_file_arg(argv: Sequence[str], default: str, flag: str = "config") -> str:
  """The value of ``--<flag>`` (``path[:arg]``) in ``argv``, or ``default``."""
  value = default
  for i, arg in enumerate(argv):
    if arg.startswith(f"--{flag}="):
      value = arg.split("=", 1)[1]
    elif arg == f"--{flag}" and i + 1 < len(argv):
      value = argv[i + 1]
  return value


def load_config_file(spec: str) -> ml_collections.ConfigDict:
  """``get_config(arg)`` of a config file given as ``path[:arg]`` (as ``config_flags``)."""
  path, _, arg = spec.partition(":")
  if not os.path.exists(path):
    raise UsageError(f"--config: no config file {path!r}")
  module_spec = importlib.util.spec_from_file_location("_mono_vifi_config", path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  return module.get_config(arg) if arg else module.get_config()


def main_with_clean_errors(fn: Callable[[], Any]) -> Any:
  """Runs ``fn()``; an ``INPUT_ERRORS`` error becomes one ``error:`` line and exit status 1."""
  try:
    return fn()
  except INPUT_ERRORS as e:  # pylint: disable=catching-non-exception
    if os.environ.get("MONO_VIFI_TRACEBACK", "0") == "1":
      raise
    print(f"error: {e}", file=sys.stderr, flush=True)
    sys.exit(1)
