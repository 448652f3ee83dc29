"""ResNet18, KITTI Eigen-Zhou at 640×192 (the official ResNet18_KITTI_MR).

  python experiments/train.py --config configs/resnet18_kitti_mr.py \
      --config.dataset.store_dir=/data/stores/kitti/... \
      --config.vfi_weights=/weights/ifrnet_l_kitti --config.init_weights=/weights/imagenet_r18 \
      --workdir runs/r18_mr
"""

from configs import common


def get_config(arg=None):
  del arg
  c = common.base_config()
  c.name = "ResNet18_KITTI_MR"
  c.dataset.name = "kitti"
  c.height, c.width = 192, 640
  c.batch_size = 10
  c.num_epochs = 20
  c.decay_epochs = (15,)
  c.lr = 1e-4
  return c
