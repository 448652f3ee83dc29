"""Pre-trains IFRNet (the VFI teacher of Mono-ViFI); the logic is ``vfi_training.train_vfi``.

Run::

  python experiments/train_vfi.py --config configs/vfi.py:synthetic --workdir runs/vfi_syn
  python experiments/train_vfi.py --config configs/vfi.py:S_KITTI --workdir runs/vfi_s_kitti \\
      --config.data.data_dir=/data/kitti_store \
      --config.model.init_weights=weights/IFRNet_S_Vimeo90K.pth

Single fields are overridden with ``--config.<field>=<value>``. Re-running with
the same ``--workdir`` resumes from its latest checkpoint. The final weights are
written to ``<workdir>/vfi_weights`` (load them with
``pretrained_io.load_pretrained``) and the test PSNR to ``<workdir>/eval_vfi.json``.
"""

from absl import app, flags, logging
from ml_collections import config_flags

from mono_vifi_jax import vfi_training

_CONFIG = config_flags.DEFINE_config_file("config", None, "configs/vfi.py:<variant>",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "run directory (created; resumed if it exists)")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if not flags.FLAGS["verbosity"].present:
    # Orbax logs several INFO lines per checkpoint; the progress bar says enough.
    logging.set_verbosity(logging.WARNING)
  vfi_training.train_vfi(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
  app.run(main)
