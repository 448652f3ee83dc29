"""VFI losses against an independent PyTorch implementation written here from torch primitives.

The PyTorch side builds the census patches the way the reference does (a
``F.conv2d`` with one-hot k×k kernels and zero padding, NCHW), so agreement also
checks the neighbour order, the padding, the border mask and the reductions.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from torch_ref import F, to_nchw, torch

from mono_vifi_jax import vfi_losses

TOL = 1e-5


# ----------------------------------------------------------------------------- torch reference


def t_one_hot(k):
  """[k², 1, k, k] one-hot correlation kernels, output channel 7·row + col."""
  return torch.eye(k * k, dtype=torch.float32).reshape(k * k, 1, k, k)


def t_border(x, r):
  b, _, h, w = x.shape
  return F.pad(torch.ones(b, 1, h - 2 * r, w - 2 * r, dtype=x.dtype), [r] * 4)


def t_code(x, k):
  """Census code of every channel of x [B, C, H, W] -> [B, C·k², H, W]."""
  b, c, h, w = x.shape
  flat = x.reshape(b * c, 1, h, w)
  d = F.conv2d(flat, t_one_hot(k), padding=k // 2) - flat
  d = d.reshape(b, c * k * k, h, w)
  return d / torch.sqrt(0.81 + d ** 2)


def t_dist(cx, cy, x, k):
  diff = cx - cy
  dist = (diff ** 2 / (0.1 + diff ** 2)).mean(dim=1, keepdim=True)
  return (dist * t_border(x, k // 2)).mean()


def t_ternary(x, y):
  return t_dist(t_code(x.mean(1, keepdim=True), 7), t_code(y.mean(1, keepdim=True), 7).detach(), x, 7)


def t_geometry(x, y):
  return t_dist(t_code(x, 3), t_code(y, 3), x, 3)


def t_charbonnier(d):
  return ((d ** 2 + 1e-6) ** 0.5).mean()


# ----------------------------------------------------------------------------- tests


def test_charbonnier_matches_torch_and_zero_case(rng):
  x = rng.normal(size=(2, 9, 11, 3)).astype(np.float32)
  got = float(vfi_losses.charbonnier(jnp.asarray(x)))
  assert abs(got - float(t_charbonnier(torch.from_numpy(x)))) < TOL
  assert float(vfi_losses.charbonnier(jnp.zeros((2, 4, 4, 3)))) == pytest.approx(1e-3, rel=1e-6)


@pytest.mark.parametrize("shape", [(2, 16, 24, 3), (1, 9, 13, 3)])
def test_ternary_matches_torch(rng, shape):
  pred = rng.random(shape).astype(np.float32)
  target = np.clip(pred + 0.2 * rng.normal(size=shape), 0, 1).astype(np.float32)
  got = float(vfi_losses.ternary_loss(jnp.asarray(pred), jnp.asarray(target)))
  want = float(t_ternary(to_nchw(pred), to_nchw(target)))
  assert abs(got - want) < TOL


def test_ternary_gradient_matches_torch_and_stops_at_target(rng):
  pred = rng.random((2, 12, 14, 3)).astype(np.float32)
  target = rng.random((2, 12, 14, 3)).astype(np.float32)
  g_pred, g_target = jax.grad(vfi_losses.ternary_loss, argnums=(0, 1))(jnp.asarray(pred),
                                                                       jnp.asarray(target))
  tp = to_nchw(pred).clone().requires_grad_(True)
  tt = to_nchw(target).clone().requires_grad_(True)
  t_ternary(tp, tt).backward()
  want = tp.grad.permute(0, 2, 3, 1).numpy()
  assert np.max(np.abs(np.asarray(g_pred) - want)) < 1e-7 + 1e-5 * np.max(np.abs(want))
  assert np.max(np.abs(np.asarray(g_pred))) > 0
  assert np.all(np.asarray(g_target) == 0.0)


def test_ternary_hand_cases():
  img = np.random.default_rng(1).random((1, 10, 12, 3)).astype(np.float32)
  assert float(vfi_losses.ternary_loss(jnp.asarray(img), jnp.asarray(img))) == 0.0
  # A brightness offset does not change a census code (away from the masked border).
  assert float(vfi_losses.ternary_loss(jnp.asarray(img), jnp.asarray(img + 0.3))) < 1e-12
  # 7×7 image: only the centre pixel survives the 3-pixel border mask. An impulse of
  # height a (on every channel, so grey = a) against a black target: 48 neighbours
  # differ by −a, the centre by 0; the mean runs over 49 channels and 49 pixels.
  a = 0.7
  pred = np.zeros((1, 7, 7, 3), np.float32)
  pred[0, 3, 3] = a
  q2 = a * a / (0.81 + a * a)
  want = (48 / 49) * q2 / (0.1 + q2) / 49
  got = float(vfi_losses.ternary_loss(jnp.asarray(pred), jnp.zeros_like(jnp.asarray(pred))))
  assert got == pytest.approx(want, rel=1e-6)


def test_geometry_matches_torch_with_gradients_into_both(rng):
  x = rng.normal(size=(2, 8, 10, 5)).astype(np.float32)
  y = (x + 0.5 * rng.normal(size=x.shape)).astype(np.float32)
  got = float(vfi_losses.geometry_loss(jnp.asarray(x), jnp.asarray(y)))
  tx = to_nchw(x).clone().requires_grad_(True)
  ty = to_nchw(y).clone().requires_grad_(True)
  want = t_geometry(tx, ty)
  assert abs(got - want.item()) < TOL
  want.backward()
  gx, gy = jax.grad(vfi_losses.geometry_loss, argnums=(0, 1))(jnp.asarray(x), jnp.asarray(y))
  for g, t in ((gx, tx), (gy, ty)):
    t_g = t.grad.permute(0, 2, 3, 1).numpy()
    assert np.max(np.abs(t_g)) > 0
    assert np.max(np.abs(np.asarray(g) - t_g)) < 1e-5 * np.max(np.abs(t_g))


def test_vfi_loss_matches_torch(rng):
  b, h, w = 2, 16, 32
  chans = (6, 8, 10)
  imgt = rng.random((b, h, w, 3)).astype(np.float32)
  mean = rng.random((b, 1, 1, 1)).astype(np.float32) * 0.5
  merge = (imgt - mean + 0.1 * rng.normal(size=imgt.shape)).astype(np.float32)
  outputs = {"merge": jnp.asarray(merge), "mean": jnp.asarray(mean), "imgt_feats": []}
  t_geo = 0.0
  for k, c in enumerate(chans, start=1):
    s = 2 ** k
    ft = rng.normal(size=(b, h // s, w // s, c)).astype(np.float32)
    fg = (ft + 0.3 * rng.normal(size=ft.shape)).astype(np.float32)
    outputs[f"ft_{k}"] = jnp.asarray(ft)
    outputs["imgt_feats"].append(jnp.asarray(fg))
    t_geo = t_geo + t_geometry(to_nchw(ft), to_nchw(fg))
  outputs["imgt_feats"] = tuple(outputs["imgt_feats"])
  loss, terms = vfi_losses.vfi_loss(outputs, jnp.asarray(imgt))
  t_target = to_nchw(imgt) - torch.from_numpy(mean).permute(0, 3, 1, 2)
  t_merge = to_nchw(merge)
  want = t_charbonnier(t_merge - t_target) + t_ternary(t_merge, t_target) + 0.01 * t_geo
  assert abs(float(loss) - float(want)) < TOL
  assert float(terms["loss"]) == float(loss)
  parts = terms["charbonnier"] + terms["ternary"] + terms["geometry"]
  assert abs(float(parts) - float(loss)) < 1e-6
  geo_sum = sum(float(terms[f"geometry_{k}"]) for k in (1, 2, 3))
  assert float(terms["geometry"]) == pytest.approx(0.01 * geo_sum, rel=1e-5)
  assert "flow" not in terms  # the official loss has no flow term


def test_flow_supervision_by_hand(rng):
  """Not official: the end-point error to exact flows, added with its weight."""
  zero = jnp.zeros((1, 2, 3, 2))
  np.testing.assert_allclose(vfi_losses.flow_loss(zero, zero), np.sqrt(1e-6), rtol=1e-6)
  off = zero.at[0, 0, 0].set(jnp.array([3.0, 4.0]))  # one pixel of six off by 5 px
  np.testing.assert_allclose(vfi_losses.flow_loss(off, zero), (5.0 + 5 * 1e-3) / 6, rtol=1e-5)
  b, h, w = 2, 16, 32
  outputs = {"merge": jnp.zeros((b, h, w, 3)), "mean": jnp.zeros((b, 1, 1, 1)),
             "imgt_feats": tuple(jnp.zeros((b, h // 2 ** k, w // 2 ** k, 4)) for k in (1, 2, 3)),
             "flow0": jnp.asarray(rng.normal(size=(b, h, w, 2)), jnp.float32),
             "flow1": jnp.asarray(rng.normal(size=(b, h, w, 2)), jnp.float32)}
  outputs.update({f"ft_{k}": outputs["imgt_feats"][k - 1] for k in (1, 2, 3)})
  imgt = jnp.zeros((b, h, w, 3))
  gt = (jnp.zeros((b, h, w, 2)), outputs["flow1"] + 1.0)
  base, _ = vfi_losses.vfi_loss(outputs, imgt)
  loss, terms = vfi_losses.vfi_loss(outputs, imgt, gt, flow_weight=0.1)
  epe0 = vfi_losses.flow_loss(outputs["flow0"], gt[0])
  np.testing.assert_allclose(terms["flow_epe"], 0.5 * (epe0 + np.sqrt(2 + 1e-6)), rtol=1e-5)
  np.testing.assert_allclose(loss - base, 0.1 * 2 * terms["flow_epe"], rtol=1e-5)
  with pytest.raises(ValueError, match="needs the exact flows"):
    vfi_losses.vfi_loss(outputs, imgt, None, flow_weight=0.1)
