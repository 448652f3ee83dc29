"""The Mono-ViFI objective: every network call and loss term of one training step.

``compute_losses`` is the official ``process_batch`` (docs/conventions.md §3) as one
pure function of the parameters, so ``jax.grad`` of it and everything around
it compile into one XLA program. ``monocular_losses`` is the plain monocular
(monodepth2) objective on the real target alone, used to warm up networks
trained from scratch (a ``monocular`` phase, ``config.phases``; not official). The batch is a flat dict (see
``mono_vifi_jax.data.samples`` for how it is produced):

=====================  ====================  ==========================================
key                    shape, dtype          meaning
=====================  ====================  ==========================================
``frames``             [B, 3, H, W, 3] f32   frames (−1, 0, +1), not colour-augmented
``frames_aug``         [B, 3, H, W, 3] f32   their colour-augmented copies
``frames_affine``      [B, 3, H, W, 3] f32   the affine view r_k of each frame
``frame_affine_aug``   [B, H, W, 3] f32      colour-augmented affine centre frame
``K``                  [B, 3, 3] f32         intrinsics in pixels at H×W
``inv_K`` (optional)   [B, 4, 4] f32         host ``pinv`` of the 4×4 K (else computed here)
``Rc``                 [B, 3, 3] f32         rectification matrix of the affine view
``ratio``              [B] f32               zoom factor of the affine view
``angle``              [B] f32               its rotation, degrees (counter-clockwise)
``box``                [B, 4] i32            (x0, y0, w, h) of the crop at H×W
``valid_mask_rec``     [B, H, W, 1] f32      valid pixels of the affine view
``valid_mask_cons``    [B, H, W, 1] f32      valid pixels of the restored depth
``frames_virtual``     [B, 2, H, W, 3] f32   exact t−½, t+½ (``virtual_frames="exact"`` only)
=====================  ====================  ==========================================

Depth convention: networks output a sigmoid *disparity* ``disp`` in (0, 1);
``geometry.disp_to_depth`` maps it to depth in [0.1, 100] m (up to scale).
"""

import dataclasses
import functools
from typing import Any, Dict, Mapping, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from mono_vifi_jax import affine, geometry, intrinsics, losses, warp, xla_options
from mono_vifi_jax.models import backbones
from mono_vifi_jax.models import ifrnet
from mono_vifi_jax.models import layers
from mono_vifi_jax.models.ifrnet import IFRNet
from mono_vifi_jax.models.pose import PoseDecoder, PoseEncoder

Array = jax.Array
Batch = Mapping[str, Array]

# The trained networks, by their official checkpoint names.
TRAINED = ("encoder", "depth", "depth_mf", "fusion_module", "pose_encoder", "pose")
WITH_BATCH_STATS = ("encoder", "pose_encoder")
EMBT = ifrnet.EMBT  # time of the interpolated frame between its two neighbours
# The batch entries the objectives read (the table of the module docstring).
BATCH_KEYS = ("frames", "frames_aug", "frames_affine", "frame_affine_aug", "K", "inv_K", "Rc",
              "ratio", "angle", "box", "valid_mask_rec", "valid_mask_cons", "frames_virtual")


@dataclasses.dataclass(frozen=True)
class Networks:
  """The Flax modules of Mono-ViFI (stateless; variables live in the train state).

  ``backbone`` (``models.backbones.Backbone``) says how the depth encoder is
  trained: whether its training-mode calls draw ``"dropout"`` keys (Lite-Mono's
  drop path), which of its parameters the forward pass never reads
  (``trainable_mask``), and the official decoder initialisation.
  """
  encoder: Any
  depth: Any
  depth_mf: Any
  fusion_module: Any
  pose_encoder: Any
  pose: Any
  vfi: Any
  backbone: backbones.Backbone = backbones.BACKBONES["resnet18"]

  @classmethod
  def build(cls, backbone: str = "resnet18", *, height: int, width: int,
            vfi_size: str = "large", dtype=None, use_pi: bool = False) -> "Networks":
    """The networks for one backbone (``resnet18``, ``litemono``, ``dhrnet``) and training size.

    Only Lite-Mono depends on the size (its dilation schedule); the pose
    network is the two-frame ResNet18 for every backbone, as officially.
    """
    b = backbones.get_backbone(backbone)
    return cls(encoder=b.encoder(height, width, dtype=dtype), depth=b.decoder(dtype=dtype),
               depth_mf=b.decoder(dtype=dtype), fusion_module=b.fusion(use_pi=use_pi),
               pose_encoder=PoseEncoder(18, dtype=dtype), pose=PoseDecoder(dtype=dtype),
               vfi=IFRNet(vfi_size), backbone=b)

  @classmethod
  def resnet18(cls, vfi_size: str = "large", dtype=None, use_pi: bool = False) -> "Networks":
    """The ResNet18 networks (any size that is a multiple of 32)."""
    return cls.build("resnet18", height=32, width=32, vfi_size=vfi_size, dtype=dtype,
                     use_pi=use_pi)

  def init(self, rng: Array, height: int, width: int) -> Dict[str, Dict[str, Any]]:
    """Fresh variables ``{name: {"params": ..., ["batch_stats": ...]}}`` (VFI included).

    Jitted, and drawn from an ``"rbg"`` key made from ``rng``'s bits: XLA's CPU
    compiler needs minutes for the hundreds of threefry draws of these
    networks, seconds for rbg. rbg streams are deterministic on one backend
    but may differ between CPU, GPU and TPU, so a fresh init is reproducible
    on the same kind of machine (pre-trained weights do not depend on it).
    """
    return xla_options.jit(self._init, static_argnums=(1, 2))(rbg_key(rng), height, width)

  def _init(self, rng: Array, height: int, width: int) -> Dict[str, Dict[str, Any]]:
    keys = dict(zip(TRAINED + ("vfi", "decoder_init"), jax.random.split(rng, len(TRAINED) + 2)))
    img = jnp.zeros((1, height, width, 3), jnp.float32)
    out = {"encoder": self.encoder.init(keys["encoder"], img, train=False)}
    feats = self.encoder.apply(out["encoder"], img, train=False)
    out["depth"] = self.depth.init(keys["depth"], feats)
    out["depth_mf"] = self.depth_mf.init(keys["depth_mf"], feats)
    if self.backbone.decoder_param_init is not None:
      k_sf, k_mf = jax.random.split(keys["decoder_init"])
      out["depth"] = {"params": self.backbone.decoder_param_init(out["depth"]["params"], k_sf)}
      out["depth_mf"] = {"params": self.backbone.decoder_param_init(out["depth_mf"]["params"],
                                                                    k_mf)}
    flow = jnp.zeros((1, height, width, 2))
    out["fusion_module"] = self.fusion_module.init(keys["fusion_module"], feats, feats, feats,
                                                   flow, flow, jnp.zeros((1, height, width, 1)))
    pair = jnp.zeros((1, height, width, 6), jnp.float32)
    out["pose_encoder"] = self.pose_encoder.init(keys["pose_encoder"], pair, train=False)
    out["pose"] = self.pose.init(keys["pose"], self.pose_encoder.apply(out["pose_encoder"], pair,
                                                                       train=False))
    embt = jnp.full((1, 1, 1, 1), EMBT)
    out["vfi"] = self.vfi.init(keys["vfi"], img, img, embt)
    return {k: dict(v) for k, v in out.items()}


