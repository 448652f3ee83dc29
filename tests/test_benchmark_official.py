"""benchmark_official.py's input checks and synthetic batch (no official checkout needed)."""

import os
import sys

import pytest

torch = pytest.importorskip("torch")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                "experiments"))
import benchmark_official  # noqa: E402  pylint: disable=wrong-import-position


def test_a_folder_that_is_not_a_checkout_is_named(tmp_path):
  with pytest.raises(SystemExit, match=str(tmp_path)):
    benchmark_official.main(["--official_repo", str(tmp_path), "--steps", "1"])


def test_a_missing_config_file_is_named(tmp_path):
  (tmp_path / "networks").mkdir()
  (tmp_path / "train.py").write_text("")
  with pytest.raises(SystemExit, match="no_such.txt"):
    benchmark_official.import_official_trainer(str(tmp_path), "configs/no_such.txt", [])


def test_random_inputs_have_the_official_keys_and_a_valid_affine_view():
  h, w, b = 64, 192, 2
  inputs = benchmark_official.random_inputs(h, w, b, seed=0)
  for kind in ("color", "color_aug", "color_affine"):
    for k in (-1, 0, 1):
      assert inputs[(kind, k, 0)].shape == (b, 3, h, w)
  assert inputs[("color_affine_aug", 0, 0)].shape == (b, 3, h, w)
  k, inv_k = inputs[("K", 0)], inputs[("inv_K", 0)]
  assert torch.allclose(k @ inv_k, torch.eye(4).expand(b, 4, 4), atol=1e-5)
  assert torch.allclose(inputs["Rc"] @ inputs["Rc"].transpose(1, 2), torch.eye(3).expand(b, 3, 3),
                        atol=1e-6)
  x0, y0, bw, bh = (int(v) for v in inputs["box"][0])
  assert 0 <= x0 and x0 + bw <= w and 0 <= y0 and y0 + bh <= h
  cons = inputs["valid_mask_cons"]
  # The restored affine depth is zero outside the box: the consistency mask must be too.
  assert cons[:, :, :y0].sum() == 0 and cons[:, :, y0 + bh:].sum() == 0
  assert cons[:, :, :, :x0].sum() == 0 and cons[:, :, :, x0 + bw:].sum() == 0
  assert cons.sum() > 0


def test_alternate_is_for_the_train_step_only(tmp_path):
  (tmp_path / "networks").mkdir()
  (tmp_path / "train.py").write_text("")
  with pytest.raises(SystemExit, match="--alternate"):
    benchmark_official.main(["--official_repo", str(tmp_path), "--mode", "single", "--alternate"])


def test_torch_families_name_the_ops_of_a_profile():
  conv = torch.nn.Conv2d(3, 4, 3)
  x = torch.rand(1, 3, 8, 8, requires_grad=True)

  def run():
    torch.nn.functional.interpolate(conv(x), scale_factor=2, mode="bilinear").sum().backward()

  prof = benchmark_official.profile_official(run, 2)
  fams = prof["by_family"]
  assert fams.get("convolution (forward)", 0) > 0
  assert fams.get("convolution (backward)", 0) > 0
  assert fams.get("upsample / interpolate", 0) > 0
