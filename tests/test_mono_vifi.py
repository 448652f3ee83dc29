"""``compute_losses`` against the official step assembled by hand, call by call.

The reference (``hand_losses`` below) follows ``train.py:process_batch``
(docs/conventions.md §3) literally: three separate VFI calls (the third on the
flow-only path), six separate pose-network calls and eight separate encoder
calls, each its own BatchNorm batch with the running statistics threaded from
one call to the next in the official order, the decoders in the order D(0),
D(pt), D(nt), the nine photometric losses in the official order, three SVDC and
three SADC terms, and ``loss = base + 0.2·dc``. It uses only the separately
tested pieces (models, ``geometry``, ``losses``, ``affine``), each jitted on its
own; the affine pose conjugation and the 4×4 intrinsics are written out here.
It never stacks or vmaps calls, which is what ``compute_losses`` does.

The auto-mask tie-break noise is the one thing the reference draws at random;
``compute_losses`` derives it from ``jax.random.split(rng, 9)`` in the order
sf_{0,nt,pt}, mf_{0,nt,pt}, affine_{0,nt,pt} (6 keys without the affine branch),
and the hand version uses the key of the same *term* (the official code draws
sf_pt before sf_nt, which only matters for replaying a torch stream).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import step_fixtures as sf
from mono_vifi_jax import affine, geometry, intrinsics, losses, mono_vifi

TARGETS = ("0", "nt", "pt")
TERM_TOL = 1e-5
STATS_TOL = 1e-5
# The worst gradient leaf is the encoder's first conv kernel: a sum over every
# input position of opposite-sign products in front of BatchNorm, where the
# float32 summation order of the vmapped and the per-call programs alone moves
# it by ~1.3e-4 (relative to its largest entry); every other leaf agrees to
# ~1e-5. A wrong term or call order moves the terms by > 1e-3 (tests below,
# at TERM_TOL). On the 2-core AMD EPYC (2026-12-18) the two programs' roundings
# also flip the auto-mask's near-tie pixels (the test frames have flat 8x8
# blocks, where identity and reprojection errors differ by the 1e-5 tie-break
# noise alone), whose gradients switch on or off: the worst leaf then moves by
# 5.1e-3 (layer2.0.conv2); on the Intel Xeon it was 1.3e-4.
GRAD_TOL = 1.5e-2


def _term_names(use_affine):
  kinds = ("sf", "mf", "affine") if use_affine else ("sf", "mf")
  return [f"{k}_{x}" for k in kinds for x in TARGETS]


# ---------------------------------------------------------------------------
# The official step, one call at a time.
# ---------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _pieces():
  """Each network (and loss) call jitted on its own, compiled once per shape."""
  nets = sf.nets()

  def bn_net(module, train):
    if train:
      def call(params, stats, x):
        out, upd = module.apply({"params": params, "batch_stats": stats}, x, train=True,
                                mutable=["batch_stats"])
        return out, upd["batch_stats"]
    else:
      def call(params, stats, x):
        return module.apply({"params": params, "batch_stats": stats}, x, train=False), stats
    return jax.jit(call)

  def embt(x):
    return jnp.full((x.shape[0], 1, 1, 1), 0.5, jnp.float32)

  def vfi(variables, x0, x1):
    out = nets.vfi.apply(variables, x0, x1, embt(x0))
    return out["pred"], out["flow0"], out["flow1"], out["mask"]

  def vfi_flows(variables, x0, x1):  # the official onlyFlow=True call
    return nets.vfi.apply(variables, x0, x1, embt(x0), method="flows")

  def base(disp, target, src_prev, src_next, t_prev, t_next, k, inv_k, key, mask):
    depth = geometry.disp_to_depth(disp)[1]  # generate_images_pred
    warped = [geometry.reproject(src_prev, depth, k, inv_k, t_prev),
              geometry.reproject(src_next, depth, k, inv_k, t_next)]
    return losses.base_loss(disp, target, warped, [src_prev, src_next], key, mask)

  return {
      "encoder": {t: bn_net(nets.encoder, t) for t in (True, False)},
      "pose_encoder": {t: bn_net(nets.pose_encoder, t) for t in (True, False)},
      "vfi": jax.jit(vfi),
      "vfi_flows": jax.jit(vfi_flows),
      "pose": jax.jit(lambda p, f: nets.pose.apply({"params": p}, f)),
      # depth and depth_mf are the same module definition with different params.
      "decoder": jax.jit(lambda p, f: nets.depth.apply({"params": p}, f)),
      "fusion": jax.jit(lambda p, *a: nets.fusion_module.apply({"params": p}, *a)),
      "base": jax.jit(base),
      "si": jax.jit(losses.si_log_loss),
      "sadc": jax.jit(affine.sadc_loss),
      "affine_image": jax.jit(affine.affine_image),
  }


def _conjugate(t, rc):
  """The official affine pose: [[Rc·R·Rc⁻¹, Rc·t], [0 0 0 0]] (row 3 all zeros)."""
  rot = jnp.matmul(rc, jnp.matmul(t[:, :3, :3], jnp.linalg.inv(rc)))
  trans = jnp.matmul(rc, t[:, :3, 3:4])
  return jnp.zeros_like(t).at[:, :3, :3].set(rot).at[:, :3, 3:4].set(trans)


def hand_losses(params, batch_stats, vfi_vars, batch, rng, *, use_affine=True, train=True):
  """``process_batch`` as the official code runs it. Returns ``(loss, (stats, terms))``."""
  pc = _pieces()
  enc, pose_enc = pc["encoder"][train], pc["pose_encoder"][train]
  c = jnp.asarray(batch["frames"])
  a = jnp.asarray(batch["frames_aug"])
  img_n1, img_0, img_p1 = c[:, 0], c[:, 1], c[:, 2]
  aug_n1, aug_0, aug_p1 = a[:, 0], a[:, 1], a[:, 2]
  k4 = np.tile(np.eye(4, dtype=np.float32), (batch["K"].shape[0], 1, 1))
  k4[:, :3, :3] = batch["K"]
  # The dataset's inv_K is numpy's pinv; jnp's differs from it by ~2e-7, which
  # shifts the reprojections systematically by ~1e-5 px and the photometric
  # terms by up to ~2e-5 (relative) at this size. compute_losses takes jnp's,
  # and so does this comparison (test_intrinsics_inverse checks the two agree).
  inv_k4 = jnp.linalg.pinv(jnp.asarray(k4))
  keys = dict(zip(_term_names(use_affine), jax.random.split(rng, 9 if use_affine else 6)))
  terms = {}

  def base(name, disp, target, srcs, t_prev, t_next, mask=None):
    value, parts = pc["base"](disp, target, srcs[0], srcs[1], t_prev, t_next, k4, inv_k4,
                              keys[name], mask)
    terms[f"base/{name}"] = value
    for part, v in parts.items():
      terms[f"{part}/{name}"] = v
    return value

  # 1. VFI, under no_grad, on the non-augmented frames.
  img_nt, flow_nt_n1, flow_nt_0, mask_nt = pc["vfi"](vfi_vars, img_n1, img_0)
  img_pt, flow_pt_0, flow_pt_p1, mask_pt = pc["vfi"](vfi_vars, img_0, img_p1)
  flow_0_n1, flow_0_p1, mask_01 = pc["vfi_flows"](vfi_vars, img_n1, img_p1)

  # 2. Six pose calls, each its own BatchNorm batch, the earlier frame first.
  pose_stats = batch_stats["pose_encoder"]

  def predict_poses(x0, x1):
    nonlocal pose_stats
    feats, pose_stats = pose_enc(params["pose_encoder"], pose_stats,
                                 jnp.concatenate([x0, x1], axis=-1))
    axisangle, translation = pc["pose"](params["pose"], feats)
    return (geometry.transformation_from_parameters(axisangle[:, 0], translation[:, 0], False),
            geometry.transformation_from_parameters(axisangle[:, 0], translation[:, 0], True))

  _, pose_0_n1 = predict_poses(aug_n1, aug_0)
  pose_0_p1, _ = predict_poses(aug_0, aug_p1)
  _, pose_nt_n1 = predict_poses(img_n1, img_nt)
  pose_nt_p1, _ = predict_poses(img_nt, img_p1)
  _, pose_pt_n1 = predict_poses(img_n1, img_pt)
  pose_pt_p1, _ = predict_poses(img_pt, img_p1)
  poses = {"0": (pose_0_n1, pose_0_p1), "nt": (pose_nt_n1, pose_nt_p1),
           "pt": (pose_pt_n1, pose_pt_p1)}

  enc_stats = batch_stats["encoder"]

  def encode(x):
    nonlocal enc_stats
    feats, enc_stats = enc(params["encoder"], enc_stats, x)
    return feats

  depth_of = lambda disp: geometry.disp_to_depth(disp)[1]

  # 3-4. Single-frame depth: E(a0), E(nt), E(pt); D(0), D(pt), D(nt); base losses.
  feats_0, feats_nt, feats_pt = encode(aug_0), encode(img_nt), encode(img_pt)
  disp = {"0": pc["decoder"](params["depth"], feats_0)}
  disp["pt"] = pc["decoder"](params["depth"], feats_pt)
  disp["nt"] = pc["decoder"](params["depth"], feats_nt)
  targets = {"0": img_0, "nt": img_nt, "pt": img_pt}
  loss_base = 0.0
  for x in ("0", "pt", "nt"):  # the official order
    loss_base += base(f"sf_{x}", disp[x], targets[x], (img_n1, img_p1), *poses[x])

  # 5. Multi-frame depth with the shared encoder: E(a−1), E(a1), three fusions.
  feats_n1, feats_p1 = encode(aug_n1), encode(aug_p1)
  fused = {
      "0": pc["fusion"](params["fusion_module"], feats_n1, feats_0, feats_p1, flow_0_n1,
                        flow_0_p1, mask_01),
      "nt": pc["fusion"](params["fusion_module"], feats_n1, feats_nt, feats_0, flow_nt_n1,
                         flow_nt_0, mask_nt),
      "pt": pc["fusion"](params["fusion_module"], feats_0, feats_pt, feats_p1, flow_pt_0,
                         flow_pt_p1, mask_pt),
  }
  disp_mf = {x: pc["decoder"](params["depth_mf"], fused[x]) for x in TARGETS}

  # 6. Multi-frame base losses and SVDC.
  loss_dc = 0.0
  for x in TARGETS:
    loss_base += base(f"mf_{x}", disp_mf[x], targets[x], (img_n1, img_p1), *poses[x])
    terms[f"svdc/{x}"] = pc["si"](depth_of(disp[x]), depth_of(disp_mf[x]))
    loss_dc += terms[f"svdc/{x}"]

  # 7. The affine branch: E(ra0), E(nta), E(pta), in that order.
  if use_affine:
    angle, box, ratio = (jnp.asarray(batch[k]) for k in ("angle", "box", "ratio"))
    r = jnp.asarray(batch["frames_affine"])
    rc = jnp.asarray(batch["Rc"])
    mask_rec = jnp.asarray(batch["valid_mask_rec"])
    mask_cons = jnp.asarray(batch["valid_mask_cons"])
    views = {"0": (jnp.asarray(batch["frame_affine_aug"]), r[:, 1])}
    for x in TARGETS:
      if x != "0":
        view = pc["affine_image"](targets[x], angle, box)
        views[x] = (view, view)
      disp_a = pc["decoder"](params["depth"], encode(views[x][0]))
      t_prev, t_next = (_conjugate(t, rc) for t in poses[x])
      loss_base += base(f"affine_{x}", disp_a, views[x][1], (r[:, 0], r[:, 2]), t_prev, t_next,
                        mask_rec)
      terms[f"sadc/{x}"] = pc["sadc"](depth_of(disp_a), depth_of(disp[x]), depth_of(disp_mf[x]),
                                      mask_cons, angle, box, ratio)
      loss_dc += terms[f"sadc/{x}"]

  loss = loss_base + 0.2 * loss_dc
  terms.update(loss=loss, loss_base=loss_base, loss_dc=loss_dc)
  return loss, ({"encoder": enc_stats, "pose_encoder": pose_stats}, terms)


# ---------------------------------------------------------------------------
# Fixtures: each expensive evaluation once per module.
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def inputs():
  params, stats, vfi = sf.split_variables(sf.variables())
  return params, stats, vfi, sf.batch(), sf.loss_key()


@pytest.fixture(scope="module")
def ours_train(inputs):
  (loss, (stats, terms, outputs)), grads = sf.jit_loss_and_grad(True)(*inputs)
  return sf.to_numpy((loss, stats, terms, outputs, grads))


@pytest.fixture(scope="module")
def hand_train(inputs):
  fn = jax.value_and_grad(functools.partial(hand_losses, use_affine=True, train=True),
                          has_aux=True)
  (loss, (stats, terms)), grads = fn(*inputs)
  return sf.to_numpy((loss, stats, terms, grads))


@pytest.fixture(scope="module")
def eval_no_affine(inputs):
  """(jitted, eager, hand) results of the use_affine=False, train=False path."""
  kw = dict(nets=sf.nets(), use_affine=False, train=False)
  jitted = jax.jit(functools.partial(mono_vifi.compute_losses, **kw))(*inputs)
  eager = mono_vifi.compute_losses(*inputs, **kw)
  hand = hand_losses(*inputs, use_affine=False, train=False)
  return sf.to_numpy((jitted, eager, hand))


def _assert_terms(got, want, tol=TERM_TOL):
  assert set(got) == set(want)
  n_pixels = sf.B * sf.H * sf.W
  for name in sorted(want):
    if name.startswith("automask_fraction/"):
      # A count of pixels: one pixel whose near-tie flips moves it by 1/n (6 pixels
      # flip between jit and eager on the AMD EPYC, 2026-12-18; at most 1 on the Xeon).
      np.testing.assert_allclose(got[name], want[name], atol=16 / n_pixels, err_msg=name)
    else:
      assert sf.rel_err(got[name], want[name]) <= tol, (name, got[name], want[name])


def _assert_trees(got, want, tol, what):
  got_leaves = jax.tree_util.tree_leaves_with_path(got)
  want_leaves = jax.tree_util.tree_leaves(want)
  assert len(got_leaves) == len(want_leaves)
  assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
  worst = max((sf.rel_err(g, w), jax.tree_util.keystr(p))
              for (p, g), w in zip(got_leaves, want_leaves))
  assert worst[0] <= tol, f"{what}: worst relative error {worst[0]:.2e} at {worst[1]}"


# ---------------------------------------------------------------------------
# Tests.
# ---------------------------------------------------------------------------

def test_loss_and_every_term_match_the_hand_assembly(ours_train, hand_train):
  loss, _, terms, _, _ = ours_train
  h_loss, _, h_terms, _ = hand_train
  assert np.isfinite(loss) and loss > 0
  assert sf.rel_err(loss, h_loss) <= TERM_TOL
  _assert_terms(terms, h_terms)
  # All 9 + 3 + 3 terms are there and add up as the reference's loss does.
  base = sum(terms[f"base/{n}"] for n in _term_names(True))
  dc = sum(terms[f"{k}/{x}"] for k in ("svdc", "sadc") for x in TARGETS)
  np.testing.assert_allclose(terms["loss"], base + 0.2 * dc, rtol=1e-6)


def test_running_statistics_follow_the_official_call_order(inputs, ours_train, hand_train):
  _, stats, _, outputs, _ = ours_train
  _, h_stats, _, _ = hand_train
  _assert_trees(stats, h_stats, STATS_TOL, "running statistics")

  # The check has teeth: the statistics moved, and the same eight encoder
  # calls in reverse order give clearly different ones.
  params, in_stats, _, batch, _ = inputs
  bn = lambda tree: tree["encoder"]["layer1.0"]["bn1"]["mean"]
  assert sf.rel_err(bn(stats["encoder"]), bn(in_stats["encoder"])) > 1e-2
  nt, pt = jnp.asarray(outputs["vfi/nt"]), jnp.asarray(outputs["vfi/pt"])
  aff = lambda x: _pieces()["affine_image"](x, batch["angle"], batch["box"])
  calls = [batch["frames_aug"][:, 1], nt, pt, batch["frames_aug"][:, 0], batch["frames_aug"][:, 2],
           batch["frame_affine_aug"], aff(nt), aff(pt)]
  rev = in_stats["encoder"]
  for x in calls[::-1]:
    _, rev = _pieces()["encoder"][True](params["encoder"], rev, jnp.asarray(x))
  assert sf.rel_err(bn(rev), bn(h_stats["encoder"])) > 1e-3


def test_gradients_match_the_hand_assembly(ours_train, hand_train):
  grads = ours_train[4]
  h_grads = hand_train[3]
  _assert_trees(grads, h_grads, GRAD_TOL, "gradients")
  # Every trained network receives a gradient.
  for name in mono_vifi.TRAINED:
    assert max(np.max(np.abs(g)) for g in jax.tree_util.tree_leaves(grads[name])) > 0, name


def test_outputs_for_pictures(ours_train):
  _, _, _, outputs, _ = ours_train
  for key in ("disp/0", "disp_mf/0"):
    assert outputs[key].shape == (sf.B, sf.H, sf.W, 1)
    assert np.all((outputs[key] > 0) & (outputs[key] < 1))
  for key in ("vfi/nt", "vfi/pt"):
    assert outputs[key].shape == (sf.B, sf.H, sf.W, 3)
    assert np.all((outputs[key] >= 0) & (outputs[key] <= 1))


def test_no_affine_eval_mode_matches_hand_assembly(inputs, eval_no_affine):
  (loss, (stats, terms, _)), _, (h_loss, (_, h_terms)) = eval_no_affine
  assert sf.rel_err(loss, h_loss) <= TERM_TOL
  _assert_terms(terms, h_terms)
  assert not any(k.startswith("sadc/") or "affine" in k for k in terms)
  np.testing.assert_allclose(terms["loss"], terms["loss_base"] + 0.2 * terms["loss_dc"],
                             rtol=1e-6)
  # Eval mode leaves the running statistics exactly as they were.
  for got, want in zip(jax.tree_util.tree_leaves(stats), jax.tree_util.tree_leaves(inputs[1])):
    np.testing.assert_array_equal(got, want)


def test_jit_matches_no_jit(eval_no_affine):
  (loss, (stats, terms, outputs)), (e_loss, (e_stats, e_terms, e_outputs)), _ = eval_no_affine
  assert sf.rel_err(loss, e_loss) <= TERM_TOL
  _assert_terms(terms, e_terms)
  _assert_trees(stats, e_stats, 0.0, "running statistics")
  _assert_trees(outputs, e_outputs, 1e-5, "outputs")


@pytest.mark.parametrize("virtual_targets,multi_frame", [(False, True), (True, False),
                                                         (False, False)])
def test_ablation_options_leave_their_terms_out_of_the_loss(inputs, eval_no_affine,
                                                            virtual_targets, multi_frame):
  """``virtual_targets`` / ``multi_frame`` off: the same terms, fewer of them summed."""
  (_, (_, want, _)), _, _ = eval_no_affine
  fn = jax.jit(functools.partial(mono_vifi.compute_losses, nets=sf.nets(), use_affine=False,
                                 train=False, virtual_targets=virtual_targets,
                                 multi_frame=multi_frame))
  loss, (_, terms, _) = sf.to_numpy(fn(*inputs))
  used = mono_vifi.loss_selection(virtual_targets, multi_frame, use_affine=False)
  assert ("sf_nt" in used) == virtual_targets and ("mf_0" in used) == multi_frame
  base = sum(np.float64(want[f"base/{n}"]) for n in used if not n.startswith("svdc"))
  dc = sum(np.float64(want[f"svdc/{n[5:]}"]) for n in used if n.startswith("svdc"))
  np.testing.assert_allclose(terms["loss_base"], base, rtol=1e-5)
  np.testing.assert_allclose(terms["loss_dc"], dc, rtol=1e-5, atol=1e-9)
  np.testing.assert_allclose(loss, base + 0.2 * dc, rtol=1e-5)
  with pytest.raises(ValueError, match="use_affine needs loss.multi_frame"):
    mono_vifi.loss_selection(multi_frame=False, use_affine=True)


def test_ground_weight_adds_the_ground_bound_of_the_standard_views_depths(inputs,
                                                                          eval_no_affine):
  """``ground_weight`` (not official) adds its terms, ``losses.ground_bound_loss`` of each
  target's single- and multi-frame depth, to the loss and leaves the others alone."""
  (_, (_, want, _)), _, _ = eval_no_affine
  fn = jax.jit(functools.partial(mono_vifi.compute_losses, nets=sf.nets(), use_affine=False,
                                 train=False, ground_weight=0.5))
  loss, (_, terms, outputs) = sf.to_numpy(fn(*inputs))
  assert not any(k.startswith("ground/") for k in want)
  _assert_terms({k: v for k, v in terms.items() if k in want and not k.startswith("loss")},
                {k: v for k, v in want.items() if not k.startswith("loss")})
  names = [f"{kind}_{x}" for kind in ("sf", "mf") for x in mono_vifi.TARGETS]
  assert sorted(k for k in terms if k.startswith("ground/")) == sorted(f"ground/{n}" for n in names)
  _, inv_k = mono_vifi._intrinsics(inputs[3])  # pylint: disable=protected-access
  for key, name in (("disp/0", "sf_0"), ("disp_mf/0", "mf_0")):
    depth = geometry.disp_to_depth(jnp.asarray(outputs[key]))[1]
    assert sf.rel_err(terms[f"ground/{name}"], losses.ground_bound_loss(depth, inv_k)) <= TERM_TOL
  ground = sum(np.float64(terms[f"ground/{n}"]) for n in names)
  assert ground > 0  # random networks put points under the ground
  np.testing.assert_allclose(loss, terms["loss_base"] + 0.2 * terms["loss_dc"] + 0.5 * ground,
                             rtol=1e-5)


