"""The affine augmentation against independent references: PIL, torch operators, geometry."""

import math
import random

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from mono_vifi_jax import affine, box_resize, warp
from mono_vifi_jax.data import affine_params
from torch_ref import F, to_nchw, to_nhwc, torch

H, W = 32, 96
# KITTI-like normalised intrinsics, scaled to pixels at H×W as the dataset does.
K_NORM = np.array([[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]], np.float32)


def _pixel_k(batch):
  k = K_NORM.copy()
  k[0] *= W
  k[1] *= H
  return np.broadcast_to(k, (batch, 3, 3)).copy()


def _params(seed, batch=3, height=H, width=W):
  return affine_params.sample_affine_params(np.random.default_rng(seed), batch, height, width)


# ---------------------------------------------------------------------------
# Torch-side references, written from the operators' documented semantics.
# ---------------------------------------------------------------------------

def _tv_rotate_torch(x, angle):
  """torchvision.transforms.functional.rotate on a tensor (bilinear, no fill).

  torchvision builds the *inverse* map (output -> input) for a counter-clockwise
  rotation by ``angle`` about the image centre, [[cos r, sin r, 0], [-sin r,
  cos r, 0]] with r = radians(-angle), applies it to a grid of pixel centres
  measured from the centre (half-integers), normalises by (W/2, H/2) and calls
  grid_sample(align_corners=False, padding_mode="zeros").
  """
  n, _, h, w = x.shape
  r = math.radians(-angle)
  theta = torch.tensor([[math.cos(r), math.sin(r), 0.0], [-math.sin(r), math.cos(r), 0.0]],
                       dtype=torch.float32)[None]
  base = torch.empty(1, h, w, 3)
  base[..., 0] = torch.linspace(-w * 0.5 + 0.5, w * 0.5 - 0.5, steps=w)
  base[..., 1] = torch.linspace(-h * 0.5 + 0.5, h * 0.5 - 0.5, steps=h)[:, None]
  base[..., 2] = 1.0
  scaled = theta.transpose(1, 2) / torch.tensor([0.5 * w, 0.5 * h])
  grid = base.view(1, h * w, 3).bmm(scaled).view(1, h, w, 2).expand(n, h, w, 2)
  return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def _affine_loop_torch(img, angles, boxes):
  """train.py:affine_transform, sample by sample: rotate, crop, F.interpolate."""
  x = to_nchw(img)
  out = []
  for b in range(x.shape[0]):
    x0, y0, w, h = (int(v) for v in boxes[b])
    xb = _tv_rotate_torch(x[b:b + 1], float(angles[b]))[:, :, y0:y0 + h, x0:x0 + w]
    out.append(F.interpolate(xb, [x.shape[2], x.shape[3]], mode="bilinear", align_corners=False))
  return to_nhwc(torch.cat(out))


def _restore_loop_torch(depth, angles, boxes, ratios):
  """The restoration inside compute_depth_consistency_loss_affine, per sample."""
  d = to_nchw(depth)
  out = []
  for b in range(d.shape[0]):
    x0, y0, w, h = (int(v) for v in boxes[b])
    small = F.interpolate(d[b:b + 1], [h, w], mode="bilinear", align_corners=False)
    canvas = torch.zeros(1, 1, d.shape[2], d.shape[3])
    canvas[:, :, y0:y0 + h, x0:x0 + w] = small
    out.append(_tv_rotate_torch(canvas, -float(angles[b])) * float(ratios[b]))
  return to_nhwc(torch.cat(out))


def _si_log_torch(pred, target, mask, beta=0.5):
  mask = mask[:, 0]
  d = torch.log(pred[:, 0] + 1e-7) * mask - torch.log(target[:, 0] + 1e-7) * mask
  n = mask.sum((1, 2)) + 1e-8
  return ((d ** 2).sum((1, 2)) / n - beta * d.sum((1, 2)) ** 2 / n ** 2).mean()


