"""Every config file loads, and the official depth settings match the reference table."""

import importlib

import pytest

from configs import common, depth, vfi
from mono_vifi_jax import cli, mono_vifi
from mono_vifi_jax.models import backbones

# docs/conventions.md §10: (batch, epochs, decay epoch, lr, size, dataset).
OFFICIAL = {
    "ResNet18_KITTI_MR": (10, 20, 15, 1e-4, (192, 640), "kitti"),
    "ResNet18_KITTI_HR": (6, 5, 5, 1e-5, (320, 1024), "kitti"),
    "ResNet18_CS": (12, 10, 7, 1e-4, (192, 512), "cityscapes"),
    "LiteMono_KITTI_MR": (8, 20, 15, 1e-4, (192, 640), "kitti"),
    "LiteMono_KITTI_HR": (6, 5, 5, 1e-5, (320, 1024), "kitti"),
    "LiteMono_CS": (8, 10, 7, 1e-4, (192, 512), "cityscapes"),
    "DHRNet_KITTI_MR": (6, 20, 15, 1e-4, (192, 640), "kitti"),
    "DHRNet_KITTI_HR": (4, 5, 5, 1e-5, (320, 1024), "kitti"),
    "DHRNet_CS": (6, 15, 10, 1e-4, (192, 512), "cityscapes"),
}


@pytest.mark.parametrize("name", sorted(OFFICIAL))
def test_official_depth_settings(name):
  c = depth.get_config(name)
  batch, epochs, decay, lr, size, data = OFFICIAL[name]
  assert (c.data.batch_size, c.optim.num_epochs, tuple(c.optim.decay_epochs),
          c.optim.lr) == (batch, epochs, (decay,), lr)
  assert (c.data.height, c.data.width) == size and c.data.name == data
  assert c.teacher.size == "large" and c.teacher.eval_size == "small"
  assert c.loss.use_affine and c.loss.lamda == 0.2 and c.optim.encoder_double_update
  # The networks build at the setting's size (Lite-Mono: its dilation schedule).
  nets = mono_vifi.Networks.build(
      c.model.backbone, height=c.data.height, width=c.data.width, vfi_size=c.teacher.size)
  assert nets.backbone is backbones.get_backbone(name.split("_")[0])


def test_depth_config_names():
  assert set(depth.VARIANTS) == set(OFFICIAL)
  with pytest.raises(ValueError, match="unknown depth config 'VGG_KITTI_MR'"):
    depth.get_config("VGG_KITTI_MR")


@pytest.mark.parametrize("module", ["synthetic_demo", "folder"])
def test_other_configs_load(module):
  c = importlib.import_module(f"configs.{module}").get_config()
  assert c.data.height % 32 == 0 and c.data.width % 32 == 0 and c.data.batch_size > 0


@pytest.mark.parametrize("variant", vfi.VARIANTS)
def test_vfi_configs_load(variant):
  c = vfi.get_config(variant)
  assert c.model.size in ("large", "small")


def test_the_transfer_variants_differ_from_their_recipes_in_the_teacher_and_the_affine_branch():
  """configs/synthetic_demo.py:transfer and configs/folder.py:scratch_transfer are the from-scratch
  recipes with the teacher's official time reversal and without the affine branch, nothing else."""
  from configs import folder, synthetic_demo  # pylint: disable=import-outside-toplevel
  for base, variant in ((synthetic_demo.get_config(), synthetic_demo.get_config("transfer")),
                        (folder.get_config("scratch"), folder.get_config("scratch_transfer"))):
    a, b = cli.config_fields(base), cli.config_fields(variant)
    assert {k for k in a if a[k] != b[k]} == {"name", "teacher.pretrain_time_reversal",
                                              "loss.use_affine"}
    assert b["teacher.pretrain_time_reversal"] and not b["loss.use_affine"]
    assert b["name"] == a["name"] + "_transfer"
  with pytest.raises(ValueError, match="unknown synthetic_demo config 'transfers'"):
    synthetic_demo.get_config("transfers")


def test_folder_scratch_is_the_demo_recipe_on_a_folder_store():
  """configs/folder.py:scratch differs from the built-in demo only in its data and name."""
  from configs import folder, synthetic_demo  # pylint: disable=import-outside-toplevel
  flat = lambda c: cli.config_fields(c)
  scratch, demo = flat(folder.get_config("scratch")), flat(synthetic_demo.get_config())
  differ = {k for k in demo if scratch[k] != demo[k]}
  assert differ == {"name", "data.name", "data.num_workers"}, differ
  assert scratch["data.name"] == "folder" and scratch["teacher.pretrain"]
  assert not scratch["teacher.pretrain_time_reversal"]  # the from-scratch teacher (docs/demo.md)
  # The plain one is official: one phase, the Mono-ViFI objective at optim.lr.
  assert folder.get_config().phases.to_dict() == {"main": common.phase("mono_vifi").to_dict()}
  with pytest.raises(ValueError, match="unknown folder config 'scratchy'"):
    folder.get_config("scratchy")
