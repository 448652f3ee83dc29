"""The converter CLI on checkpoints built here in the official container layouts.

Depth encoder, depth decoder and pose networks come from the small PyTorch
modules of torch_modules.py, which have the official attribute names
(torchvision's ResNet inside an ``encoder`` attribute, monodepth2's
``decoder`` ModuleList, the pose ``net`` ModuleList), so their state dicts
have the checkpoint key layout and their outputs are an independent reference.
The fusion module and IFRNet come from random Flax variables of the right
shapes, exported with ``weights.flax_to_torch``. Everything is saved with
``torch.save`` to ``tmp_path`` and converted by calling ``convert.main``
in-process.
"""

import copy
import os

import jax
import numpy as np
import pytest
from torch_modules import TDepthDecoder, TPoseDecoder, TResNet18, TResNetEncoder, random_batchnorm
from torch_ref import max_rel_err, to_nchw, to_nhwc, torch

from mono_vifi_jax import convert, pretrained_io, weights
from mono_vifi_jax.models import backbones, ifrnet
from mono_vifi_jax.models.depth_decoder import DepthDecoder
from mono_vifi_jax.models.fusion import FusionModule
from mono_vifi_jax.models.pose import PoseDecoder, PoseEncoder
from mono_vifi_jax.models.resnet import ResNetEncoder

B, H, W = 2, 64, 96
TOL = 1e-5

# ----------------------------------------------------------------------------- helpers


def random_flax_state_dict(template, seed):
  """Random Flax variables shaped like ``template``, as (variables, torch state dict)."""
  rng = np.random.default_rng(seed)
  variables = jax.tree_util.tree_map(
      lambda s: rng.standard_normal(s.shape).astype(np.float32) * 0.05, template)
  return variables, {k: torch.from_numpy(v) for k, v in weights.flax_to_torch(variables).items()}


def assert_trees_equal(got, want):
  """Same structure and bit-identical leaves."""
  g, w = jax.tree_util.tree_flatten_with_path(got), jax.tree_util.tree_flatten_with_path(want)
  assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
  for (path, a), (_, b) in zip(g[0], w[0]):
    assert np.array_equal(np.asarray(a), np.asarray(b)), jax.tree_util.keystr(path)


def assert_matches_state_dict(variables, state_dict, skip=("num_batches_tracked", "fc.")):
  """The converted variables, exported back, equal the torch state dict minus skipped keys."""
  want = {k: v.numpy() for k, v in state_dict.items() if not any(s in k for s in skip)}
  got = weights.flax_to_torch(variables)
  assert sorted(got) == sorted(want)
  for k in want:
    assert np.array_equal(got[k], want[k]), k


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def nets():
  """The torch modules and random Flax-side variables of one depth checkpoint."""
  fusion_vars, fusion_sd = random_flax_state_dict(convert.get_backbone("resnet18").fusion(H, W), 1)
  return {
      "encoder": random_batchnorm(TResNetEncoder(1), 2).eval(),
      "depth": random_batchnorm(TDepthDecoder(), 3).eval(),
      "depth_mf": random_batchnorm(TDepthDecoder(), 4).eval(),
      "pose_encoder": random_batchnorm(TResNetEncoder(2), 5).eval(),
      "pose": random_batchnorm(TPoseDecoder(), 6).eval(),
      "fusion_vars": fusion_vars,
      "fusion_sd": fusion_sd,
  }


def depth_checkpoint(nets, **extra):
  sd = {n: nets[n].state_dict() for n in ("encoder", "depth", "depth_mf", "pose_encoder", "pose")}
  ckpt = {**sd, "encoder_mf": copy.deepcopy(sd["encoder"]),
          "fusion_module": dict(nets["fusion_sd"]),
          "height": H, "width": W, "use_stereo": False}
  ckpt.update(extra)
  return ckpt


def save(tmp_path, obj, name="model.pth"):
  path = str(tmp_path / name)
  torch.save(obj, path)
  return path


