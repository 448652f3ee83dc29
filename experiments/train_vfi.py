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

from absl import flags, logging

from mono_vifi_jax import cli


def define_flags(fv: flags.FlagValues) -> None:
  """The command line (``cli.parse_flags``)."""
  cli.define_config_file("config", None, "configs/vfi.py:<variant>", flag_values=fv,
                         lock_config=True)
  flags.DEFINE_string("workdir", None, "run directory (created; resumed if it exists)",
                      flag_values=fv)
  cli.define_compilation_cache(fv)
  flags.mark_flags_as_required(["config", "workdir"], flag_values=fv)
  # Orbax logs several INFO lines per checkpoint; the progress bar says enough.
  flags.DEFINE_integer("verbosity", -1, "absl logging: -1 warnings and errors, 0 also info, "
                       "1 also debug", flag_values=fv)


def main(argv=None):
  args = cli.parse_flags(define_flags, argv, __doc__)
  logging.use_absl_handler()
  logging.set_verbosity(args.verbosity)
  from mono_vifi_jax import vfi_training  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax import xla_options  # pylint: disable=import-outside-toplevel
  xla_options.use_compilation_cache(args.compilation_cache)
  vfi_training.train_vfi(args.config, args.workdir)


if __name__ == "__main__":
  cli.run(main)
