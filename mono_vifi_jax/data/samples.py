"""One sample of a frame store's triplet: decoded, flipped, resized, colour-jittered, affine view.

A sample is a dict of numpy arrays; ``data.batching`` stacks B of them on a new
leading axis. The keys below are given with that axis (B the per-host batch
size, H×W the network input size); a sample has the same shapes without B.

Training samples (``train_sample``, ``sample_from_draws``)
---------------------------------------------------------
* ``frames``: float32 ``[B, 3, H, W, 3]`` in [0, 1], frames ordered (−1, 0, +1),
  flipped but not colour-augmented (the reference's ``color``).
* ``frames_aug``: float32 ``[B, 3, H, W, 3]``, colour-jittered copies
  (``color_aug``); equal to ``frames`` where ``color_aug`` is False.
* ``K``: float32 ``[B, 3, 3]`` pixel intrinsics at H×W of the centre frame.
* ``inv_K``: float32 ``[B, 4, 4]``, ``np.linalg.pinv`` of ``[[K, 0], [0, 1]]``
  (``intrinsics.inverse_4x4``, as the reference dataset's ``inv_K``).
* ``flip``, ``color_aug``: bool ``[B]``, the two coin flips of each sample
  (the flip mirrors every native frame; K is unchanged, as in the reference).
* ``index``: int32 ``[B]`` triplet index of each sample in the split.
* ``depth``: float32 ``[B, H, W]`` ground truth of the centre frame, flipped
  with it and resized with PIL NEAREST (``depth_size="input"``), or
  ``[B, hd, wd]`` at the stored resolution zero-padded to the split's largest
  GT plus ``depth_hw`` int32 ``[B, 2]`` (``depth_size="native"``). Only when the
  split has ground truth.
* ``frames_virtual``: float32 ``[B, 2, H, W, 3]``, the exact frames halfway
  between frames −1 and 0 and between 0 and +1 (t − ½ and t + ½), flipped and
  resized as ``frames``. Only with ``virtual_frames`` (a ``VirtualFrameSource``,
  e.g. ``synthetic_tfds.VirtualFrames``: a video holds no such frames; not official).

With the affine view (``use_affine``, the default; docs/conventions.md §12, parameters,
Rc and masks from ``data.affine_params``), also:

* ``frames_affine``: float32 ``[B, 3, H, W, 3]``, the zoom-rotate-crop view of
  each native frame (LANCZOS ×ratio, PIL rotate +angle bilinear, crop W×H),
  not colour-augmented (``color_affine``).
* ``frame_affine_aug``: float32 ``[B, H, W, 3]``, the colour-jittered affine view
  of the centre frame (``color_aug_affine`` of frame 0).
* ``ratio``: float32 ``[B]`` zoom factor in [1.2, 2); ``angle``: float32 ``[B]``
  degrees, counter-clockwise; ``box``: int32 ``[B, 4]`` ``(x0, y0, w, h)`` in
  the H×W frame; ``crop_offset``: int32 ``[B, 2]`` ``(w0, h0)`` in the zoomed
  frame; ``Rc``: float32 ``[B, 3, 3]``; ``valid_mask_rec``, ``valid_mask_cons``:
  float32 ``[B, H, W, 1]`` in {0, 1}.

Evaluation samples (``eval_sample``): ``frames``, ``K``, ``index`` as above (no
augmentation) and, when the split has ground truth, ``depth`` ``[B, hd, wd]`` +
``depth_hw`` (native GT, zero-padded), and ``dynamic`` bool ``[B, hd, wd]`` (the
pixels that move, padded like ``depth``) where the records have such a mask (the
synthetic world's); ``data.batching.eval_batches`` adds ``_mask``.

Randomness
----------
Each training sample draws everything from ``default_rng([seed, epoch, triplet
index])`` in the reference's order: colour coin (p = 0.5), flip coin (p = 0.5),
the four affine uniforms (ratio, w0, h0, angle), then one ColorJitter draw per
augmented image (frames −1, 0, +1, then the affine centre frame;
docs/conventions.md §4), or a single draw shared by all four with
``shared_color_jitter``. ``draw_sample`` makes these draws (a ``SampleDraws``) and
``sample_from_draws`` applies them, so a sample can also be made from another
loader's draws (``experiments/parity_data.py`` replays the official loaders').
"""

import dataclasses
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
from PIL import Image

from mono_vifi_jax import intrinsics
from mono_vifi_jax.data import affine_params, augment
from mono_vifi_jax.data.errors import DataError
from mono_vifi_jax.data.frame_store import FrameSplit, read_triplet


Sample = Dict[str, np.ndarray]

# Network input sizes must be multiples of this (5 stride-2 stages).
SIZE_MULTIPLE = 32
DEPTH_SIZES = ("input", "native")
# The records of a triplet (prev, centre, next) -> the two native uint8 [h, w, 3]
# frames halfway between prev and centre and between centre and next.
VirtualFrameSource = Callable[[Sequence[Dict[str, np.ndarray]]], List[np.ndarray]]


