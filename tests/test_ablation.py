"""experiments/ablation.py: the arms add the paper's parts in turn, and a quick run writes its table."""

import json
import os
import subprocess
import sys

import experiment_scripts
import pytest

from configs import synthetic_demo
from mono_vifi_jax import mono_vifi, trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def ablation():
  return experiment_scripts.load("ablation")


def test_each_arm_adds_terms_to_the_one_before(ablation):
  config = synthetic_demo.get_config()
  used = []
  for arm in ablation.ARMS:
    c = ablation.arm_config(config, arm, 400, 300, "/teacher")
    phases = trainer.phases(c)
    assert [(p.name, p.start) for p in phases] == [("warmup", 0), ("main", 400)]
    assert c.optim.total_steps == 700 and c.teacher.weights == "/teacher" and not c.teacher.pretrain
    assert phases[0].objective == "monocular"  # the shared warm-up is the same in every arm
    if phases[1].objective == "monocular":
      used.append({"sf_0"})
      continue
    terms = set(mono_vifi.loss_selection(c.loss.virtual_targets, c.loss.multi_frame,
                                         c.loss.use_affine))
    if c.loss.lamda == 0:
      terms = {t for t in terms if not t.startswith(("svdc", "sadc"))}
    used.append(terms)
  for before, after in zip(used, used[1:]):
    assert before < after, (before, after)
  # The last arm is the config's own objective: every term.
  assert used[-1] == set(mono_vifi.loss_selection())
  assert used[1] == {"sf_0", "sf_nt", "sf_pt"}


def test_the_warmup_stops_where_the_main_phase_would_start(ablation):
  c = ablation.warmup_config(synthetic_demo.get_config(), 123)
  assert c.optim.total_steps == 123 and c.phases.main.start == 123
  bad = synthetic_demo.get_config()
  del bad.phases["warmup"]
  bad.phases.main.start = 0
  with pytest.raises(ValueError, match="a 'warmup' and a 'main' phase"):
    ablation.warmup_config(bad, 10)


def test_exact_virtual_frames_reach_the_mono_vifi_arms_only(ablation):
  """The warm-up and the monocular arm read no virtual frame: they keep the teacher's (and
  render none), so one warm-up serves either source."""
  config = synthetic_demo.get_config()
  config.loss.virtual_frames = "exact"
  assert ablation.warmup_config(config, 400).loss.virtual_frames == "teacher"
  for arm, (_, objective, _) in ablation.ARMS.items():
    c = ablation.arm_config(config, arm, 400, 300, "/teacher")
    assert c.loss.virtual_frames == ("exact" if objective == "mono_vifi" else "teacher"), arm


def test_the_table_marks_the_parts_and_leaves_out_untrained_multi_frame_models(ablation):
  entry = lambda a: {"metrics": {"abs_rel": a, "sq_rel": 0.1, "rmse": 1.0, "a1": 0.5}}
  summary = lambda a: {"single-frame (trained)": entry(a), "multi-frame (trained)": entry(a / 2),
                       "constant depth": entry(0.5)}
  results = {"warmup": summary(0.4), "monocular": summary(0.3), "virtual": summary(0.25),
             "affine": summary(0.2)}
  rows = ablation.table_rows(results)
  assert [r["parts"] for r in rows] == [[False] * 4, [False] * 4, [True, False, False, False],
                                        [True] * 4]
  assert [r["multi"] is None for r in rows] == [True, True, True, False]
  text = ablation.format_markdown(rows, 400, 300, synthetic_demo.get_config())
  lines = text.splitlines()
  assert lines[4].startswith("| warm-up only |") and "| — | — |" in lines[4]
  assert "| + affine augmentation (full) | ✓ | ✓ | ✓ | ✓ | 0.200 |" in text and "| 60% |" in text


@pytest.mark.slow
def test_quick_ablation_writes_its_table(tmp_path):
  out = subprocess.run([sys.executable, "experiments/ablation.py", "--quick",
                        "--arms=monocular,fusion", f"--workdir={tmp_path / 'ab'}",
                        f"--config.data.data_dir={tmp_path / 'data'}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=1500, check=False)
  assert out.returncode == 0, out.stderr[-3000:]
  with open(tmp_path / "ab" / "ablation.json") as f:
    saved = json.load(f)
  assert [r["arm"] for r in saved["rows"]] == ["warmup", "monocular", "fusion"]
  assert (saved["warmup_steps"], saved["arm_steps"]) == (2, 1)
  for r in saved["rows"]:
    assert 0 < r["single"]["abs_rel"] < 10
  assert saved["rows"][2]["multi"] is not None
  for name in ("ablation.md", "ablation.png", "ablation_loss.png"):
    assert (tmp_path / "ab" / name).exists(), name
  # Each arm resumed from the warm-up's checkpoint: its log holds step 3 only (the train
  # row and the evaluation's).
  with open(tmp_path / "ab" / "fusion" / "metrics.jsonl") as f:
    rows = [json.loads(line) for line in f]
  assert {r["step"] for r in rows} == {3} and "loss" in rows[0]
