"""The fields every Mono-ViFI depth run has, with the official defaults.

Every config file builds on ``base_config()`` and changes what its setting
changes. Fields (all overridable as ``--config.<field>=<value>``):

* data: ``dataset.name`` (``synthetic``, ``kitti``, ``cityscapes``, ``folder``),
  ``dataset.store_dir`` (a frame store built by ``experiments/build_dataset.py``),
  ``dataset.data_dir`` / ``dataset.synthetic_config`` (the built-in world),
  ``dataset.train_split`` / ``dataset.test_split``; ``height``, ``width``
  (multiples of 32); ``batch_size`` (global, over all hosts and devices).
* model: ``backbone``; ``vfi_size`` of the frozen teacher used in training
  (IFRNet-L in every official config) and ``vfi_weights`` (a pretrained
  directory from ``experiments/train_vfi.py`` or ``mono_vifi_jax.convert``);
  ``eval_vfi_size`` / ``eval_vfi_weights`` for evaluation (IFRNet-S officially);
  ``init_weights`` (ImageNet-converted encoders, or a previous run's weights);
  ``pretrain_vfi`` / ``pretrain_vfi_steps``: without ``vfi_weights``, first
  pre-train the teacher on the same data (the demo);
  ``use_pi`` (the paper's π in the flow encoding; off = the official code).
* optimisation: AdamW ``lr``, ``weight_decay``; ``num_epochs`` with a ×0.1 step
  decay at each of ``decay_epochs``; ``clip_norm``; ``encoder_double_update``
  (reproduces the official optimiser seeing the shared encoder twice; README);
  ``warmup_monocular_steps`` / ``warmup_lr`` (not official, 0 = off): train the
  first steps on the monocular objective alone (``mono_vifi.monocular_losses``),
  for networks that start from scratch rather than from ImageNet weights;
  ``warmup_depth_lr_scale`` (not official, 1 = off): the depth decoder's
  learning rate during that warm-up, as a multiple of ``warmup_lr``;
  ``warmup_init_multi_from_single`` (not official): at the end of that warm-up,
  start the multi-frame decoder and fusion as a copy of the single-frame model
  (``mono_vifi.multi_from_single``).
  ``init_pose_translation`` (not official, empty = off): a fresh pose decoder
  starts as this constant motion (``models.pose.constant_motion_params``), a
  prior for from-scratch runs.
* loss: ``lamda`` (depth consistency), ``smoothness_weight``, ``use_affine``.
* augmentation: ``shared_color_jitter`` (False = per-image draws, as the
  official code with torchvision ≥ 0.8).
* run: ``seed``, ``total_steps`` (> 0 overrides ``num_epochs``), ``log_every``,
  ``checkpoint_every``, ``keep_checkpoints``, ``eval_every_epochs``, ``eval_every_steps`` (0: off),
  ``num_vis``, ``num_workers``, ``dtype`` (``float32`` or ``bfloat16`` compute).
"""

import ml_collections


def base_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.name = "mono_vifi"
  c.seed = 1234

  c.dataset = ml_collections.ConfigDict()
  c.dataset.name = "kitti"
  c.dataset.store_dir = ""
  c.dataset.data_dir = ""
  c.dataset.synthetic_config = "small"
  c.dataset.train_split = "train"
  c.dataset.test_split = "test"
  c.height = 192
  c.width = 640
  c.batch_size = 10

  c.backbone = "resnet18"
  c.vfi_size = "large"
  c.vfi_weights = ""
  c.allow_random_vfi = False
  c.pretrain_vfi = False  # with vfi_weights empty: pre-train the teacher in <workdir>/vfi first
  c.pretrain_vfi_steps = 0  # steps of that pre-training (0: configs/vfi.py:synthetic's)
  c.eval_vfi_size = "small"
  c.eval_vfi_weights = ""
  c.init_weights = ""
  c.use_pi = False

  c.lr = 1e-4
  c.weight_decay = 1e-2
  c.num_epochs = 20
  c.decay_epochs = (15,)
  c.clip_norm = 5.0
  c.encoder_double_update = True
  c.warmup_monocular_steps = 0  # not official: first steps on the monocular objective only
  c.warmup_lr = 1e-4  # their learning rate
  c.warmup_depth_lr_scale = 1.0  # not official: the depth decoder's warm-up lr = this × warmup_lr
  c.warmup_init_multi_from_single = False  # not official: multi-frame model = single-frame at the switch
  c.init_pose_translation = ()  # not official: (tx, ty, tz), a fresh pose decoder's constant motion

  c.lamda = 0.2
  c.smoothness_weight = 1e-3
  c.use_affine = True
  c.shared_color_jitter = False

  c.total_steps = -1
  c.log_every = 50
  c.checkpoint_every = 1000
  c.keep_checkpoints = 3
  c.eval_every_epochs = 1
  c.eval_every_steps = 0
  c.num_vis = 4
  c.num_workers = 0
  c.dtype = "float32"
  return c