def test_photometric_levels_change_only_the_photometric_terms(inputs, eval_no_affine):
  """With ``photometric_levels`` (not official) every base term's photometric part is the
  mean of its levels, level 0 being the official one; the rest of the objective is as it was."""
  (_, (_, want, _)), _, _ = eval_no_affine
  fn = jax.jit(functools.partial(mono_vifi.compute_losses, nets=sf.nets(), use_affine=False,
                                 train=False, photometric_levels=2))
  loss, (_, terms, _) = sf.to_numpy(fn(*inputs))
  names = [n for n in mono_vifi.BASE_TERMS if f"base/{n}" in want]
  assert sorted(k for k in terms if k.startswith("photometric_level1/")) == sorted(
      f"photometric_level1/{n}" for n in names)
  for n in names:
    assert sf.rel_err(terms[f"photometric/{n}"],
                      (np.float64(want[f"photometric/{n}"]) + terms[f"photometric_level1/{n}"]) / 2
                      ) <= TERM_TOL
    assert sf.rel_err(terms[f"base/{n}"], np.float64(want[f"base/{n}"])
                      - want[f"photometric/{n}"] + terms[f"photometric/{n}"]) <= TERM_TOL
  unchanged = {k: v for k, v in want.items()
               if not k.startswith(("loss", "base/", "photometric/"))}
  _assert_terms({k: terms[k] for k in unchanged}, unchanged)
  np.testing.assert_allclose(loss, terms["loss_base"] + 0.2 * terms["loss_dc"], rtol=1e-5)


