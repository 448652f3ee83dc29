"""The generic state-dict converter: round trips and strict error reporting."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mono_vifi_jax import weights
from mono_vifi_jax.models import layers as L
from torch_ref import torch


class _Net(nn.Module):
  """A module tree named like a small PyTorch model (incl. dotted names)."""

  @nn.compact
  def __call__(self, x, *, train=False):
    x = L.Conv2d(4, 3, padding=1, use_bias=False, name="conv1")(x)
    x = L.BatchNorm(use_running_average=not train, name="bn1")(x)
    x = L.ConvBlock(5, name="decoder.0")(x)
    x = L.ConvTranspose2d(3, name="up")(x)
    x = L.PReLU(name="act")(x)
    return nn.Dense(2, name="fc")(x.mean((1, 2)))


class _TorchNet(torch.nn.Module):

  def __init__(self):
    super().__init__()
    self.conv1 = torch.nn.Conv2d(3, 4, 3, padding=1, bias=False)
    self.bn1 = torch.nn.BatchNorm2d(4)
    block = torch.nn.Module()
    block.conv = torch.nn.Module()
    block.conv.conv = torch.nn.Conv2d(4, 5, 3)
    self.decoder = torch.nn.ModuleList([block])
    self.up = torch.nn.ConvTranspose2d(5, 3, 4, 2, 1)
    self.act = torch.nn.PReLU(3)
    self.fc = torch.nn.Linear(3, 2)


def _template():
  return _Net().init(jax.random.PRNGKey(0), jnp.ones((1, 8, 8, 3)))


def test_round_trip_and_layouts():
  sd = {k: v.numpy() for k, v in _TorchNet().state_dict().items()}
  variables = weights.torch_to_flax(sd, _template())
  p = variables["params"]
  assert p["conv1"]["kernel"].shape == (3, 3, 3, 4)
  np.testing.assert_array_equal(p["conv1"]["kernel"][1, 2, 0, 3], sd["conv1.weight"][3, 0, 1, 2])
  assert p["up"]["transpose_kernel"].shape == (4, 4, 5, 3)
  np.testing.assert_array_equal(p["up"]["transpose_kernel"][0, 3, 4, 2], sd["up.weight"][4, 2, 0, 3])
  np.testing.assert_array_equal(p["fc"]["kernel"], sd["fc.weight"].T)
  np.testing.assert_array_equal(p["act"]["alpha"], sd["act.weight"])
  assert "decoder.0" in p and p["decoder.0"]["conv"]["conv"]["kernel"].shape == (3, 3, 4, 5)
  np.testing.assert_array_equal(variables["batch_stats"]["bn1"]["var"], sd["bn1.running_var"])
  back = weights.flax_to_torch(variables)
  expected = {k: v for k, v in sd.items() if not k.endswith("num_batches_tracked")}
  assert sorted(back) == sorted(expected)
  for k in expected:
    np.testing.assert_array_equal(back[k], expected[k])


def test_errors_list_every_bad_key():
  sd = {k: v.numpy() for k, v in _TorchNet().state_dict().items()}
  del sd["bn1.running_mean"]
  sd["extra.weight"] = np.zeros(3, np.float32)
  sd["fc.weight"] = np.zeros((2, 4), np.float32)
  with pytest.raises(weights.ConversionError) as err:
    weights.torch_to_flax(sd, _template(), what="my.pth")
  msg = str(err.value)
  assert "my.pth" in msg
  assert "1 missing keys" in msg and "bn1.running_mean" in msg
  assert "1 unexpected keys" in msg and "extra.weight" in msg
  assert "1 mis-shaped keys" in msg and "fc.weight" in msg


def test_prefix_and_ignore():
  sd = {"module." + k: v for k, v in _TorchNet().state_dict().items()}
  sd["module.head.weight"] = torch.zeros(3)
  variables = weights.torch_to_flax(sd, _template(), prefix="module.",
                                    ignore=weights.DEFAULT_IGNORE + (r"^head\.",))
  assert set(variables) == {"params", "batch_stats"}
