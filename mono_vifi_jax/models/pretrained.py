"""PyTorch ResNet weights -> Flax variables of ``ResNetEncoder``.

Two sources:

* Mono-ViFI state dicts of a ResNet encoder (checkpoint entries ``encoder``,
  ``encoder_mf`` and ``pose_encoder``): keys ``encoder.<torchvision name>``,
  read by ``resnet_encoder_from_torch``.
* torchvision's ImageNet ``resnet18`` weights (keys without a prefix), the
  initialisation of ``weights_init=pretrained`` runs, read by
  ``imagenet_resnet18_to_encoder``. For a multi-image (pose) encoder the 3-channel
  ``conv1`` kernel is tiled ``n`` times along its input channels and divided by
  ``n`` (``networks/posenet.py:resnet_multiimage_input``), so that ``n`` identical
  input frames give the single-image response.

Both drop the unused classifier ``fc.*`` and BatchNorm's ``num_batches_tracked``;
every other key must fit the model exactly (``weights.ConversionError``
otherwise).
"""

from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from mono_vifi_jax import weights
from mono_vifi_jax.models.resnet import ResNetEncoder

# Skipped keys, relative to the Mono-ViFI module (``encoder.fc.weight``, ...).
RESNET_IGNORE = weights.DEFAULT_IGNORE + (r"^encoder\.fc\.",)
# Any multiple of 32 works: the template only fixes parameter shapes.
_TEMPLATE_SIZE = 64


def encoder_template(num_layers: int = 18, num_input_images: int = 1) -> Mapping[str, Any]:
  """Abstract (shape-only) variables of ``ResNetEncoder``, without running it."""
  model = ResNetEncoder(num_layers=num_layers, num_input_images=num_input_images)
  x = jax.ShapeDtypeStruct((1, _TEMPLATE_SIZE, _TEMPLATE_SIZE, 3 * num_input_images), jnp.float32)
  return jax.eval_shape(lambda inp: model.init(jax.random.PRNGKey(0), inp, train=False), x)


def resnet_encoder_from_torch(state_dict: Mapping[str, Any], num_layers: int = 18,
                              num_input_images: int = 1, prefix: str = "",
                              what: str = "ResNet encoder") -> weights.Variables:
  """Converts a Mono-ViFI ResNet encoder state dict (keys ``encoder.*``).

  Args:
    state_dict: ``{key: tensor or array}``, e.g. ``ckpt["encoder"]`` or
      ``ckpt["pose_encoder"]``.
    num_layers: 18 or 34.
    num_input_images: 1 for the depth encoder, 2 for the pose encoder.
    prefix: stripped from the keys first (e.g. ``"module."``).
    what: name used in error messages.

  Returns:
    ``{"params": ..., "batch_stats": ...}`` for ``ResNetEncoder`` (numpy float32).
  """
  return weights.torch_to_flax(state_dict, encoder_template(num_layers, num_input_images),
                               ignore=RESNET_IGNORE, prefix=prefix, what=what)


def imagenet_resnet18_to_encoder(torchvision_state_dict: Mapping[str, Any],
                                 num_input_images: int = 1) -> weights.Variables:
  """Initialises a ResNet18 ``ResNetEncoder`` from torchvision ImageNet weights.

  Args:
    torchvision_state_dict: ``torchvision.models.resnet18(...).state_dict()``
      (keys ``conv1.weight``, ``layer1.0.bn1.running_mean``, ``fc.bias``, ...).
    num_input_images: number of stacked RGB inputs; for ``n > 1`` the
      ``conv1`` kernel ``[64, 3, 7, 7]`` becomes ``concat([w] * n, 1) / n``.

  Returns:
    Flax variables for ``ResNetEncoder(18, num_input_images)``.
  """
  sd = {f"encoder.{k}": weights.to_numpy(v) for k, v in torchvision_state_dict.items()}
  if num_input_images > 1 and "encoder.conv1.weight" in sd:
    w = sd["encoder.conv1.weight"]
    sd["encoder.conv1.weight"] = np.concatenate([w] * num_input_images, axis=1) / np.float32(
        num_input_images)
  return resnet_encoder_from_torch(sd, 18, num_input_images, what="torchvision resnet18")