def run_cli(capsys, *argv):
  rc = convert.main([str(a) for a in argv])
  out, err = capsys.readouterr()
  return rc, out, err


# ----------------------------------------------------------------------------- depth


def test_depth_checkpoint_round_trip_and_forward(tmp_path, capsys, nets):
  # A resume file: the training state beside the weights is ignored.
  ckpt = depth_checkpoint(nets, epoch=3, step_in_total=100, batch_idx=0,
                          optimizer={"state": {}, "param_groups": [{"lr": 1e-4}]},
                          lr_scheduler={"last_epoch": 3})
  src = save(tmp_path, ckpt, "ckpt.pth")
  out_dir = tmp_path / "out"
  rc, out, err = run_cli(capsys, src, "--kind", "depth", "--output", out_dir)
  assert rc == 0, err
  assert "encoder_mf is identical to encoder" in out and "ignored training state" in out
  assert "11,176,512" in out  # the ResNet18 encoder's parameter count in the summary

  networks, meta = pretrained_io.load_pretrained(str(out_dir))
  assert sorted(networks) == sorted(["encoder", "depth", "depth_mf", "fusion_module",
                                     "pose_encoder", "pose"])
  assert meta["kind"] == "depth" and meta["backbone"] == "resnet18"
  assert (meta["height"], meta["width"], meta["use_stereo"]) == (H, W, False)
  assert meta["source"] == os.path.abspath(src)
  assert meta["converter_version"] == convert.CONVERTER_VERSION
  assert meta["encoder_mf"] == "shared"
  assert meta["parameter_counts"]["encoder"] == {"params": 11_176_512, "batch_stats": 9_600}
  for name in ("encoder", "depth", "depth_mf", "pose_encoder", "pose"):
    assert_matches_state_dict(networks[name], nets[name].state_dict())
  assert_trees_equal(networks["fusion_module"], nets["fusion_vars"])

  # The Flax networks on the converted weights reproduce the torch modules.
  rng = np.random.default_rng(0)
  x = rng.random((B, H, W, 3), np.float32)
  with torch.no_grad():
    t_feats = nets["encoder"](to_nchw(x))
    t_disp = nets["depth"](t_feats)
    pair = rng.random((B, H, W, 6), np.float32)
    t_aa, t_tr = nets["pose"](nets["pose_encoder"](to_nchw(pair)))
  feats = ResNetEncoder(18).apply(networks["encoder"], x, train=False)
  for f, t in zip(feats, t_feats):
    assert max_rel_err(f, to_nhwc(t)) < TOL
  disp = DepthDecoder().apply(networks["depth"], feats)
  assert max_rel_err(disp, to_nhwc(t_disp)) < TOL
  aa, tr = PoseDecoder().apply(networks["pose"],
                               PoseEncoder(18).apply(networks["pose_encoder"], pair, train=False))
  assert max_rel_err(aa, t_aa[:, :, 0].numpy()) < TOL
  assert max_rel_err(tr, t_tr[:, :, 0].numpy()) < TOL
  flow = rng.normal(size=(B, H, W, 2)).astype(np.float32)
  fused = jax.jit(FusionModule().apply)(networks["fusion_module"], feats, feats, feats, flow, -flow,
                               rng.random((B, H, W, 1), np.float32))
  assert [f.shape for f in fused] == [f.shape for f in feats]
  assert all(np.isfinite(np.asarray(f)).all() for f in fused)


def test_evaluation_only_checkpoint(tmp_path, nets):
  """Any subset of networks converts (here: what evaluate_depth.py reads)."""
  ckpt = {"encoder": nets["encoder"].state_dict(), "depth": nets["depth"].state_dict(),
          "height": H, "width": W}
  got = convert.convert_depth_checkpoint(ckpt, "ResNet18")  # official spelling
  assert sorted(got) == ["depth", "encoder"]
  assert_matches_state_dict(got["depth"], nets["depth"].state_dict())


