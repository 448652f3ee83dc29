"""Runs a tiny training in one process, as ``experiments/train.py`` would, for the
exact-resume test (test_trainer.py).

  python tests/resume_worker.py WORKDIR DATA_DIR TOTAL_STEPS [KILL_AFTER]

With KILL_AFTER the process sends itself SIGKILL right after it has logged that
step (a crash between two checkpoints: no cleanup, no final save). At the end
of a run it writes the final train state to ``WORKDIR/final_state.npz``.
"""

import os
import signal
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import jax  # noqa: E402
import numpy as np  # noqa: E402

from configs import synthetic_demo  # noqa: E402
from mono_vifi_jax import metric_writer, trainer  # noqa: E402

WARMUP = 2  # steps 1-2 monocular; the resume from checkpoint 2 crosses to Mono-ViFI
CHECKPOINT_EVERY = 2


def config(data_dir, total_steps):
  c = synthetic_demo.get_config()
  c.data.synthetic_config = "tiny"
  c.data.data_dir = data_dir
  c.data.height, c.data.width = 32, 64
  c.data.batch_size = 2
  c.optim.total_steps = total_steps
  c.phases.main.start = WARMUP
  c.phases.warmup.lr = 3e-4
  c.optim.lr = 1e-4
  c.teacher.pretrain = False
  c.teacher.allow_random = True
  c.log_every = 1
  c.checkpoint_every = CHECKPOINT_EVERY
  c.keep_checkpoints = 1  # ~250 MB each (ResNet18s, IFRNet-S, AdamW moments)
  c.data.num_workers = 2
  return c


def main(workdir, data_dir, total_steps, kill_after=None):
  if kill_after is not None:
    write = metric_writer.MetricWriter.write

    def write_then_die(self, step, scalars, prefix=""):
      write(self, step, scalars, prefix)
      if step == kill_after:
        os.kill(os.getpid(), signal.SIGKILL)

    metric_writer.MetricWriter.write = write_then_die
  state, _ = trainer.train_and_evaluate(config(data_dir, total_steps), workdir)
  leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(state))[0]
  np.savez(os.path.join(workdir, "final_state.npz"),
           **{jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves})


if __name__ == "__main__":
  main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]) if len(sys.argv) > 4 else None)
