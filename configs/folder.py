"""Your own video: a frame store built from ``<root>/<sequence>/image/*.png`` folders.

  python experiments/build_dataset.py folder --raw_dir /my/videos --data_dir /my/stores \
      --split train=seq1,seq2 --split test=seq3
  python experiments/train.py --config configs/folder.py:scratch \
      --config.data.store_dir=<printed store dir> --workdir runs/mine

``configs/folder.py`` is the KITTI MR recipe at 640×192 (ImageNet-initialised
encoders, a teacher given by ``--config.teacher.weights``). ``configs/folder.py:scratch``
is the built-in demo's from-scratch recipe (``common.from_scratch``): it
pre-trains its own teacher on the store's train split, warms up and trains, at
64×192 with batch 2 for a CPU. Change ``height``/``width`` to your footage's
aspect (multiples of 32); the teacher's crops follow. The test split, when the
store has one with depth, is scored at the end. ``configs/folder.py:scratch_transfer``
is the from-scratch recipe that transferred best to unseen synthetic worlds
(``common.transfer``; docs/robustness.md).
"""

from configs import common

VARIANTS = ("", "scratch", "scratch_transfer")


def get_config(arg=None):
  variant = arg or ""
  if variant not in VARIANTS:
    raise ValueError(f"unknown folder config {variant!r}; choose configs/folder.py, "
                     "configs/folder.py:scratch or configs/folder.py:scratch_transfer")
  c = common.base_config()
  c.name = "folder" if not variant else f"folder_{variant}"
  c.data.name = "folder"
  if variant in ("scratch", "scratch_transfer"):
    c.data.height, c.data.width = 64, 192
    c.data.batch_size = 2
    common.from_scratch(c)
    return common.transfer(c) if variant == "scratch_transfer" else c
  c.data.height, c.data.width = 192, 640
  c.data.batch_size = 8
  c.optim.num_epochs = 20
  c.optim.decay_epochs = (15,)
  return c
