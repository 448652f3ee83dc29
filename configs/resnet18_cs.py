"""ResNet18, Cityscapes at 512×192 (ResNet18_CS).

  python experiments/train.py --config configs/resnet18_cs.py \
      --config.dataset.store_dir=... --config.vfi_weights=... --workdir runs/r18_cs
"""

from configs import common


def get_config(arg=None):
  del arg
  c = common.base_config()
  c.name = "ResNet18_CS"
  c.dataset.name = "cityscapes"
  c.height, c.width = 192, 512
  c.batch_size = 12
  c.num_epochs = 10
  c.decay_epochs = (7,)
  c.lr = 1e-4
  return c
