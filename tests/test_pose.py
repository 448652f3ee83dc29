"""PoseDecoder against a PyTorch monodepth2 pose decoder written from primitives.

The reference (torch_modules.TPoseDecoder) keeps posenet's ``net`` ModuleList,
so its state dict has Mono-ViFI's ``pose`` key layout. The pose encoder is
``ResNetEncoder`` with two input images, whose PyTorch parity (train and eval)
is tested in test_resnet.py. Errors are relative: max|jax − torch| / max|torch|.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from torch_modules import TPoseDecoder, assert_state_dict_equal, state_dict_np
from torch_ref import max_rel_err, to_nhwc, torch

from mono_vifi_jax import geometry, weights
from mono_vifi_jax.data import synthetic
from mono_vifi_jax.models import pretrained
from mono_vifi_jax.models.pose import POSE_SCALE, PoseDecoder, PoseEncoder, constant_motion_params
from mono_vifi_jax.models.resnet import ResNetEncoder

B, H, W = 2, 64, 192
REL_TOL = 1e-5
NUM_FRAMES = 2


def decoder_template():
  f4 = jax.ShapeDtypeStruct((1, 2, 6, 512), jnp.float32)
  return jax.eval_shape(lambda f: PoseDecoder().init(jax.random.PRNGKey(0), f), f4)


@functools.cache
def jitted_decoder():
  return jax.jit(PoseDecoder().apply)


def test_decoder_matches_torch():
  torch.manual_seed(0)
  model = TPoseDecoder(NUM_FRAMES)
  g = torch.Generator().manual_seed(1)
  f4 = torch.rand(B, 512, H // 32, W // 32, generator=g)
  with torch.no_grad():
    want_aa, want_t = model(f4)
  variables = weights.torch_to_flax(model.state_dict(), decoder_template(), what="pose")
  features = [None] * 4 + [jnp.asarray(to_nhwc(f4))]  # Only the last feature is read.
  aa, t = jitted_decoder()(variables, features)
  assert aa.shape == t.shape == (B, NUM_FRAMES, 3)
  assert aa.dtype == t.dtype == jnp.float32
  assert max_rel_err(aa, want_aa[:, :, 0].numpy()) <= REL_TOL
  assert max_rel_err(t, want_t[:, :, 0].numpy()) <= REL_TOL
  # A bare feature map works as well as the encoder's list.
  aa2, t2 = jitted_decoder()(variables, features[-1])
  np.testing.assert_array_equal(aa2, aa)
  np.testing.assert_array_equal(t2, t)


@pytest.mark.parametrize("layer", [0, 1, 2, 3])
def test_decoder_relu_placement(layer):
  """net.0-2 end in a ReLU, net.3 does not.

  All weights are zero except a bias of −1 on ``net.<layer>``, a kernel of −1s
  on the next conv and kernels of +1s after that: a ReLU at ``layer`` clips the
  −1 to 0 and the output is exactly zero; without one the next conv turns it
  positive, which the later ReLUs pass on.
  """
  variables = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), decoder_template())
  params = variables["params"]
  params[f"net.{layer}"]["bias"] = -np.ones_like(params[f"net.{layer}"]["bias"])
  for j in range(layer + 1, 4):
    sign = -1.0 if j == layer + 1 else 1.0
    params[f"net.{j}"]["kernel"] = np.full_like(params[f"net.{j}"]["kernel"], sign)
  aa, t = jitted_decoder()(variables, jnp.ones((B, 2, 6, 512)))
  out = np.concatenate([aa, t], -1)
  if layer < 3:
    np.testing.assert_array_equal(out, 0.0)
  else:
    np.testing.assert_allclose(out, -0.01, rtol=1e-6)


def test_decoder_keys_round_trip_and_count():
  torch.manual_seed(0)
  sd = state_dict_np(TPoseDecoder(NUM_FRAMES))
  assert set(sd) == {f"net.{i}.{leaf}" for i in range(4) for leaf in ("weight", "bias")}
  back = weights.flax_to_torch(weights.torch_to_flax(sd, decoder_template()))
  assert_state_dict_equal(back, sd)
  count = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(decoder_template()))
  assert count == sum(v.size for v in sd.values()) == 1_314_572


def test_pose_encoder_is_the_two_image_resnet():
  assert PoseEncoder().num_input_images == 2
  template = pretrained.encoder_template(18, 2)
  x = jax.ShapeDtypeStruct((1, 64, 64, 6), jnp.float32)
  pose_template = jax.eval_shape(
      lambda inp: PoseEncoder().init(jax.random.PRNGKey(0), inp, train=False), x)
  assert jax.tree_util.tree_structure(pose_template) == jax.tree_util.tree_structure(template)
  assert pose_template["params"]["encoder"]["conv1"]["kernel"].shape == (7, 7, 6, 64)
  with pytest.raises(ValueError, match="expected 6 input channels"):
    jax.eval_shape(lambda inp: PoseEncoder().init(jax.random.PRNGKey(0), inp, train=False),
                   jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32))
  assert isinstance(PoseEncoder(), ResNetEncoder)


def test_pose_pipeline_gives_inverse_transforms():
  """Encoder -> decoder -> geometry, as train.py:predict_poses composes them."""
  k_enc, k_dec, k_img = jax.random.split(jax.random.PRNGKey(0), 3)
  imgs = jax.random.uniform(k_img, (2, B, 64, 64, 3))

  @jax.jit
  def run(imgs):
    x = jnp.concatenate([imgs[0], imgs[1]], -1)
    enc_vars = PoseEncoder().init(k_enc, x, train=False)
    feats = PoseEncoder().apply(enc_vars, x, train=False)
    dec_vars = PoseDecoder().init(k_dec, feats)
    aa, t = PoseDecoder().apply(dec_vars, feats)
    # Make the motion non-trivial: an untrained decoder outputs ~1e-3.
    aa, t = 100.0 * aa[:, 0], 100.0 * t[:, 0]
    return (geometry.transformation_from_parameters(aa, t, invert=False),
            geometry.transformation_from_parameters(aa, t, invert=True))

  fwd, inv = run(imgs)
  assert fwd.shape == inv.shape == (B, 4, 4)
  assert float(jnp.max(jnp.abs(fwd - jnp.eye(4)))) > 1e-3
  np.testing.assert_allclose(np.asarray(fwd @ inv), np.broadcast_to(np.eye(4), (B, 4, 4)),
                             atol=1e-5)


def test_constant_motion_params_give_that_motion_for_any_input():
  variables = PoseDecoder().init(jax.random.PRNGKey(0), jnp.zeros((1, 2, 6, 512)))
  translation = (0.003, -0.001, -0.02)
  params = constant_motion_params(variables["params"], translation)
  for name in ("net.0", "net.1", "net.2"):  # only the last conv changes
    for leaf in ("kernel", "bias"):
      np.testing.assert_array_equal(params[name][leaf], variables["params"][name][leaf])
  assert np.any(variables["params"]["net.3"]["kernel"] != 0)  # the input is not modified
  feats = jax.random.normal(jax.random.PRNGKey(1), (B, 2, 6, 512))
  aa, t = jitted_decoder()({"params": params}, feats)
  assert aa.shape == t.shape == (B, NUM_FRAMES, 3)
  np.testing.assert_array_equal(aa, 0.0)
  np.testing.assert_allclose(t, np.broadcast_to(translation, (B, NUM_FRAMES, 3)), rtol=1e-6)


def test_keep_kernel_adds_the_motion_to_the_untrained_output():
  variables = PoseDecoder().init(jax.random.PRNGKey(0), jnp.zeros((1, 2, 6, 512)))
  translation = (0.003, -0.001, -0.02)
  params = constant_motion_params(variables["params"], translation, keep_kernel=True)
  np.testing.assert_array_equal(params["net.3"]["kernel"], variables["params"]["net.3"]["kernel"])
  feats = jax.random.normal(jax.random.PRNGKey(1), (B, 2, 6, 512))
  aa0, t0 = jitted_decoder()(variables, feats)
  aa, t = jitted_decoder()({"params": params}, feats)
  # The bias's share of the spatial mean is the bias itself: swapping biases shifts the output
  # by (new − old bias) · POSE_SCALE.
  old = POSE_SCALE * np.asarray(variables["params"]["net.3"]["bias"]).reshape(NUM_FRAMES, 6)
  np.testing.assert_allclose(t, t0 - old[:, 3:] + np.asarray(translation), atol=1e-6)
  np.testing.assert_allclose(aa, aa0 - old[:, :3], atol=1e-6)
  assert float(np.std(np.asarray(t)[:, 0, 2])) > 0  # the output still depends on the input


def test_forward_driving_is_negative_tz_in_the_decoder_convention():
  """The convention of ``constant_motion_params``, checked on the synthetic world.

  For the pair (target, next) the decoder's un-inverted output is the
  target→next transform, ``X_next = T @ X_target``; a camera driving forward
  sees every point come closer, so ``tz < 0``, about minus the speed.
  """
  scene = synthetic.make_scene(0)
  target, nxt = synthetic.camera_pose(scene, 10.0), synthetic.camera_pose(scene, 11.0)
  t_target_to_next = np.linalg.inv(nxt) @ target  # camera-to-world poses
  tx, ty, tz = t_target_to_next[:3, 3]
  assert tz < 0 and abs(tz + scene.speed) < 0.05 * scene.speed
  assert abs(tx) < 0.1 * scene.speed and abs(ty) < 0.1 * scene.speed
