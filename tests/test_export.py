"""Exported depth programs (StableHLO, ONNX) give the JAX predictor's disparities."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from mono_vifi_jax import export as export_lib
from mono_vifi_jax.models import layers

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
H, W = 32, 64


@pytest.fixture(scope="module")
def predictor():
  return export_lib.random_predictor("resnet18", H, W, "both")


def test_portable_max_pool_is_bit_identical():
  x = np.random.default_rng(0).standard_normal((2, 9, 12, 4)).astype(np.float32)
  want = np.asarray(layers.max_pool_3x3_s2(x))
  with layers.portable_ops():
    got = np.asarray(layers.max_pool_3x3_s2(x))
  np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("model", export_lib.MODELS)
def test_stablehlo_round_trip(predictor, model, tmp_path):
  """Serialized, deserialized without the model code, it computes the same disparity."""
  data = export_lib.export_stablehlo(predictor, model)
  run = export_lib.load_stablehlo(data)
  x = np.random.default_rng(1).random((1, export_lib.frames_per_sample(model), H, W, 3), np.float32)
  want = np.asarray(export_lib.model_function(predictor, model)(x))
  got = run(x)
  assert got.shape == (1, H, W)
  assert export_lib.max_rel_error(got, want) <= 1e-5


@pytest.mark.parametrize("model", export_lib.MODELS)
def test_onnx_in_onnxruntime(predictor, model, tmp_path):
  """The single-frame model, and the multi-frame one (IFRNet, fusion, decoder), in onnxruntime."""
  pytest.importorskip("jax2onnx")
  pytest.importorskip("onnxruntime")
  path = export_lib.export_onnx(predictor, model, str(tmp_path / f"{model}.onnx"))
  x = np.random.default_rng(2).random((1, export_lib.frames_per_sample(model), H, W, 3), np.float32)
  want = np.asarray(export_lib.model_function(predictor, model)(x))
  assert export_lib.max_rel_error(export_lib.run_onnx(path, x), want) <= 1e-4


def test_export_script_reports_each_program(tmp_path):
  proc = subprocess.run([sys.executable, "experiments/export.py", "--random_init", "--height",
                         str(H), "--width", str(W), "--model", "single", "--format", "stablehlo",
                         "--output", str(tmp_path), "--check"], cwd=ROOT, capture_output=True,
                        text=True, timeout=900, check=False)
  assert proc.returncode == 0, proc.stderr[-3000:]
  with open(tmp_path / "export.json") as f:
    report = json.load(f)
  entry = report["exports"]["single.stablehlo"]
  assert entry["max_rel_error"] <= 1e-5 and os.path.getsize(entry["path"]) == entry["bytes"]
  assert "max rel error" in proc.stdout
  bad = subprocess.run([sys.executable, "experiments/export.py", "--output", str(tmp_path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
  assert bad.returncode == 1 and bad.stderr.strip() == "error: pass --weights DIR (or --random_init)"