def _si_log_jax(pred, target, mask, beta=0.5):
  d = jnp.log(pred + 1e-7) * mask - jnp.log(target + 1e-7) * mask
  n = jnp.sum(mask, axis=(1, 2, 3)) + 1e-8
  return jnp.mean(jnp.sum(d ** 2, (1, 2, 3)) / n - beta * jnp.sum(d, (1, 2, 3)) ** 2 / n ** 2)


# ---------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------

def test_params_replay_the_reference_python_random_stream():
  seed, batch = 7, 6
  ref_rng, rng = random.Random(seed), random.Random(seed)
  ref = []
  for _ in range(batch):  # The dataset's draws, in its order.
    ratio = ref_rng.uniform(1.2, 2.0)
    hr, wr = int(H * ratio), int(W * ratio)
    w0 = int((wr - W) * ref_rng.random())
    h0 = int((hr - H) * ref_rng.random())
    angle = ref_rng.uniform(-5, 5)
    box = [round(w0 / ratio), round(h0 / ratio), round(W / ratio), round(H / ratio)]
    ref.append((ratio, hr, wr, w0, h0, angle, box))
  u = np.array([[rng.random() for _ in range(4)] for _ in range(batch)])
  p = affine_params.affine_params_from_uniforms(u, H, W)
  for b, (ratio, hr, wr, w0, h0, angle, box) in enumerate(ref):
    assert p["ratio"][b] == ratio and p["angle"][b] == angle  # bit-exact float64
    assert (p["hr"][b], p["wr"][b], p["w0"][b], p["h0"][b]) == (hr, wr, w0, h0)
    assert p["box"][b].tolist() == box


def test_box_rounding_is_half_to_even():
  # ratio 1.25, W = 90: W/ratio = 72 exactly; w0 = 5 -> 4.0; w0/ratio = 2.5 -> 2 (not 3).
  u = np.array([[0.0625, 5.5 / 22, 0.0, 0.5]])  # ratio = 1.2 + 0.8·0.0625 = 1.25
  p = affine_params.affine_params_from_uniforms(u, 40, 90)
  assert p["ratio"][0] == 1.25 and p["wr"][0] == 112 and p["w0"][0] == 5
  assert p["box"][0].tolist() == [round(5 / 1.25), 0, 72, 32] == [4, 0, 72, 32]
  u = np.array([[0.0625, 2.5 / 22, 0.0, 0.5]])  # w0 = 2 -> 1.6 -> 2
  assert affine_params.affine_params_from_uniforms(u, 40, 90)["box"][0, 0] == 2


def test_sampling_is_deterministic_and_in_range():
  a, b = _params(3, batch=64), _params(3, batch=64)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k])
  assert not np.array_equal(a["angle"], _params(4, batch=64)["angle"])
  key = jax.random.PRNGKey(0)
  ka = affine_params.sample_affine_params(key, 64, H, W)
  kb = affine_params.sample_affine_params(key, 64, H, W)
  for k in ka:
    np.testing.assert_array_equal(ka[k], kb[k])
  for p in (a, ka):
    assert np.all((p["ratio"] >= 1.2) & (p["ratio"] < 2.0))
    assert np.all(np.abs(p["angle"]) <= 5.0)
    assert np.all((p["w0"] >= 0) & (p["w0"] + W <= p["wr"]))
    assert np.all((p["h0"] >= 0) & (p["h0"] + H <= p["hr"]))
    x0, y0, w, h = p["box"].T
    # The box always fits in the frame (the reference's paste relies on it).
    assert np.all((x0 >= 0) & (x0 + w <= W) & (y0 >= 0) & (y0 + h <= H))


# ---------------------------------------------------------------------------
# Rc and the pose conjugation
# ---------------------------------------------------------------------------

