"""Tests for mono_vifi_jax.losses: hand-computed values, a PyTorch reference written from
torch primitives (NCHW, mirroring the official train.py / layers.py formulas), gradients."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from jax.test_util import check_grads

from mono_vifi_jax import losses

# ----------------------------------------------------------------------------- torch reference


def t_ssim(x, y):
  x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
  pool = lambda a: F.avg_pool2d(a, 3, 1)
  mu_x, mu_y = pool(x), pool(y)
  sigma_x = pool(x ** 2) - mu_x ** 2
  sigma_y = pool(y ** 2) - mu_y ** 2
  sigma_xy = pool(x * y) - mu_x * mu_y
  c1, c2 = 0.01 ** 2, 0.03 ** 2
  num = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
  den = (mu_x ** 2 + mu_y ** 2 + c1) * (sigma_x + sigma_y + c2)
  return torch.clamp((1 - num / den) / 2, 0, 1)


def t_photometric(pred, target):
  l1 = torch.abs(target - pred).mean(1, True)
  return 0.85 * t_ssim(pred, target).mean(1, True) + 0.15 * l1


def t_smooth(disp, img):
  gdx = torch.abs(disp[:, :, :, :-1] - disp[:, :, :, 1:])
  gdy = torch.abs(disp[:, :, :-1, :] - disp[:, :, 1:, :])
  gix = torch.mean(torch.abs(img[:, :, :, :-1] - img[:, :, :, 1:]), 1, keepdim=True)
  giy = torch.mean(torch.abs(img[:, :, :-1, :] - img[:, :, 1:, :]), 1, keepdim=True)
  return (gdx * torch.exp(-gix)).mean() + (gdy * torch.exp(-giy)).mean()


def t_base(disp, target, warped, sources, noise, mask=None):
  """Auto-masked min reprojection + 1e-3 normalised smoothness; noise [B, S, H, W] ~ N(0, 1)."""
  reproj = torch.cat([t_photometric(w, target) for w in warped], 1)
  ident = torch.cat([t_photometric(s, target) for s in sources], 1) + noise * 0.00001
  to_optimise, idxs = torch.min(torch.cat((ident, reproj), 1), dim=1)
  if mask is not None:
    to_optimise = to_optimise * mask[:, 0]
  automask = (idxs > ident.shape[1] - 1).float().unsqueeze(1)
  norm_disp = disp / (disp.mean(2, True).mean(3, True) + 1e-7)
  loss = to_optimise.mean() + 1e-3 * t_smooth(norm_disp, target)
  return loss, to_optimise, idxs, automask


def t_si_log(pred, target, mask=None, beta=0.5):
  if mask is None:
    mask = torch.ones_like(pred)
  mask = mask[:, 0]
  diff = torch.log(pred[:, 0] + 1e-7) * mask - torch.log(target[:, 0] + 1e-7) * mask
  n = mask.sum(1).sum(1) + 1e-8
  loss = (diff ** 2).sum(1).sum(1) / n - beta * diff.sum(1).sum(1) ** 2 / n ** 2
  return loss.mean()


def _t(x):
  """NHWC numpy -> NCHW torch."""
  return torch.from_numpy(np.ascontiguousarray(np.asarray(x).transpose(0, 3, 1, 2)))


def _images(seed, n, b=2, h=12, w=16, c=3):
  rng = np.random.default_rng(seed)
  return [rng.uniform(0, 1, (b, h, w, c)).astype(np.float32) for _ in range(n)]


def _max_rel(a, b):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-6)))


# ----------------------------------------------------------------------------- SSIM / photometric

def test_ssim_identical_images_is_zero():
  (x,) = _images(0, 1)
  out = losses.ssim(jnp.asarray(x), jnp.asarray(x))
  assert out.shape == x.shape and out.dtype == jnp.float32
  assert float(jnp.max(jnp.abs(out))) <= 1e-7


def test_ssim_and_photometric_of_constant_images():
  a, b = 0.2, 0.6
  x = jnp.full((1, 4, 5, 3), a, jnp.float32)
  y = jnp.full((1, 4, 5, 3), b, jnp.float32)
  c1 = 0.01 ** 2
  # Zero variance: SSIM = (2ab + C1) C2 / ((a^2 + b^2 + C1) C2).
  expected = (1 - (2 * a * b + c1) / (a * a + b * b + c1)) / 2
  # Worst case for float32: E[x^2] - E[x]^2 cancels, leaving a few 1e-8 of "variance"
  # that shows against C2 = 9e-4. PyTorch's float32 formula deviates likewise, and the
  # two differ by 1e-5 here, because XLA rewrites the pool's x / 9 as x * (1 / 9) (1 ulp).
  out = np.asarray(losses.ssim(x, y))
  np.testing.assert_allclose(out, np.full((1, 4, 5, 3), expected), rtol=3e-4)
  ref = t_ssim(_t(x), _t(y)).numpy().transpose(0, 2, 3, 1)
  np.testing.assert_allclose(out, ref, rtol=1e-4)
  np.testing.assert_allclose(losses.photometric_error(x, y),
                             np.full((1, 4, 5, 1), 0.85 * expected + 0.15 * abs(a - b)), rtol=3e-4)


def test_ssim_reflect_padding_hand_computed():
  """1x3 columns: reflection makes the left edge window [x1, x0, x1] (not [x0, x0, x1])."""
  x = jnp.array([0.0, 1.0, 0.0], jnp.float32).reshape(1, 1, 3, 1)
  x = jnp.concatenate([x, x], axis=1)  # H = 2 so rows reflect too
  y = jnp.zeros_like(x) + 0.5
  # Pixel (0, 0): the 3x3 window holds column values [1, 0, 1] in every row.
  mu_x, ex2 = 2 / 3, 2 / 3
  sig_x = ex2 - mu_x ** 2
  c1, c2 = 0.01 ** 2, 0.03 ** 2
  ssim_val = (2 * mu_x * 0.5 + c1) * c2 / ((mu_x ** 2 + 0.25 + c1) * (sig_x + c2))
  np.testing.assert_allclose(losses.ssim(x, y)[0, 0, 0, 0], (1 - ssim_val) / 2, rtol=1e-5)


def test_ssim_and_photometric_match_torch():
  x, y = _images(1, 2)
  ref = t_ssim(_t(x), _t(y)).numpy().transpose(0, 2, 3, 1)
  out = np.asarray(losses.ssim(jnp.asarray(x), jnp.asarray(y)))
  assert np.abs(out - ref).max() <= 5e-6
  out_jit = np.asarray(jax.jit(losses.ssim)(jnp.asarray(x), jnp.asarray(y)))
  assert np.abs(out_jit - ref).max() <= 5e-6
  ref_p = t_photometric(_t(x), _t(y)).numpy().transpose(0, 2, 3, 1)
  out_p = np.asarray(losses.photometric_error(jnp.asarray(x), jnp.asarray(y)))
  assert out_p.shape == (2, 12, 16, 1)
  assert np.abs(out_p - ref_p).max() <= 5e-6


# ----------------------------------------------------------------------------- min reprojection

def test_min_reprojection_channel_order_and_tie_break():
  """Target == prev source == every warped image: all four errors are 0. Without noise the
  first identity channel wins; the tie-break noise decides otherwise."""
  (tgt, other) = _images(2, 2, b=1, h=4, w=5)
  tgt_j, other_j = jnp.asarray(tgt), jnp.asarray(other)
  warped, sources = [tgt_j, tgt_j], [tgt_j, other_j]
  loss, aux = losses.min_reprojection_loss(tgt_j, warped, sources, None)
  assert float(loss) == 0.0
  np.testing.assert_array_equal(aux["argmin"], 0)
  np.testing.assert_array_equal(aux["automask"], 0.0)
  # Positive noise on I_prev lifts it above R_prev = 0, which then wins (channel 2).
  noise = np.zeros((1, 4, 5, 2), np.float32)
  noise[..., 0] = 1.0
  loss, aux = losses.min_reprojection_loss(tgt_j, warped, sources, jnp.asarray(noise))
  assert float(loss) == 0.0
  np.testing.assert_array_equal(aux["argmin"], 2)
  np.testing.assert_array_equal(aux["automask"], 1.0)
  # Negative noise: I_prev = -1e-5 wins and is the loss.
  loss, aux = losses.min_reprojection_loss(tgt_j, warped, sources, jnp.asarray(-noise))
  np.testing.assert_allclose(float(loss), -1e-5, rtol=1e-6)
  np.testing.assert_array_equal(aux["argmin"], 0)


def test_min_reprojection_picks_the_smaller_error_and_masks_after_min():
  tgt, src_far = _images(3, 2, b=1, h=4, w=6)
  tgt_j = jnp.asarray(tgt)
  close = jnp.asarray(np.clip(tgt + 0.01, 0, 1))
  # R_next is the clear winner everywhere: its error equals the per-pixel min.
  loss, aux = losses.min_reprojection_loss(
      tgt_j, [jnp.asarray(src_far), close], [jnp.asarray(src_far), jnp.asarray(src_far)], None)
  np.testing.assert_array_equal(aux["argmin"], 3)
  np.testing.assert_allclose(aux["min"], losses.photometric_error(close, tgt_j), rtol=1e-6)
  np.testing.assert_allclose(float(loss), float(jnp.mean(losses.photometric_error(close, tgt_j))),
                             rtol=1e-6)
  # The mask multiplies after the min; the mean still runs over all pixels.
  mask = np.zeros((1, 4, 6, 1), np.float32)
  mask[:, :2] = 1.0
  masked, _ = losses.min_reprojection_loss(
      tgt_j, [jnp.asarray(src_far), close], [jnp.asarray(src_far), jnp.asarray(src_far)], None,
      mask=jnp.asarray(mask))
  expected = float(jnp.sum(losses.photometric_error(close, tgt_j)[:, :2])) / 24
  np.testing.assert_allclose(float(masked), expected, rtol=1e-6)


def test_min_reprojection_with_key_is_deterministic_and_close():
  tgt, a, b, c, d = _images(4, 5, b=1, h=6, w=8)
  args = [jnp.asarray(tgt), [jnp.asarray(a), jnp.asarray(b)], [jnp.asarray(c), jnp.asarray(d)]]
  key = jax.random.key(0)
  l1, _ = losses.min_reprojection_loss(*args, key)
  l2, _ = losses.min_reprojection_loss(*args, key)
  l0, _ = losses.min_reprojection_loss(*args, None)
  assert float(l1) == float(l2)
  assert abs(float(l1) - float(l0)) <= 1e-4
  with pytest.raises(ValueError):
    losses.min_reprojection_loss(*args, jnp.zeros((1, 6, 8, 3)))


# ----------------------------------------------------------------------------- smoothness

def test_smoothness_hand_computed():
  disp = jnp.ones((2, 4, 5, 1), jnp.float32) * 0.3
  img = jnp.asarray(_images(5, 1, h=4, w=5)[0])
  assert float(losses.smoothness_loss(disp, img)) == 0.0
  assert float(losses.normalized_smoothness(disp, img)) == 0.0
  # Horizontal ramp, step 0.1 per column, on a constant image: 0.1 (x) + 0 (y).
  ramp = jnp.broadcast_to(0.1 * jnp.arange(5.0)[None, None, :, None], (1, 4, 5, 1))
  flat = jnp.full((1, 4, 5, 3), 0.5)
  np.testing.assert_allclose(float(losses.smoothness_loss(ramp, flat)), 0.1, rtol=1e-6)
  # A unit colour step between columns 1 and 2 damps that difference by exp(-1):
  # mean over the 4 column pairs = 0.1 * (3 + e^-1) / 4.
  step = flat.at[:, :, 2:].set(1.5)
  np.testing.assert_allclose(float(losses.smoothness_loss(ramp, step)),
                             0.1 * (3 + math.exp(-1)) / 4, rtol=1e-6)
  # The normalised version divides by the mean disparity 0.2 (and is scale invariant).
  np.testing.assert_allclose(float(losses.normalized_smoothness(ramp + 0.0, flat)), 0.1 / 0.2,
                             rtol=1e-5)
  np.testing.assert_allclose(float(losses.normalized_smoothness(3.0 * ramp, step)),
                             float(losses.normalized_smoothness(ramp, step)), rtol=1e-5)


def test_smoothness_matches_torch():
  (img,) = _images(6, 1)
  disp = np.random.default_rng(7).uniform(0.01, 1, (2, 12, 16, 1)).astype(np.float32)
  ref = float(t_smooth(_t(disp), _t(img)))
  assert _max_rel(losses.smoothness_loss(jnp.asarray(disp), jnp.asarray(img)), ref) <= 1e-5
  td = _t(disp)
  ref_n = float(t_smooth(td / (td.mean(2, True).mean(3, True) + 1e-7), _t(img)))
  assert _max_rel(losses.normalized_smoothness(jnp.asarray(disp), jnp.asarray(img)), ref_n) <= 1e-5


# ----------------------------------------------------------------------------- base loss

@pytest.mark.parametrize("use_mask", [False, True])
def test_base_loss_matches_torch(use_mask):
  tgt, wp, wn, sp, sn = _images(8, 5)
  rng = np.random.default_rng(9)
  disp = rng.uniform(0.01, 1, (2, 12, 16, 1)).astype(np.float32)
  noise = rng.standard_normal((2, 12, 16, 2)).astype(np.float32)
  mask = (rng.uniform(size=(2, 12, 16, 1)) > 0.3).astype(np.float32) if use_mask else None
  ref_loss, ref_min, ref_idx, ref_auto = t_base(
      _t(disp), _t(tgt), [_t(wp), _t(wn)], [_t(sp), _t(sn)], _t(noise),
      None if mask is None else _t(mask))
  loss, terms = losses.base_loss(
      jnp.asarray(disp), jnp.asarray(tgt), [jnp.asarray(wp), jnp.asarray(wn)],
      [jnp.asarray(sp), jnp.asarray(sn)], jnp.asarray(noise),
      mask=None if mask is None else jnp.asarray(mask))
  assert loss.dtype == jnp.float32 and loss.shape == ()
  assert _max_rel(loss, float(ref_loss)) <= 1e-5
  np.testing.assert_allclose(float(terms["photometric"]) + 1e-3 * float(terms["smoothness"]),
                             float(loss), rtol=1e-6)
  _, aux = losses.min_reprojection_loss(
      jnp.asarray(tgt), [jnp.asarray(wp), jnp.asarray(wn)], [jnp.asarray(sp), jnp.asarray(sn)],
      jnp.asarray(noise), mask=None if mask is None else jnp.asarray(mask))
  assert np.abs(np.asarray(aux["min"])[..., 0] - ref_min.numpy()).max() <= 2e-6
  np.testing.assert_array_equal(aux["argmin"], ref_idx.numpy())
  np.testing.assert_array_equal(np.asarray(aux["automask"])[..., 0], ref_auto[:, 0].numpy())
  np.testing.assert_allclose(float(terms["automask_fraction"]), float(ref_auto.mean()), rtol=1e-6)
  # Every channel wins somewhere, so the order [I_prev, I_next, R_prev, R_next] is exercised.
  assert set(np.unique(ref_idx.numpy())) == {0, 1, 2, 3}


def test_base_loss_jit_and_vmap():
  tgt, wp, wn, sp, sn = (jnp.asarray(x) for x in _images(10, 5, b=2, h=8, w=8))
  disp = jnp.asarray(np.random.default_rng(11).uniform(0.1, 1, (2, 8, 8, 1)).astype(np.float32))
  key = jax.random.key(1)
  eager, _ = losses.base_loss(disp, tgt, [wp, wn], [sp, sn], key)
  jitted, _ = jax.jit(losses.base_loss)(disp, tgt, [wp, wn], [sp, sn], key)
  np.testing.assert_allclose(float(jitted), float(eager), rtol=1e-6)
  # vmap over an extra leading axis (two targets), one key each.
  stack = lambda a: jnp.stack([a, a[::-1]])
  keys = jax.random.split(key, 2)
  out, terms = jax.jit(jax.vmap(losses.base_loss))(stack(disp), stack(tgt), [stack(wp), stack(wn)],
                                          [stack(sp), stack(sn)], keys)
  single, _ = losses.base_loss(disp, tgt, [wp, wn], [sp, sn], keys[0])
  np.testing.assert_allclose(float(out[0]), float(single), rtol=1e-6)
  assert out.shape == (2,) and terms["smoothness"].shape == (2,)


# ----------------------------------------------------------------------------- SI-log

def test_si_log_constant_scale():
  rng = np.random.default_rng(12)
  tgt = rng.uniform(1, 10, (2, 6, 7, 1)).astype(np.float32)
  s = 1.7
  for beta in (0.5, 0.0, 1.0):
    val = float(losses.si_log_loss(jnp.asarray(s * tgt), jnp.asarray(tgt), beta=beta))
    np.testing.assert_allclose(val, (1 - beta) * math.log(s) ** 2, rtol=1e-4, atol=1e-7)
  # A mask selecting the region with ratio s (elsewhere ratio 3) sees only that region.
  pred = np.where(np.arange(7)[None, None, :, None] < 3, s * tgt, 3.0 * tgt)
  mask = (np.arange(7)[None, None, :, None] < 3).astype(np.float32) * np.ones_like(tgt)
  val = float(losses.si_log_loss(jnp.asarray(pred), jnp.asarray(tgt), jnp.asarray(mask)))
  np.testing.assert_allclose(val, 0.5 * math.log(s) ** 2, rtol=1e-4)
  # [B, H, W] inputs work as well.
  np.testing.assert_allclose(
      float(losses.si_log_loss(jnp.asarray(pred[..., 0]), jnp.asarray(tgt[..., 0]),
                               jnp.asarray(mask[..., 0]))), val, rtol=1e-6)


def test_si_log_matches_torch_values_and_gradients():
  rng = np.random.default_rng(13)
  pred = rng.uniform(0.5, 50, (2, 12, 16, 1)).astype(np.float32)
  tgt = rng.uniform(0.5, 50, (2, 12, 16, 1)).astype(np.float32)
  mask = (rng.uniform(size=(2, 12, 16, 1)) > 0.4).astype(np.float32)
  for m in (None, mask):
    tp, tt = _t(pred).requires_grad_(True), _t(tgt).requires_grad_(True)
    ref = t_si_log(tp, tt, None if m is None else _t(m))
    ref.backward()
    ref = ref.detach()
    mj = None if m is None else jnp.asarray(m)
    val, (gp, gt) = jax.value_and_grad(losses.si_log_loss, argnums=(0, 1))(
        jnp.asarray(pred), jnp.asarray(tgt), mj)
    assert _max_rel(val, ref.item()) <= 1e-5
    # No stop-gradient: both arguments receive (opposite) gradients.
    np.testing.assert_allclose(gp, tp.grad.numpy().transpose(0, 2, 3, 1), rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(gt, tt.grad.numpy().transpose(0, 2, 3, 1), rtol=1e-4, atol=1e-9)
    assert float(jnp.abs(gt).max()) > 0


def test_check_grads_si_log_and_photometric():
  rng = np.random.default_rng(14)
  with jax.enable_x64(True):
    pred = jnp.asarray(rng.uniform(1, 5, (2, 3, 4, 1)))
    tgt = jnp.asarray(rng.uniform(1, 5, (2, 3, 4, 1)))
    check_grads(jax.jit(losses.si_log_loss), (pred, tgt), order=2, modes=("fwd", "rev"), eps=1e-4)
    x = jnp.asarray(rng.uniform(0, 1, (1, 4, 5, 3)))
    y = jnp.asarray(rng.uniform(0, 1, (1, 4, 5, 3)))
    check_grads(jax.jit(losses.photometric_error), (x, y), order=1, modes=("fwd", "rev"),
                eps=1e-5)


def _level_ground(h_px=16, w_px=24, fy=20.0, cy=7.5, height=1.5, far=50.0):
  """Depth of a level camera ``height`` above a flat ground (rows above the horizon at
  ``far``), and its inverse intrinsics."""
  k = np.array([[20.0, 0, 12.0, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)
  slope = (np.arange(h_px, dtype=np.float64)[:, None] - cy) / fy * np.ones((1, w_px))
  depth = np.where(slope > 0, height / np.maximum(slope, 1e-9), far)
  depth = np.minimum(depth, far).astype(np.float32)[None, ..., None]
  return depth, np.linalg.inv(k)[None].astype(np.float32), slope


def test_ground_bound_is_zero_on_and_above_the_ground_and_scale_invariant():
  depth, inv_k, _ = _level_ground()
  # Objects standing on the ground (nearer than it) cost nothing either.
  nearer = depth.copy()
  nearer[0, 9:13, 4:10] = nearer[0, 12, 4:10]  # a box whose foot is at row 12
  for d in (depth, nearer, 7.0 * nearer):
    assert float(losses.ground_bound_loss(d, inv_k)) < 1e-6


def test_ground_bound_hand_computed():
  depth, inv_k, slope = _level_ground()
  below = int(np.sum(slope > np.tan(np.deg2rad(losses.GROUND_MARGIN_DEG))))
  far = depth.copy()
  far[0, 10, 5] *= math.e        # ln excess 1
  far[0, 11, 6:8] *= math.e ** 2  # ln excess 2, two pixels
  far[0, 8, 3] *= math.e         # 0.5 row below the horizon: inside the margin, free
  expected = (1 + 2 * 2) / below
  np.testing.assert_allclose(float(losses.ground_bound_loss(far, inv_k)), expected, rtol=1e-5)
  # The batch mean; a camera twice as high (its own band says so) changes nothing.
  both = np.concatenate([far, 2.0 * depth])
  np.testing.assert_allclose(float(losses.ground_bound_loss(both, np.concatenate([inv_k] * 2))),
                             expected / 2, rtol=1e-5)


def test_ground_bound_pulls_only_the_points_below_the_ground():
  depth, inv_k, _ = _level_ground()
  scene = depth.copy()
  scene[0, :12] *= 0.9  # above the bottom band (rows 12-15, the ground): nearer than the ground
  scene[0, 10, 5] *= 3.0  # under the ground
  scene[0, 12, 8] *= 0.5  # in the band, nearer than the ground
  grad = np.array(jax.grad(lambda d: losses.ground_bound_loss(d, inv_k))(jnp.asarray(scene)))
  assert grad[0, 10, 5, 0] > 0  # decreasing the too-far depth lowers the loss
  assert grad[0, 12, 8, 0] == 0
  grad[0, 10, 5, 0] = 0
  # Nothing else above the band (the band's points on the ground sit at the bound, up
  # to rounding).
  np.testing.assert_array_equal(grad[0, :12], 0)
