"""Every config file loads, and the official depth settings match the reference table."""

import importlib

import pytest

from configs import depth, vfi
from mono_vifi_jax import mono_vifi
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
  assert (c.batch_size, c.num_epochs, tuple(c.decay_epochs), c.lr) == (batch, epochs, (decay,), lr)
  assert (c.height, c.width) == size and c.dataset.name == data
  assert c.vfi_size == "large" and c.eval_vfi_size == "small"
  assert c.use_affine and c.lamda == 0.2 and c.encoder_double_update
  # The networks build at the setting's size (Lite-Mono: its dilation schedule).
  nets = mono_vifi.Networks.build(c.backbone, height=c.height, width=c.width, vfi_size=c.vfi_size)
  assert nets.backbone is backbones.get_backbone(name.split("_")[0])


def test_depth_config_names():
  assert set(depth.VARIANTS) == set(OFFICIAL)
  with pytest.raises(ValueError, match="unknown depth config 'VGG_KITTI_MR'"):
    depth.get_config("VGG_KITTI_MR")


@pytest.mark.parametrize("module", ["synthetic_demo", "folder"])
def test_other_configs_load(module):
  c = importlib.import_module(f"configs.{module}").get_config()
  assert c.height % 32 == 0 and c.width % 32 == 0 and c.batch_size > 0


@pytest.mark.parametrize("variant", vfi.VARIANTS)
def test_vfi_configs_load(variant):
  c = vfi.get_config(variant)
  assert c.vfi_size in ("large", "small")


def test_folder_scratch_is_the_demo_recipe_on_a_folder_store():
  """configs/folder.py:scratch differs from the built-in demo only in its data and name."""
  from configs import folder, synthetic_demo  # pylint: disable=import-outside-toplevel
  scratch, demo = folder.get_config("scratch").to_dict(), synthetic_demo.get_config().to_dict()
  differ = {k for k in demo if scratch[k] != demo[k]}
  assert differ == {"name", "dataset", "num_workers"}, differ
  assert scratch["dataset"]["name"] == "folder" and scratch["pretrain_vfi"]
  assert folder.get_config().to_dict()["warmup_monocular_steps"] == 0  # the plain one is official
  with pytest.raises(ValueError, match="unknown folder config 'scratchy'"):
    folder.get_config("scratchy")