def test_rectification_matches_reference_float32_arithmetic():
  # Bit for bit: torch's float32 3x3 products sum in order without FMA, and so does Rc
  # (a BLAS product differs by 1 ulp in most of these matrices).
  n = 64
  p = _params(11, batch=n)
  k = _pixel_k(n)
  rc = affine_params.rectification_matrix(k, p["ratio"], p["angle"], p["w0"], p["h0"], p["wr"],
                                          p["hr"])
  assert rc.dtype == np.float32 and rc.shape == (n, 3, 3)
  for b in range(n):
    ratio, angle = float(p["ratio"][b]), float(p["angle"][b])
    wr, hr, w0, h0 = (int(p[n][b]) for n in ("wr", "hr", "w0", "h0"))
    k4 = np.eye(4, dtype=np.float32)
    k4[:3, :3] = k[b]
    kt = torch.from_numpy(k4)[:3, :3]
    ikt = torch.from_numpy(np.linalg.pinv(k4))[:3, :3]
    a = math.pi / 180 * angle
    rot = torch.tensor([[math.cos(a), math.sin(a), 0], [-math.sin(a), math.cos(a), 0], [0, 0, 1]])
    fs = 1 / ratio
    tau = rot @ torch.tensor([-fs * wr / 2, -fs * hr / 2, fs - 1]) + torch.tensor(
        [(wr / 2 - w0) * fs, (hr / 2 - h0) * fs, 0])
    ref = ikt @ rot @ kt
    ref[:, 2] += ikt @ tau
    np.testing.assert_array_equal(rc[b], ref.numpy())


def test_matmul32_sums_in_order_without_fma():
  a = np.array([[1.0, 2.0 ** -24, -1.0]], np.float32)
  b = np.array([[1.0], [1.0], [1.0 + 2.0 ** -23]], np.float32)
  # In order: 1 + 2^-24 rounds to 1 (ties to even), then 1 - (1 + 2^-23) = -2^-23.
  np.testing.assert_array_equal(affine_params._matmul32(a, b), [[-(2.0 ** -23)]])
  rng = np.random.default_rng(0)
  x = rng.normal(size=(50, 3, 3)).astype(np.float32)
  y = rng.normal(size=(50, 3, 3)).astype(np.float32)
  want = np.zeros_like(x)
  for i in range(3):
    for j in range(3):
      acc = np.float32(0)
      for kk in range(3):
        acc = np.float32(acc + np.float32(x[:, i, kk] * y[:, kk, j]))
      want[:, i, j] = acc
  np.testing.assert_array_equal(affine_params._matmul32(x, y), want)


def test_rectification_geometric_meaning(rng):
  p = _params(5, batch=4)
  k = _pixel_k(4).astype(np.float64)
  rc = affine_params.rectification_matrix(k, p["ratio"], p["angle"], p["w0"], p["h0"], p["wr"],
                                          p["hr"]).astype(np.float64)
  n = 50
  uv = np.stack([rng.uniform(0, W, n), rng.uniform(0, H, n), np.ones(n)], -1)
  z = rng.uniform(1.0, 80.0, n)
  for b in range(4):
    x_cam = z[:, None] * (np.linalg.inv(k[b]) @ uv.T).T
    y_cam = (rc[b] @ x_cam.T).T
    proj = (k[b] @ y_cam.T).T
    pix = proj[:, :2] / proj[:, 2:]
    a = np.deg2rad(p["angle"][b])
    r2 = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    centre = np.array([p["wr"][b] / 2, p["hr"][b] / 2])
    expect = (r2 @ (p["ratio"][b] * uv[:, :2] - centre).T).T + centre - [p["w0"][b], p["h0"][b]]
    np.testing.assert_allclose(pix, expect, atol=2e-3)
    np.testing.assert_allclose(y_cam[:, 2], z / p["ratio"][b], rtol=1e-5)