def test_key_errors_are_all_listed_with_file_and_network(tmp_path, capsys, nets):
  ckpt = depth_checkpoint(nets)
  ckpt["depth"] = dict(ckpt["depth"])
  del ckpt["depth"]["decoder.10.conv.bias"]
  ckpt["encoder"] = dict(ckpt["encoder"])
  ckpt["encoder"]["encoder.layer5.0.conv1.weight"] = torch.zeros(3)
  ckpt["encoder_mf"] = dict(ckpt["encoder"])
  ckpt["pose"] = dict(ckpt["pose"])
  ckpt["pose"]["net.3.weight"] = torch.zeros(6, 256, 1, 1)
  src = save(tmp_path, ckpt)
  rc, out, err = run_cli(capsys, src, "--kind", "depth", "--output", tmp_path / "out")
  assert rc == 1 and out == ""
  assert "Traceback" not in err
  assert f"{src}, network 'depth'" in err and "decoder.10.conv.bias" in err
  assert f"{src}, network 'encoder'" in err and "encoder.layer5.0.conv1.weight" in err
  assert f"{src}, network 'pose'" in err and "net.3.weight" in err and "(6, 256, 1, 1)" in err
  assert "missing keys" in err and "unexpected keys" in err and "mis-shaped keys" in err
  assert not (tmp_path / "out").exists()


def test_encoder_mf_must_equal_encoder(tmp_path, capsys, nets):
  sd = nets["encoder"].state_dict()
  ckpt = {"encoder": sd, "encoder_mf": copy.deepcopy(sd), "height": H, "width": W}
  ckpt["encoder_mf"]["encoder.layer3.1.bn2.running_var"] = (
      ckpt["encoder_mf"]["encoder.layer3.1.bn2.running_var"] + 1.0)
  src = save(tmp_path, ckpt)
  rc, _, err = run_cli(capsys, src, "--kind", "depth", "--output", tmp_path / "a")
  assert rc == 1
  assert "'encoder_mf'" in err and "encoder.layer3.1.bn2.running_var" in err
  # Kept as its own network when asked.
  rc, _, err = run_cli(capsys, src, "--kind", "depth", "--output", tmp_path / "b",
                       "--separate_encoder_mf")
  assert rc == 0, err
  networks, meta = pretrained_io.load_pretrained(str(tmp_path / "b"))
  assert meta["encoder_mf"] == "separate"
  assert_matches_state_dict(networks["encoder_mf"], ckpt["encoder_mf"])
  # BatchNorm's skipped step counter does not make the encoders differ.
  counter = {**sd, "encoder.bn1.num_batches_tracked": torch.tensor(7)}
  assert sorted(convert.convert_depth_checkpoint({"encoder": sd, "encoder_mf": counter})) == [
      "encoder"]


def test_container_errors(tmp_path, capsys, nets):
  cases = {
      "none.pth": ({"height": H, "width": W}, "no network found"),
      "extra.pth": ({"encoder": nets["encoder"].state_dict(), "foo": 1},
                    "unexpected entries ['foo']"),
      "bare.pth": (nets["depth"].state_dict(), "bare state dict"),
  }
  for name, (obj, message) in cases.items():
    rc, _, err = run_cli(capsys, save(tmp_path, obj, name), "--kind", "depth", "--output",
                         tmp_path / name[:-4])
    assert rc == 1 and message in err and name in err, err
  # A size contradicting the file's is refused.
  src = save(tmp_path, {"depth": nets["depth"].state_dict(), "height": H, "width": W})
  rc, _, err = run_cli(capsys, src, "--kind", "depth", "--height", 2 * H, "--output",
                       tmp_path / "h")
  assert rc == 1 and f"height={H}" in err


