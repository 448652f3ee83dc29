"""Depth networks as self-contained programs: serialized StableHLO (``jax.export``) and ONNX.

An exported program holds the weights as constants and runs without this
project's model code:

* input ``frames``: float32 ``[B, T, h, w, 3]`` in [0, 1] at the network size,
  T = 1 for the single-frame model, T = 3 (frames −1, 0, +1) for the
  multi-frame one;
* output: the sigmoid disparity ``[B, h, w]`` (``protocols.disp_to_depth``
  turns it into relative depth).

``export_stablehlo`` returns ``jax.export``'s serialized bytes; ``load_stablehlo``
turns them back into a callable (any JAX with a compatible StableHLO version, no
model code). ``export_onnx`` writes an ONNX file through ``jax2onnx`` (the
``[export]`` extra; ``onnxruntime`` runs it). Both trace the predictor inside
``models.layers.portable_ops``, so exporters see forms they translate, with the
same values.
"""

import os
from typing import Callable, Dict, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mono_vifi_jax.evaluation import predictor as predictor_lib
from mono_vifi_jax.models import layers

FORMATS = ("stablehlo", "onnx")
MODELS = ("single", "multi")
_OUTPUT = {"single": "disp", "multi": "disp_mf"}


def frames_per_sample(model: str) -> int:
  if model not in MODELS:
    raise ValueError(f"model must be one of {MODELS}, got {model!r}")
  return 1 if model == "single" else 3


def model_function(pred: predictor_lib.Predictor, model: str) -> Callable[[jax.Array], jax.Array]:
  """``frames [B, T, h, w, 3] -> disparity [B, h, w]`` with ``pred``'s weights as constants."""
  frames_per_sample(model)
  variables, nets = pred.variables, pred.nets

  # The plain function, not its jit: a cached trace of the jit would skip portable_ops.
  forward = getattr(predictor_lib.forward, "__wrapped__", predictor_lib.forward)

  def fn(frames):
    out = forward(variables, frames, nets=nets, single=model == "single", multi=model == "multi")
    return out[_OUTPUT[model]]

  return fn


def input_spec(pred: predictor_lib.Predictor, model: str, batch: int = 1) -> jax.ShapeDtypeStruct:
  return jax.ShapeDtypeStruct((batch, frames_per_sample(model), pred.height, pred.width, 3),
                              jnp.float32)


def export_stablehlo(pred: predictor_lib.Predictor, model: str, batch: int = 1) -> bytes:
  """The serialized ``jax.export`` of ``model_function`` at a fixed batch."""
  with layers.portable_ops():
    exported = jax.export.export(jax.jit(model_function(pred, model)))(
        input_spec(pred, model, batch))
  return exported.serialize()


def load_stablehlo(data: bytes) -> Callable[[np.ndarray], np.ndarray]:
  """A callable of serialized StableHLO bytes (no model code needed)."""
  exported = jax.export.deserialize(bytearray(data))
  return lambda frames: np.asarray(exported.call(jnp.asarray(frames, jnp.float32)))


def export_onnx(pred: predictor_lib.Predictor, model: str, path: str, batch: int = 1) -> str:
  """Writes the ONNX model of ``model_function`` to ``path`` (needs ``jax2onnx``)."""
  try:
    import jax2onnx  # pylint: disable=import-outside-toplevel
  except ImportError:
    raise ImportError("ONNX export needs jax2onnx: pip install -e '.[export]'") from None
  import onnx  # pylint: disable=import-outside-toplevel
  spec = input_spec(pred, model, batch)
  with layers.portable_ops():
    proto = jax2onnx.to_onnx(model_function(pred, model), inputs=[spec.shape],
                             model_name=f"mono_vifi_{model}", input_names=["frames"],
                             output_names=["disparity"])
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  onnx.save(proto, path)
  return path


def run_onnx(path: str, frames: np.ndarray) -> np.ndarray:
  """The disparity of an exported ONNX model in onnxruntime (CPU)."""
  import onnxruntime  # pylint: disable=import-outside-toplevel
  runtime = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
  return np.asarray(runtime.run(None, {"frames": np.asarray(frames, np.float32)})[0])


def max_rel_error(got: np.ndarray, want: np.ndarray) -> float:
  """max |got − want| / max |want|."""
  return float(np.max(np.abs(got - want)) / max(float(np.max(np.abs(want))), 1e-12))


def export(pred: predictor_lib.Predictor, models: Sequence[str], formats: Sequence[str],
           output: str, check: bool = True, batch: int = 1,
           samples: int = 2) -> Dict[str, Dict[str, object]]:
  """Exports each model in each format to ``output``; with ``check``, runs every
  export on ``samples`` random inputs and records the largest relative difference
  from the JAX predictor.

  Returns ``{"<model>.<format>": {"path": ..., "max_rel_error": ... or "error": ...}}``;
  an export that fails is recorded with its error, the others still run.
  """
  os.makedirs(output, exist_ok=True)
  rng = np.random.default_rng(0)
  report: Dict[str, Dict[str, object]] = {}
  for model in models:
    spec = input_spec(pred, model, batch)
    inputs = [rng.random(spec.shape, np.float32) for _ in range(samples)] if check else []
    want = [np.asarray(model_function(pred, model)(x)) for x in inputs]
    for fmt in formats:
      if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
      key = f"{model}.{fmt}"
      path = os.path.join(output, f"mono_vifi_{model}.{'onnx' if fmt == 'onnx' else 'stablehlo'}")
      entry: Dict[str, object] = {"path": path, "input_shape": list(spec.shape)}
      try:
        if fmt == "stablehlo":
          with open(path, "wb") as f:
            f.write(export_stablehlo(pred, model, batch))
          run = load_stablehlo(open(path, "rb").read())
        else:
          export_onnx(pred, model, path, batch)
          run = lambda x, p=path: run_onnx(p, x)  # noqa: E731
        if check:
          entry["max_rel_error"] = max(max_rel_error(run(x), w) for x, w in zip(inputs, want))
        entry["bytes"] = os.path.getsize(path)
      except Exception as e:  # pylint: disable=broad-except
        entry["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"
      report[key] = entry
  return report


def random_predictor(backbone: str, height: int, width: int, model: str,
                     vfi_size: str = "small", seed: int = 0) -> predictor_lib.Predictor:
  """A predictor of freshly initialised networks (to check the export path without weights)."""
  from mono_vifi_jax import mono_vifi  # pylint: disable=import-outside-toplevel
  nets = mono_vifi.Networks.build(backbone, height=height, width=width, vfi_size=vfi_size)
  variables = nets.init(jax.random.PRNGKey(seed), height, width)
  names = predictor_lib.needed_networks(model)
  return predictor_lib.Predictor({n: variables[n] for n in names}, model=model, height=height,
                                 width=width, vfi_size=vfi_size if "vfi" in names else None,
                                 metadata={"backbone": backbone})


def default_models(model: str) -> Optional[Sequence[str]]:
  return {"single": ("single",), "multi": ("multi",), "both": ("single", "multi")}.get(model)