def test_intrinsics_inverse_is_numpy_pinv():
  """compute_losses builds K⁻¹ with jnp's pinv; the dataset's inv_K is numpy's."""
  k3 = sf.batch()["K"]
  k, inv_k = intrinsics.device_4x4(jnp.asarray(k3))
  want = np.tile(np.eye(4, dtype=np.float32), (k3.shape[0], 1, 1))
  want[:, :3, :3] = k3
  np.testing.assert_array_equal(k, want)
  np.testing.assert_allclose(inv_k, np.linalg.pinv(want), rtol=0, atol=1e-6)
  np.testing.assert_allclose(np.asarray(inv_k) @ want, np.broadcast_to(np.eye(4), want.shape),
                             atol=1e-6)


def test_batch_inv_k_is_used_when_given():
  """Pipeline batches carry numpy's K⁻¹ (``inv_K``); compute_losses uses it."""
  params, stats, vfi = sf.split_variables(sf.variables())
  base = {k: jnp.asarray(v) for k, v in sf.batch().items()}
  fn = jax.jit(lambda b: mono_vifi.compute_losses(params, stats, vfi, b, sf.loss_key(),
                                                  nets=sf.nets(), use_affine=False)[0])
  exact = intrinsics.inverse_4x4(sf.batch()["K"])
  loss_np = fn(dict(base, inv_K=jnp.asarray(exact)))
  scaled = exact.copy()
  scaled[:, :2, :3] *= 1.2  # a different back-projection: another loss
  loss_scaled = fn(dict(base, inv_K=jnp.asarray(scaled)))
  loss_device = fn(base)  # no inv_K: the device's pinv
  assert abs(float(loss_np) - float(loss_device)) <= 1e-4 * abs(float(loss_device))
  assert abs(float(loss_scaled) - float(loss_np)) > 1e-3 * abs(float(loss_np))


