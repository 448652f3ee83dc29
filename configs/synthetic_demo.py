"""The built-in demo: the synthetic driving world, end to end on a CPU, no download.

  python experiments/train.py        # this config, workdir runs/demo

Builds the synthetic world (``mono_vifi_jax.data.synthetic``) if absent,
pre-trains a small IFRNet on it (``configs/vfi.py:synthetic``), trains
Mono-ViFI with it as the frozen teacher, and evaluates single- and multi-frame
depth on the held-out sequences next to two baselines. Deliberate differences
from the official recipe, for a 2-core CPU and 15 minutes: IFRNet-S (not -L) as
the training teacher (150 pre-training steps), 64×192 inputs, batch 2, and —
since the networks start from scratch, not from ImageNet weights — 400 warm-up
steps on the monocular objective alone at lr 1e-3 (the depth decoder at 1e-4),
with the pose decoder started as a constant forward motion
(``init_pose_translation``), then — with the multi-frame
model started as a copy of the single-frame one — 100 steps of the full
Mono-ViFI objective at the official lr 1e-4 (``common.from_scratch``; docs/demo.md).

``configs/synthetic_demo.py:transfer`` is the recipe that transferred best to the
world families it was not tuned on (``common.transfer``: the teacher's official
time reversal, no affine branch; docs/robustness.md).
"""

from configs import common

VARIANTS = ("", "transfer")


def get_config(arg=None):
  variant = arg or ""
  if variant not in VARIANTS:
    raise ValueError(f"unknown synthetic_demo config {variant!r}; choose "
                     "configs/synthetic_demo.py or configs/synthetic_demo.py:transfer")
  c = common.base_config()
  c.name = "synthetic_demo" if not variant else f"synthetic_demo_{variant}"
  c.data.name = "synthetic"
  c.data.synthetic_config = "small"
  c.data.height, c.data.width = 64, 192
  c.data.batch_size = 2
  common.from_scratch(c)
  if variant == "transfer":
    common.transfer(c)
  c.data.num_workers = 2
  return c