def rbg_key(rng: Array) -> Array:
  """An ``"rbg"`` key from the bits of any key (raw ``uint32[2]`` or typed); traceable."""
  bits = jnp.ravel(jax.random.key_data(rng)).astype(jnp.uint32)[-2:]
  return jax.random.wrap_key_data(jnp.concatenate([bits, bits ^ jnp.uint32(0x9E3779B9)]),
                                  impl="rbg")


BN_MOMENTUM = 0.1  # PyTorch's default, used by every BatchNorm here.
DROPOUT_STREAM = 1  # drop-path keys come from fold_in(step rng, DROPOUT_STREAM)


SHARD_AXIS = "data_shards"  # the vmapped axis of ``map_calls``'s batch blocks


def map_calls(fn, *args, data_shards: int = 1, keys=None, invariant=None):
  """``jax.vmap(fn)`` over the leading call axis of ``args`` (leaves ``[K, B, ...]``).

  ``jax.vmap`` over the call axis keeps one copy of a network in the XLA
  program (instead of K) while every call still normalises with its *own*
  batch statistics. JAX batches a vmapped convolution by merging the call axis
  into the batch axis, call-major: ``[K, B] → [K·B]``. With ``data_shards``
  D > 1 the batch axis is split over D devices, and a merged axis whose
  *minor* factor is the sharded one is not a tiled sharding: GSPMD would
  all-gather the activations in front of every convolution and every device
  would compute every sample (docs/scaling.md). So the batch is cut into D
  equal blocks made the major axis, ``[D, K, B/D, ...]``, and ``fn`` is vmapped
  over calls inside a vmap over blocks (axis ``SHARD_AXIS``, over which
  BatchNorm takes its statistics: those of each call's whole batch, as one
  device's program). A convolution then sees ``[D·K·B/D]``, block-major, and
  stays sharded. With D = 1 this is ``jax.vmap(fn)(*args)``.

  Args:
    fn: one call, ``fn(*per_call_args, [key])``.
    *args: pytrees with leaves ``[K, B, ...]``.
    data_shards: D, the number of devices the batch axis is split over.
    keys: optional ``[K]`` PRNG keys, one per call, passed as ``fn``'s last
      argument; each block gets ``fold_in(key, block)`` (so with D > 1 a
      random draw inside ``fn`` differs from the one-device program's).
    invariant: optional pytree prefix of ``fn``'s output, True where an output
      has no batch axis and is the same for every block (e.g. BatchNorm
      statistics); it is returned once, ``[K, ...]``.

  Returns:
    ``fn``'s outputs with a leading K axis (then ``B`` where batched).
  """
  with_keys = () if keys is None else (keys,)
  if data_shards == 1:
    return jax.vmap(fn)(*args, *with_keys)
  d = data_shards

  def split(x):  # [K, B, ...] -> [D, K, B/D, ...]
    if x.shape[1] % d:
      raise ValueError(f"batch of {x.shape[1]} does not split over {d} devices")
    return jnp.swapaxes(x.reshape(x.shape[0], d, x.shape[1] // d, *x.shape[2:]), 0, 1)

  def merge(y):  # [D, K, B/D, ...] -> [K, B, ...]
    y = jnp.swapaxes(y, 0, 1)
    return y.reshape(y.shape[0], -1, *y.shape[3:])

  blocks = jax.tree_util.tree_map(split, args)
  if keys is not None:
    with_keys = (jax.vmap(lambda i: jax.vmap(lambda k: jax.random.fold_in(k, i))(keys))(
        jnp.arange(d)),)
  out_axes = 0 if invariant is None else jax.tree_util.tree_map(
      lambda inv: None if inv else 0, invariant)
  with layers.batch_norm_over(SHARD_AXIS):
    out = jax.vmap(jax.vmap(fn), axis_name=SHARD_AXIS, out_axes=out_axes)(*blocks, *with_keys)
  if invariant is None:
    return jax.tree_util.tree_map(merge, out)
  return jax.tree_util.tree_map(lambda inv, o: o if inv else jax.tree_util.tree_map(merge, o),
                                invariant, out, is_leaf=lambda v: isinstance(v, bool))


def _stacked_calls(module, variables, xs, *, train: bool, rngs=None, data_shards: int = 1):
  """Runs ``module`` on K separate batches ``xs [K, B, ...]`` as K separate calls.

  Through ``map_calls``: one copy of the network in the program, every call
  normalising with its *own* batch statistics, exactly as K successive PyTorch
  calls (docs/conventions.md §6). The running statistics are then updated once
  per call, in order: ``r_k = (1 − m)·r_{k−1} + m·s_k``. Each call is given
  zero running statistics, so the update it returns is exactly the ``m·s_k``
  term of that recursion.

  Args:
    rngs: optional ``[K]`` keys, one ``"dropout"`` stream per call (drop path).
    data_shards: devices the batch axis is split over (``map_calls``).

  Returns:
    (outputs with a leading K axis, new batch_stats or None when not training).
  """
  params = variables["params"]
  stats = variables.get("batch_stats")  # None for networks without BatchNorm
  with_rng = lambda *key: {"rngs": {"dropout": key[0]}} if key else {}
  if stats is None or not train:
    return map_calls(lambda x, *key: module.apply(variables, x, train=train, **with_rng(*key)),
                     xs, data_shards=data_shards, keys=rngs), stats
  zeros = jax.tree_util.tree_map(jnp.zeros_like, stats)

  def one(x, *key):
    out, upd = module.apply({"params": params, "batch_stats": zeros}, x, train=True,
                            mutable=["batch_stats"], **with_rng(*key))
    return out, upd["batch_stats"]

  outs, terms = map_calls(one, xs, data_shards=data_shards, keys=rngs, invariant=(False, True))
  return outs, jax.tree_util.tree_map(_running_update, stats, terms)


@jax.jit
def _running_update(running: Array, terms: Array) -> Array:
  """``r_K`` of ``r_k = (1 − m)·r_{k−1} + t_k`` for the K rows of ``terms`` (in order).

  Jitted so that it is traced once per statistic shape, not once per
  BatchNorm and call (D-HRNet has 320 statistics and 8 encoder calls); inlined
  into the step, it is the same arithmetic.
  """
  for k in range(terms.shape[0]):
    running = (1.0 - BN_MOMENTUM) * running + terms[k]
  return running


def _take(tree, idx):
  """Selects calls ``idx`` (a static int or sequence of ints) along the leading axis of every leaf.

  Static slices, not a gather: the gradient of a gather is a scatter-add into a
  zero buffer of the whole stack, which XLA allocates early and holds through
  the backward pass (two such buffers at the encoder's first level cost 0.25 GB
  at 192×640); the gradient of slices is a sum of pads.
  """
  if isinstance(idx, (int, np.integer)):
    return jax.tree_util.tree_map(lambda x: x[int(idx)], tree)
  idx = tuple(int(i) for i in idx)
  if idx == tuple(range(idx[0], idx[0] + len(idx))):
    return jax.tree_util.tree_map(lambda x: x[idx[0]:idx[0] + len(idx)], tree)
  return jax.tree_util.tree_map(lambda x: jnp.stack([x[i] for i in idx]), tree)


TARGETS = ("0", "nt", "pt")  # t, t−½, t+½
BASE_TERMS = tuple(f"{kind}_{x}" for kind in ("sf", "mf", "affine") for x in TARGETS)

# The network calls of one step by name, in the reference's order (docs/conventions.md §3).
# Frames: c = plain, a = colour-augmented, r = affine view; −1, 0, +1 real, n_t / p_t
# the virtual frames at t−½ / t+½.
# The interpolator's calls and the pair each interpolates: n_t, p_t, and (c−1, c+1) for
# the flows and mask of t (the reference's onlyFlow call).
VFI_CALLS = (("n_t", ("c-1", "c0")), ("p_t", ("c0", "c+1")), ("flows_t", ("c-1", "c+1")))
# The shared encoder's calls (the affine views only with the affine branch).
ENCODER_CALLS = ("a0", "n_t", "p_t", "a-1", "a+1", "r0", "r_n_t", "r_p_t")
# Per target, in TARGETS order (t, t−½, t+½):
SF_CALLS = ("a0", "n_t", "p_t")          # the encoder call its single-frame depth decodes
AFFINE_CALLS = ("r0", "r_n_t", "r_p_t")  # ... and its affine view's (the SADC term)
MF_CALLS = (("a-1", "a0", "a+1"),        # the (previous, centre, next) calls the fusion
            ("a-1", "n_t", "a0"),        # aligns ...
            ("a0", "p_t", "a+1"))
MF_FLOWS = ("flows_t", "n_t", "p_t")     # ... with the flows and mask of this VFI call


def loss_selection(virtual_targets: bool = True, multi_frame: bool = True,
                   use_affine: bool = True) -> Tuple[str, ...]:
  """The terms that enter the loss: ``BASE_TERMS`` names and ``svdc_<target>`` /
  ``sadc_<target>``; all of them with every option on (the official objective).

  The options remove, in the order of the paper's ablation, the virtual targets
  t∓½ (``virtual_targets``), the multi-frame model (``multi_frame``: its
  photometric terms and SVDC), and the affine branch (``use_affine``: the
  affine-view terms and SADC). ``lamda`` = 0 removes the consistency terms.
  """
  if use_affine and not multi_frame:
    raise ValueError("loss.use_affine needs loss.multi_frame: the SADC term compares the affine "
                     "view's depth with the multi-frame depth")
  targets = TARGETS if virtual_targets else TARGETS[:1]
  kinds = ("sf",) + (("mf",) if multi_frame else ()) + (("affine",) if use_affine else ())
  used = [f"{k}_{x}" for k in kinds for x in targets]
  if multi_frame:
    used += [f"svdc_{x}" for x in targets]
  if use_affine:
    used += [f"sadc_{x}" for x in targets]
  return tuple(used)


def _call_index(calls, names):
  """Positions of ``names`` in a call list (``ENCODER_CALLS``, or ``VFI_CALLS``' names)."""
  order = [c if isinstance(c, str) else c[0] for c in calls]
  return [order.index(n) for n in names]


def _intrinsics(batch: Batch) -> Tuple[Array, Array]:
  """(K, K⁻¹) ``[B, 4, 4]``: the batch's host ``inv_K`` when given (numpy's pinv, as the reference)."""
  k, inv_k = intrinsics.device_4x4(batch["K"])
  if "inv_K" in batch:
    inv_k = batch["inv_K"].astype(jnp.float32)
  return k, inv_k


def _pose_transforms(nets: Networks, params, batch_stats, firsts: Array, seconds: Array, *,
                     train: bool, data_shards: int = 1, mix: Optional[np.ndarray] = None):
  """Pose calls on the pairs (firsts[i], seconds[i]), the earlier frame first.

  Even calls are backward pairs (inverted: T_target→earlier), odd calls forward
  ones (T_target→later), as the reference's ``predict_poses``. With ``mix``
  (``[K, calls]``) the K transforms are built from those linear combinations of
  the calls' (axis-angle, translation) instead (``virtual_pose_mix``).

  Returns:
    ``(t_prev [K/2, B, 4, 4], t_next [K/2, B, 4, 4], new pose-encoder statistics)``.
  """
  feats, stats = _stacked_calls(
      nets.pose_encoder, {
          "params": params["pose_encoder"],
          "batch_stats": batch_stats["pose_encoder"]
      },
      jnp.concatenate([firsts, seconds], -1),
      train=train,
      data_shards=data_shards)
  axisangle, translation = map_calls(
      lambda f: nets.pose.apply({"params": params["pose"]}, f), feats, data_shards=data_shards)
  axisangle, translation = axisangle[:, :, 0], translation[:, :, 0]  # [calls, B, 3]
  if mix is not None:
    combine = lambda v: jnp.einsum("kc,cbi->kbi", jnp.asarray(mix, v.dtype), v)
    axisangle, translation = combine(axisangle), combine(translation)
  t_fwd = geometry.transformation_from_parameters(axisangle, translation, False)
  t_inv = geometry.transformation_from_parameters(axisangle, translation, True)
  return t_inv[0::2], t_fwd[1::2], stats


VIRTUAL_POSES = ("network", "interpolated")
SADC_MASKS = ("official", "interior")
# Where the virtual frames t ± ½ come from: the teacher, or the batch's exact
# frames_virtual in both roles, as the photometric targets only, or as the networks'
# inputs only (the other role keeps the teacher's).
VIRTUAL_FRAMES = ("teacher", "exact", "exact_targets", "exact_inputs")


def virtual_pose_mix(embt: float = EMBT) -> np.ndarray:
  """``[6, 2]``: the six pose pairs' motions from the real pairs' under constant velocity.

  Rows follow ``compute_losses``' six pose pairs, (−1, 0), (0, +1), (−1, nt),
  (nt, +1), (−1, pt), (pt, +1), with nt at time −1 + embt and pt at embt;
  columns are the real pairs (−1, 0) and (0, +1). A pair's motion is the sum of
  the fractions of the two real intervals it spans: (−1, nt) is ``embt`` of the
  first, (nt, +1) the rest of it and all of the second. Not official
  (``loss.virtual_pose = "interpolated"``): exact for a camera moving at constant
  velocity without rotation, first-order in the rotation.
  """
  e = float(embt)
  return np.array([[1, 0], [0, 1], [e, 0], [1 - e, 1], [1, e], [0, 1 - e]], np.float32)


def _base_term(disp, depth, target, src_prev, src_next, pose_prev, pose_next, mask, key, *,
               k, inv_k, smoothness_weight, photometric_levels: int = 1):
  """One ``compute_losses_base``: both sources reprojected into the target.

  With ``photometric_levels`` L > 1 (not official) the photometric term is the mean
  of L auto-masked minimum reprojection errors: the full-size one, and at level
  l = 1 … L−1 the same with the target, sources, depth and mask average-pooled by
  2^l and the intrinsics to match (``geometry.pooled_intrinsics``), so that the
  coarse levels see motions 2^l times smaller in pixels. Level 0 is the official
  term bit for bit; its tie-break noise comes from ``key``, level l's from
  ``fold_in(key, l)``. The smoothness stays at full size. ``terms["photometric"]``
  is the mean, ``terms["photometric_level<l>"]`` each coarse level.
  """
  warped = [geometry.reproject(src_prev, depth, k, inv_k, pose_prev),
            geometry.reproject(src_next, depth, k, inv_k, pose_next)]
  loss, terms = losses.base_loss(disp, target, warped, [src_prev, src_next], key, mask,
                                 smoothness_weight)
  if photometric_levels == 1:
    return loss, terms
  photos = [terms["photometric"]]
  for level in range(1, photometric_levels):
    f = 2 ** level
    k_l, inv_k_l = geometry.pooled_intrinsics(k, inv_k, f)
    tgt_l, prev_l, next_l, depth_l = (warp.average_pool(x, f) for x in
                                      (target, src_prev, src_next, depth))
    mask_l = None if mask is None else warp.average_pool(mask, f)
    warped_l = [geometry.reproject(prev_l, depth_l, k_l, inv_k_l, pose_prev),
                geometry.reproject(next_l, depth_l, k_l, inv_k_l, pose_next)]
    photo_l, _ = losses.min_reprojection_loss(tgt_l, warped_l, [prev_l, next_l],
                                              jax.random.fold_in(key, level), mask_l)
    terms[f"photometric_level{level}"] = photo_l
    photos.append(photo_l)
  photo = sum(photos) / photometric_levels
  terms["photometric"] = photo
  return photo + smoothness_weight * terms["smoothness"], terms


def compute_losses(params: Mapping[str, Any], batch_stats: Mapping[str, Any],
                   vfi_variables: Mapping[str, Any], batch: Batch, rng: Array, *,
                   nets: Networks, lamda: float = 0.2, use_affine: bool = True,
                   smoothness_weight: float = 1e-3, virtual_targets: bool = True,
                   multi_frame: bool = True, virtual_pose: str = "network",
                   sadc_mask: str = "official", virtual_frames: str = "teacher",
                   ground_weight: float = 0.0, photometric_levels: int = 1,
                   train: bool = True, data_shards: int = 1):
  """The total loss and every term, for the three targets t, t−½ (nt) and t+½ (pt).

  Repeated network calls are stacked on a leading "call" axis and vmapped (see
  ``map_calls`` and ``_stacked_calls``): the VFI's 3 calls, the pose network's 6, the encoder's 8,
  the decoders' 6 + 3, the fusion's 3 and the 9 photometric losses each compile
  once. The result equals the reference's sequential calls, in its call order
  for the BatchNorm running statistics (tests assemble it call by call).

  Args:
    params: ``{name: params}`` for the names in ``TRAINED``.
    batch_stats: ``{"encoder": ..., "pose_encoder": ...}`` running statistics.
    vfi_variables: the frozen IFRNet's variables (no gradient flows into them).
    batch: the flat batch described in the module docstring.
    rng: PRNG key for the auto-mask tie-break noise (``split(rng, 9)``, one
      per loss) and, for a backbone with drop path, the encoder calls
      (``split(fold_in(rng, DROPOUT_STREAM), 8)``).
    nets: the modules.
    lamda: weight of the depth-consistency losses (0.2 in every config).
    use_affine: include the affine branch (on in every official config).
    smoothness_weight: weight of the edge-aware smoothness (1e-3).
    virtual_targets: the terms of the virtual targets t−½ and t+½ enter the loss
      (off: only target t's; an ablation, ``loss_selection``).
    multi_frame: the multi-frame terms and SVDC enter the loss (off: an
      ablation; needs ``use_affine`` off, as SADC compares with the multi-frame
      depth). Terms left out are still computed and reported, with no
      gradient; the networks run as in the full objective.
    virtual_pose: ``"network"`` (official): the virtual targets' four poses
      are pose-network calls on (−1, nt), (nt, +1), (−1, pt), (pt, +1);
      ``"interpolated"`` (not official): only the real pairs (−1, 0) and
      (0, +1) are called, and the virtual targets' poses are their fractions
      under constant velocity (``virtual_pose_mix``).
    sadc_mask: ``"official"``: SADC over ``valid_mask_cons``; ``"interior"``
      (not official): over its pixels whose restored depth is not blended with
      the zero fill (``affine.interior_mask``).
    virtual_frames: ``"teacher"`` (official): the virtual targets n_t and p_t
      are the frozen interpolator's; ``"exact"`` (not official; the synthetic
      world): they are the batch's ``frames_virtual``, the frames a perfect
      teacher would give; ``"exact_targets"``: those as the photometric targets
      (and their affine views) only, the teacher's as the pose, encoder and
      fusion inputs; ``"exact_inputs"``: the other way round. The interpolator
      still gives the fusion's flows and mask.
    ground_weight: weight of ``losses.ground_bound_loss`` on the standard view's
      single- and multi-frame depths of the targets in the loss (not official;
      0: off, and not computed). Its terms are ``ground/<term>``.
    photometric_levels: the number of image-pyramid levels each photometric
      term averages (not official; 1: the official full-size term; ``_base_term``).
    train: BatchNorm on batch statistics (updating the running ones).
    data_shards: the number of devices the batch axis is sharded over; the
      networks then run data-parallel (``map_calls``).

  Returns:
    ``(loss, (new_batch_stats, terms, outputs))``: the scalar loss; updated
    running statistics; a flat dict of scalar terms; and maps for pictures
    (``disp/0``, ``disp_mf/0``, ``vfi/nt``, ``vfi/pt``).
  """
  c = batch["frames"].astype(jnp.float32)
  a = batch["frames_aug"].astype(jnp.float32)
  c_m1, c_0, c_1 = c[:, 0], c[:, 1], c[:, 2]
  a_m1, a_0, a_1 = a[:, 0], a[:, 1], a[:, 2]
  k, inv_k = _intrinsics(batch)
  bsz = c.shape[0]
  embt = jnp.full((bsz, 1, 1, 1), EMBT, jnp.float32)
  stack = lambda *xs: jnp.stack(xs)
  plain = {"c-1": c_m1, "c0": c_0, "c+1": c_1}

  # 1. The frozen interpolator, 3 calls (VFI_CALLS): n_t at t−½, p_t at t+½, and the
  #    flows and mask of t.
  vfi = jax.lax.stop_gradient(map_calls(
      lambda x0, x1: nets.vfi.apply(vfi_variables, x0, x1, embt[:x0.shape[0]]),
      jnp.stack([plain[pair[0]] for _, pair in VFI_CALLS]),
      jnp.stack([plain[pair[1]] for _, pair in VFI_CALLS]), data_shards=data_shards))
  if virtual_frames not in VIRTUAL_FRAMES:
    raise ValueError(f"virtual_frames must be one of {VIRTUAL_FRAMES}, got {virtual_frames!r}")
  n_t, p_t = (vfi["pred"][i] for i in _call_index(VFI_CALLS, ("n_t", "p_t")))
  tg_n_t, tg_p_t = n_t, p_t  # the photometric targets (n_t, p_t: the networks' inputs)
  if virtual_frames != "teacher":
    if "frames_virtual" not in batch:
      raise ValueError(f"virtual_frames={virtual_frames!r} needs the batch's frames_virtual (a "
                       "pipeline made with a virtual-frame source, data.batching.TrainPipeline)")
    v = batch["frames_virtual"].astype(jnp.float32)
    exact = (v[:, 0], v[:, 1])
    if virtual_frames in ("exact", "exact_inputs"):
      n_t, p_t = exact
    if virtual_frames in ("exact", "exact_targets"):
      tg_n_t, tg_p_t = exact
  by_target = jnp.array(_call_index(VFI_CALLS, MF_FLOWS))  # VFI call of each target

  # 2. Poses, 6 calls, the earlier frame first; backward pairs are inverted
  #    (or 2 calls on the real pairs, and the virtual targets' poses from them).
  if virtual_pose not in VIRTUAL_POSES:
    raise ValueError(f"virtual_pose must be one of {VIRTUAL_POSES}, got {virtual_pose!r}")
  if sadc_mask not in SADC_MASKS:
    raise ValueError(f"sadc_mask must be one of {SADC_MASKS}, got {sadc_mask!r}")
  if virtual_pose == "network":
    firsts, seconds = stack(a_m1, a_0, c_m1, n_t, c_m1, p_t), stack(a_0, a_1, n_t, c_1, p_t, c_1)
    mix = None
  else:
    firsts, seconds, mix = stack(a_m1, a_0), stack(a_0, a_1), virtual_pose_mix()
  # t_prev: T_t→−1 and t_next: T_t→+1 for t = 0, nt, pt.
  t_prev, t_next, pose_stats = _pose_transforms(nets, params, batch_stats, firsts, seconds,
                                                train=train, data_shards=data_shards, mix=mix)

  # 3. The shared encoder, 8 calls (ENCODER_CALLS).
  frame_of = {"a0": a_0, "n_t": n_t, "p_t": p_t, "a-1": a_m1, "a+1": a_1}
  if use_affine:
    angle, box, ratio = batch["angle"], batch["box"], batch["ratio"]
    frame_of.update({"r0": batch["frame_affine_aug"].astype(jnp.float32),
                     "r_n_t": affine.affine_image(n_t, angle, box),
                     "r_p_t": affine.affine_image(p_t, angle, box)})
    tg_r_n_t, tg_r_p_t = frame_of["r_n_t"], frame_of["r_p_t"]
    if virtual_frames in ("exact_targets", "exact_inputs"):
      tg_r_n_t, tg_r_p_t = (affine.affine_image(x, angle, box) for x in (tg_n_t, tg_p_t))
  enc_inputs = [frame_of[name] for name in ENCODER_CALLS if name in frame_of]
  #    Drop path (Lite-Mono) draws an independent mask in every call.
  enc_rngs = (jax.random.split(jax.random.fold_in(rng, DROPOUT_STREAM), len(enc_inputs))
              if train and nets.backbone.uses_dropout_rng else None)
  feats, enc_stats = _stacked_calls(
      nets.encoder, {"params": params["encoder"], "batch_stats": batch_stats["encoder"]},
      jnp.stack(enc_inputs), train=train, rngs=enc_rngs, data_shards=data_shards)

  # 4. Single-frame (and affine-view) disparities from the one depth decoder.
  sf_calls = _call_index(ENCODER_CALLS, SF_CALLS + (AFFINE_CALLS if use_affine else ()))
  disp_sf = map_calls(lambda f: nets.depth.apply({"params": params["depth"]}, f),
                      _take(feats, sf_calls), data_shards=data_shards)
  disp_sf = disp_sf.astype(jnp.float32)  # losses in float32 also with bfloat16 compute

  # 5. Multi-frame (MF_CALLS): neighbour features aligned by the VFI flows and fused.
  #    t: (−1, 0, +1); nt: (−1, nt, 0); pt: (0, pt, +1).
  mf_feats = [_take(feats, _call_index(ENCODER_CALLS, [calls[k] for calls in MF_CALLS]))
              for k in range(3)]  # previous, centre, next
  fused = map_calls(lambda fp, fc, fn, flp, fln, m: nets.fusion_module.apply(
      {"params": params["fusion_module"]}, fp, fc, fn, flp, fln, m),
      *mf_feats, vfi["flow0"][by_target], vfi["flow1"][by_target], vfi["mask"][by_target],
      data_shards=data_shards)
  disp_mf = map_calls(lambda f: nets.depth_mf.apply({"params": params["depth_mf"]}, f), fused,
                      data_shards=data_shards)
  disp_mf = disp_mf.astype(jnp.float32)
  depth_sf = geometry.disp_to_depth(disp_sf)[1]
  depth_mf = geometry.disp_to_depth(disp_mf)[1]

  # 6. The photometric losses: 3 single-frame, 3 multi-frame and 3 affine-view.
  #    Sources are always frames −1 and +1 (their affine views for the affine branch).
  targets = [c_0, tg_n_t, tg_p_t] * 2
  srcs = [(c_m1, c_1)] * 6
  poses_prev, poses_next = [t_prev] * 2, [t_next] * 2
  masks = [jnp.ones_like(c_0[..., :1])] * 6
  disps = [disp_sf[:3], disp_mf]
  depths = [depth_sf[:3], depth_mf]
  if use_affine:
    r = batch["frames_affine"].astype(jnp.float32)
    targets += [r[:, 1], tg_r_n_t, tg_r_p_t]
    srcs += [(r[:, 0], r[:, 2])] * 3
    rectify = jax.vmap(affine.rectify_pose, in_axes=(0, None))
    poses_prev.append(rectify(t_prev, batch["Rc"]))
    poses_next.append(rectify(t_next, batch["Rc"]))
    masks += [batch["valid_mask_rec"].astype(jnp.float32)] * 3
    disps.append(disp_sf[3:])
    depths.append(depth_sf[3:])
  n_base = len(targets)

  base = functools.partial(_base_term, k=k, inv_k=inv_k, smoothness_weight=smoothness_weight,
                           photometric_levels=photometric_levels)
  base_values, base_parts = jax.vmap(base)(
      jnp.concatenate(disps), jnp.concatenate(depths), jnp.stack(targets),
      jnp.stack([s[0] for s in srcs]), jnp.stack([s[1] for s in srcs]),
      jnp.concatenate(poses_prev), jnp.concatenate(poses_next), jnp.stack(masks),
      jax.random.split(rng, n_base))

  # 7. Depth consistency: SVDC (single vs multi-frame) and SADC (affine view restored).
  svdc = jax.vmap(losses.svdc_loss)(depth_sf[:3], depth_mf)
  used = loss_selection(virtual_targets, multi_frame, use_affine)
  def pick(values, names):  # the used terms (all: the array itself, as the reference sums it)
    idx = [i for i, n in enumerate(names) if n in used]
    return values if len(idx) == len(names) else values[jnp.array(idx, jnp.int32)]
  loss_base = jnp.sum(pick(base_values, BASE_TERMS[:n_base]))
  loss_dc = jnp.sum(pick(svdc, [f"svdc_{x}" for x in TARGETS]))
  terms: Dict[str, Array] = {}
  for i, name in enumerate(BASE_TERMS[:n_base]):
    terms[f"base/{name}"] = base_values[i]
    for part, v in base_parts.items():
      terms[f"{part}/{name}"] = v[i]
  for i, x in enumerate(TARGETS):
    terms[f"svdc/{x}"] = svdc[i]
  if use_affine:
    mask_cons = batch["valid_mask_cons"]
    if sadc_mask == "interior":
      mask_cons = affine.interior_mask(mask_cons, batch["valid_mask_rec"], angle, box)
    sadc = jax.vmap(lambda da, ds, dm: affine.sadc_loss(
        da, ds, dm, mask_cons, angle, box, ratio, losses.si_log_loss))(
            depth_sf[3:], depth_sf[:3], depth_mf)
    loss_dc = loss_dc + jnp.sum(pick(sadc, [f"sadc_{x}" for x in TARGETS]))
    for i, x in enumerate(TARGETS):
      terms[f"sadc/{x}"] = sadc[i]

  loss = loss_base + lamda * loss_dc
  if ground_weight:  # 8. The ground-plane bound (not official) on the standard view's depths.
    ground = jax.vmap(losses.ground_bound_loss, in_axes=(0, None))(
        jnp.concatenate([depth_sf[:3], depth_mf]), inv_k)
    for i, name in enumerate(BASE_TERMS[:6]):
      terms[f"ground/{name}"] = ground[i]
    loss = loss + ground_weight * jnp.sum(pick(ground, BASE_TERMS[:6]))
  terms.update({"loss": loss, "loss_base": loss_base, "loss_dc": loss_dc})
  outputs = {"disp/0": disp_sf[0], "disp_mf/0": disp_mf[0], "vfi/nt": tg_n_t, "vfi/pt": tg_p_t}
  new_stats = {"encoder": enc_stats, "pose_encoder": pose_stats}
  return loss, (new_stats, terms, outputs)


def monocular_losses(params: Mapping[str, Any], batch_stats: Mapping[str, Any],
                     vfi_variables: Mapping[str, Any], batch: Batch, rng: Array, *,
                     nets: Networks, smoothness_weight: float = 1e-3, ground_weight: float = 0.0,
                     photometric_levels: int = 1, train: bool = True, data_shards: int = 1,
                     **unused):
  """The monodepth2 objective on target t alone: ``base/sf_0`` of ``compute_losses``.

  Not part of the official recipe. Networks trained from scratch (the official
  ones start from ImageNet weights) learn depth from it in a few hundred steps,
  while the full objective, whose virtual targets and consistency terms assume a
  working teacher and depth network, does not (README, "The built-in demo").
  The calls are the first ones of ``compute_losses``: the pose network on
  (a−1, a0) and (a0, a1), the encoder and single-frame decoder on a0, the
  sources c−1 and c+1 reprojected into c0 with auto-masking and smoothness.
  The teacher is not used; the multi-frame decoder and fusion get no gradient.
  ``ground_weight`` adds ``losses.ground_bound_loss`` of the depth, and
  ``photometric_levels`` averages the photometric term over an image pyramid (both as
  ``compute_losses``).

  Returns:
    ``(loss, (new_batch_stats, terms, outputs))`` as ``compute_losses``, with the
    ``sf_0`` terms, ``loss_base``, a zero ``loss_dc`` and
    ``pose/abs_translation_{x,y,z}``: the batch mean of |t| of the target→next
    transform (camera axes x right, y down, z forward). For a camera driving
    forward z should dominate; in the demo's failed warm-ups x and y grew as
    large as z (README, "The built-in demo").
  """
  del vfi_variables, unused
  c = batch["frames"].astype(jnp.float32)
  a = batch["frames_aug"].astype(jnp.float32)
  k, inv_k = _intrinsics(batch)
  t_prev, t_next, pose_stats = _pose_transforms(
      nets, params, batch_stats, jnp.stack([a[:, 0], a[:, 1]]), jnp.stack([a[:, 1], a[:, 2]]),
      train=train, data_shards=data_shards)
  enc_rngs = (jax.random.split(jax.random.fold_in(rng, DROPOUT_STREAM), 1)
              if train and nets.backbone.uses_dropout_rng else None)
  feats, enc_stats = _stacked_calls(
      nets.encoder, {"params": params["encoder"], "batch_stats": batch_stats["encoder"]},
      a[None, :, 1], train=train, rngs=enc_rngs, data_shards=data_shards)
  disp = nets.depth.apply({"params": params["depth"]}, _take(feats, 0)).astype(jnp.float32)
  depth = geometry.disp_to_depth(disp)[1]
  loss, parts = _base_term(disp, depth, c[:, 1], c[:, 0], c[:, 2], t_prev[0], t_next[0], None,
                           jax.random.split(rng, len(BASE_TERMS))[0], k=k, inv_k=inv_k,
                           smoothness_weight=smoothness_weight,
                           photometric_levels=photometric_levels)
  base, extra = loss, {}
  if ground_weight:
    extra["ground/sf_0"] = losses.ground_bound_loss(depth, inv_k)
    loss = loss + ground_weight * extra["ground/sf_0"]
  # A health check of the pose network: mean |translation| (target -> next) per axis.
  abs_t = jnp.mean(jnp.abs(t_next[0][:, :3, 3]), axis=0)
  terms = {"base/sf_0": base, **{f"{part}/sf_0": v for part, v in parts.items()},
           **extra,
           **{f"pose/abs_translation_{axis}": abs_t[i] for i, axis in enumerate("xyz")},
           "loss": loss, "loss_base": base, "loss_dc": jnp.zeros_like(loss)}
  outputs = {"disp/0": disp}
  return loss, ({"encoder": enc_stats, "pose_encoder": pose_stats}, terms, outputs)


# The objectives a run can optimise (``train_step.train_step``'s ``objective``), by the
# names the trainer's phases use: the official one, and the monocular warm-up.
OBJECTIVES = {"mono_vifi": compute_losses, "monocular": monocular_losses}


def multi_from_single(params: Mapping[str, Any]) -> Dict[str, Any]:
  """Params whose multi-frame model starts as a copy of the single-frame one.

  Not part of the official recipe (a phase's ``init``, ``config.phases``):
  after a monocular warm-up the multi-frame decoder and fusion are still at
  their initialisation, and from the first Mono-ViFI step the SVDC term pulls
  the trained single-frame depth towards that untrained prediction. Here
  ``depth_mf`` becomes a copy of ``depth``, and each level's fusion 1×1 conv
  (input channels ``[f_centre (C), emb(0) (42), mixed neighbours (C + 42)]``)
  passes ``f_centre`` through: identity on the first C input channels, zero on
  the rest, zero bias. The ELU that follows is the identity on features ≥ 0,
  so for encoders whose features end in a ReLU (ResNet) the multi-frame
  disparity equals the single-frame one; the neighbour channels get gradients
  from the first step on. Other entries are returned unchanged.

  Args:
    params: the train state's params (``depth``, ``depth_mf``, ``fusion_module``, ...).

  Returns:
    A new params dict.
  """
  out = dict(params)
  out["depth_mf"] = jax.tree_util.tree_map(jnp.array, params["depth"])
  convs = {}
  for name, level in params["fusion_module"]["fusion_conv"].items():
    kernel = level["conv"]["conv"]["kernel"]  # [1, 1, 2(C + 42), C]
    c_out = kernel.shape[-1]
    identity = jnp.zeros(kernel.shape, kernel.dtype).at[0, 0, :c_out, :].set(
        jnp.eye(c_out, dtype=kernel.dtype))
    convs[name] = {"conv": {"conv": {"kernel": identity,
                                     "bias": jnp.zeros_like(level["conv"]["conv"]["bias"])}}}
  out["fusion_module"] = {**params["fusion_module"], "fusion_conv": convs}
  return out
