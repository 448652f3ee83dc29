"""The fields every Mono-ViFI depth run has, with the official defaults.

Every config file builds on ``base_config()`` and changes what its setting
changes. The fields are grouped: ``data`` (what is read and at which size),
``model`` (the depth and pose networks), ``teacher`` (the frozen interpolator),
``optim`` (AdamW, the schedule, the run's length), ``loss`` (the objective's
weights and parts), ``phases`` (the run's stages, in order) and ``evals``
(what is evaluated when); the run's name, seed and cadence are at the top.
Every field is overridable as ``--config.<group>.<field>=<value>``;
``FIELD_HELP`` says what each one means (``experiments/train.py
--print_config`` prints them beside the resolved values).
"""

import ml_collections

FIELD_HELP = {
    "name": "the run's name (recorded in the exported weights)",
    "seed": "the seed of initialisation, data order and every augmentation draw; may change on "
            "resume",
    "log_every": "steps between logged rows; may change on resume",
    "checkpoint_every": "steps between checkpoints; may change on resume",
    "keep_checkpoints": "how many recent checkpoints are kept",

    "data.name": "synthetic, kitti, cityscapes or folder",
    "data.store_dir": "a frame store built by experiments/build_dataset.py",
    "data.data_dir": "where the built-in synthetic world is built (empty: <workdir>/data)",
    "data.synthetic_config": "the synthetic world's size: tiny or small",
    "data.synthetic_family": "the synthetic world's family (mono_vifi_jax/data/synthetic.py "
                             "FAMILIES; docs/worlds.md): city, open_road, alley, dusk, highway, "
                             "van or plain",
    "data.train_split": "the store's split to train on",
    "data.test_split": "the store's split to evaluate on",
    "data.height": "network input height in pixels (a multiple of 32)",
    "data.width": "network input width in pixels (a multiple of 32)",
    "data.batch_size": "global batch, over every host and device",
    "data.shared_color_jitter": "one colour-jitter draw for all frames of a sample (False: per "
                                "image, as the official code with torchvision >= 0.8)",
    "data.num_workers": "host threads that assemble batches (0: one per core); may change on "
                        "resume",

    "model.backbone": "depth/pose encoder: resnet18, resnet50, litemono or dhrnet",
    "model.dtype": "compute dtype: float32 or bfloat16",
    "model.use_pi": "the paper's pi in the Fourier flow encoding (off: the official code)",
    "model.init_weights": "a pretrained directory to start networks from (ImageNet encoders, or "
                          "a run's weights)",
    "model.init_pose_translation": "not official: (tx, ty, tz), a fresh pose decoder's constant "
                                   "motion (empty: off)",
    "model.init_pose_keep_kernel": "not official: with init_pose_translation, keep the decoder's "
                                   "last kernel (the prior is added to its output)",

    "teacher.size": "the frozen training teacher: IFRNet small or large (large in every official "
                    "config)",
    "teacher.weights": "the teacher's pretrained directory (experiments/train_vfi.py or "
                       "mono_vifi_jax.convert)",
    "teacher.allow_random": "train with an untrained teacher (a smoke test only)",
    "teacher.pretrain": "with teacher.weights empty: pre-train the teacher in <workdir>/vfi first",
    "teacher.pretrain_steps": "steps of that pre-training (0: configs/vfi.py:synthetic's)",
    "teacher.pretrain_exact_midframes": "not official: that pre-training on the built-in world's "
                                        "exact (t, t+1/2, t+1) instead of the store's triplets",
    "teacher.pretrain_flow_weight": "not official: with teacher.pretrain_exact_midframes, the weight "
                                    "of the world's exact flows supervising the teacher's (0: off)",
    "teacher.pretrain_time_reversal": "that pre-training reverses half of its triplets in time, as "
                                      "the official one (off, not official: the video's direction "
                                      "only, the one the depth step asks for)",
    "teacher.eval_size": "the teacher used at evaluation (IFRNet small officially)",
    "teacher.eval_weights": "its pretrained directory (empty: the training teacher, if the size "
                            "fits)",

    "optim.lr": "AdamW learning rate of the phases without their own; may change on resume",
    "optim.weight_decay": "AdamW decoupled weight decay",
    "optim.num_epochs": "epochs of training (when total_steps <= 0); may change on resume",
    "optim.decay_epochs": "epochs at which the rate is multiplied by 0.1",
    "optim.clip_norm": "gradient clipping norm (the official 5)",
    "optim.encoder_double_update": "update the shared encoder twice a Mono-ViFI step, as the "
                                   "official optimiser that lists it twice",
    "optim.total_steps": "steps of training (> 0 overrides num_epochs); may change on resume",

    "loss.lamda": "weight of the triplet depth-consistency loss (SVDC + SADC)",
    "loss.smoothness_weight": "edge-aware smoothness weight",
    "loss.use_affine": "affine (resize-crop + rotation) augmentation and its SADC terms",
    "loss.virtual_targets": "the photometric terms at the virtual targets t-1/2 and t+1/2 "
                            "(off: target t alone; an ablation)",
    "loss.multi_frame": "the multi-frame model's terms and its consistency with the single-frame "
                        "one (off: single-frame terms only; an ablation)",
    "loss.virtual_pose": "network (official): the virtual targets' poses from pose-network "
                         "calls; interpolated (not official): from the real pairs' under "
                         "constant velocity",
    "loss.sadc_mask": "official: SADC over valid_mask_cons; interior (not official): without "
                      "the pixels whose restored depth is blended with the zero fill",
    "loss.virtual_frames": "teacher (official): the virtual targets t-1/2, t+1/2 are the "
                           "interpolator's; exact (not official; the synthetic world): the "
                           "world's own frames there, rendered for each sample; exact_targets "
                           "/ exact_inputs: those as the photometric targets / network inputs "
                           "only",
    "loss.ground_weight": "not official: weight of the ground-plane bound, which penalises "
                          "depth below the ground under the horizon of a level camera "
                          "(losses.ground_bound_loss; 0: off)",
    "loss.photometric_levels": "not official: image-pyramid levels each photometric term "
                               "averages (the full size and 2^l average-pooled; 1: off, "
                               "the official term)",

    "phases": "the run's stages by name, each {start, objective, lr, lr_scales, init, strides}, "
              "in the order of their start steps (mono_vifi_jax/trainer.py, Phase)",

    "evals.every_epochs": "epochs between evaluations on the test split; may change on resume",
    "evals.every_steps": "steps between evaluations (0: off); may change on resume",
    "evals.num_vis": "test pictures drawn at the end; may change on resume",
    "evals.benchmarks": "benchmarks scored at each evaluation besides the test split, as "
                        "NAME[=STORE],... of kitti_eigen, kitti_benchmark, cityscapes, make3d, "
                        "folder, synthetic (mono_vifi_jax/evaluation/evaluators.py); may change "
                        "on resume",
}