def test_bfloat16_compute_keeps_float32_losses():
  """``dtype=bfloat16``: convolutions in bf16, parameters, disparities and losses float32."""
  params, stats, vfi = sf.split_variables(sf.variables())
  batch = {k: jnp.asarray(v) for k, v in sf.batch().items()}

  def run(nets):
    fn = jax.jit(lambda p: mono_vifi.compute_losses(p, stats, vfi, batch, sf.loss_key(), nets=nets,
                                                    use_affine=False))
    return fn(params)

  loss32, (_, terms32, out32) = run(sf.nets())
  loss16, (stats16, terms16, out16) = run(mono_vifi.Networks.resnet18(sf.VFI_SIZE,
                                                                      dtype=jnp.bfloat16))
  assert loss16.dtype == jnp.float32 and out16["disp/0"].dtype == jnp.float32
  assert all(v.dtype == jnp.float32 for v in jax.tree_util.tree_leaves(stats16))
  assert np.isfinite(float(loss16))
  # bf16 has 8 mantissa bits: the terms move by about 1%, not more.
  np.testing.assert_allclose(float(loss16), float(loss32), rtol=3e-2)
  for k in ("base/sf_0", "base/mf_0", "svdc/0"):
    np.testing.assert_allclose(float(terms16[k]), float(terms32[k]), rtol=1e-1, atol=1e-4)


