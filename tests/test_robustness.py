"""experiments/robustness.py: one run per world family and seed, and the goal it checks."""

import json
import os
import subprocess
import sys

import experiment_scripts
import pytest

from configs import synthetic_demo
from mono_vifi_jax.data import synthetic

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def robustness():
  return experiment_scripts.load("robustness")


def test_each_run_is_the_recipe_on_one_family_and_seed(robustness, tmp_path):
  base = synthetic_demo.get_config()
  c = robustness.run_config(base, "plain", 4, str(tmp_path))
  assert c.data.synthetic_family == "plain" and c.seed == 4
  assert c.data.data_dir == os.path.join(str(tmp_path), "data")  # one world build per family
  # Everything else is the recipe's.
  assert c.phases.to_dict() == base.phases.to_dict() and c.optim.to_dict() == base.optim.to_dict()
  assert base.data.synthetic_family == "city"  # the given recipe is left as it was


def test_unknown_families_and_other_datasets_are_refused(robustness, tmp_path):
  with pytest.raises(ValueError, match="unknown family 'moon'"):
    robustness.run_config(synthetic_demo.get_config(), "moon", 0, str(tmp_path))
  c = synthetic_demo.get_config()
  c.data.name = "folder"
  with pytest.raises(ValueError, match="built-in world"):
    robustness.run_config(c, "city", 0, str(tmp_path))


def test_the_default_families_are_the_held_out_ones(robustness):
  assert set(synthetic.HELD_OUT_FAMILIES).isdisjoint(synthetic.TUNING_FAMILIES)
  from absl import flags
  fv = flags.FlagValues()
  robustness.define_flags(fv)
  fv(["robustness"])
  assert tuple(fv.families) == synthetic.HELD_OUT_FAMILIES and fv.seeds == ["0", "1", "2"]
  assert not fv.reevaluate  # a finished run is reused as it is


def test_the_goal_needs_both_models_30_percent_below_constant_and_multi_at_most_single(
    robustness):
  def summary(single, multi, constant=0.6):
    entry = lambda v: {"metrics": {"abs_rel": v}}
    return {"single-frame (trained)": entry(single), "multi-frame (trained)": entry(multi),
            "constant depth": entry(constant)}

  met = robustness.row("van", 0, summary(0.40, 0.39), 600.0)
  assert met["goal"] and met["multi_le_single"]
  assert met["single_below"] == pytest.approx(1 - 0.40 / 0.6)
  assert not robustness.row("van", 1, summary(0.43, 0.41), None)["goal"]  # 28% below
  assert not robustness.row("van", 2, summary(0.40, 0.41), None)["goal"]  # multi > single
  text = robustness.format_markdown([met], synthetic_demo.get_config())
  # A run without region rows (finished before they existed) shows none.
  assert "| van | 0 | 0.400 | 0.390 | 0.600 | 33% | 35% | yes | met | — | — | 10.0 min |" in text
  assert "Goal met in 1 of 1 runs." in text


def test_the_table_shows_the_static_and_the_moving_pixels_beside_the_goal(robustness):
  entry = lambda v: {"metrics": {"abs_rel": v}}
  summary = {"single-frame (trained)": entry(0.45), "multi-frame (trained)": entry(0.44),
             "constant depth": entry(0.5)}
  for region, (single, multi, constant) in (("static", (0.2, 0.18, 0.4)),
                                            ("dynamic", (0.9, 0.8, 0.6))):
    summary.update({f"single-frame, {region}": entry(single),
                    f"multi-frame, {region}": entry(multi),
                    f"constant depth, {region}": entry(constant)})
  r = robustness.row("highway", 0, summary, 60.0)
  assert not r["goal"]  # the goal stays on all pixels
  assert r["static_single_below"] == pytest.approx(0.5) and r["dynamic_multi_below"] == (
      pytest.approx(1 - 0.8 / 0.6))
  text = robustness.format_markdown([r], synthetic_demo.get_config())
  assert ("| highway | 0 | 0.450 | 0.440 | 0.500 | 10% | 12% | yes | not met | "
          "50% / 55% (0.200 / 0.180 vs 0.400) | -50% / -33% (0.900 / 0.800 vs 0.600) | 1.0 min |"
          in text)


@pytest.mark.slow
def test_quick_robustness_run_writes_its_table(tmp_path):
  out = subprocess.run([sys.executable, "experiments/robustness.py", "--quick",
                        "--families=plain", "--seeds=0", f"--workdir={tmp_path / 'rb'}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=1500, check=False)
  assert out.returncode == 0, out.stderr[-3000:]
  with open(tmp_path / "rb" / "robustness.json") as f:
    saved = json.load(f)
  (r,) = saved["rows"]
  assert (r["family"], r["seed"]) == ("plain", 0) and r["seconds"] > 0
  assert 0 < r["single"] < 10 and 0 < r["constant"] < 10
  assert saved["config"]["data"]["synthetic_family"] == "city"  # the recipe as given
  run_dir = tmp_path / "rb" / "plain" / "seed_0"
  with open(run_dir / "config.json") as f:
    assert json.load(f)["data"]["synthetic_family"] == "plain"
  # The final table reuses the end-of-training evaluation: the same numbers as logged.
  with open(run_dir / "metrics.jsonl") as f:
    logged = [json.loads(line) for line in f if "eval/single/abs_rel" in line][-1]
  with open(run_dir / "results.json") as f:
    table = json.load(f)
  for model, key in (("single", "single-frame (trained)"), ("multi", "multi-frame (trained)")):
    assert table[key]["metrics"]["abs_rel"] == logged[f"eval/{model}/abs_rel"]
  # The world marks its moving pixels, so the table has the static and the moving rows too.
  assert table["single-frame, static"]["num_images"] == table[
      "single-frame (trained)"]["num_images"]
  assert 0 < r["static_single"] < 10 and 0 < r["static_constant"] < 10
  # Where the error comes from: the depth bins' contributions add up to the Abs Rel.
  with open(run_dir / "depth_bins.json") as f:
    by_depth = json.load(f)
  for model, key in (("single", "single-frame (trained)"), ("multi", "multi-frame (trained)")):
    parts = sum(b["contribution"] for b in by_depth[model]["bins"])
    assert parts == pytest.approx(table[key]["metrics"]["abs_rel"], rel=1e-4)
    assert 0 <= by_depth[model]["near_limit_share"] <= 1
  assert "Abs Rel by ground-truth depth" in out.stdout
  for name in ("robustness.md", "robustness.png"):
    assert (tmp_path / "rb" / name).exists(), name
