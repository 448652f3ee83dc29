"""Official-layout Lite-Mono and D-HRNet depth checkpoints convert exactly."""

import jax
import numpy as np
import pytest

from mono_vifi_jax import convert, weights
from mono_vifi_jax.models import backbones
from torch_ref import torch


def _random(template, seed):
  rng = np.random.default_rng(seed)
  return jax.tree_util.tree_map(lambda s: rng.standard_normal(s.shape).astype(np.float32), template)


def _state_dict(variables):
  return {k: torch.from_numpy(v) for k, v in weights.flax_to_torch(variables).items()}


@pytest.mark.parametrize("name", ["litemono", "dhrnet"])
def test_depth_checkpoint_of_other_backbones(name):
  b = backbones.get_backbone(name)
  enc = _random(b.encoder_template(), 0)
  dec = _random(b.decoder_template(), 1)
  fus = _random(convert.get_backbone(name).fusion(192, 640), 2)
  ckpt = {"encoder": _state_dict(enc), "encoder_mf": _state_dict(enc), "depth": _state_dict(dec),
          "depth_mf": _state_dict(dec), "fusion_module": _state_dict(fus), "height": 192,
          "width": 640}
  nets = convert.convert_depth_checkpoint(ckpt, backbone=name)
  assert sorted(nets) == ["depth", "depth_mf", "encoder", "fusion_module"]
  for got, want in ((nets["encoder"], enc), (nets["depth_mf"], dec), (nets["fusion_module"], fus)):
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
    for a, c in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
      np.testing.assert_array_equal(a, c)
  # Without --backbone the encoder's keys tell it; a wrong one is one line.
  assert convert.backbones_fitting(ckpt) == [name]
  assert convert.resolve_backbone(ckpt, None, "x.pth") == name
  with pytest.raises(weights.ConversionError,
                     match=rf"^x.pth: the encoder's keys fit --backbone {name}, not --backbone resnet18$"):
    convert.resolve_backbone(ckpt, "resnet18", "x.pth")
  # The official spelling of the backbone works too, and a wrong key is reported.
  del ckpt["depth"][next(iter(ckpt["depth"]))]
  with pytest.raises(weights.ConversionError, match="missing"):
    convert.convert_depth_checkpoint(ckpt, backbone={"litemono": "LiteMono", "dhrnet": "DHRNet"}[name])