def test_file_errors(tmp_path, capsys):
  missing = tmp_path / "nope.pth"
  rc, _, err = run_cli(capsys, missing, "--kind", "depth", "--output", tmp_path / "o")
  assert rc == 1 and f"{missing}: no such file" in err and "Traceback" not in err
  garbage = tmp_path / "garbage.pth"
  garbage.write_text("not a checkpoint")
  rc, _, err = run_cli(capsys, garbage, "--kind", "vfi", "--output", tmp_path / "o")
  assert rc == 1 and f"{garbage}: is not a PyTorch file" in err
  truncated = tmp_path / "truncated.pth"
  torch.save({"VFI": {"w": torch.zeros(64)}}, str(truncated))
  truncated.write_bytes(truncated.read_bytes()[:100])
  rc, _, err = run_cli(capsys, truncated, "--kind", "vfi", "--output", tmp_path / "o")
  assert rc == 1 and f"{truncated}: cannot be read as a PyTorch file" in err
  rc, _, err = run_cli(capsys, tmp_path, "--kind", "vfi", "--output", tmp_path / "o")
  assert rc == 1 and "is a directory" in err
  with pytest.raises(SystemExit) as e:  # argparse usage errors exit with 2
    convert.main(["x.pth", "--kind", "depth", "--output", "o", "--backbone", "vgg"])
  assert e.value.code == 2
  capsys.readouterr()


def test_pickled_objects_need_allow_pickle(tmp_path, capsys, nets):
  # numpy scalars (e.g. from a config) are refused by torch.load(weights_only=True).
  src = save(tmp_path, {"depth": nets["depth"].state_dict(), "height": np.int64(H),
                        "width": np.int64(W)})
  rc, _, err = run_cli(capsys, src, "--kind", "depth", "--output", tmp_path / "a")
  assert rc == 1 and "--allow_pickle" in err and src in err
  rc, _, err = run_cli(capsys, src, "--kind", "depth", "--output", tmp_path / "b", "--allow_pickle")
  assert rc == 0, err
  assert pretrained_io.load_pretrained(str(tmp_path / "b"))[1]["height"] == H


def test_existing_output_is_refused(tmp_path, capsys, nets):
  src = save(tmp_path, {"depth": nets["depth"].state_dict()})
  assert run_cli(capsys, src, "--kind", "depth", "--output", tmp_path / "o")[0] == 0
  rc, _, err = run_cli(capsys, src, "--kind", "depth", "--output", tmp_path / "o")
  assert rc == 1 and "already holds converted weights" in err


def test_backbone_registry():
  """The converter reads the one registry of backbones (models.backbones)."""
  assert convert.get_backbone("ResNet18") is convert.get_backbone("resnet18")
  with pytest.raises(convert.ConversionError, match="unknown backbone 'vgg'"):
    convert.get_backbone("vgg")
  assert not hasattr(convert, "BACKBONES") and not hasattr(convert, "register_backbone")
  for name in backbones.BACKBONES:
    assert name in convert.build_parser().parse_args(
        ["x", "--kind", "depth", "--output", "o", "--backbone", name.upper()]).backbone


# ----------------------------------------------------------------------------- vfi


