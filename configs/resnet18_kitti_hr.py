"""ResNet18, KITTI at 1024×320, initialised from the MR run (ResNet18_KITTI_HR).

  python experiments/train.py --config configs/resnet18_kitti_hr.py \
      --config.dataset.store_dir=... --config.vfi_weights=... \
      --config.init_weights=runs/r18_mr/weights --workdir runs/r18_hr
"""

from configs import common


def get_config(arg=None):
  del arg
  c = common.base_config()
  c.name = "ResNet18_KITTI_HR"
  c.dataset.name = "kitti"
  c.height, c.width = 320, 1024
  c.batch_size = 6
  c.num_epochs = 5
  c.decay_epochs = (5,)
  c.lr = 1e-5
  return c