def test_interpolated_virtual_poses_are_fractions_of_the_real_pairs(inputs, eval_no_affine):
  """``virtual_pose="interpolated"``: two pose calls on the real pairs; the virtual targets'
  poses are their constant-velocity fractions; target t's terms are unchanged."""
  e = mono_vifi.EMBT
  np.testing.assert_array_equal(mono_vifi.virtual_pose_mix(0.5), [[1, 0], [0, 1], [0.5, 0],
                                                                  [0.5, 1], [1, 0.5], [0, 0.5]])
  params, stats, _, batch, _ = inputs
  nets = sf.nets()
  a = jnp.asarray(batch["frames_aug"], jnp.float32)

  def motion(x0, x1):  # the decoder's (axis-angle, translation) of one pair, [B, 3] each
    f = nets.pose_encoder.apply({"params": params["pose_encoder"],
                                 "batch_stats": stats["pose_encoder"]},
                                jnp.concatenate([x0, x1], -1), train=False)
    aa, t = nets.pose.apply({"params": params["pose"]}, f)
    return aa[:, 0], t[:, 0]

  (aa_b, t_b), (aa_f, t_f) = motion(a[:, 0], a[:, 1]), motion(a[:, 1], a[:, 2])
  make = geometry.transformation_from_parameters
  want_prev = [make(aa_b, t_b, True), make(e * aa_b, e * t_b, True),
               make(aa_b + e * aa_f, t_b + e * t_f, True)]
  want_next = [make(aa_f, t_f), make((1 - e) * aa_b + aa_f, (1 - e) * t_b + t_f),
               make((1 - e) * aa_f, (1 - e) * t_f)]
  t_prev, t_next, _ = mono_vifi._pose_transforms(  # pylint: disable=protected-access
      nets, params, stats, jnp.stack([a[:, 0], a[:, 1]]), jnp.stack([a[:, 1], a[:, 2]]),
      train=False, mix=mono_vifi.virtual_pose_mix())
  np.testing.assert_allclose(t_prev, jnp.stack(want_prev), atol=1e-6)
  np.testing.assert_allclose(t_next, jnp.stack(want_next), atol=1e-6)

  fn = jax.jit(functools.partial(mono_vifi.compute_losses, nets=nets, use_affine=False,
                                 train=False, virtual_pose="interpolated"))
  _, (_, terms, _) = sf.to_numpy(fn(*inputs))
  (_, (_, network, _)), _, _ = eval_no_affine
  for name in ("base/sf_0", "base/mf_0"):  # the real target's poses are the same calls
    assert sf.rel_err(terms[name], network[name]) <= TERM_TOL, name
  assert sf.rel_err(terms["base/sf_nt"], network["base/sf_nt"]) > 1e-4
  with pytest.raises(ValueError, match="virtual_pose must be one of"):
    mono_vifi.compute_losses(*inputs, nets=nets, use_affine=False, virtual_pose="exact")