def test_vfi_small_container_and_forward(tmp_path, capsys):
  variables, sd = random_flax_state_dict(ifrnet.init_template("small"), 7)
  src = save(tmp_path, {"VFI": sd, "height": 32, "width": 64, "vfi_scale": "small", "epoch": 9})
  rc, out, err = run_cli(capsys, src, "--kind", "vfi", "--output", tmp_path / "out")
  assert rc == 0, err  # the size comes from vfi_scale
  assert "IFRNet-small" in out
  networks, meta = pretrained_io.load_pretrained(str(tmp_path / "out"))
  assert sorted(networks) == ["vfi"]
  assert (meta["vfi_size"], meta["height"], meta["width"]) == ("small", 32, 64)
  assert_trees_equal(networks["vfi"], variables)
  rng = np.random.default_rng(1)
  img0, img1 = rng.random((2, 1, 32, 64, 3), np.float32)
  pred = jax.jit(ifrnet.IFRNet("small").apply)(networks["vfi"], img0, img1,
                                                np.full((1, 1, 1, 1), 0.5))
  assert pred["pred"].shape == (1, 32, 64, 3) and pred["flow0"].shape == (1, 32, 64, 2)
  assert np.isfinite(np.asarray(pred["pred"])).all()
  # The wrong size is caught, whether asked for or inferred from the keys.
  rc, _, err = run_cli(capsys, src, "--kind", "vfi", "--vfi_size", "large", "--output",
                       tmp_path / "x")
  assert rc == 1 and "IFRNet-small" in err
  bare = save(tmp_path, dict(sd), "bare.pth")
  rc, _, err = run_cli(capsys, bare, "--kind", "vfi", "--output", tmp_path / "y")
  assert rc == 1 and "--vfi_size" in err
  rc, _, err = run_cli(capsys, bare, "--kind", "vfi", "--vfi_size", "large", "--output",
                       tmp_path / "z")
  assert rc == 1 and "network 'vfi' (IFRNet-large)" in err and "mis-shaped keys" in err


def test_vfi_large_bare_data_parallel_state_dict(tmp_path, capsys):
  # No forward for the large model: only the layout and the values.
  variables, sd = random_flax_state_dict(ifrnet.init_template("large"), 8)
  src = save(tmp_path, {f"module.{k}": v for k, v in sd.items()})
  rc, out, err = run_cli(capsys, src, "--kind", "vfi", "--vfi_size", "large", "--output",
                         tmp_path / "out")
  assert rc == 0, err
  networks, meta = pretrained_io.load_pretrained(str(tmp_path / "out"))
  assert meta["vfi_size"] == "large"
  assert_trees_equal(networks["vfi"], variables)


# ----------------------------------------------------------------------------- imagenet


def test_imagenet_resnet18(tmp_path, capsys):
  net = random_batchnorm(TResNet18(3), 9).eval()
  src = save(tmp_path, net.state_dict())
  rc, out, err = run_cli(capsys, src, "--kind", "imagenet", "--output", tmp_path / "out")
  assert rc == 0, err
  networks, meta = pretrained_io.load_pretrained(str(tmp_path / "out"))
  assert sorted(networks) == ["encoder", "pose_encoder"] and meta["backbone"] == "resnet18"
  wrapped = {f"encoder.{k}": v for k, v in net.state_dict().items()}
  assert_matches_state_dict(networks["encoder"], wrapped)
  pose_sd = weights.flax_to_torch(networks["pose_encoder"])
  w = net.conv1.weight.detach().numpy()
  np.testing.assert_array_equal(pose_sd["encoder.conv1.weight"], np.concatenate([w, w], 1) / 2)
  del pose_sd["encoder.conv1.weight"]
  del wrapped["encoder.conv1.weight"]
  for k, v in pose_sd.items():
    np.testing.assert_array_equal(v, wrapped[k].numpy())
  # The 6-channel rule: a pair of identical frames gives the single-frame features.
  x = np.random.default_rng(2).random((1, 64, 64, 3), np.float32)
  f1 = ResNetEncoder(18).apply(networks["encoder"], x, train=False)[-1]
  f2 = PoseEncoder(18).apply(networks["pose_encoder"], np.concatenate([x, x], -1), train=False)[-1]
  assert max_rel_err(f2, f1) < TOL
  # A missing key is reported with the file and the network.
  sd = net.state_dict()
  del sd["layer4.1.bn2.weight"]
  rc, _, err = run_cli(capsys, save(tmp_path, sd, "bad.pth"), "--kind", "imagenet", "--output",
                       tmp_path / "bad")
  assert rc == 1 and "network 'encoder'" in err and "network 'pose_encoder'" in err
  assert "encoder.layer4.1.bn2.weight" in err
