"""ResNetEncoder against a PyTorch ResNet18 written with torchvision's names.

The reference (torch_modules.TResNetEncoder) is built from torch.nn primitives
with torchvision's attribute names (``conv1``, ``bn1``,
``layer1.0.downsample.1``, ``fc``) inside an ``encoder`` attribute, as
Mono-ViFI's depth and pose encoders hold it, so its state dict has the
checkpoint's key layout. Errors are relative to the
largest magnitude of the reference output: max|jax − torch| / max|torch|.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from torch_modules import TResNetEncoder, rand_images, random_batchnorm, state_dict_np
from torch_ref import max_rel_err, to_nhwc, torch

from mono_vifi_jax import weights
from mono_vifi_jax.models import pretrained
from mono_vifi_jax.models.resnet import ResNetEncoder

B, H, W = 2, 64, 192
REL_TOL = 1e-5
# torchvision resnet18 has 11,689,512 parameters; fc (512·1000 + 1000) is not built.
RESNET18_PARAMS = 11_689_512 - 513_000
FEATURE_SHAPES = [(B, H // 2, W // 2, 64), (B, H // 4, W // 4, 64), (B, H // 8, W // 8, 128),
                  (B, H // 16, W // 16, 256), (B, H // 32, W // 32, 512)]


# --- PyTorch reference --------------------------------------------------------


def make_torch_encoder(num_input_images, seed=0):
  """A reference encoder with random convs and random BN affine + running stats."""
  torch.manual_seed(seed)
  return random_batchnorm(TResNetEncoder(num_input_images), kaiming_convs=True)


def torch_images(num_input_images, seed=1):
  return rand_images(B, H, W, seed, channels=3 * num_input_images)


# --- Flax side ----------------------------------------------------------------


@functools.cache
def jitted_apply(num_input_images, train):
  model = ResNetEncoder(num_input_images=num_input_images)
  if train:
    return jax.jit(lambda v, x: model.apply(v, x, train=True, mutable=["batch_stats"]))
  return jax.jit(lambda v, x: model.apply(v, x, train=False))


def convert(sd, num_input_images):
  return pretrained.resnet_encoder_from_torch(sd, num_input_images=num_input_images)


# --- tests --------------------------------------------------------------------


@pytest.mark.parametrize("num_input_images", [1, 2])
def test_eval_matches_torch(num_input_images):
  model = make_torch_encoder(num_input_images).eval()
  variables = convert(model.state_dict(), num_input_images)
  x = torch_images(num_input_images)
  with torch.no_grad():
    want = [to_nhwc(f) for f in model(x)]
  got = jitted_apply(num_input_images, False)(variables, jnp.asarray(to_nhwc(x)))
  assert [g.shape for g in got] == FEATURE_SHAPES
  errs = [max_rel_err(g, w) for g, w in zip(got, want)]
  assert max(errs) <= REL_TOL, errs


@pytest.mark.parametrize("num_input_images", [1, 2])
def test_train_matches_torch_including_running_stats(num_input_images):
  model = make_torch_encoder(num_input_images).train()
  variables = convert(model.state_dict(), num_input_images)
  x = torch_images(num_input_images)
  with torch.no_grad():
    want = [to_nhwc(f) for f in model(x)]  # Updates the running stats in place.
  got, updates = jitted_apply(num_input_images, True)(variables, jnp.asarray(to_nhwc(x)))
  errs = [max_rel_err(g, w) for g, w in zip(got, want)]
  assert max(errs) <= REL_TOL, errs

  old_sd = state_dict_np(make_torch_encoder(num_input_images))
  new_sd = state_dict_np(model)
  stats = weights.flax_to_torch({"batch_stats": updates["batch_stats"]})
  assert len(stats) == 40  # running_mean and running_var of 20 BatchNorms.
  for key, value in stats.items():
    assert key.endswith(("running_mean", "running_var"))
    assert not np.allclose(value, old_sd[key]), key  # The update did happen.
    assert max_rel_err(value, new_sd[key]) <= REL_TOL, key
  # Parameters are not touched by a forward pass.
  assert set(updates) == {"batch_stats"}


def test_running_var_update_uses_unbiased_variance():
  """On the stem BN the update must use var·n/(n−1), n = B·H/2·W/2 samples."""
  model = make_torch_encoder(1)
  variables = convert(model.state_dict(), 1)
  _, updates = jitted_apply(1, True)(variables, jnp.asarray(to_nhwc(torch_images(1))))
  with torch.no_grad():
    e = model.encoder
    pre = e.conv1((torch_images(1) - 0.45) / 0.225)
  n = pre.shape[0] * pre.shape[2] * pre.shape[3]
  unbiased = pre.var(dim=(0, 2, 3), unbiased=True).numpy()
  old = model.encoder.bn1.running_var.numpy()
  want = 0.9 * old + 0.1 * unbiased
  got = np.asarray(updates["batch_stats"]["encoder"]["bn1"]["var"])
  assert n > 1
  assert max_rel_err(got, want) <= REL_TOL


def test_state_dict_round_trip():
  sd = state_dict_np(make_torch_encoder(1))
  variables = convert(sd, 1)
  back = weights.flax_to_torch(variables)
  kept = {k: v for k, v in sd.items()
          if not k.startswith("encoder.fc.") and not k.endswith("num_batches_tracked")}
  assert set(back) == set(kept)
  assert len(kept) == 100  # 20 convs + 20 BNs × 4 tensors.
  for k, v in kept.items():
    assert back[k].dtype == np.float32
    np.testing.assert_array_equal(back[k], v, err_msg=k)


def test_conversion_error_lists_all_bad_keys():
  sd = state_dict_np(make_torch_encoder(1))
  del sd["encoder.layer3.1.bn2.running_var"]
  sd["encoder.layer5.0.conv1.weight"] = np.zeros((8, 8, 3, 3), np.float32)
  sd["encoder.layer2.0.downsample.0.weight"] = np.zeros((128, 64, 3, 3), np.float32)
  with pytest.raises(weights.ConversionError) as info:
    convert(sd, 1)
  sections = error_sections(str(info.value))
  assert "encoder.layer3.1.bn2.running_var" in sections["missing keys"]
  assert sections["unexpected keys"] == ["encoder.layer5.0.conv1.weight"]
  assert len(sections["mis-shaped keys"]) == 1
  assert sections["mis-shaped keys"][0].startswith("encoder.layer2.0.downsample.0.weight: ")


def error_sections(msg):
  """{"missing keys": [...], "unexpected keys": [...], "mis-shaped keys": [...]}."""
  sections, current = {}, None
  for line in msg.splitlines()[1:]:
    if line.startswith("    "):
      sections[current].append(line.strip())
    else:
      current = line.strip().split(" ", 1)[1].rstrip(":")
      sections[current] = []
  return sections


def test_imagenet_six_channel_rule():
  torchvision_sd = state_dict_np(make_torch_encoder(1).encoder)  # No "encoder." prefix.
  assert "fc.weight" in torchvision_sd and "conv1.weight" in torchvision_sd
  v1 = pretrained.imagenet_resnet18_to_encoder(torchvision_sd, num_input_images=1)
  v2 = pretrained.imagenet_resnet18_to_encoder(torchvision_sd, num_input_images=2)
  w = torchvision_sd["conv1.weight"]
  k2 = v2["params"]["encoder"]["conv1"]["kernel"]
  assert k2.shape == (7, 7, 6, 64)
  np.testing.assert_array_equal(k2, (np.concatenate([w, w], 1) / 2).transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(v1["params"]["encoder"]["conv1"]["kernel"], w.transpose(2, 3, 1, 0))
  # Everything but conv1 is shared.
  flat1 = weights.flax_to_torch(v1)
  flat2 = weights.flax_to_torch(v2)
  assert set(flat1) == set(flat2)
  for k in flat1:
    if k != "encoder.conv1.weight":
      np.testing.assert_array_equal(flat1[k], flat2[k], err_msg=k)
  # Behaviour: two identical frames through the 2-image encoder = one frame
  # through the 1-image encoder.
  x = jnp.asarray(to_nhwc(torch_images(1)))
  f1 = jitted_apply(1, False)(v1, x)
  f2 = jitted_apply(2, False)(v2, jnp.concatenate([x, x], -1))
  errs = [max_rel_err(a, b) for a, b in zip(f2, f1)]
  assert max(errs) <= REL_TOL, errs


def test_parameter_counts():
  for n, extra in ((1, 0), (2, 64 * 3 * 7 * 7)):
    template = pretrained.encoder_template(18, n)
    count = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(template["params"]))
    assert count == RESNET18_PARAMS + extra
    torch_count = sum(p.numel() for name, p in TResNetEncoder(n).named_parameters()
                      if not name.startswith("encoder.fc."))
    assert count == torch_count
    stats = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(template["batch_stats"]))
    assert stats == 2 * 4800  # Mean and var over the 4,800 BatchNorm channels.
  assert RESNET18_PARAMS == 11_176_512


def test_from_scratch_init_is_torchvision():
  model = ResNetEncoder()
  variables = jax.jit(lambda k, x: model.init(k, x, train=False))(
      jax.random.PRNGKey(0), jnp.zeros((1, 32, 32, 3)))
  enc = variables["params"]["encoder"]
  kernel = np.asarray(enc["layer4.1"]["conv2"]["kernel"])  # 2.4M samples.
  assert abs(kernel.std() / np.sqrt(2.0 / (3 * 3 * 512)) - 1) < 0.01
  assert abs(kernel.mean()) < 0.01 * kernel.std()
  stem = np.asarray(enc["conv1"]["kernel"])
  assert abs(stem.std() / np.sqrt(2.0 / (7 * 7 * 64)) - 1) < 0.05
  assert "bias" not in enc["conv1"]
  for leaf_path, value in jax.tree_util.tree_leaves_with_path(variables):
    name = jax.tree_util.keystr(leaf_path)
    if "bn" in name or "downsample.1" in name:
      want = 0.0 if name.endswith(("['bias']", "['mean']")) else 1.0
      np.testing.assert_array_equal(np.asarray(value), want, err_msg=name)


def test_rejects_wrong_channel_count():
  with pytest.raises(ValueError, match="expected 6 input channels"):
    jax.eval_shape(lambda x: ResNetEncoder(num_input_images=2).init(
        jax.random.PRNGKey(0), x, train=False), jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32))
  with pytest.raises(ValueError, match="num_layers"):
    jax.eval_shape(lambda x: ResNetEncoder(num_layers=50).init(
        jax.random.PRNGKey(0), x, train=False), jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32))