def test_interior_sadc_mask_changes_the_sadc_terms_only(inputs, ours_train):
  """``sadc_mask="interior"``: SADC over ``affine.interior_mask``; every other term is the
  official objective's."""
  fn = jax.jit(functools.partial(mono_vifi.compute_losses, nets=sf.nets(), train=True,
                                 sadc_mask="interior"))
  loss, (_, terms, _) = sf.to_numpy(fn(*inputs))
  official = ours_train[2]
  for name, value in official.items():
    if name.startswith("sadc/") or name in ("loss", "loss_dc"):
      continue
    assert sf.rel_err(terms[name], value) <= TERM_TOL, name
  for x in mono_vifi.TARGETS:
    assert sf.rel_err(terms[f"sadc/{x}"], official[f"sadc/{x}"]) > 1e-3, x
  np.testing.assert_allclose(loss, terms["loss_base"] + 0.2 * terms["loss_dc"], rtol=1e-6)
  with pytest.raises(ValueError, match="sadc_mask must be one of"):
    mono_vifi.compute_losses(*inputs, nets=sf.nets(), sadc_mask="strict")


def test_exact_virtual_frames_replace_the_teachers(inputs, eval_no_affine):
  """``virtual_frames="exact"``: the virtual targets are the batch's ``frames_virtual``.
  Given the teacher's own frames it computes the official terms; given others, only the
  virtual targets' terms move."""
  params, stats, vfi, batch, key = inputs
  (_, (_, official, outputs)), _, _ = eval_no_affine
  fn = jax.jit(functools.partial(mono_vifi.compute_losses, nets=sf.nets(), use_affine=False,
                                 train=False, virtual_frames="exact"))
  teachers = dict(batch, frames_virtual=np.stack([outputs["vfi/nt"], outputs["vfi/pt"]], 1))
  _, (_, terms, out) = sf.to_numpy(fn(params, stats, vfi, teachers, key))
  _assert_terms(terms, official)
  frames = np.asarray(batch["frames"], np.float32)
  others = dict(batch, frames_virtual=frames[:, [0, 2]])
  _, (_, terms, out) = sf.to_numpy(fn(params, stats, vfi, others, key))
  np.testing.assert_array_equal(out["vfi/nt"], frames[:, 0])
  for name in ("base/sf_0", "base/mf_0", "svdc/0"):
    assert sf.rel_err(terms[name], official[name]) <= TERM_TOL, name
  for name in ("base/sf_nt", "base/sf_pt", "base/mf_nt", "base/mf_pt"):
    assert sf.rel_err(terms[name], official[name]) > 1e-4, name
  # One role each: the targets move the photometric terms only; the inputs move the
  # disparities too, and with them SVDC, as the exact frames in both roles do.
  for mode in ("exact_targets", "exact_inputs"):
    _, (_, split, out) = sf.to_numpy(jax.jit(functools.partial(
        mono_vifi.compute_losses, nets=sf.nets(), use_affine=False, train=False,
        virtual_frames=mode))(params, stats, vfi, others, key))
    svdc_as = official if mode == "exact_targets" else terms
    for name in ("base/sf_0", "base/mf_0", "svdc/0"):
      assert sf.rel_err(split[name], official[name]) <= TERM_TOL, (mode, name)
    for name in ("svdc/nt", "svdc/pt"):
      assert sf.rel_err(split[name], svdc_as[name]) <= TERM_TOL, (mode, name)
    for name in ("base/sf_nt", "base/mf_pt"):  # (the fixture's disparities barely follow input)
      assert sf.rel_err(split[name], official[name]) > 2 * TERM_TOL, (mode, name)
      assert sf.rel_err(split[name], terms[name]) > 2 * TERM_TOL, (mode, name)
    want = frames[:, 0] if mode == "exact_targets" else outputs["vfi/nt"]
    np.testing.assert_array_equal(out["vfi/nt"], want)
  with pytest.raises(ValueError, match="needs the batch's frames_virtual"):
    mono_vifi.compute_losses(params, stats, vfi, batch, key, nets=sf.nets(), use_affine=False,
                             virtual_frames="exact")
  with pytest.raises(ValueError, match="virtual_frames must be one of"):
    mono_vifi.compute_losses(params, stats, vfi, batch, key, nets=sf.nets(), use_affine=False,
                             virtual_frames="oracle")


