"""The training loop: logs, checkpoints, and exact resume after an interruption."""

import json
import os

import jax
import numpy as np
import pytest

from configs import synthetic_demo
from mono_vifi_jax import checkpoint as ckpt_lib
from mono_vifi_jax import metric_writer, trainer


def _tiny_config(tmp_data, total_steps):
  c = synthetic_demo.get_config()
  c.dataset.synthetic_config = "tiny"
  c.dataset.data_dir = str(tmp_data)
  c.height, c.width = 32, 64
  c.batch_size = 2
  c.total_steps = total_steps
  c.warmup_monocular_steps = 1  # step 1 on the monocular objective, then Mono-ViFI
  c.warmup_lr = 3e-4
  c.lr = 1e-4
  c.pretrain_vfi = False
  c.allow_random_vfi = True
  c.log_every = 1
  c.checkpoint_every = 1
  c.keep_checkpoints = 1  # ~250 MB each (ResNet18s, IFRNet-S, AdamW moments)
  c.num_workers = 1
  return c


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
  return tmp_path_factory.mktemp("synthetic")


def test_train_logs_checkpoints_and_resumes_exactly(tmp_path, data_dir):
  """Two steps straight, or one step, a restart and one more, give the same state;
  the restart also crosses from the monocular warm-up to the Mono-ViFI objective."""
  straight, _ = trainer.train_and_evaluate(_tiny_config(data_dir, 2), str(tmp_path / "a"))

  # The same run interrupted after one step and restarted in its workdir.
  trainer.train_and_evaluate(_tiny_config(data_dir, 1), str(tmp_path / "b"))
  assert ckpt_lib.Checkpointer(str(tmp_path / "b")).latest_step() == 1
  resumed, last = trainer.train_and_evaluate(_tiny_config(data_dir, 2), str(tmp_path / "b"))

  assert int(resumed.step) == 2
  flat_a = jax.tree_util.tree_leaves(jax.device_get(straight.params))
  flat_b = jax.tree_util.tree_leaves(jax.device_get(resumed.params))
  for x, y in zip(flat_a, flat_b):
    np.testing.assert_array_equal(x, y)
  for x, y in zip(jax.tree_util.tree_leaves(jax.device_get(straight.batch_stats)),
                  jax.tree_util.tree_leaves(jax.device_get(resumed.batch_stats))):
    np.testing.assert_array_equal(x, y)

  rows = metric_writer.read_jsonl(str(tmp_path / "b" / "metrics.jsonl"))
  assert [r["step"] for r in rows] == [1, 2]
  for name in ("loss", "loss_base", "loss_dc", "base/sf_0", "sadc/pt", "svdc/nt", "grad_norm",
               "learning_rate"):
    assert np.isfinite(rows[-1][name]), name
  # Step 1 was the warm-up: the real target's terms only, at warmup_lr.
  assert "base/sf_0" in rows[0] and "base/mf_0" not in rows[0] and "sadc/0" not in rows[0]
  np.testing.assert_allclose([r["learning_rate"] for r in rows], [3e-4, 1e-4], rtol=1e-6)
  # Step 2 began with the multi-frame model copied from the single-frame one (the
  # demo's warmup_init_multi_from_single), so single and multi-frame depth agreed.
  assert max(rows[1][f"svdc/{x}"] for x in ("0", "nt", "pt")) < 1e-9
  assert os.listdir(tmp_path / "b" / "tensorboard")
  with open(tmp_path / "b" / "config.json") as f:
    assert json.load(f)["height"] == 32


def test_initial_pose_translation_is_applied_and_checked(data_dir):
  c = _tiny_config(data_dir, 1)
  assert tuple(c.init_pose_translation) == (0.0, 0.0, -0.02)  # the demo's prior
  nets = trainer.build_networks(c)
  variables = trainer.initial_variables(c, nets, jax.random.PRNGKey(0))
  last = variables["pose"]["params"]["net.3"]
  np.testing.assert_array_equal(last["kernel"], 0.0)
  np.testing.assert_allclose(last["bias"].reshape(2, 6), [[0, 0, 0, 0, 0, -2.0]] * 2, rtol=1e-6)
  c.init_pose_translation = (0.0, -0.02)
  with pytest.raises(ValueError, match=r"config.init_pose_translation must be empty or \(tx, ty, tz\)"):
    trainer.initial_variables(c, nets, jax.random.PRNGKey(0))


def test_resume_refuses_a_different_config(tmp_path):
  ckpt_lib.save_config(str(tmp_path), {"height": 32, "total_steps": 2})
  ckpt_lib.save_config(str(tmp_path), {"height": 32, "total_steps": 5})  # may change
  with pytest.raises(ValueError, match="height: 32 -> 64"):
    ckpt_lib.save_config(str(tmp_path), {"height": 64, "total_steps": 5})


def test_non_finite_metric_is_named():
  with pytest.raises(metric_writer.NonFiniteError, match="step 7: loss_dc = nan"):
    metric_writer.check_finite({"loss": 1.0, "loss_dc": float("nan")}, 7)


def test_global_batch_keeps_every_key_the_objective_reads():
  from mono_vifi_jax import train_step as ts  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax.data import fake  # pylint: disable=import-outside-toplevel
  local = fake.random_batch(32, 64, 2)
  local["_mask"] = np.ones(2, bool)  # host-only bookkeeping is dropped
  mesh = ts.make_data_mesh()
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
  out = trainer._global_batch(local, sharding)  # pylint: disable=protected-access
  assert set(out) == set(local) - {"_mask"}
  np.testing.assert_array_equal(np.asarray(out["inv_K"]), local["inv_K"])