def check_size(height: int, width: int) -> None:
  """Raises DataError unless H and W are positive multiples of 32."""
  for name, v in (("height", height), ("width", width)):
    if not isinstance(v, (int, np.integer)) or v <= 0 or v % SIZE_MULTIPLE:
      raise DataError(f"{name}={v!r}", f"the network input size must be a positive multiple of "
                      f"{SIZE_MULTIPLE}", "Use e.g. 640x192, 1024x320 or 512x192")


def _depth_of(ex, flip: bool) -> Optional[np.ndarray]:
  depth = np.asarray(ex.get("depth", np.zeros((0, 0), np.float32)), np.float32)
  if depth.size == 0:
    return None
  return augment.flip_lr(depth) if flip else depth


def _resize_depth_nearest(depth: np.ndarray, height: int, width: int) -> np.ndarray:
  if depth.shape == (height, width):
    return depth
  return np.asarray(Image.fromarray(depth, "F").resize((width, height), Image.NEAREST), np.float32)


def _pad_to_depth_shape(split: FrameSplit, array: np.ndarray, dtype) -> np.ndarray:
  """``array`` ``[h, w]`` zero-padded at the bottom and right to the split's ``depth_shape``."""
  out = np.zeros(tuple(int(v) for v in split.depth_shape), dtype)
  out[:array.shape[0], :array.shape[1]] = array
  return out


def _pad_depth(split: FrameSplit, depth: Optional[np.ndarray], t: int):
  if depth is None:
    raise DataError(f"{split.name} sample {t}", "the centre frame has no ground truth although the "
                    "split has", "Rebuild the store so every centre frame has depth")
  return _pad_to_depth_shape(split, depth, np.float32), np.array(depth.shape, np.int32)


@dataclasses.dataclass(frozen=True)
class SampleDraws:
  """Every random choice of one training sample (the reference's, in its order).

  Attributes:
    color_aug: the colour coin (the reference's ``random.random() > 0.5``).
    flip: the flip coin.
    affine_uniforms: ``[4]`` float64 U[0, 1) draws (ratio, w0, h0, angle) of
      ``affine_params.affine_params_from_uniforms``, or None without the affine view.
    jitters: one ``augment.ColorJitterParams`` per augmented image (frames −1,
      0, +1, then the affine centre frame when there is one); empty when
      ``color_aug`` is False.
  """
  color_aug: bool
  flip: bool
  affine_uniforms: Optional[np.ndarray]
  jitters: Sequence[augment.ColorJitterParams]


def draw_sample(rng: np.random.Generator, *, use_affine: bool = True,
                shared_color_jitter: bool = False) -> SampleDraws:
  """Draws one sample's ``SampleDraws`` from ``rng`` (colour coin, flip coin, affine, jitters).

  Args:
    rng: the sample's generator.
    use_affine: draw the four affine uniforms.
    shared_color_jitter: one ColorJitter draw for all images of the sample
      instead of the reference's independent draws.
  """
  do_color = bool(rng.random() > 0.5)
  do_flip = bool(rng.random() > 0.5)
  u = rng.random(4) if use_affine else None
  jitters = []
  if do_color:
    n = 3 + int(use_affine)
    jitters = ([augment.sample_color_jitter(rng)] * n if shared_color_jitter
               else [augment.sample_color_jitter(rng) for _ in range(n)])
  return SampleDraws(do_color, do_flip, u, tuple(jitters))


def train_sample(split: FrameSplit, t: int, *, seed: int, epoch: int, height: int, width: int,
                 use_affine: bool = True, shared_color_jitter: bool = False,
                 depth_size: str = "input",
                 virtual_frames: Optional[VirtualFrameSource] = None) -> Sample:
  """One augmented training sample (the keys of the module docstring, without B).

  Args:
    split: the split.
    t: triplet index.
    seed, epoch: with ``t``, the seed of this sample's generator.
    height, width: network input size.
    use_affine: add the affine view and its parameters.
    shared_color_jitter: one ColorJitter draw for all images of the sample
      instead of the reference's independent draws.
    depth_size: ``"input"`` or ``"native"`` (see the module docstring).
    virtual_frames: adds ``frames_virtual`` (see the module docstring); draws nothing.

  Returns:
    dict of numpy arrays.
  """
  draws = draw_sample(np.random.default_rng([int(seed), int(epoch), int(t)]),
                      use_affine=use_affine, shared_color_jitter=shared_color_jitter)
  return sample_from_draws(split, t, draws, height=height, width=width, depth_size=depth_size,
                           virtual_frames=virtual_frames)


