"""Trains Mono-ViFI. With no arguments: the built-in synthetic demo (no download).

  python experiments/train.py                                    # the demo, in runs/demo
  python experiments/train.py --config configs/depth.py:ResNet18_KITTI_MR \\
      --config.data.store_dir=... --config.teacher.weights=... --workdir runs/r18_mr
  python experiments/train.py --config configs/depth.py:ResNet18_KITTI_MR --print_config

Any config field can be overridden with ``--config.<group>.<field>=<value>``
(``--print_config`` lists them with their meanings). Running again with the
same ``--workdir`` resumes exactly where the run stopped; a finished run is
left as it is unless ``--reevaluate``. Several hosts: start the same command
on each with ``--coordinator``, ``--num_processes`` and ``--process_id``
(``jax.distributed``).
"""

import os
import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:  # so that `configs` imports when run as a script
  sys.path.insert(0, _ROOT)

from absl import flags  # noqa: E402

from mono_vifi_jax import cli  # noqa: E402

DEFAULT_CONFIG = os.path.join(_ROOT, "configs", "synthetic_demo.py")


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  cli.define_config_file("config", DEFAULT_CONFIG, "Run configuration (path[:variant]).",
                         flag_values=fv, lock_config=True)
  flags.DEFINE_string("workdir", os.path.join("runs", "demo"), "Run directory.", flag_values=fv)
  flags.DEFINE_boolean("print_config", False, "Print the resolved config, each field with its "
                       "meaning, and exit.", flag_values=fv)
  flags.DEFINE_boolean("reevaluate", False, "Evaluate a finished run again (otherwise it is left "
                       "as it is).", flag_values=fv)
  flags.DEFINE_string("coordinator", "", "host:port of process 0 (multi-host).", flag_values=fv)
  flags.DEFINE_integer("num_processes", 1, "Number of processes (multi-host).", flag_values=fv)
  cli.define_compilation_cache(fv)
  flags.DEFINE_integer("process_id", 0, "This process's index (multi-host).", flag_values=fv)


def main(argv=None):
  args = cli.parse_flags(define_flags, argv, __doc__)
  if args.print_config:
    from configs import common  # pylint: disable=import-outside-toplevel
    print(cli.describe_config(args.config, common.FIELD_HELP))
    return
  from absl import logging  # pylint: disable=import-outside-toplevel
  logging.set_verbosity(logging.WARNING)  # TFDS and JAX log every file at INFO
  import jax  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax import xla_options  # pylint: disable=import-outside-toplevel
  xla_options.use_compilation_cache(args.compilation_cache)
  if args.coordinator:
    jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
  from configs import vfi as vfi_configs  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax import run  # pylint: disable=import-outside-toplevel
  run.main(args.config, args.workdir, reevaluate=args.reevaluate,
           vfi_base=vfi_configs.get_config("synthetic"))


if __name__ == "__main__":
  cli.run(main)