def test_rectification_direction_matches_pil_rotation():
  # A bright dot moved by PIL's zoom + rotate + crop lands where Rc sends it.
  p = _params(9, batch=1)
  ratio = p["ratio"][0]
  wr, hr, w0, h0 = (int(p[n][0]) for n in ("wr", "hr", "w0", "h0"))
  angle = 4.0
  k = _pixel_k(1)[0].astype(np.float64)

  def rc_pixel(deg, uv):
    rc = affine_params.rectification_matrix(k, p["ratio"], np.array([deg]), p["w0"], p["h0"],
                                            p["wr"], p["hr"])[0].astype(np.float64)
    q = k @ rc @ np.linalg.inv(k) @ np.array([uv[0], uv[1], 1.0])
    return q[:2] / q[2]

  # Pick the source pixel whose image is near the view's right edge, far from the
  # centre, where the two rotation directions differ most.
  a = np.deg2rad(angle)
  r2 = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
  centre = np.array([wr / 2, hr / 2])
  src = (r2.T @ (np.array([W - 8.0, H - 6.0]) + [w0, h0] - centre) + centre) / ratio
  u, v = np.round(src).astype(int)
  img = np.zeros((H, W), np.float32)
  img[v, u] = 1.0
  big = Image.fromarray(img, "F").resize((wr, hr), Image.Resampling.BILINEAR)
  out = np.asarray(big.rotate(angle, resample=Image.Resampling.BILINEAR).crop(
      (w0, h0, w0 + W, h0 + H)))
  ys, xs = np.mgrid[:H, :W]
  found = np.array([(xs * out).sum(), (ys * out).sum()]) / out.sum()
  # Rc ignores PIL's half-pixel offsets and the int() of wr, hr (docs/conventions.md §12): ~0.5 px.
  err = np.linalg.norm(rc_pixel(angle, (u, v)) - found)
  assert err < 0.8, err
  assert np.linalg.norm(rc_pixel(-angle, (u, v)) - found) > 3.0