def sample_from_draws(split: FrameSplit, t: int, draws: SampleDraws, *, height: int, width: int,
                      depth_size: str = "input",
                      virtual_frames: Optional[VirtualFrameSource] = None) -> Sample:
  """The training sample of triplet ``t`` made with the given random choices.

  ``train_sample`` is this with ``draw_sample``'s draws; given the reference
  loader's own draws it reproduces that loader's sample
  (``experiments/parity_data.py``).

  Args:
    split: the split.
    t: triplet index.
    draws: the sample's random choices (the affine view iff
      ``draws.affine_uniforms`` is not None).
    height, width: network input size.
    depth_size: ``"input"`` or ``"native"`` (see the module docstring).
    virtual_frames: adds ``frames_virtual`` (see the module docstring).

  Returns:
    dict of numpy arrays (the keys of the module docstring, without B).
  """
  use_affine = draws.affine_uniforms is not None
  n_aug = 3 + int(use_affine)
  if draws.color_aug and len(draws.jitters) != n_aug:
    raise ValueError(f"{len(draws.jitters)} ColorJitter draws for {n_aug} augmented images")
  params = (affine_params.affine_params_from_uniforms(np.asarray(draws.affine_uniforms)[None],
                                                     height, width) if use_affine else None)

  exs = read_triplet(split, t)
  natives = [Image.fromarray(np.asarray(ex["image"])) for ex in exs]
  if draws.flip:
    natives = [img.transpose(Image.FLIP_LEFT_RIGHT) for img in natives]
  frames = [augment.resize_lanczos(img, width, height) for img in natives]
  between = None
  if virtual_frames is not None:
    between = [Image.fromarray(np.asarray(v)) for v in virtual_frames(exs)]
    if draws.flip:
      between = [img.transpose(Image.FLIP_LEFT_RIGHT) for img in between]
    between = [augment.resize_lanczos(img, width, height) for img in between]
  to_jitter = list(frames)
  if use_affine:
    p = {k: v[0] for k, v in params.items()}
    views = [augment.affine_view(img, p["wr"], p["hr"], p["angle"], p["w0"], p["h0"], width, height)
             for img in natives]
    to_jitter.append(views[1])
  if draws.color_aug:
    jittered = [augment.apply_color_jitter(img, d) for img, d in zip(to_jitter, draws.jitters)]
  else:
    jittered = to_jitter

  K = intrinsics.to_pixels(np.asarray(exs[1]["K"], np.float32), height, width)
  if use_affine and not np.all(np.isfinite(K)):
    raise DataError(f"{split.name} sample {t}", "the frame has no intrinsics (K is not finite), "
                    "which the affine augmentation needs", "Train on a split with intrinsics "
                    "or pass use_affine=False")
  out = {
      "frames": np.stack([augment.to_float(f) for f in frames]),
      "frames_aug": np.stack([augment.to_float(f) for f in jittered[:3]]),
      "K": K,
      "inv_K": intrinsics.inverse_4x4(K),
      "flip": np.bool_(draws.flip),
      "color_aug": np.bool_(draws.color_aug),
      "index": np.int32(t),
  }
  if between is not None:
    out["frames_virtual"] = np.stack([augment.to_float(f) for f in between])
  if use_affine:
    out["frames_affine"] = np.stack([augment.to_float(v) for v in views])
    out["frame_affine_aug"] = augment.to_float(jittered[3])
    entries = affine_params.host_affine_entries(params, K[None], height, width)
    out.update({k: v[0] for k, v in entries.items()})
    out["crop_offset"] = np.array([p["w0"], p["h0"]], np.int32)
  if split.has_depth:
    depth = _depth_of(exs[1], draws.flip)
    if depth_size == "input":
      if depth is None:
        _pad_depth(split, depth, t)  # raises
      out["depth"] = _resize_depth_nearest(depth, height, width)
    else:
      out["depth"], out["depth_hw"] = _pad_depth(split, depth, t)
  return out


def eval_sample(split: FrameSplit, t: int, *, height: int, width: int) -> Sample:
  """One evaluation sample: resized frames, K and native GT; no randomness."""
  exs = read_triplet(split, t)
  frames = [augment.resize_lanczos(Image.fromarray(np.asarray(ex["image"])), width, height)
            for ex in exs]
  out = {
      "frames": np.stack([augment.to_float(f) for f in frames]),
      "K": intrinsics.to_pixels(np.asarray(exs[1]["K"], np.float32), height, width),
      "index": np.int32(t),
  }
  if split.has_depth:
    depth = _depth_of(exs[1], False)
    out["depth"], out["depth_hw"] = _pad_depth(split, depth, t)
    if "dynamic" in exs[1]:
      out["dynamic"] = _pad_dynamic(split, exs[1]["dynamic"], depth.shape, t)
  return out


def _pad_dynamic(split: FrameSplit, dynamic, shape, t: int) -> np.ndarray:
  """The centre record's ``dynamic`` mask, zero-padded (False) like its depth."""
  dynamic = np.asarray(dynamic, bool)
  if dynamic.shape != tuple(shape):
    raise DataError(f"{split.name} sample {t}", f"its 'dynamic' mask is {dynamic.shape} but "
                    f"its depth is {tuple(shape)}", "Rebuild the store with the masks at the "
                    "ground truth's size")
  return _pad_to_depth_shape(split, dynamic, bool)
