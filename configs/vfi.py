"""IFRNet (VFI) pre-training configs: the official settings and a quick synthetic run.

Variants (``get_config(arg)``):

* ``L_KITTI``, ``S_KITTI``: IFRNet large / small on KITTI eigen_zhou triplets,
  frames 640×192, crops 160×576 (``configs/vfi/IFRNet_{L,S}_KITTI.txt``).
* ``L_CS``, ``S_CS``: on the preprocessed Cityscapes triplets (t−2, t, t+2),
  frames 512×192, crops 176×480.
* ``synthetic``: IFRNet small from scratch on the built-in synthetic world
  (rendered at 96×320, resized to 64×192, 48×128 crops, batch 4, 600 steps at
  1e-3 → 1e-4); needs no download.

All official variants: batch 16, 150 epochs, AdamW 1e-4 (β 0.9/0.999, eps 1e-8,
wd 1e-2), cosine to 1e-5 stepped every iteration, grad-norm clip 5, initialised
from ``IFRNet_{L,S}_Vimeo90K.pth`` (set ``init_weights``).

Run::

  python experiments/train_vfi.py --config configs/vfi.py:synthetic --workdir runs/vfi_syn
  python experiments/train_vfi.py --config configs/vfi.py:L_KITTI --workdir runs/vfi_l_kitti \\
      --config.data.data_dir=<KITTI frame store> \\
      --config.model.init_weights=weights/IFRNet_L_Vimeo90K.pth

The KITTI store must hold the ``train`` split built from
``splits/kitti/eigen_zhou/train_files.txt`` (and ``val`` for the final PSNR
evaluation, or pass ``--config.data.eval_split=``), e.g. ``kitti.build_kitti(raw,
out, {"train": ..., "val": ...})``; the Cityscapes store a ``train`` and a
``test`` split. The final weights land in ``<workdir>/vfi_weights``.
"""

import ml_collections

VARIANTS = ("L_KITTI", "S_KITTI", "L_CS", "S_CS", "synthetic")
_SIZES = {"L": "large", "S": "small"}


def get_config(arg: str = "synthetic") -> ml_collections.ConfigDict:
  """The config of variant ``arg`` (one of ``VARIANTS``)."""
  if arg not in VARIANTS:
    raise ValueError(f"unknown VFI config {arg!r}; choose one of {VARIANTS}")
  c = ml_collections.ConfigDict()
  c.variant = arg

  # Data: a frame store (frame_store.open_split) and its splits.
  c.data = ml_collections.ConfigDict()
  c.data.name = "kitti"  # "kitti" | "cityscapes" | "folder" | "synthetic"
  c.data.data_dir = ""  # frame store directory; synthetic: where to build it
  c.data.synthetic_config = "small"  # synthetic_tfds config (dataset="synthetic" only)
  c.data.synthetic_family = "city"  # its world: a synthetic.FAMILIES name (docs/worlds.md)
  c.data.train_split = "train"
  c.data.eval_split = "val"  # "" = no final evaluation
  c.data.eval_batch_size = 8
  c.data.eval_max_samples = 0  # 0 = the whole eval split
  c.data.height = 192  # frames are resized (cv2 INTER_LINEAR) to height × width
  c.data.width = 640
  c.data.crop_height = 160  # random training crop
  c.data.crop_width = 576
  c.data.cache_frames = False  # keep resized frames in memory (small stores)
  c.data.exact_midframes = False  # not official: train on exact (t, t+1/2, t+1) (synthetic only)
  # Reverse half of the training triplets in time (the official augmentation). Not official:
  # False keeps the video's direction of motion, the only one the depth step asks for; only
  # then does a teacher trained from scratch learn flows in a few hundred steps (docs/demo.md).
  c.data.time_reversal = True
  c.data.num_workers = 0  # host decoding threads (0 = one per CPU core)
  c.data.batch_size = 16

  # Model.
  c.model = ml_collections.ConfigDict()
  c.model.size = "large"
  c.model.init_weights = ""  # "" (scratch), a pretrained_io dir, or a .pth

  # Optimisation.
  c.optim = ml_collections.ConfigDict()
  c.optim.num_epochs = 150
  c.optim.total_steps = 0  # 0 = num_epochs × (triplets // batch_size)
  c.optim.lr = 1e-4
  c.optim.eta_min = 1e-5
  c.optim.b1 = 0.9
  c.optim.b2 = 0.999
  c.optim.eps = 1e-8
  c.optim.weight_decay = 1e-2
  c.optim.clip_norm = 5.0

  # Loss: the official IFRNet loss of Mono-ViFI (vfi_losses.vfi_loss), plus, not official,
  # the synthetic world's exact flows supervising IFRNet's (needs data.exact_midframes).
  c.loss = ml_collections.ConfigDict()
  c.loss.flow_weight = 0.0

  # Logging and checkpoints.
  c.log_every = 400
  c.checkpoint_every = 400
  c.keep_checkpoints = 3
  c.seed = 1234

  if arg == "synthetic":
    # Small enough to pre-train from scratch on a laptop CPU in minutes. The store
    # is rendered at 96×320 and resized to 64×192; 48×128 crops give the IFRNet
    # internal size 48×64 (multiples of 16). 1e-3 is about the largest stable rate
    # from scratch (2e-3 diverged: flows blow up and get stuck at the border).
    c.data.name = "synthetic"
    c.data.eval_split = "test"
    c.data.height, c.data.width = 64, 192
    c.data.crop_height, c.data.crop_width = 48, 128
    c.data.cache_frames = True
    c.data.num_workers = 2
    c.model.size = "small"
    c.data.batch_size = 4
    c.optim.total_steps = 600
    c.optim.lr = 1e-3
    c.optim.eta_min = 1e-4
    c.log_every = 25
    c.checkpoint_every = 200
    c.data.eval_batch_size = 16
    return c

  scale, data = arg.split("_")
  c.model.size = _SIZES[scale]
  if data == "CS":
    c.data.name = "cityscapes"
    c.data.eval_split = "test"
    c.data.height, c.data.width = 192, 512
    c.data.crop_height, c.data.crop_width = 176, 480
    c.log_every = c.checkpoint_every = 600
  return c
