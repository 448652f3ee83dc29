"""Trains Mono-ViFI. With no arguments: the built-in synthetic demo (no download).

  python experiments/train.py                                    # the demo, in runs/demo
  python experiments/train.py --config configs/depth.py:ResNet18_KITTI_MR \
      --config.data.store_dir=... --config.teacher.weights=... --workdir runs/r18_mr
  python experiments/train.py --config configs/depth.py:ResNet18_KITTI_MR --print_config

Any config field can be overridden with ``--config.<field>=<value>``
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

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from mono_vifi_jax import cli  # noqa: E402

_DEFAULT_CONFIG = os.path.join(_ROOT, "configs", "synthetic_demo.py")
if __name__ == "__main__":  # before config_flags reads the overrides (and raises on a misspelled one)
  cli.main_with_clean_errors(lambda: cli.check_overrides(
      cli.load_config_file(cli.config_file_arg(sys.argv[1:], _DEFAULT_CONFIG)), sys.argv[1:]))
_CONFIG = config_flags.DEFINE_config_file("config", _DEFAULT_CONFIG, "Run configuration.",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", os.path.join("runs", "demo"), "Run directory.")
_PRINT_CONFIG = flags.DEFINE_boolean(
    "print_config", False, "Print the resolved config, each field with its meaning, and exit.")
_REEVALUATE = flags.DEFINE_boolean(
    "reevaluate", False, "Evaluate a finished run again (otherwise it is left as it is).")
_COORDINATOR = flags.DEFINE_string("coordinator", "", "host:port of process 0 (multi-host).")
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", 1, "Number of processes (multi-host).")
_PROCESS_ID = flags.DEFINE_integer("process_id", 0, "This process's index (multi-host).")


def main(argv):
  del argv
  if _PRINT_CONFIG.value:
    from configs import common  # pylint: disable=import-outside-toplevel
    print(cli.describe_config(_CONFIG.value, common.FIELD_HELP))
    return
  from absl import logging  # pylint: disable=import-outside-toplevel
  logging.set_verbosity(logging.WARNING)  # TFDS and JAX log every file at INFO
  import jax  # pylint: disable=import-outside-toplevel
  if _COORDINATOR.value:
    jax.distributed.initialize(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
  from configs import vfi as vfi_configs  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax import run  # pylint: disable=import-outside-toplevel
  cli.main_with_clean_errors(lambda: run.main(
      _CONFIG.value, _WORKDIR.value, reevaluate=_REEVALUATE.value,
      vfi_base=vfi_configs.get_config("synthetic")))


if __name__ == "__main__":
  app.run(main)
