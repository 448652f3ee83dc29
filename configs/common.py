"""The fields every Mono-ViFI depth run has, with the official defaults.

Every config file builds on ``base_config()`` and changes what its setting
changes. Every field is overridable as ``--config.<field>=<value>``;
``FIELD_HELP`` says what each one means (``experiments/train.py
--print_config`` prints them beside the resolved values).
"""

import ml_collections

FIELD_HELP = {
    "name": "the run's name (recorded in the exported weights)",
    "seed": "the seed of initialisation, data order and every augmentation draw; may change on "
            "resume",
    "dataset.name": "synthetic, kitti, cityscapes or folder",
    "dataset.store_dir": "a frame store built by experiments/build_dataset.py",
    "dataset.data_dir": "where the built-in synthetic world is built (empty: <workdir>/data)",
    "dataset.synthetic_config": "the synthetic world's size: tiny or small",
    "dataset.train_split": "the store's split to train on",
    "dataset.test_split": "the store's split to evaluate on",
    "height": "network input height in pixels (a multiple of 32)",
    "width": "network input width in pixels (a multiple of 32)",
    "batch_size": "global batch, over every host and device",
    "backbone": "depth/pose encoder: resnet18, resnet50, litemono or dhrnet",
    "vfi_size": "the frozen training teacher: IFRNet small or large (large in every official "
                "config)",
    "vfi_weights": "the teacher's pretrained directory (experiments/train_vfi.py or "
                   "mono_vifi_jax.convert)",
    "allow_random_vfi": "train with an untrained teacher (a smoke test only)",
    "pretrain_vfi": "with vfi_weights empty: pre-train the teacher in <workdir>/vfi first",
    "pretrain_vfi_steps": "steps of that pre-training (0: configs/vfi.py:synthetic's)",
    "eval_vfi_size": "the teacher used at evaluation (IFRNet small officially)",
    "eval_vfi_weights": "its pretrained directory (empty: the training teacher, if the size fits)",
    "init_weights": "a pretrained directory to start networks from (ImageNet encoders, or a run's "
                    "weights)",
    "use_pi": "the paper's pi in the Fourier flow encoding (off: the official code)",
    "lr": "AdamW learning rate; may change on resume",
    "weight_decay": "AdamW decoupled weight decay",
    "num_epochs": "epochs of training (when total_steps <= 0)",
    "decay_epochs": "epochs at which the rate is multiplied by 0.1",
    "clip_norm": "gradient clipping norm (the official 5)",
    "encoder_double_update": "update the shared encoder twice a step, as the official optimiser "
                             "that lists it twice",
    "warmup_monocular_steps": "not official: first steps on the monocular objective alone (0: off)",
    "warmup_lr": "their learning rate; may change on resume",
    "warmup_depth_lr_scale": "not official: the depth decoder's warm-up rate, as a multiple of "
                             "warmup_lr",
    "warmup_init_multi_from_single": "not official: at the warm-up's end the multi-frame decoder "
                                     "and fusion start as the single-frame model",
    "init_pose_translation": "not official: (tx, ty, tz), a fresh pose decoder's constant motion "
                             "(empty: off)",
    "lamda": "weight of the triplet depth-consistency loss",
    "smoothness_weight": "edge-aware smoothness weight",
    "use_affine": "affine (resize-crop + rotation) augmentation and its consistency terms",
    "shared_color_jitter": "one colour-jitter draw for all frames of a sample (False: per image, "
                           "as the official code with torchvision >= 0.8)",
    "total_steps": "steps of training (> 0 overrides num_epochs); may change on resume",
    "log_every": "steps between logged rows; may change on resume",
    "checkpoint_every": "steps between checkpoints; may change on resume",
    "keep_checkpoints": "how many recent checkpoints are kept",
    "eval_every_epochs": "epochs between evaluations on the test split",
    "eval_every_steps": "steps between evaluations (0: off)",
    "num_vis": "test pictures drawn at the end",
    "num_workers": "host threads that assemble batches (0: one per core)",
    "dtype": "compute dtype: float32 or bfloat16",
}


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


def from_scratch(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """The from-scratch recipe of the built-in demo, applied to ``c`` (in place; returned).

  For networks that start from random weights instead of ImageNet's (none of it
  is official; docs/demo.md says why each part is there): a small IFRNet
  pre-trained first on the run's own frames as the teacher (150 steps), 400
  warm-up steps on the monocular objective at lr 1e-3 with the depth decoder at
  a tenth of it, the pose decoder started as forward motion, then the
  multi-frame model started as the single-frame one and 100 steps of the full
  objective at the official lr 1e-4. Data, size and batch stay ``c``'s.
  """
  c.vfi_size = "small"
  c.eval_vfi_size = "small"
  c.pretrain_vfi = True  # train the teacher first when vfi_weights is empty
  c.pretrain_vfi_steps = 150  # it does not beat frame averaging in this budget (docs/demo.md)
  c.warmup_monocular_steps = 400
  c.warmup_lr = 1e-3
  c.warmup_depth_lr_scale = 0.1  # the unnormalised decoder at 1e-4 (the sigmoid saturates)
  c.warmup_init_multi_from_single = True
  c.init_pose_translation = (0.0, 0.0, -0.02)  # forward motion (3 of 4 seeds failed without)
  c.total_steps = 500
  c.num_epochs = 1
  c.decay_epochs = (1000,)
  c.lr = 1e-4
  c.log_every = 10
  c.checkpoint_every = 250
  c.eval_every_epochs = 100  # evaluate once, at the end (time)
  return c