@functools.lru_cache(maxsize=None)
def _forward_without_affine():
  """``compute_losses`` on the fixtures' batch (no affine branch), jitted once per process."""
  _, stats, vfi = sf.split_variables(sf.variables())
  batch = {k: jnp.asarray(v) for k, v in sf.batch().items()}
  return jax.jit(lambda p: mono_vifi.compute_losses(p, stats, vfi, batch, sf.loss_key(),
                                                    nets=sf.nets(), use_affine=False))


def test_multi_from_single_makes_the_multi_frame_model_a_copy():
  """After ``multi_from_single`` the multi-frame disparity equals the single-frame
  one for every target (ResNet features are ReLU outputs, so the fusion's ELU
  passes them), the SVDC terms vanish, and only depth_mf and fusion change."""
  params = sf.split_variables(sf.variables())[0]
  new = mono_vifi.multi_from_single(params)
  for name in set(params) - {"depth_mf", "fusion_module"}:
    _assert_trees(new[name], params[name], 0.0, name)
  _assert_trees(new["depth_mf"], params["depth"], 0.0, "depth_mf")
  kernel = new["fusion_module"]["fusion_conv"]["0"]["conv"]["conv"]["kernel"]
  c = kernel.shape[-1]
  np.testing.assert_array_equal(kernel[0, 0, :c], np.eye(c))
  assert not np.any(kernel[0, 0, c:])
  forward = _forward_without_affine()
  _, (_, before, out_before) = forward(params)
  _, (_, after, out_after) = forward(new)
  assert min(float(before[f"svdc/{x}"]) for x in mono_vifi.TARGETS) > 1e-4
  for x in mono_vifi.TARGETS:
    assert abs(float(after[f"svdc/{x}"])) < 1e-9, x
    assert sf.rel_err(after[f"base/sf_{x}"], before[f"base/sf_{x}"]) <= TERM_TOL, x
  np.testing.assert_allclose(out_after["disp_mf/0"], out_after["disp/0"], rtol=1e-6, atol=1e-7)


def test_monocular_objective_is_the_real_target_term():
  """The warm-up objective equals compute_losses' ``sf_0`` term (the same pose,
  encoder and decoder calls, each normalised by its own batch statistics), trains
  no multi-frame network, and updates each running statistic once per call."""
  params, stats, vfi = sf.split_variables(sf.variables())
  batch = {k: jnp.asarray(v) for k, v in sf.batch().items()}
  nets = sf.nets()
  full = _forward_without_affine()
  mono = jax.jit(jax.value_and_grad(
      lambda p: mono_vifi.monocular_losses(p, stats, vfi, batch, sf.loss_key(), nets=nets),
      has_aux=True))
  _, (_, want, _) = full(params)
  (loss, (new_stats, terms, outputs)), grads = mono(params)
  for part in ("base", "photometric", "smoothness", "automask_fraction"):
    assert sf.rel_err(terms[f"{part}/sf_0"], want[f"{part}/sf_0"]) <= TERM_TOL, part
  assert float(loss) == float(terms["base/sf_0"]) and float(terms["loss_dc"]) == 0.0
  a = batch["frames_aug"]
  t_next = mono_vifi._pose_transforms(  # pylint: disable=protected-access
      nets, params, stats, jnp.stack([a[:, 0], a[:, 1]]), jnp.stack([a[:, 1], a[:, 2]]),
      train=True)[1]
  for i, axis in enumerate("xyz"):  # the pose health metric: mean |t| of target -> next
    assert sf.rel_err(terms[f"pose/abs_translation_{axis}"],
                      np.mean(np.abs(np.asarray(t_next)[0][:, i, 3]))) <= TERM_TOL, axis
  assert outputs["disp/0"].shape == batch["frames"].shape[:1] + batch["frames"].shape[2:4] + (1,)
  for name in ("depth_mf", "fusion_module"):
    assert all(not np.any(g) for g in jax.tree_util.tree_leaves(grads[name])), name
  for name in ("encoder", "depth", "pose_encoder", "pose"):
    assert any(np.any(g) for g in jax.tree_util.tree_leaves(grads[name])), name
  # Running statistics: one encoder call on a0, then the two pose calls in order.
  m = mono_vifi.BN_MOMENTUM

  def call_stats(module, variables, x):
    zeros = jax.tree_util.tree_map(jnp.zeros_like, variables["batch_stats"])
    _, upd = module.apply({"params": variables["params"], "batch_stats": zeros}, x, train=True,
                          mutable=["batch_stats"])
    return upd["batch_stats"]

  enc = {"params": params["encoder"], "batch_stats": stats["encoder"]}
  want_enc = jax.tree_util.tree_map(lambda r, s: (1 - m) * r + s, stats["encoder"],
                                    call_stats(nets.encoder, enc, a[:, 1]))
  pose = {"params": params["pose_encoder"], "batch_stats": stats["pose_encoder"]}
  want_pose = stats["pose_encoder"]
  for x in (jnp.concatenate([a[:, 0], a[:, 1]], -1), jnp.concatenate([a[:, 1], a[:, 2]], -1)):
    want_pose = jax.tree_util.tree_map(lambda r, s: (1 - m) * r + s, want_pose,
                                       call_stats(nets.pose_encoder, pose, x))
  _assert_trees(new_stats["encoder"], want_enc, STATS_TOL, "encoder statistics")
  _assert_trees(new_stats["pose_encoder"], want_pose, STATS_TOL, "pose statistics")


