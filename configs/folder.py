"""Your own video: a frame store built from ``<root>/<sequence>/image/*.png`` folders.

  python experiments/build_dataset.py folder --raw_dir /my/videos --data_dir /my/stores
  python experiments/train.py --config configs/folder.py \
      --config.dataset.store_dir=<printed store dir> --config.vfi_weights=... --workdir runs/mine

Defaults follow the KITTI MR recipe at 640×192; change ``height``/``width``
to your footage's aspect (multiples of 32).
"""

from configs import common


def get_config(arg=None):
  del arg
  c = common.base_config()
  c.name = "folder"
  c.dataset.name = "folder"
  c.height, c.width = 192, 640
  c.batch_size = 8
  c.num_epochs = 20
  c.decay_epochs = (15,)
  return c
