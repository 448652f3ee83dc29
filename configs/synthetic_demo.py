"""The built-in demo: the synthetic driving world, end to end on a CPU, no download.

  python experiments/train.py        # this config, workdir runs/demo

Builds the synthetic world (``mono_vifi_jax.data.synthetic``) if absent,
pre-trains a small IFRNet on it (``configs/vfi.py:synthetic``), trains
Mono-ViFI with it as the frozen teacher, and evaluates single- and multi-frame
depth on the held-out sequences next to two baselines. Deliberate differences
from the official recipe, for speed: IFRNet-S (not -L) as the training
teacher (300 pre-training steps), 64×192 inputs, batch 2, lr 1e-3 and a
350-step schedule, to fit 15 minutes on a 2-core CPU.
"""

from configs import common


def get_config(arg=None):
  del arg
  c = common.base_config()
  c.name = "synthetic_demo"
  c.dataset.name = "synthetic"
  c.dataset.synthetic_config = "small"
  c.height, c.width = 64, 192
  c.batch_size = 2
  c.vfi_size = "small"
  c.eval_vfi_size = "small"
  c.pretrain_vfi = True  # train the teacher first when vfi_weights is empty
  c.pretrain_vfi_steps = 300
  c.total_steps = 350
  c.num_epochs = 1
  c.decay_epochs = (1000,)
  # From scratch and short: a larger rate than the official 1e-4 learns faster
  # here (400 steps: Abs Rel 0.613 at 1e-3 vs 0.628 at 2e-4).
  c.lr = 1e-3
  c.log_every = 10
  c.checkpoint_every = 100
  c.num_workers = 2
  return c