def test_rectify_pose_identity_and_conjugation(rng):
  rc = affine_params.rectification_matrix(_pixel_k(2), *(_params(2, batch=2)[n] for n in (
      "ratio", "angle", "w0", "h0", "wr", "hr")))
  eye = np.broadcast_to(np.eye(4, dtype=np.float32), (2, 4, 4))
  out = np.asarray(affine.rectify_pose(eye, rc))
  np.testing.assert_allclose(out[:, :3], np.eye(4)[None, :3].repeat(2, 0), atol=1e-5)
  np.testing.assert_array_equal(out[:, 3], 0.0)  # Row 3 is all zeros, as in the reference.
  t = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
  q, _ = np.linalg.qr(rng.standard_normal((2, 3, 3)))
  t[:, :3, :3] = q * np.sign(np.linalg.det(q))[:, None, None]
  t[:, :3, 3] = rng.standard_normal((2, 3))
  out = np.asarray(affine.rectify_pose(t, rc))
  rc64 = rc.astype(np.float64)
  np.testing.assert_allclose(out[:, :3, :3], rc64 @ t[:, :3, :3] @ np.linalg.inv(rc64),
                             rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(out[:, :3, 3], np.einsum("bij,bj->bi", rc64, t[:, :3, 3]),
                             rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(out[:, 3], 0.0)


# ---------------------------------------------------------------------------
# Rotation, image affine, depth restoration
# ---------------------------------------------------------------------------

def test_rotations_match_torchvision_reconstruction(rng):
  img = rng.standard_normal((4, H, W, 2)).astype(np.float32)
  angles = np.array([4.3, -2.9, 0.0, -5.0])
  ref = np.concatenate([to_nhwc(_tv_rotate_torch(to_nchw(img[b:b + 1]), float(angles[b])))
                        for b in range(4)])
  # The same rotation through F.affine_grid (normalised coordinates, aspect-scaled).
  th = [[[math.cos(a), -math.sin(a) * H / W, 0], [math.sin(a) * W / H, math.cos(a), 0]]
        for a in np.deg2rad(angles)]
  grid = F.affine_grid(torch.tensor(th, dtype=torch.float32), (4, 2, H, W), align_corners=False)
  ref2 = to_nhwc(F.grid_sample(to_nchw(img), grid, padding_mode="zeros", align_corners=False))
  # Different float32 roundings of the same coordinates: ~1e-6 px, i.e. ~1e-5
  # on unit-variance noise.
  np.testing.assert_allclose(ref, ref2, atol=1e-4)
  np.testing.assert_allclose(warp.rotate(img, angles.astype(np.float32)), ref, atol=1e-4)
  # The host version follows torchvision's arithmetic: bit-exact where PyTorch's
  # kernel takes the FMA path it emulates, ~1e-5 apart on CPUs where it does not.
  np.testing.assert_allclose(affine_params._tv_rotate_np(img, angles), ref, atol=3e-5)


def test_rotation_matches_pil_on_float_images(rng):
  img = rng.uniform(0, 1, (H, W)).astype(np.float32)
  ys, xs = np.mgrid[:H, :W].astype(np.float64)
  for angle in (4.7, -3.1, 1e-3, -5.0):
    pil = np.asarray(Image.fromarray(img, "F").rotate(angle, resample=Image.Resampling.BILINEAR))
    ours = np.asarray(warp.rotate(img[None, :, :, None], np.array([angle], np.float32)))[0, ..., 0]
    # PIL clamps border taps where torchvision reads zeros: compare where all
    # four taps are inside the image.
    a = np.deg2rad(angle)
    x, y = xs + 0.5 - W / 2, ys + 0.5 - H / 2
    sx = x * np.cos(a) - y * np.sin(a) + W / 2 - 0.5
    sy = x * np.sin(a) + y * np.cos(a) + H / 2 - 0.5
    inner = (sx >= 0) & (sx <= W - 1) & (sy >= 0) & (sy <= H - 1)
    assert inner.mean() > 0.8
    np.testing.assert_allclose(ours[inner], pil[inner], atol=2e-5)


def test_crop_resize_gather_equals_crop_then_interpolate(rng):
  img = rng.standard_normal((3, H, W, 3)).astype(np.float32)
  boxes = np.array([[3, 2, 80, 27], [0, 0, W, H], [10, 7, 48, 16]])
  ref = []
  for b in range(3):
    x0, y0, w, h = boxes[b]
    ref.append(F.interpolate(to_nchw(img[b:b + 1, y0:y0 + h, x0:x0 + w]), [H, W],
                             mode="bilinear", align_corners=False))
  ref = to_nhwc(torch.cat(ref))
  out = jax.jit(lambda x, bx: box_resize.crop_resize(jnp, x, bx))(img, boxes.astype(np.int32))
  np.testing.assert_allclose(out, ref, atol=1e-6)
  np.testing.assert_allclose(box_resize.crop_resize(np, img, boxes), ref, atol=1e-6)


def test_affine_image_matches_per_sample_torch_loop(rng):
  p = _params(21, batch=3)
  img = rng.uniform(0, 1, (3, H, W, 3)).astype(np.float32)
  angle = p["angle"].astype(np.float32)
  ref = _affine_loop_torch(img, angle, p["box"])
  out = jax.jit(affine.affine_image)(img, angle, p["box"].astype(np.int32))
  assert out.shape == (3, H, W, 3)
  np.testing.assert_allclose(out, ref, atol=3e-5)


def test_restore_depth_matches_per_sample_torch_loop(rng):
  p = _params(22, batch=3)
  depth = rng.uniform(1, 50, (3, H, W, 1)).astype(np.float32)
  angle, ratio = p["angle"].astype(np.float32), p["ratio"].astype(np.float32)
  ref = _restore_loop_torch(depth, angle, p["box"], ratio)
  out = jax.jit(affine.restore_depth)(depth, angle, p["box"].astype(np.int32), ratio)
  np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-3)
  # Outside the restored region the depth is exactly zero, as in the reference.
  np.testing.assert_array_equal(np.asarray(out)[ref == 0], 0.0)


def test_restore_undoes_affine_inside_the_view():
  # A smooth depth field survives affine_image then restore_depth (×ratio undone).
  p = _params(23, batch=2)
  ys, xs = np.mgrid[:H, :W].astype(np.float32)
  depth = np.broadcast_to((10 + 0.05 * xs + 0.1 * ys)[None, ..., None], (2, H, W, 1))
  angle, ratio, box = p["angle"].astype(np.float32), p["ratio"].astype(np.float32), p["box"]

  @jax.jit
  def round_trip(d):
    return affine.restore_depth(affine.affine_image(d, angle, box) / ratio[:, None, None, None],
                                angle, box, ratio)

  back = np.asarray(round_trip(depth))
  # Away from the rims that the two zero-filled rotations blend, it is accurate.
  inner = np.abs(np.asarray(round_trip(np.ones_like(depth))) - 1) < 1e-4
  assert inner.mean() > 0.3
  np.testing.assert_allclose(back[inner], depth[inner], rtol=2e-3)


# ---------------------------------------------------------------------------
# Masks
# ---------------------------------------------------------------------------

def _mask_rec_pil(angle, w0, h0, wr, hr, height, width):
  white = Image.new("L", (int(wr), int(hr)), 255)
  rot = white.rotate(float(angle), resample=Image.Resampling.BILINEAR, expand=False)
  m = np.asarray(rot.crop((int(w0), int(h0), int(w0) + width, int(h0) + height)), np.float32) / 255
  return (m > 0).astype(np.float32)


@pytest.mark.parametrize("height,width", [(32, 96), (24, 40), (17, 33), (64, 64)])
def test_mask_rec_matches_pil(height, width):
  p = affine_params.sample_affine_params(np.random.default_rng(height * width), 24, height, width)
  # Add edge cases: zero, the extremes, tiny, and an out-of-range angle.
  p["angle"][:6] = [0.0, 5.0, -5.0, 1e-9, -1e-7, 30.0]
  ours = affine_params.valid_mask_rec(p["angle"], p["w0"], p["h0"], p["wr"], p["hr"], height, width)
  assert ours.shape == (24, height, width, 1) and ours.dtype == np.float32
  ref = np.stack([_mask_rec_pil(p["angle"][b], p["w0"][b], p["h0"][b], p["wr"][b], p["hr"][b],
                                height, width) for b in range(24)])
  np.testing.assert_array_equal(ours[..., 0], ref)
  assert ref[1:].min() == 0.0  # The rotations do cut corners.


def test_mask_cons_matches_torch():
  p = _params(31, batch=6)
  p["angle"][0] = 0.0
  mask_rec = affine_params.valid_mask_rec(p["angle"], p["w0"], p["h0"], p["wr"], p["hr"], H, W)
  ours = affine_params.valid_mask_cons(mask_rec, p["angle"], p["box"])
  for b in range(6):
    x0, y0, w, h = (int(v) for v in p["box"][b])
    small = F.interpolate(to_nchw(mask_rec[b:b + 1]), [h, w], mode="bilinear", align_corners=False)
    canvas = torch.zeros(1, 1, H, W)
    canvas[:, :, y0:y0 + h, x0:x0 + w] = small
    ref = (_tv_rotate_torch(canvas, -float(p["angle"][b])) > 0).float()
    np.testing.assert_array_equal(ours[b, ..., 0], ref[0, 0].numpy())
  # The restored region is smaller than the frame and inside it.
  assert 0.3 < ours.mean() < 1.0


def test_host_affine_entries_shapes():
  p = _params(41, batch=2)
  e = affine_params.host_affine_entries(p, K_NORM * np.array([[W], [H], [1]], np.float32), H, W)
  assert e["Rc"].shape == (2, 3, 3) and e["Rc"].dtype == np.float32
  assert e["ratio"].dtype == np.float32 and e["angle"].dtype == np.float32
  assert e["box"].dtype == np.int32 and e["box"].shape == (2, 4)
  assert e["valid_mask_rec"].shape == e["valid_mask_cons"].shape == (2, H, W, 1)


# ---------------------------------------------------------------------------
# SADC
# ---------------------------------------------------------------------------

def _sadc_inputs(rng, seed=51, batch=3):
  p = _params(seed, batch=batch)
  mask_rec = affine_params.valid_mask_rec(p["angle"], p["w0"], p["h0"], p["wr"], p["hr"], H, W)
  cons = affine_params.valid_mask_cons(mask_rec, p["angle"], p["box"])
  d = [rng.uniform(1, 60, (batch, H, W, 1)).astype(np.float32) for _ in range(3)]
  return p, cons, d


def test_sadc_loss_matches_per_sample_torch_loop(rng):
  p, cons, (da, dsf, dmf) = _sadc_inputs(rng)
  angle, ratio = p["angle"].astype(np.float32), p["ratio"].astype(np.float32)
  restored = torch.from_numpy(_restore_loop_torch(da, angle, p["box"], ratio)).permute(0, 3, 1, 2)
  ref = 0.0
  for b in range(3):
    m = to_nchw(cons[b:b + 1])
    ref += float(_si_log_torch(restored[b:b + 1], to_nchw(dmf[b:b + 1]), m))
    ref += float(_si_log_torch(restored[b:b + 1], to_nchw(dsf[b:b + 1]), m))
  ref /= 3
  loss = jax.jit(lambda x: affine.sadc_loss(x, dsf, dmf, cons, angle, p["box"], ratio,
                                            si_log_fn=_si_log_jax))
  np.testing.assert_allclose(float(loss(da)), ref, rtol=1e-5)
  grad = jax.jit(jax.grad(loss))(da)
  assert np.all(np.isfinite(grad)) and float(jnp.abs(grad).max()) > 0


def test_sadc_loss_default_uses_project_si_log(rng):
  losses = pytest.importorskip("mono_vifi_jax.losses")
  p, cons, (da, dsf, dmf) = _sadc_inputs(rng, seed=52, batch=2)
  args = (da, dsf, dmf, cons, p["angle"].astype(np.float32), p["box"],
          p["ratio"].astype(np.float32))
  project = jax.jit(lambda *a: affine.sadc_loss(*a))(*args)
  local = jax.jit(lambda *a: affine.sadc_loss(*a, si_log_fn=_si_log_jax))(*args)
  np.testing.assert_allclose(project, local, rtol=1e-5)
  assert callable(losses.si_log_loss)


def test_interior_mask_drops_the_pixels_blended_with_the_zero_fill():
  """A view whose depth is exactly the original's divided by the ratio: over the interior
  mask SADC is zero up to rounding; over valid_mask_cons the blended rim makes it large."""
  p = _params(53, batch=4)
  p["angle"][0] = 0.0  # no rotation: the only blend is the pasted box's resize
  mask_rec = affine_params.valid_mask_rec(p["angle"], p["w0"], p["h0"], p["wr"], p["hr"], H, W)
  cons = affine_params.valid_mask_cons(mask_rec, p["angle"], p["box"])
  angle, ratio, box = p["angle"].astype(np.float32), p["ratio"].astype(np.float32), p["box"]
  interior = np.asarray(jax.jit(affine.interior_mask)(cons, mask_rec, angle, box))
  assert set(np.unique(interior)) <= {0.0, 1.0}
  assert np.all(interior <= cons)  # inside valid_mask_cons
  # The rim is a small part of the mask, and where the weight is 1 the pixel stays.
  weight = np.asarray(affine.restore_depth(mask_rec, angle, box, np.ones(4, np.float32)))
  np.testing.assert_array_equal(interior, cons * (weight >= 1 - 1e-3))
  assert 0.0 < 1 - interior.sum() / cons.sum() < 0.5
  depth = np.full((4, H, W, 1), 12.0, np.float32)
  view = depth / ratio[:, None, None, None]  # what a consistent network predicts in the view
  def sadc(mask):
    return float(affine.sadc_loss(view, depth, depth, mask, angle, box, ratio))
  assert sadc(interior) < 1e-9
  assert sadc(cons) > 0.01


def test_rectified_pose_explains_the_affine_view_of_the_synthetic_world():
  """End to end on rendered frames: the affine views made as the data pipeline makes
  them, the affine view's depth ``Z/ratio``, and the world's true motion rectified by
  ``Rc`` reproject frame −1's view onto frame 0's as well as the plain warp does for the
  plain frames; the unrectified motion does not."""
  from mono_vifi_jax import geometry  # pylint: disable=import-outside-toplevel
  from mono_vifi_jax.data import augment, synthetic  # pylint: disable=import-outside-toplevel
  h, w = 64, 192
  scene = synthetic.make_scene(0)
  native = [synthetic.render_frame(scene, t, 2 * h, 2 * w) for t in (9, 10)]
  small = [synthetic.render_frame(scene, t, h, w) for t in (9, 10)]
  k3 = small[1]["K"]
  k4 = np.eye(4, dtype=np.float32)
  k4[:3, :3] = k3
  inv_k4 = np.linalg.inv(k4).astype(np.float32)
  motion = (np.linalg.inv(small[0]["pose"].astype(np.float64))
            @ small[1]["pose"].astype(np.float64)).astype(np.float32)[None]  # T_0→−1
  static = ~small[1]["dynamic"]

  def warp_error(src, tgt, depth, t, mask):
    got = geometry.reproject(jnp.asarray(src)[None], jnp.asarray(depth)[None, ..., None],
                             jnp.asarray(k4)[None], jnp.asarray(inv_k4)[None], jnp.asarray(t))
    return float(np.abs(np.asarray(got)[0] - tgt)[mask].mean())

  to_float = lambda img: np.asarray(img, np.float32) / 255.0
  plain = warp_error(to_float(small[0]["image"]), to_float(small[1]["image"]), small[1]["depth"],
                     motion, static)
  rng = np.random.default_rng(0)
  for _ in range(3):
    params = affine_params.sample_affine_params(rng, 1, h, w)
    p = {k: v[0] for k, v in params.items()}
    views = [to_float(augment.affine_view(Image.fromarray(f["image"]), p["wr"], p["hr"], p["angle"],
                                          p["w0"], p["h0"], w, h)) for f in native]
    e = affine_params.host_affine_entries(params, k3[None], h, w)
    angle, box = jnp.asarray(e["angle"]), jnp.asarray(e["box"])
    depth_a = np.asarray(affine.affine_image(jnp.asarray(small[1]["depth"])[None, ..., None],
                                             angle, box))[0, ..., 0] / e["ratio"][0]
    still = np.asarray(affine.affine_image(jnp.asarray(static, jnp.float32)[None, ..., None],
                                           angle, box))[0, ..., 0] > 0.999
    mask = still & (e["valid_mask_rec"][0, ..., 0] > 0.999)
    rectified = np.asarray(affine.rectify_pose(jnp.asarray(motion), jnp.asarray(e["Rc"])))
    err_rect = warp_error(views[0], views[1], depth_a, rectified, mask)
    err_raw = warp_error(views[0], views[1], depth_a, motion, mask)
    assert err_rect < 1.5 * plain, (err_rect, plain)
    assert err_rect < 0.6 * err_raw, (err_rect, err_raw)
