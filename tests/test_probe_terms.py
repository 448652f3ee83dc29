"""experiments/probe_terms.py: the gradient table's arithmetic, and the probe on a quick run."""

import json
import subprocess
import sys

import numpy as np
import pytest

import experiment_scripts
from mono_vifi_jax import mono_vifi

ROOT = experiment_scripts.ROOT


@pytest.fixture(scope="module")
def probe_terms():
  return experiment_scripts.load("probe_terms")


def test_group_weights_put_each_group_at_its_weight_in_the_loss(probe_terms):
  names = ["base/sf_0", "base/sf_nt", "svdc/0", "sadc/0"]
  groups = {"sf_0": ("t", ["base/sf_0"]), "sf_virtual": ("v", ["base/sf_nt"]),
            "svdc": ("s", ["svdc/0"]), "sadc": ("a", ["sadc/0"])}
  w = probe_terms.group_weights(names, groups, 0.2)
  assert w == {"sf_0": [1, 0, 0, 0], "sf_virtual": [0, 1, 0, 0], "svdc": [0, 0, 0.2, 0],
               "sadc": [0, 0, 0, 0.2]}
  # Every term of the loss is in exactly one group of the probe, and the groups cover the loss.
  covered = sorted(n for _, members in probe_terms.GROUPS.values() for n in members)
  loss_terms = [f"base/{n}" for n in mono_vifi.BASE_TERMS] + [f"{k}/{x}" for k in ("svdc", "sadc")
                                                               for x in mono_vifi.TARGETS]
  assert covered == sorted(loss_terms) and len(covered) == 15


def test_gradient_table_norms_and_cosines_by_hand(probe_terms):
  grads = {"sf_0": {"encoder": {"k": np.array([3.0, 0.0])}, "depth": {"k": np.array([1.0])}},
           "sadc": {"encoder": {"k": np.array([0.0, 4.0])}, "depth": {"k": np.array([-2.0])}},
           "svdc": {"encoder": {"k": np.zeros(2)}, "depth": {"k": np.zeros(1)}}}
  t = probe_terms.gradient_table(grads, {"enc": ("encoder",), "all": ("encoder", "depth")},
                                 reference="sf_0")
  assert t["enc"]["sf_0"] == {"norm": 3.0, "cos_reference": 1.0, "cos_total": 0.6}
  assert t["enc"]["sadc"]["norm"] == 4.0 and t["enc"]["sadc"]["cos_reference"] == 0.0
  np.testing.assert_allclose(t["enc"]["sadc"]["cos_total"], 0.8)
  assert t["enc"]["svdc"] == {"norm": 0.0, "cos_reference": 0.0, "cos_total": 0.0}
  # Over both networks: sf_0 = (3, 0, 1), sadc = (0, 4, -2), total = (3, 4, -1).
  np.testing.assert_allclose(t["all"]["sadc"]["cos_reference"], -2 / (np.sqrt(10) * np.sqrt(20)))
  np.testing.assert_allclose(t["all"]["sf_0"]["cos_total"], 8 / (np.sqrt(10) * np.sqrt(26)))
  mean = probe_terms.mean_tables([t, t])
  assert mean["enc"]["sf_0"]["cos_total"] == pytest.approx(0.6)
  text = probe_terms.format_markdown(mean, {"sf_0": ("target t",), "sadc": ("SADC",),
                                            "svdc": ("SVDC",)})
  assert "| target t | 3.0000 | 1.000 | 0.600 |" in text and text.startswith("enc:")


@pytest.mark.slow
def test_probe_of_a_quick_warmup(tmp_path):
  """The quick ablation's warm-up, probed as its arms start: every group has a gradient,
  target t's cosine with itself is 1, and the interior SADC is below the official one."""
  out = subprocess.run([sys.executable, "experiments/ablation.py", "--quick", "--arms=monocular",
                        f"--workdir={tmp_path / 'ab'}", f"--config.data.data_dir={tmp_path / 'data'}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=1500, check=False)
  assert out.returncode == 0, out.stderr[-3000:]
  out = subprocess.run([sys.executable, "experiments/probe_terms.py",
                        f"--workdir={tmp_path / 'ab' / 'warmup'}", "--init=multi_from_single",
                        "--batches=1", f"--output={tmp_path / 'probe.json'}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=1500, check=False)
  assert out.returncode == 0, out.stderr[-3000:]
  assert "| SADC |" in out.stdout
  with open(tmp_path / "probe.json") as f:
    result = json.load(f)
  assert result["step"] == 2 and result["init"] == "multi_from_single"
  enc = result["gradients"]["encoder"]
  assert enc["sf_0"]["cos_reference"] == pytest.approx(1.0)
  assert all(enc[g]["norm"] > 0 for g in ("sf_0", "sf_virtual", "mf", "affine", "sadc"))
  official, interior = result["sadc"]["official"], result["sadc"]["interior"]
  assert all(0 <= i < o for i, o in zip(interior, official))
  assert 0 < result["rim_share_of_mask_cons"] < 0.5
