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
      --config.data_dir=<KITTI frame store> --config.init_weights=weights/IFRNet_L_Vimeo90K.pth

The KITTI store must hold the ``train`` split built from
``splits/kitti/eigen_zhou/train_files.txt`` (and ``val`` for the final PSNR
evaluation, or pass ``--config.eval_split=``), e.g. ``kitti.build_kitti(raw,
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

  # Data: a frame store (pipeline.open_split) and its splits.
  c.dataset = "kitti"           # "kitti" | "cityscapes" | "folder" | "synthetic"
  c.data_dir = ""               # frame store directory; synthetic: where to build it
  c.synthetic_config = "small"  # synthetic_tfds config (dataset="synthetic" only)
  c.split = "train"
  c.eval_split = "val"          # "" = no final evaluation
  c.eval_batch_size = 8
  c.eval_max_samples = 0        # 0 = the whole eval split
  c.height = 192                # frames are resized (cv2 INTER_LINEAR) to height × width
  c.width = 640
  c.crop_height = 160           # random training crop
  c.crop_width = 576
  c.cache_frames = False        # keep resized frames in memory (small stores)
  c.num_workers = 0             # host decoding threads (0 = one per CPU core)

  # Model.
  c.vfi_size = "large"
  c.init_weights = ""           # "" (scratch), a pretrained_io dir, or a .pth

  # Optimisation.
  c.batch_size = 16
  c.num_epochs = 150
  c.total_steps = 0             # 0 = num_epochs × (triplets // batch_size)
  c.lr = 1e-4
  c.eta_min = 1e-5
  c.b1 = 0.9
  c.b2 = 0.999
  c.eps = 1e-8
  c.weight_decay = 1e-2
  c.clip_grad = 5.0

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
    c.dataset = "synthetic"
    c.eval_split = "test"
    c.height, c.width = 64, 192
    c.crop_height, c.crop_width = 48, 128
    c.cache_frames = True
    c.num_workers = 2
    c.vfi_size = "small"
    c.batch_size = 4
    c.total_steps = 600
    c.lr = 1e-3
    c.eta_min = 1e-4
    c.log_every = 25
    c.checkpoint_every = 200
    c.eval_batch_size = 16
    return c

  scale, data = arg.split("_")
  c.vfi_size = _SIZES[scale]
  if data == "CS":
    c.dataset = "cityscapes"
    c.eval_split = "test"
    c.height, c.width = 192, 512
    c.crop_height, c.crop_width = 176, 480
    c.log_every = c.checkpoint_every = 600
  return c