def phase(objective: str = "mono_vifi", start: int = 0, lr: float = 0.0,
          lr_scales=None, init: str = "", strides=(1,)) -> ml_collections.ConfigDict:
  """One stage of a run (``trainer.Phase`` reads it).

  Args:
    objective: ``mono_vifi`` (the official objective) or ``monocular``
      (monodepth2's on target t alone).
    start: its first step; a phase runs until the next one starts (the last
      until ``optim.total_steps``), so the first phase starts at 0.
    lr: a constant learning rate for the phase (0: ``optim.lr`` with its decay).
    lr_scales: ``{network: multiplier}`` of that rate, e.g. ``{"depth": 0.1}``.
    init: what happens to the parameters when the phase starts: ``""`` or
      ``multi_from_single`` (the multi-frame decoder and fusion start as the
      single-frame model; ``mono_vifi.multi_from_single``).
    strides: the frame gaps of the phase's triplets (``frame_store.with_strides``):
      ``(1,)`` is the dataset's own (official); ``(1, 2)`` adds triplets two frames
      apart, so that a pose network sees more than one gap (not official).
  """
  return ml_collections.ConfigDict({"objective": objective, "start": start, "lr": lr,
                                    "lr_scales": dict(lr_scales or {}), "init": init,
                                    "strides": tuple(strides)})


