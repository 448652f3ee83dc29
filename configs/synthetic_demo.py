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
"""

from configs import common


def get_config(arg=None):
  del arg
  c = common.base_config()
  c.name = "synthetic_demo"
  c.data.name = "synthetic"
  c.data.synthetic_config = "small"
  c.data.height, c.data.width = 64, 192
  c.data.batch_size = 2
  common.from_scratch(c)
  c.data.num_workers = 2
  return c
