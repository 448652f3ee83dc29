"""The pose network: a 6-channel ResNet encoder and monodepth2's pose decoder.

Mono-ViFI keeps the two halves as separate networks with separate state dicts
(checkpoint entries ``pose_encoder``, keys ``encoder.*``, and ``pose``, keys
``net.*``), so they are separate Flax modules here with separate variables:

  feats = PoseEncoder().apply(enc_vars, concat([img_a, img_b], -1), train=...)
  axisangle, translation = PoseDecoder().apply(dec_vars, feats)
  T = geometry.transformation_from_parameters(axisangle[:, 0], translation[:, 0])

``train.py:predict_poses`` uses only the first of the two predicted transforms,
and builds the inverse from the same outputs with ``invert=True``.
"""

from typing import Any, Mapping, Optional, Sequence, Tuple, Union

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mono_vifi_jax.models.layers import Conv2d
from mono_vifi_jax.models.resnet import ResNetEncoder

Array = jax.Array

# The decoder's outputs are scaled down so that an untrained network starts
# near the identity motion.
POSE_SCALE = 0.01


class PoseEncoder(ResNetEncoder):
  """``ResNetEncoder`` over two frames stacked along channels: ``[B, H, W, 6]``.

  Both frames get the same scalar ``(x − 0.45) / 0.225`` normalisation.
  """
  num_input_images: int = 2


class PoseDecoder(nn.Module):
  """monodepth2's ``PoseDecoder(num_input_features=1)`` (``networks/posenet.py``).

  ``net.0``: 1×1 conv 512→256 + ReLU (the "squeeze"); ``net.1`` and ``net.2``:
  3×3 convs (stride 1, zero padding 1) 256→256, each + ReLU; ``net.3``: 1×1
  conv 256→6·F with no activation. The result is averaged over space,
  multiplied by 0.01 and split into F (axis-angle, translation) pairs. All
  convs have a bias and PyTorch's default init.

  Attributes:
    num_frames_to_predict_for: F, the number of transforms predicted (2 in
      Mono-ViFI, of which only the first is used).
    dtype: computation dtype (outputs are float32).
  """
  num_frames_to_predict_for: int = 2
  dtype: Optional[Any] = None

  @nn.compact
  def __call__(self, features: Union[Array, Sequence[Array]]) -> Tuple[Array, Array]:
    """Predicts relative camera motions.

    Args:
      features: the pose encoder's feature list (only the last, ``[B, h, w,
        512]``, is used) or that last feature map itself.

    Returns:
      ``(axisangle, translation)``, each ``[B, F, 3]`` float32: axis-angle
      rotation in radians and translation in the network's (unscaled) units.
      PyTorch returns ``[B, F, 1, 3]``; the singleton axis is dropped.
    """
    x = features[-1] if isinstance(features, (list, tuple)) else features
    x = nn.relu(Conv2d(256, 1, dtype=self.dtype, name="net.0")(x))
    x = nn.relu(Conv2d(256, 3, padding=1, dtype=self.dtype, name="net.1")(x))
    x = nn.relu(Conv2d(256, 3, padding=1, dtype=self.dtype, name="net.2")(x))
    x = Conv2d(6 * self.num_frames_to_predict_for, 1, dtype=self.dtype, name="net.3")(x)
    # PyTorch averages over width, then height: keep the same summation order.
    out = POSE_SCALE * jnp.mean(jnp.mean(x.astype(jnp.float32), axis=2), axis=1)
    out = out.reshape(out.shape[0], self.num_frames_to_predict_for, 6)
    return out[..., :3], out[..., 3:]


def constant_motion_params(params: Mapping[str, Any], translation: Sequence[float], *,
                           keep_kernel: bool = False):
  """PoseDecoder ``params`` whose output is one fixed motion, whatever the input.

  The last conv (``net.3``) gets a zero kernel and the bias that makes every
  predicted transform "no rotation, ``translation``"; the other layers are kept.
  With ``keep_kernel`` the last conv keeps its kernel, so the output is that
  motion plus the untrained decoder's input-dependent term (and the layers
  before it get a gradient from the first step).
  Not in the official code (its decoder starts from PyTorch's default init):
  ``config.model.init_pose_translation`` uses it to start a from-scratch run from a
  motion prior, e.g. a camera driving forward (README, "The built-in demo").

  Args:
    params: the decoder's ``params`` (``{"net.0": ..., "net.3": {"kernel",
      "bias"}}``).
    translation: ``(tx, ty, tz)`` of the target→source transform returned
      *without* inversion, in the network's units (camera axes x right, y down,
      z forward): a camera moving forward between the two input frames is
      ``(0, 0, -s)``.
    keep_kernel: keep ``net.3``'s kernel instead of zeroing it.

  Returns:
    A new params dict (``params`` is not modified).
  """
  last = params["net.3"]
  frames = last["bias"].shape[0] // 6
  motion = np.concatenate([np.zeros(3), np.asarray(translation, np.float64)]) / POSE_SCALE
  bias = jnp.asarray(np.tile(motion, frames), last["bias"].dtype)
  kernel = last["kernel"] if keep_kernel else jnp.zeros_like(last["kernel"])
  return {**params, "net.3": {"kernel": kernel, "bias": bias}}