def base_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.name = "mono_vifi"
  c.seed = 1234
  c.log_every = 50
  c.checkpoint_every = 1000
  c.keep_checkpoints = 3

  c.data = ml_collections.ConfigDict()
  c.data.name = "kitti"
  c.data.store_dir = ""
  c.data.data_dir = ""
  c.data.synthetic_config = "small"
  c.data.synthetic_family = "city"
  c.data.train_split = "train"
  c.data.test_split = "test"
  c.data.height = 192
  c.data.width = 640
  c.data.batch_size = 10
  c.data.shared_color_jitter = False
  c.data.num_workers = 0

  c.model = ml_collections.ConfigDict()
  c.model.backbone = "resnet18"
  c.model.dtype = "float32"
  c.model.use_pi = False
  c.model.init_weights = ""
  c.model.init_pose_translation = ()  # not official: (tx, ty, tz)
  c.model.init_pose_keep_kernel = False  # not official: keep net.3's kernel with that prior

  c.teacher = ml_collections.ConfigDict()
  c.teacher.size = "large"
  c.teacher.weights = ""
  c.teacher.allow_random = False
  c.teacher.pretrain = False
  c.teacher.pretrain_steps = 0
  c.teacher.pretrain_exact_midframes = False
  c.teacher.pretrain_flow_weight = 0.0
  c.teacher.pretrain_time_reversal = True
  c.teacher.eval_size = "small"
  c.teacher.eval_weights = ""

  c.optim = ml_collections.ConfigDict()
  c.optim.lr = 1e-4
  c.optim.weight_decay = 1e-2
  c.optim.num_epochs = 20
  c.optim.decay_epochs = (15,)
  c.optim.clip_norm = 5.0
  c.optim.encoder_double_update = True
  c.optim.total_steps = -1

  c.loss = ml_collections.ConfigDict()
  c.loss.lamda = 0.2
  c.loss.smoothness_weight = 1e-3
  c.loss.use_affine = True
  c.loss.virtual_targets = True
  c.loss.multi_frame = True
  c.loss.virtual_pose = "network"  # official; "interpolated": not official
  c.loss.sadc_mask = "official"  # "interior": not official
  c.loss.virtual_frames = "teacher"  # "exact", "exact_targets", "exact_inputs": not official
  c.loss.ground_weight = 0.0  # not official: the ground-plane bound on depth (0: off)
  c.loss.photometric_levels = 1  # not official: image-pyramid levels of the photometric term

  # The official run is one phase: the Mono-ViFI objective at optim.lr throughout.
  c.phases = ml_collections.ConfigDict({"main": phase("mono_vifi")})

  c.evals = ml_collections.ConfigDict()
  c.evals.every_epochs = 1
  c.evals.every_steps = 0
  c.evals.num_vis = 4
  c.evals.benchmarks = ""
  return c


def from_scratch(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """The from-scratch recipe of the built-in demo, applied to ``c`` (in place; returned).

  For networks that start from random weights instead of ImageNet's (none of it
  is official; docs/demo.md says why each part is there): a small IFRNet
  pre-trained first on the run's own frames as the teacher (150 steps, its
  triplets in the video's direction only), a
  ``warmup`` phase of 400 steps on the monocular objective at lr 1e-3 with the
  depth decoder at a tenth of it, the pose decoder started as forward motion,
  then a ``main`` phase that starts the multi-frame model as the single-frame
  one and runs 100 steps of the full objective at the official lr 1e-4. Data,
  size and batch stay ``c``'s.
  """
  c.teacher.size = "small"
  c.teacher.eval_size = "small"
  c.teacher.pretrain = True  # train the teacher first when teacher.weights is empty
  c.teacher.pretrain_steps = 150
  # With half of the triplets reversed the from-scratch teacher learns no flow in this budget;
  # in the video's direction it beats frame averaging by 1.3 dB at t ± 1/2 (docs/demo.md).
  c.teacher.pretrain_time_reversal = False
  c.model.init_pose_translation = (0.0, 0.0, -0.02)  # forward motion (3 of 4 seeds failed without)
  c.phases = ml_collections.ConfigDict({
      # The unnormalised decoder at 1e-4 in the warm-up (at 1e-3 its sigmoid saturates).
      "warmup": phase("monocular", start=0, lr=1e-3, lr_scales={"depth": 0.1}),
      "main": phase("mono_vifi", start=400, init="multi_from_single"),
  })
  c.optim.total_steps = 500
  c.optim.num_epochs = 1
  c.optim.decay_epochs = (1000,)
  c.optim.lr = 1e-4
  c.log_every = 10
  c.checkpoint_every = 250
  c.evals.every_epochs = 100  # evaluate once, at the end (time)
  return c


def transfer(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """``from_scratch``'s recipe for footage it was not tuned on (in place; returned): its
  teacher pre-trained with the official time reversal, and without the affine branch
  (not official). On the synthetic world families at 64×192 it gave the best depth
  measured, held-out and tuning families alike, with multi-frame above single-frame
  by up to 0.015 in five of six van and plain runs (docs/robustness.md, "Two knobs");
  its teacher learns little flow, so it does not beat frame averaging by 1 dB."""
  c.teacher.pretrain_time_reversal = True
  c.loss.use_affine = False
  return c


def smoke_test(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """A copy of a built-in-world config shrunk to a smoke test (the scripts' ``--quick``): the
  tiny world at 32×64, an untrained teacher, logs and one picture at every step. The steps
  are the caller's to set."""
  c = config.copy_and_resolve_references()
  c.data.synthetic_config = "tiny"
  c.data.height, c.data.width = 32, 64
  c.data.num_workers = 1
  c.teacher.pretrain = False
  c.teacher.allow_random = True
  c.log_every = 1
  c.keep_checkpoints = 1
  c.evals.num_vis = 1
  return c
