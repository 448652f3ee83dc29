"""Exports the depth networks as StableHLO or ONNX programs that run without this project.

  python experiments/export.py --weights runs/demo/weights --model both --format stablehlo \
      --output exported/ --check
  python experiments/export.py --random_init --height 64 --width 192 --model single --format onnx \
      --output exported/ --check                      # the path alone, without weights

Each model is one program, ``mono_vifi_<single|multi>.<stablehlo|onnx>``: input
``frames`` float32 ``[B, T, h, w, 3]`` in [0, 1] (T = 1 single, 3 multi:
frames −1, 0, +1), output the sigmoid disparity ``[B, h, w]``
(``mono_vifi_jax.export``). ``--check`` runs every export on random inputs
(StableHLO deserialized, ONNX in onnxruntime) and prints the largest relative
difference from the JAX predictor. ONNX needs the ``[export]`` extra
(``pip install -e '.[export]'``). A report ``export.json`` lands beside the
programs.
"""

import json
import os
import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
  sys.path.insert(0, _ROOT)

from absl import flags  # noqa: E402

from mono_vifi_jax import cli  # noqa: E402


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  flags.DEFINE_string("weights", "", "a weights directory (train.py's <workdir>/weights, or "
                      "converted official weights)", flag_values=fv)
  flags.DEFINE_string("vfi_weights", "", "the interpolator, if --weights has none", flag_values=fv)
  flags.DEFINE_enum("model", "both", ("single", "multi", "both"), "the models to export",
                    flag_values=fv)
  flags.DEFINE_enum("format", "stablehlo", ("stablehlo", "onnx", "both"), "the program formats",
                    flag_values=fv)
  flags.DEFINE_string("output", None, "directory for the programs and export.json", required=True,
                      flag_values=fv)
  flags.DEFINE_integer("height", None, "network height (default: the weights')", flag_values=fv)
  flags.DEFINE_integer("width", None, "network width (default: the weights')", flag_values=fv)
  flags.DEFINE_integer("batch", 1, "the programs' fixed batch size", flag_values=fv)
  flags.DEFINE_boolean("check", False, "run each export and compare with JAX", flag_values=fv)
  flags.DEFINE_boolean("random_init", False,
                       "export freshly initialised networks (needs --height and --width)",
                       flag_values=fv)
  flags.DEFINE_string("backbone", "resnet18", "with --random_init", flag_values=fv)


def main(argv=None) -> int:
  args = cli.parse_flags(define_flags, argv, __doc__)

  from mono_vifi_jax import export as export_lib  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax.evaluation import predictor as predictor_lib  # pylint: disable=import-outside-toplevel
  try:
    if args.random_init:
      if args.height is None or args.width is None:
        raise ValueError("--random_init needs --height and --width")
      pred = export_lib.random_predictor(args.backbone, args.height, args.width, args.model)
    elif args.weights:
      pred = predictor_lib.Predictor(args.weights, model=args.model, height=args.height,
                                     width=args.width, vfi_weights=args.vfi_weights or None)
    else:
      raise ValueError("pass --weights DIR (or --random_init)")
  except (ValueError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  formats = ("stablehlo", "onnx") if args.format == "both" else (args.format,)
  report = export_lib.export(pred, export_lib.default_models(args.model), formats, args.output,
                             check=args.check, batch=args.batch)
  with open(os.path.join(args.output, "export.json"), "w") as f:
    json.dump({"height": pred.height, "width": pred.width, "backbone": pred.backbone.name,
               "batch": args.batch, "exports": report}, f, indent=2)
  failed = False
  for key, entry in report.items():
    if "error" in entry:
      failed = True
      print(f"{key}: FAILED ({entry['error']})")
    else:
      err = f", max rel error {entry['max_rel_error']:.2e}" if "max_rel_error" in entry else ""
      print(f"{key}: {entry['path']} ({entry['bytes'] / 2**20:.1f} MiB{err})")
  return 1 if failed else 0


if __name__ == "__main__":
  cli.run(main)
