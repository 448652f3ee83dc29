"""Host-side image operations of the training input pipeline (PIL and numpy).

These replay the official data loader's PIL operations (docs/conventions.md §4, §8),
so the images match it bit for bit given the same random parameters:

* Resizes are PIL ``LANCZOS`` (the old ``Image.ANTIALIAS``) on uint8 RGB images.
* The horizontal flip is PIL's ``FLIP_LEFT_RIGHT`` of every native frame, done
  before any resize; the intrinsics are not changed.
* Colour jitter is torchvision's ``ColorJitter(brightness=(0.8, 1.2),
  contrast=(0.8, 1.2), saturation=(0.8, 1.2), hue=(-0.1, 0.1))`` on PIL images:
  four factors and a random order of the four operations, drawn anew for every
  image it is applied to (the official code calls one jitter object per image).
* The affine view is "resize the native frame to (wr, hr) with LANCZOS, rotate by
  +angle degrees (counter-clockwise on screen, about the centre, bilinear, black
  fill, same canvas), crop W×H at (w0, h0)".
* Images become float32 in [0, 1] as ``uint8 / 255`` (torchvision ``ToTensor``).

Randomness is never drawn here from a global state: callers pass a
``np.random.Generator``.
"""

import dataclasses
from typing import Tuple

import numpy as np
from PIL import Image, ImageEnhance

BRIGHTNESS = (0.8, 1.2)
CONTRAST = (0.8, 1.2)
SATURATION = (0.8, 1.2)
HUE = (-0.1, 0.1)

# Operation ids in torchvision's ColorJitter order.
OP_BRIGHTNESS, OP_CONTRAST, OP_SATURATION, OP_HUE = 0, 1, 2, 3


@dataclasses.dataclass(frozen=True)
class ColorJitterParams:
  """One draw of torchvision's ColorJitter.

  Attributes:
    order: permutation of the op ids (0 brightness, 1 contrast, 2 saturation,
      3 hue), applied left to right.
    brightness, contrast, saturation: multiplicative factors.
    hue: shift in [-0.5, 0.5] of the hue circle.
  """
  order: Tuple[int, int, int, int]
  brightness: float
  contrast: float
  saturation: float
  hue: float


def sample_color_jitter(rng: np.random.Generator) -> ColorJitterParams:
  """Draws ColorJitter parameters in torchvision's order (permutation, then b, c, s, h).

  Args:
    rng: numpy generator; consumes one permutation and four uniforms.

  Returns:
    the parameters.
  """
  order = tuple(int(i) for i in rng.permutation(4))
  b = float(rng.uniform(*BRIGHTNESS))
  c = float(rng.uniform(*CONTRAST))
  s = float(rng.uniform(*SATURATION))
  h = float(rng.uniform(*HUE))
  return ColorJitterParams(order, b, c, s, h)


def adjust_hue(img: Image.Image, hue: float) -> Image.Image:
  """torchvision's PIL ``adjust_hue``: shift the HSV hue channel with uint8 wrap-around.

  The shift is ``hue·255`` truncated towards zero and taken modulo 256, which is
  what torchvision's ``np.array(hue * 255).astype(np.uint8)`` gives on x86.

  Args:
    img: RGB PIL image.
    hue: in [-0.5, 0.5].

  Returns:
    RGB PIL image.
  """
  if not -0.5 <= hue <= 0.5:
    raise ValueError(f"hue shift {hue} is outside [-0.5, 0.5]")
  h, s, v = img.convert("HSV").split()
  shift = np.uint8(int(np.trunc(hue * 255.0)) % 256)
  h_arr = np.asarray(h, np.uint8) + shift  # uint8 addition wraps, as intended.
  return Image.merge("HSV", (Image.fromarray(h_arr, "L"), s, v)).convert(img.mode)


def apply_color_jitter(img: Image.Image, params: ColorJitterParams) -> Image.Image:
  """Applies one ColorJitter draw to an RGB PIL image (PIL ImageEnhance ops, as torchvision).

  Args:
    img: RGB PIL image.
    params: from ``sample_color_jitter``.

  Returns:
    RGB PIL image.
  """
  for op in params.order:
    if op == OP_BRIGHTNESS:
      img = ImageEnhance.Brightness(img).enhance(params.brightness)
    elif op == OP_CONTRAST:
      img = ImageEnhance.Contrast(img).enhance(params.contrast)
    elif op == OP_SATURATION:
      img = ImageEnhance.Color(img).enhance(params.saturation)
    else:
      img = adjust_hue(img, params.hue)
  return img


def resize_lanczos(img: Image.Image, width: int, height: int) -> Image.Image:
  """PIL LANCZOS resize to ``width × height`` (torchvision ``Resize`` with ANTIALIAS)."""
  if img.size == (width, height):
    # PIL returns a copy for a same-size resize; skipping it is exact.
    return img
  return img.resize((width, height), Image.LANCZOS)


def flip_lr(img: np.ndarray) -> np.ndarray:
  """Left-right flip of an ``[H, W, ...]`` array (PIL ``FLIP_LEFT_RIGHT``)."""
  return np.ascontiguousarray(img[:, ::-1])


def affine_view(native: Image.Image, wr: int, hr: int, angle_deg: float, w0: int, h0: int,
                width: int, height: int) -> Image.Image:
  """The zoom-rotate-crop view of a native frame (docs/conventions.md §12).

  Args:
    native: the (possibly flipped) native-resolution RGB PIL frame.
    wr, hr: zoomed size ``int(W·ratio)``, ``int(H·ratio)``.
    angle_deg: rotation in degrees, counter-clockwise on screen (the float64 value
      the reference hands to PIL, not the float32 copy).
    w0, h0: crop offset in the zoomed, rotated frame.
    width, height: network input size W, H.

  Returns:
    ``width × height`` RGB PIL image.
  """
  img = resize_lanczos(native, int(wr), int(hr))
  img = img.rotate(float(angle_deg), resample=Image.BILINEAR, expand=False)
  return img.crop((int(w0), int(h0), int(w0) + width, int(h0) + height))


def to_float(img) -> np.ndarray:
  """uint8 PIL image or array ``[H, W, C]`` → float32 in [0, 1] (``ToTensor``'s x / 255)."""
  arr = np.asarray(img)
  if arr.dtype != np.uint8:
    raise TypeError(f"expected a uint8 image, got {arr.dtype}")
  return arr.astype(np.float32) / np.float32(255.0)
