"""The nine official depth settings (``configs/*.txt`` of the reference code).

``get_config(arg)`` with ``arg`` = ``<Backbone>_<Data>``::

  backbone \\ data   KITTI_MR (640×192)   KITTI_HR (1024×320)   CS (512×192)
  ResNet18           B 10, 20 ep, @15     B 6, 5 ep, @5          B 12, 10 ep, @7
  LiteMono           B 8,  20 ep, @15     B 6, 5 ep, @5          B 8,  10 ep, @7
  DHRNet             B 6,  20 ep, @15     B 4, 5 ep, @5          B 6,  15 ep, @10

(B: global batch; "@N": the ×0.1 learning-rate step after epoch N.) The MR and
CS settings start at lr 1e-4 from ImageNet encoders (``init_weights``: a
``mono_vifi_jax.convert --kind imagenet`` directory); the HR settings at 1e-5
from the MR run's ``<workdir>/weights``. All of them: IFRNet-L teacher
(``vfi_weights``), IFRNet-S for evaluation (``eval_vfi_weights``), shared
encoder, affine augmentation, lamda 0.2. Run::

  python experiments/train.py --config configs/depth.py:LiteMono_KITTI_MR \\
      --config.data.store_dir=STORE --config.teacher.weights=VFI_L_DIR \\
      --config.teacher.eval_weights=VFI_S_DIR --config.model.init_weights=IMAGENET_DIR \\
      --workdir runs/lm_mr
"""

import ml_collections

from configs import common

# data: (dataset, height, width, lr)
DATA = {
    "KITTI_MR": ("kitti", 192, 640, 1e-4),
    "KITTI_HR": ("kitti", 320, 1024, 1e-5),
    "CS": ("cityscapes", 192, 512, 1e-4),
}
# (backbone, data): (batch size, epochs, decay epochs)
SCHEDULES = {
    ("ResNet18", "KITTI_MR"): (10, 20, (15,)),
    ("ResNet18", "KITTI_HR"): (6, 5, (5,)),
    ("ResNet18", "CS"): (12, 10, (7,)),
    ("LiteMono", "KITTI_MR"): (8, 20, (15,)),
    ("LiteMono", "KITTI_HR"): (6, 5, (5,)),
    ("LiteMono", "CS"): (8, 10, (7,)),
    ("DHRNet", "KITTI_MR"): (6, 20, (15,)),
    ("DHRNet", "KITTI_HR"): (4, 5, (5,)),
    ("DHRNet", "CS"): (6, 15, (10,)),
}
BACKBONE_NAMES = {"ResNet18": "resnet18", "LiteMono": "litemono", "DHRNet": "dhrnet"}
VARIANTS = tuple(f"{b}_{d}" for b, d in SCHEDULES)


def get_config(arg: str = "ResNet18_KITTI_MR") -> ml_collections.ConfigDict:
  """The official setting ``arg`` (one of ``VARIANTS``)."""
  if arg not in VARIANTS:
    raise ValueError(f"unknown depth config {arg!r}; choose one of {VARIANTS}")
  backbone, data = arg.split("_", 1)
  c = common.base_config()
  c.name = arg
  c.model.backbone = BACKBONE_NAMES[backbone]
  c.data.name, c.data.height, c.data.width, c.optim.lr = DATA[data]
  c.data.batch_size, c.optim.num_epochs, c.optim.decay_epochs = SCHEDULES[(backbone, data)]
  return c