def test_picking_calls_is_slicing_and_its_gradient_is_pads():
  """``_take`` selects calls as the gather would, and neither it nor its gradient
  gathers or scatters (a scatter's zero buffer of the whole stack was held through
  the backward pass)."""
  x = jnp.arange(5 * 2 * 3, dtype=jnp.float32).reshape(5, 2, 3)
  for idx in (3, [1, 2, 3], [0, 4, 0, 2]):
    np.testing.assert_array_equal(mono_vifi._take({"f": x}, idx)["f"], np.asarray(x)[np.asarray(idx)])
  w = jnp.linspace(1.0, 2.0, 4 * 2 * 3).reshape(4, 2, 3)
  f = lambda x: jnp.sum(mono_vifi._take(x, [0, 4, 0, 2]) * w)
  want = np.zeros((5, 2, 3), np.float32)
  for row, i in enumerate([0, 4, 0, 2]):
    want[i] += np.asarray(w[row])
  np.testing.assert_allclose(jax.grad(f)(x), want, rtol=1e-6)
  prims = {e.primitive.name for e in jax.make_jaxpr(jax.grad(f))(x).jaxpr.eqns}
  assert not prims & {"gather", "scatter-add", "scatter_add", "scatter"}, prims


@pytest.mark.parametrize("levels", [2, 3])
def test_photometric_levels_average_the_term_over_an_image_pyramid(levels):
  """``photometric_levels`` (not official): level 0 is the official term, level l the same
  on 2^l-block means of the images, depth and mask with the intrinsics of the pooled
  pixel grid (hand-built here); the term is their mean, the smoothness stays full size."""
  rng = np.random.default_rng(3)
  b, h, w = 2, 16, 32
  img = lambda: jnp.asarray(rng.uniform(size=(b, h, w, 3)), jnp.float32)
  target, prev, nxt = img(), img(), img()
  disp = jnp.asarray(rng.uniform(0.05, 0.5, size=(b, h, w, 1)), jnp.float32)
  depth = geometry.disp_to_depth(disp)[1]
  mask = jnp.asarray(rng.uniform(size=(b, h, w, 1)) > 0.2, jnp.float32)
  k_np = np.array([[0.58 * w, 0, 0.5 * w, 0], [0, 1.92 * h, 0.5 * h, 0], [0, 0, 1, 0],
                   [0, 0, 0, 1]], np.float32)
  k = jnp.asarray(np.stack([k_np] * b))
  inv_k = jnp.asarray(np.linalg.inv(k))
  pose = lambda tz: jnp.asarray(np.stack([np.eye(4)] * b), jnp.float32).at[:, 2, 3].set(tz)
  key = jax.random.PRNGKey(0)
  args = (disp, depth, target, prev, nxt, pose(0.02), pose(-0.02), mask, key)
  official, official_terms = mono_vifi._base_term(*args, k=k, inv_k=inv_k,
                                                  smoothness_weight=1e-3)
  got, terms = mono_vifi._base_term(*args, k=k, inv_k=inv_k, smoothness_weight=1e-3,
                                    photometric_levels=levels)

  def pool(x, f):
    x = np.asarray(x)
    return jnp.asarray(x.reshape(b, h // f, f, w // f, f, x.shape[-1]).mean(axis=(2, 4)))

  photos = [official_terms["photometric"]]
  for level in range(1, levels):
    f = 2 ** level
    kc = k_np.copy()
    kc[:2, :2] /= f
    kc[:2, 2] = (k_np[:2, 2] - (f - 1) / 2) / f
    kc_b = jnp.asarray(np.stack([kc] * b))
    inv_kc = jnp.asarray(np.linalg.inv(kc_b))
    t_l, p_l, n_l, d_l, m_l = (pool(x, f) for x in (target, prev, nxt, depth, mask))
    warped = [geometry.reproject(p_l, d_l, kc_b, inv_kc, pose(0.02)),
              geometry.reproject(n_l, d_l, kc_b, inv_kc, pose(-0.02))]
    want, _ = losses.min_reprojection_loss(t_l, warped, [p_l, n_l],
                                           jax.random.fold_in(key, level), m_l)
    np.testing.assert_allclose(terms[f"photometric_level{level}"], want, rtol=1e-5, atol=1e-6)
    photos.append(want)
  photo = sum(photos) / levels
  np.testing.assert_allclose(terms["photometric"], photo, rtol=1e-5)
  np.testing.assert_array_equal(terms["smoothness"], official_terms["smoothness"])
  np.testing.assert_allclose(got, photo + 1e-3 * official_terms["smoothness"], rtol=1e-5)
  assert float(official) == float(official_terms["photometric"]
                                  + 1e-3 * official_terms["smoothness"])
  assert set(terms) == set(official_terms) | {f"photometric_level{l}" for l in range(1, levels)}
