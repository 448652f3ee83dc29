"""A procedural driving world, rendered by exact ray casting in NumPy.

Fresh machines have no KITTI, so this module makes KITTI-like training data from
nothing: a camera about 1.65 m above a straight road drives forward at about
1 m per frame with a small yaw/pitch/roll wobble, past textured building
facades, lamp posts, parked cars and a few moving cars. Each frame comes with
its exact z-depth, intrinsics, camera-to-world pose and a mask of the pixels
whose 3D point is not fixed in the world.

Conventions:

* Camera and world axes are both x right, y down, z forward (the usual
  depth-estimation convention). The world origin lies on the road surface
  (plane ``y = 0``) on the road's centre line, with the road along ``+z``; the
  camera starts at ``z = 0`` in the right lane. Lengths are metres, time is the
  frame index ``t`` (a float is allowed, e.g. ``t = 0.5`` renders the true
  in-between frame), velocities are metres per frame, angles radians.
* Pixel centres sit at integer coordinates: pixel (row i, column j) sees the
  ray through ``(u, v) = (j, i)``, as in ``mono_vifi_jax.warp``.
* Intrinsics imitate KITTI's normalised convention (docs/conventions.md §8) but
  with square pixels: ``fx = fy = focal_norm * W`` (``SceneConfig.focal_norm``,
  by default ``FOCAL_NORM`` = 0.58: KITTI's horizontal field of view, about 82
  degrees), ``cx = W / 2``, ``cy = H / 2``. The normalised 4x4 ``K_norm`` is
  ``[[0.58, 0, 0.5, 0], [0, 0.58 W / H, 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]``;
  multiplying row 0 by W and row 1 by H gives ``K``. At 640x192 this is
  fx = fy = 371.2, close to KITTI's 371.2 / 368.6.
* ``depth`` is z-depth (the camera-frame z of the surface point), not ray
  length. Everything at z-depth ``>= BACKDROP_DEPTH`` is replaced by the
  backdrop (sky, distant skyline, haze), which is given depth
  ``BACKDROP_DEPTH``. The backdrop's colour depends only on the world ray
  direction, so photometrically it behaves like a scene at infinity (it moves
  with the camera's rotation, not its translation), exactly as KITTI's sky.
* ``dynamic`` marks pixels whose 3D point is not fixed in the world: moving
  cars and the backdrop. A static-scene warp with the true depth and pose is
  exact everywhere else, up to occlusions and resampling.

Textures are procedural and tied to object surfaces (world coordinates for the
road, object-local coordinates for boxes, so moving cars carry their texture).
They are band-limited analytically: every pattern is box-filtered over its
per-pixel footprint (computed from the exact ray differentials) and faded to
its mean where it would be finer than a few pixels, which keeps one ray per
pixel from aliasing and keeps warps consistent. Object silhouettes are not
anti-aliased.

The world is laid out in order along the road from one random stream per
object family, so what is near frame ``t`` does not depend on
``SceneConfig.max_frames`` (which only sets how far the world extends).
Seeds are non-negative integers.

Families of variation (docs/worlds.md): ``SceneConfig`` also sets the field of
view (``focal_norm``), the layout (``layout``: "street" with facades, parking
and sidewalks; "open_road" with a gravel shoulder, grass verges, trees, marker
posts and far low buildings under hills; "alley" with tall stone facades right
beside a narrow road), the texture family (``texture``: "urban", "stone",
"plain", "painted"), the light (``sky``, ``exposure``, ``light_contrast``,
``tint``), the camera height and speed, and the moving objects (cars ahead,
oncoming lanes, slower cars overtaken on the right, pedestrians). Light stays
constant per face orientation in every family, so brightness constancy holds.
``FAMILIES`` names complete worlds (``"city"`` is ``SceneConfig()``, today's
world); ``TUNING_FAMILIES`` and ``HELD_OUT_FAMILIES`` split them for tuning a
recipe on some and reporting it on genuinely different others.
"""

import collections
import concurrent.futures
import dataclasses
import multiprocessing
import os
import threading
import time
from typing import Any, Dict, Iterator, Optional, Sequence, Tuple

import numpy as np

# z-depth (m) of the backdrop, and the far clip: depth is always in (0, 90].
BACKDROP_DEPTH = 90.0
# Nearest z-depth (m) a surface may have; boxes are never closer in practice.
NEAR_DEPTH = 0.05
# fx / W, as KITTI; fy = fx (square pixels).
FOCAL_NORM = 0.58
# Box-filter width, in pixels, used to band-limit every texture pattern.
AA_PIXELS = 1.5
# Patterns with a period under MIN_PERIOD_PIXELS pixels are replaced by their
# mean; they fade in fully over the next FADE_PIXELS pixels of period. Finer
# detail would alias and would not survive a bilinear warp.
MIN_PERIOD_PIXELS = 3.0
FADE_PIXELS = 3.0

# Materials of boxes (trunks and crowns of trees, pedestrians: not in "city").
BUILDING, CAR_BODY, CAR_CABIN, WHEEL, POLE, BARK, FOLIAGE, PERSON = range(8)
# Object ids of the non-box surfaces in the per-pixel id map.
GROUND_ID, BACKDROP_ID = -1, -2

# Lambert-like constant brightness per outward face normal (+x, -x, +y, -y, +z,
# -z); constant per orientation, so brightness constancy holds between frames.
_FACE_LIGHT = np.array([0.72, 0.88, 0.45, 1.0, 0.62, 0.95])

# The 12 edges of a box, as pairs of corner indices (corner bit k = axis k).
_BOX_EDGES = np.array([(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3),
                       (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)])
_CORNER_BITS = np.array([[(c >> k) & 1 for k in range(3)] for c in range(8)])


@dataclasses.dataclass(frozen=True)
class _Row:
  """A row of buildings on each side: facades at ``front + [face_lo, face_hi]``
  (``front`` = kerb line + sidewalk), heights, lengths along the road and the
  gaps between buildings (a gap follows a building with probability
  ``gap_prob``), all in metres."""
  face_lo: float
  face_hi: float
  height_lo: float
  height_hi: float
  gap_prob: float
  gap: Tuple[float, float] = (1.0, 8.0)
  length: Tuple[float, float] = (6.0, 25.0)


@dataclasses.dataclass(frozen=True)
class _Layout:
  """What lines the road in a ``SceneConfig.layout``.

  Attributes:
    rows: the building rows (``_Row``), nearest first; at most two.
    kerb: a kerb and a sidewalk beyond the parking strip (else the strip is a
      gravel shoulder and the verge beyond it grass).
    markings: painted lane lines (centre and edge dashes, parking slots).
    posts: ``(offset beyond the kerb line, height range, spacing range)`` of
      the posts on each side (lamp posts, bollards, marker posts), or None.
    post_color: RGB of the posts ("grey": a random grey per post).
    tree_offset: range of a tree trunk's offset beyond the kerb line.
    skyline: the backdrop below the sky: "city" blocks or "hills".
  """
  rows: Tuple[_Row, ...]
  kerb: bool = True
  markings: bool = True
  posts: Optional[Tuple[float, Tuple[float, float], Tuple[float, float]]] = (
      0.6, (5.0, 7.0), (15.0, 35.0))
  post_color: Any = "grey"
  tree_offset: Tuple[float, float] = (1.0, 2.0)
  skyline: str = "city"


LAYOUTS: Dict[str, _Layout] = {
    # Today's street: two rows of facades behind parking strips and sidewalks.
    "street": _Layout(rows=(_Row(0.0, 2.5, 5.0, 22.0, 0.45), _Row(14.0, 22.0, 10.0, 35.0, 0.3))),
    # Fields: far, low, sparse houses; shoulder, grass, trees and marker posts.
    "open_road": _Layout(rows=(_Row(15.0, 45.0, 3.0, 9.0, 0.9, gap=(15.0, 70.0),
                                    length=(8.0, 18.0)),),
                         kerb=False, posts=(0.8, (0.9, 1.2), (25.0, 50.0)),
                         post_color=(0.92, 0.92, 0.88), tree_offset=(3.0, 14.0), skyline="hills"),
    # Tall, nearly continuous facades at the back of a narrow sidewalk; bollards.
    "alley": _Layout(rows=(_Row(0.0, 0.3, 12.0, 30.0, 0.08, gap=(0.8, 2.5), length=(5.0, 14.0)),
                           _Row(10.0, 16.0, 15.0, 35.0, 0.3)),
                     markings=False, posts=(0.35, (0.8, 1.1), (4.0, 10.0))),
}
TEXTURES = ("urban", "stone", "plain", "painted")

# Skies: horizon and zenith colours (None: the seed's day sky), cloud colour,
# cloud cover bias (more is cloudier) and the colour of the distant skyline.
_SKIES = {
    "day": (None, None, (0.95, 0.95, 0.97), 0.2, (0.42, 0.45, 0.52)),
    "dusk": ((1.0, 0.62, 0.36), (0.24, 0.22, 0.45), (0.9, 0.5, 0.42), 0.0, (0.17, 0.14, 0.22)),
    "overcast": ((0.8, 0.81, 0.83), (0.66, 0.68, 0.72), (0.88, 0.88, 0.9), 0.6,
                 (0.5, 0.52, 0.56)),
}
SKIES = tuple(_SKIES)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
  """Parameters of the procedural world (lengths in metres, time in frames).

  The defaults are today's world, the "city" family; ``FAMILIES`` holds the
  others.

  Attributes:
    max_frames: the world is laid out for frames ``t <= max_frames``.
    camera_height: camera height above the road.
    speed: mean forward speed per frame; each sequence draws its own in
      ``speed * [1 - speed_jitter, 1 + speed_jitter]``.
    speed_jitter: relative spread of the per-sequence speed.
    lane_x: lateral position of the camera's lane centre (right lane; 0 drives
      on the centre line, e.g. in an alley). Lanes are ``2 * lane_x`` wide.
    lateral_amp, bounce_amp: amplitudes of the lateral sway and the vertical
      bounce of the camera.
    yaw_amp_deg, pitch_amp_deg, roll_amp_deg: rotation wobble amplitudes.
    road_half_width: half width of the driving lanes.
    parking_width: width of the parking strip (a gravel shoulder on an
      "open_road") on each side of the lanes.
    sidewalk_width: width of the sidewalk between parking strip and facades
      (on an "open_road": of the verge before the building row's offsets).
    parked_prob: probability that a parking slot holds a car.
    moving_every: mean number of frames between oncoming cars passing, per
      oncoming lane (``<= 0``: none).
    num_ahead: number of cars driving ahead of the camera in its lane.
    focal_norm: ``fx / W`` (= ``fy / W``, square pixels): the field of view;
      the horizontal one is ``2 atan(1 / (2 focal_norm))`` (0.58: 82 degrees).
    layout: what lines the road, a ``LAYOUTS`` key: "street", "open_road" or
      "alley" (module docstring).
    texture: the texture family of facades and ground, one of ``TEXTURES``:
      "urban" (plaster, brick, glass, asphalt, tiles), "stone" (ashlar blocks,
      cobbles, flagstones), "plain" (weak, low-contrast texture: a hard case)
      or "painted" (saturated murals, coloured tiles and markings).
    sky: the backdrop's light, one of ``SKIES``: "day", "dusk", "overcast".
    exposure: global gain on linear RGB (surfaces and sky) before 8-bit
      quantisation.
    light_contrast: scales the per-face-orientation brightness away from (> 1)
      or toward (< 1) one: ``1 + light_contrast * (light - 1)``, floored at
      0.05. The road and other up-facing faces stay at 1.
    tint: RGB gain of the light on surfaces (not the sky).
    ahead_speed: range of the speeds of the cars ahead, relative to the
      camera's; above 1, so that they are never caught up.
    oncoming_lanes: oncoming lanes, centred at ``-(2 k + 1) lane_x``.
    overtake_every: mean frames between passing slower cars in the lane right
      of the camera's (centre ``3 lane_x``; ``<= 0``: none).
    walker_every: mean distance between pedestrians on each side (``<= 0``:
      none); they walk along the road at 0.06 to 0.16 m/frame.
    tree_every: mean distance between trees on each side (``<= 0``: none).
  """
  max_frames: int = 1000
  camera_height: float = 1.65
  speed: float = 1.0
  speed_jitter: float = 0.15
  lane_x: float = 1.75
  lateral_amp: float = 0.25
  bounce_amp: float = 0.02
  yaw_amp_deg: float = 1.5
  pitch_amp_deg: float = 0.5
  roll_amp_deg: float = 0.3
  road_half_width: float = 3.5
  parking_width: float = 2.0
  sidewalk_width: float = 3.0
  parked_prob: float = 0.65
  moving_every: float = 30.0
  num_ahead: int = 1
  focal_norm: float = FOCAL_NORM
  layout: str = "street"
  texture: str = "urban"
  sky: str = "day"
  exposure: float = 1.0
  light_contrast: float = 1.0
  tint: Tuple[float, float, float] = (1.0, 1.0, 1.0)
  ahead_speed: Tuple[float, float] = (1.1, 1.35)
  oncoming_lanes: int = 1
  overtake_every: float = 0.0
  walker_every: float = 0.0
  tree_every: float = 0.0

  def __post_init__(self):
    for field, value, known in (("layout", self.layout, tuple(LAYOUTS)),
                                ("texture", self.texture, TEXTURES), ("sky", self.sky, SKIES)):
      if value not in known:
        raise ValueError(f"SceneConfig.{field}={value!r} is unknown; known: {', '.join(known)}")
    if not self.focal_norm > 0 or not self.exposure > 0 or self.light_contrast < 0:
      raise ValueError(f"SceneConfig: focal_norm ({self.focal_norm}) and exposure "
                       f"({self.exposure}) must be > 0, light_contrast ({self.light_contrast}) "
                       ">= 0")
    if len(self.tint) != 3 or min(self.tint) < 0:
      raise ValueError(f"SceneConfig.tint={self.tint!r}: expected three gains >= 0")
    if not 1.0 < self.ahead_speed[0] <= self.ahead_speed[1]:
      raise ValueError(f"SceneConfig.ahead_speed={self.ahead_speed!r}: expected (lo, hi) with "
                       "1 < lo <= hi (cars ahead slower than the camera would be driven into)")
    lanes = 2 * self.oncoming_lanes * self.lane_x
    if self.moving_every > 0 and (self.lane_x < 1.2 or lanes > self.road_half_width + 1e-9):
      raise ValueError(f"SceneConfig: {self.oncoming_lanes} oncoming lane(s) of width "
                       f"{2 * self.lane_x:g} m do not fit left of the camera's lane (lane_x="
                       f"{self.lane_x:g}, road_half_width={self.road_half_width:g}); set "
                       "moving_every=0 for no oncoming cars")
    if self.overtake_every > 0 and 4 * self.lane_x > self.road_half_width + 1e-9:
      raise ValueError(f"SceneConfig: overtake_every needs a lane right of the camera's: "
                       f"road_half_width >= 4 lane_x = {4 * self.lane_x:g} m")
    if self.parked_prob > 0 and self.parking_width < 1.9:
      raise ValueError(f"SceneConfig: parked cars (parked_prob={self.parked_prob:g}) need "
                       f"parking_width >= 1.9 m, got {self.parking_width:g}")


@dataclasses.dataclass(frozen=True)
class Scene:
  """One procedural world: boxes at ``t = 0`` plus the camera's motion.

  Attributes:
    seed: the seed it was made from.
    config: its ``SceneConfig``.
    box_min, box_max: ``[N, 3]`` corners of axis-aligned boxes at ``t = 0``.
    box_velocity: ``[N, 3]`` velocity (m/frame); nonzero for moving cars.
    box_material: ``[N]`` one of BUILDING, CAR_BODY, CAR_CABIN, WHEEL, POLE,
      BARK, FOLIAGE, PERSON.
    box_colors: ``[N, 2, 3]`` two RGB colours in [0, 1] per box.
    box_params: ``[N, 3]`` material parameters (buildings: window spacing,
      floor height, brick flag; pedestrians: height).
    box_seed: ``[N]`` uint32 texture seed per box.
    box_moving: ``[N]`` bool, whether the box moves.
    camera: ``[6, 2, 3]`` camera wobble: for x, y, z, yaw, pitch and roll, two
      sinusoids' (amplitude, period in frames, phase); see ``camera_pose``.
    speed: forward speed of this sequence (m/frame).
    palette: ``[8, 3]`` scene colours (asphalt, parking, kerb, sidewalk, sky
      horizon, sky zenith, grass, gravel).
  """
  seed: int
  config: SceneConfig
  box_min: np.ndarray
  box_max: np.ndarray
  box_velocity: np.ndarray
  box_material: np.ndarray
  box_colors: np.ndarray
  box_params: np.ndarray
  box_seed: np.ndarray
  box_moving: np.ndarray
  camera: np.ndarray
  speed: float
  palette: np.ndarray


def intrinsics(height: int, width: int, focal_norm: float = FOCAL_NORM):
  """KITTI-style intrinsics with square pixels.

  Args:
    height, width: image size in pixels.
    focal_norm: ``fx / W`` (a scene's ``SceneConfig.focal_norm``).

  Returns:
    ``(K, K_norm)``: ``[3, 3]`` float32 pixel intrinsics (fx = fy =
    focal_norm * W, cx = W / 2, cy = H / 2) and the ``[4, 4]`` float32
    normalised matrix (row 0 divided by W, row 1 by H), KITTI's layout.
  """
  k_norm = np.eye(4, dtype=np.float32)
  k_norm[0, 0] = focal_norm
  k_norm[1, 1] = focal_norm * width / height
  k_norm[0, 2] = k_norm[1, 2] = 0.5
  k = k_norm[:3, :3].copy()
  k[0] *= width
  k[1] *= height
  return k, k_norm


# ----------------------------------------------------------------------------
# World generation.


def _hsv(h, s, v):
  """HSV in [0, 1] to an RGB triple."""
  i = int(h * 6.0) % 6
  f = h * 6.0 - int(h * 6.0)
  p, q, r = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
  return [(v, r, p), (q, v, p), (p, v, r), (p, q, v), (r, p, v), (v, p, q)][i]


class _Boxes:
  """Accumulates boxes while the world is laid out."""

  def __init__(self):
    self.rows = []

  def add(self, lo, hi, material, colors, params=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0),
          seed=0):
    self.rows.append((lo, hi, velocity, material, colors, params, seed))

  def car(self, rng, x_center, z_rear, velocity=(0.0, 0.0, 0.0)):
    """A car of four boxes (body, cabin, two axles) with its rear at z_rear."""
    length, width = rng.uniform(3.8, 4.8), rng.uniform(1.65, 1.9)
    x0, x1, z1 = x_center - width / 2, x_center + width / 2, z_rear + length
    paint = _hsv(rng.uniform(), rng.uniform(0.3, 0.9), rng.uniform(0.35, 0.95))
    glass = _hsv(rng.uniform(0.5, 0.7), 0.3, rng.uniform(0.12, 0.3))
    colors = (paint, glass)
    seed = int(rng.integers(1 << 31))
    self.add((x0, -1.05, z_rear), (x1, -0.3, z1), CAR_BODY, colors, velocity=velocity, seed=seed)
    self.add((x0 + 0.1, -1.5, z_rear + 0.25 * length), (x1 - 0.1, -1.05, z_rear + 0.8 * length),
             CAR_CABIN, colors, velocity=velocity, seed=seed + 1)
    for zc in (z_rear + 0.75, z1 - 0.75):
      self.add((x0 + 0.05, -0.62, zc - 0.31), (x1 - 0.05, 0.0, zc + 0.31), WHEEL,
               ((0.06, 0.06, 0.07), (0.3, 0.3, 0.3)), velocity=velocity, seed=seed + 2)
    return length


def _building_row(boxes, rng, side, face_lo, face_hi, height_lo, height_hi, z_lo, z_hi, gap_prob,
                  gap=(1.0, 8.0), length_range=(6.0, 25.0)):
  z = z_lo - rng.uniform(0.0, 10.0)
  while z < z_hi:
    length = rng.uniform(*length_range)
    face = rng.uniform(face_lo, face_hi)
    height = rng.uniform(height_lo, height_hi)
    x0, x1 = (face, face + 12.0) if side > 0 else (-face - 12.0, -face)
    wall = _hsv(rng.uniform(0.0, 0.15) if rng.uniform() < 0.7 else rng.uniform(),
                rng.uniform(0.1, 0.55), rng.uniform(0.45, 0.9))
    accent = _hsv(rng.uniform(), rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.7))
    params = (rng.uniform(1.8, 3.6), rng.uniform(2.8, 3.6), float(rng.uniform() < 0.5))
    boxes.add((x0, -height, z), (x1, 0.0, z + length), BUILDING, (wall, accent), params,
              seed=int(rng.integers(1 << 31)))
    z += length + (rng.uniform(*gap) if rng.uniform() < gap_prob else 0.0)


def _trees(boxes, rng, side, cfg, layout, curb, z_lo, z_hi):
  """Trees of a trunk box and a crown box, ``cfg.tree_every`` apart on average."""
  z = z_lo + rng.uniform(0.0, cfg.tree_every)
  while z < z_hi:
    offset = rng.uniform(*layout.tree_offset)
    x = side * (curb + offset)
    trunk_w, trunk_h = rng.uniform(0.25, 0.45), rng.uniform(1.8, 3.2)
    # Crowns may reach over a parking strip or shoulder, never over the lanes.
    half_x = max(min(rng.uniform(1.2, 2.6), curb + offset - cfg.road_half_width - 0.3), trunk_w)
    half_z, crown_h = rng.uniform(1.2, 2.6), rng.uniform(2.5, 5.5)
    bark = _hsv(rng.uniform(0.05, 0.1), rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.4))
    leaf = _hsv(rng.uniform(0.2, 0.33), rng.uniform(0.45, 0.8), rng.uniform(0.25, 0.5))
    leaf2 = _hsv(rng.uniform(0.12, 0.3), rng.uniform(0.4, 0.7), rng.uniform(0.4, 0.7))
    seed = int(rng.integers(1 << 31))
    half_w = trunk_w / 2
    boxes.add((x - half_w, -trunk_h, z - half_w), (x + half_w, 0.0, z + half_w), BARK,
              (bark, tuple(0.6 * np.array(bark))), seed=seed)
    boxes.add((x - half_x, -trunk_h - crown_h, z - half_z), (x + half_x, -trunk_h + 0.3, z + half_z),
              FOLIAGE, (leaf, leaf2), seed=seed + 1)
    z += rng.uniform(0.4, 1.6) * cfg.tree_every


def _walkers(boxes, rng, side, cfg, layout, curb, z_lo, z_hi):
  """Pedestrians (one box each) walking along the road on a sidewalk or verge."""
  z = z_lo + rng.exponential(cfg.walker_every)
  while z < z_hi:
    if layout.kerb:
      x = side * (curb + 0.3 + rng.uniform(0.25, max(0.3, cfg.sidewalk_width - 0.55)))
    else:
      x = side * (curb + rng.uniform(0.8, 2.5))
    v = rng.uniform(0.06, 0.16) * (1.0 if rng.uniform() < 0.5 else -1.0)
    height, width = rng.uniform(1.55, 1.9), rng.uniform(0.42, 0.55)
    shirt = _hsv(rng.uniform(), rng.uniform(0.2, 0.8), rng.uniform(0.3, 0.9))
    trousers = _hsv(rng.uniform(0.55, 0.7), rng.uniform(0.1, 0.5), rng.uniform(0.12, 0.45))
    boxes.add((x - width / 2, -height, z), (x + width / 2, 0.0, z + 0.32), PERSON,
              (shirt, trousers), (height, 0.0, 0.0), velocity=(0.0, 0.0, v),
              seed=int(rng.integers(1 << 31)))
    z += 0.5 + rng.exponential(cfg.walker_every)


def _oncoming(boxes, rng, x_lane, speed, cfg):
  """Oncoming cars in the lane centred at ``x_lane``; ``t_meet`` is when one passes."""
  v_on = speed * rng.uniform(0.6, 1.2)
  t_meet = rng.uniform(5.0, 0.7 * cfg.moving_every)
  while t_meet < cfg.max_frames + BACKDROP_DEPTH / (speed + v_on):
    # The car's rear meets the camera at t_meet: z_rear(t) = z0 - v_on t.
    boxes.car(rng, x_lane + rng.uniform(-0.2, 0.2), t_meet * (speed + v_on),
              velocity=(0.0, 0.0, -v_on))
    t_meet += max(rng.exponential(cfg.moving_every), 6.0)


def _overtaken(boxes, rng, speed, cfg):
  """Slower cars in the lane right of the camera's, which the camera passes."""
  v_slow = speed * rng.uniform(0.5, 0.8)
  rel = speed - v_slow
  t_meet = rng.uniform(-12.0, cfg.overtake_every)
  while t_meet < cfg.max_frames + BACKDROP_DEPTH / rel:
    # The camera reaches the car's rear at t_meet: z_rear(t) = z0 + v_slow t.
    boxes.car(rng, 3 * cfg.lane_x + rng.uniform(-0.2, 0.2), t_meet * rel,
              velocity=(0.0, 0.0, v_slow))
    t_meet += max(rng.exponential(cfg.overtake_every), 8.0 / rel)


def make_scene(seed: int, config: Optional[SceneConfig] = None) -> Scene:
  """Lays out a deterministic world for ``seed`` (see module docstring)."""
  cfg = config or SceneConfig()
  layout = LAYOUTS[cfg.layout]
  streams = [np.random.default_rng([seed, k]) for k in range(16)]
  extra = lambda k: np.random.default_rng([seed, 16 + k])  # Object kinds the city lacks.
  cam_rng = streams[0]
  speed = cfg.speed * cam_rng.uniform(1 - cfg.speed_jitter, 1 + cfg.speed_jitter)
  z_lo = -30.0
  z_hi = cfg.max_frames * speed + BACKDROP_DEPTH + 40.0
  boxes = _Boxes()
  curb = cfg.road_half_width + cfg.parking_width
  front = curb + cfg.sidewalk_width
  for k, side in enumerate((-1.0, 1.0)):
    for r, row in enumerate(layout.rows):  # At most two rows (streams 1 to 4).
      _building_row(boxes, streams[1 + 2 * r + k], side, front + row.face_lo, front + row.face_hi,
                    row.height_lo, row.height_hi, z_lo, z_hi, row.gap_prob, row.gap, row.length)
    rng = streams[5 + k]  # Parked cars, in slots along the parking strip.
    z = z_lo + rng.uniform(0.0, 6.0)
    while z < z_hi:
      if rng.uniform() < cfg.parked_prob:
        x_center = side * (cfg.road_half_width + cfg.parking_width / 2 + rng.uniform(-0.15, 0.15))
        z += boxes.car(rng, x_center, z) + rng.uniform(0.8, 3.0)
      else:
        z += rng.uniform(4.0, 8.0)
    if layout.posts is not None:
      rng = streams[7 + k]  # Lamp posts on the sidewalk (bollards, marker posts).
      offset, height, spacing = layout.posts
      z = z_lo + rng.uniform(0.0, 30.0)
      while z < z_hi:
        x = side * (curb + offset)
        grey = rng.uniform(0.25, 0.6)
        colors = (((grey, grey, grey * 1.05) if layout.post_color == "grey" else layout.post_color),
                  (0.9, 0.9, 0.8))
        boxes.add((x - 0.1, -rng.uniform(*height), z), (x + 0.1, 0.0, z + 0.2), POLE,
                  colors, seed=int(rng.integers(1 << 31)))
        z += rng.uniform(*spacing)
    if cfg.tree_every > 0:
      _trees(boxes, extra(k), side, cfg, layout, curb, z_lo, z_hi)
    if cfg.walker_every > 0:
      # Pedestrians walk toward the camera from up to 0.16 m/frame * max_frames beyond z_hi.
      _walkers(boxes, extra(2 + k), side, cfg, layout, curb, z_lo, z_hi + 0.16 * cfg.max_frames)
  rng = streams[9]  # Cars ahead in the camera's lane, driving away (never caught up).
  z = rng.uniform(10.0, 25.0)
  for _ in range(cfg.num_ahead):
    v = speed * rng.uniform(*cfg.ahead_speed)
    z += boxes.car(rng, cfg.lane_x, z, velocity=(0.0, 0.0, v)) + rng.uniform(8.0, 25.0)
  if cfg.moving_every > 0:  # Oncoming cars, lane k centred at -(2k + 1) lane_x.
    for k in range(cfg.oncoming_lanes):
      _oncoming(boxes, streams[10] if k == 0 else extra(4 + k), -(2 * k + 1) * cfg.lane_x, speed,
                cfg)
  if cfg.overtake_every > 0:
    _overtaken(boxes, extra(8), speed, cfg)
  lo, hi, vel, mat, col, prm, sd = zip(*boxes.rows)
  # Camera wobble: per degree of freedom two sinusoids (amplitude, period, phase).
  amps = np.array([cfg.lateral_amp, cfg.bounce_amp, 0.4 * speed, np.deg2rad(cfg.yaw_amp_deg),
                   np.deg2rad(cfg.pitch_amp_deg), np.deg2rad(cfg.roll_amp_deg)])
  periods = np.array([[60.0, 25.0], [6.0, 2.7], [50.0, 21.0], [45.0, 13.0], [9.0, 3.7],
                      [23.0, 7.0]])
  camera = np.stack([
      amps[:, None] * cam_rng.uniform(0.4, 1.0, (6, 2)) * np.array([0.75, 0.25]),
      periods * cam_rng.uniform(0.8, 1.25, (6, 2)),
      cam_rng.uniform(0.0, 2 * np.pi, (6, 2))], axis=-1)
  palette = np.array([
      [0.34, 0.34, 0.36], [0.27, 0.27, 0.29], [0.62, 0.61, 0.6],
      _hsv(cam_rng.uniform(0.05, 0.15), cam_rng.uniform(0.05, 0.25), cam_rng.uniform(0.55, 0.75)),
      [0.78, 0.82, 0.86], _hsv(cam_rng.uniform(0.55, 0.62), cam_rng.uniform(0.3, 0.6), 0.85)])
  palette[:3] *= cam_rng.uniform(0.85, 1.15)
  rng = streams[11]  # Grass and gravel (not in "city").
  palette = np.concatenate([palette, [
      _hsv(rng.uniform(0.2, 0.3), rng.uniform(0.45, 0.7), rng.uniform(0.32, 0.5)),
      _hsv(rng.uniform(0.06, 0.12), rng.uniform(0.08, 0.25), rng.uniform(0.45, 0.6))]])
  horizon, zenith = _SKIES[cfg.sky][:2]
  if horizon is not None:
    palette[4], palette[5] = horizon, zenith
  return Scene(seed=int(seed), config=cfg, box_min=np.array(lo, np.float64),
               box_max=np.array(hi, np.float64), box_velocity=np.array(vel, np.float64),
               box_material=np.array(mat, np.int32), box_colors=np.array(col, np.float64),
               box_params=np.array(prm, np.float64), box_seed=np.array(sd, np.uint32),
               box_moving=np.any(np.array(vel) != 0, axis=-1),
               camera=camera, speed=float(speed), palette=palette)


def camera_pose(scene: Scene, t: float) -> np.ndarray:
  """Camera-to-world ``[4, 4]`` float64 pose at (possibly fractional) frame t.

  ``X_world = R @ X_cam + c`` with ``R = R_yaw @ R_pitch @ R_roll``: yaw about
  the (down) y axis, positive turns right; pitch about x, positive looks up;
  roll about z.
  """
  amp, period, phase = scene.camera[..., 0], scene.camera[..., 1], scene.camera[..., 2]
  wob = (amp * np.sin(2 * np.pi * t / period + phase)).sum(-1)
  cfg = scene.config
  center = np.array([cfg.lane_x + wob[0], -cfg.camera_height + wob[1], scene.speed * t + wob[2]])
  cy, sy = np.cos(wob[3]), np.sin(wob[3])
  cp, sp = np.cos(wob[4]), np.sin(wob[4])
  cr, sr = np.cos(wob[5]), np.sin(wob[5])
  r_yaw = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
  r_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
  r_roll = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
  pose = np.eye(4)
  pose[:3, :3] = r_yaw @ r_pitch @ r_roll
  pose[:3, 3] = center
  return pose


# ----------------------------------------------------------------------------
# Band-limited texture primitives. Coordinates are metres on a surface (radians
# for the backdrop) and ``fp`` is the per-pixel footprint in the same unit.


def _hash(ix, iy, seed):
  """Hashes integer lattice points (int64 arrays) and uint32 seeds to [0, 1)."""
  h = ix.astype(np.uint32) * np.uint32(0x8DA6B343)
  h ^= iy.astype(np.uint32) * np.uint32(0xD8163841)
  h ^= seed * np.uint32(0xCB1AB31F)
  h ^= h >> 15
  h *= np.uint32(0x2C1B3C6D)
  h ^= h >> 12
  h *= np.uint32(0x297A2D39)
  h ^= h >> 15
  return h * (1.0 / 4294967296.0)


def _noise(x, y, seed):
  """Smooth value noise in [0, 1] on a unit lattice."""
  x0, y0 = np.floor(x), np.floor(y)
  fx, fy = x - x0, y - y0
  fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
  ix, iy = x0.astype(np.int64), y0.astype(np.int64)
  a, b = _hash(ix, iy, seed), _hash(ix + 1, iy, seed)
  c, d = _hash(ix, iy + 1, seed), _hash(ix + 1, iy + 1, seed)
  return a + (b - a) * fx + (c - a) * fy + (a - b - c + d) * fx * fy


def _fade(freq, fp):
  """Weight in [0, 1] of a pattern of ``freq`` cycles per unit seen with
  footprint ``fp`` (units per pixel): 0 below MIN_PERIOD_PIXELS pixels per
  period, 1 above MIN_PERIOD_PIXELS + FADE_PIXELS (a frequency-domain mip-map)."""
  period_px = 1.0 / (freq * np.maximum(fp, 1e-9))
  return np.clip((period_px - MIN_PERIOD_PIXELS) / FADE_PIXELS, 0.0, 1.0)


def _fbm(x, y, fp, seed, freq, octaves, gain=0.6):
  """Band-limited fractal value noise, zero-mean, within about [-0.5, 0.5].

  Args: flat [n] coordinates ``x``, ``y``, footprint ``fp`` and uint32
  ``seed``; base frequency ``freq`` (cycles per unit), doubling per octave.
  """
  total, norm = np.zeros_like(x), 0.0
  for k in range(octaves):
    f = freq * 2.0**k
    amp = gain**k
    norm += amp
    w = _fade(f, fp)
    # Fine octaves only reach near pixels: evaluate noise where it shows.
    i = np.nonzero(w)[0]
    if i.size:
      n = _noise(x[i] * f + 17.3 * k, y[i] * f - 31.7 * k, seed[i] + np.uint32(7919 * k))
      total[i] += (amp * w[i]) * (n - 0.5)
  return total / norm


def _ramp(z, duty):
  """Integral over [0, z] of the indicator frac(z) < duty."""
  fz = np.floor(z)
  return fz * duty + np.minimum(z - fz, duty)


def _pulse(x, period, duty, fp):
  """Indicator of ``frac(x / period) < duty``, in [0, 1], band-limited: box-
  filtered over AA_PIXELS footprints (exact for a square wave), then faded to
  its mean ``duty`` where the period itself is too short to resample well."""
  w = np.maximum(AA_PIXELS * fp / period, 1e-6)
  a = x / period - 0.5 * w
  box = (_ramp(a + w, duty) - _ramp(a, duty)) / w
  return duty + _fade(1.0 / period, fp) * (box - duty)


def _step(x, edge, fp):
  """Box-filtered indicator of ``x > edge``."""
  return np.clip((x - edge) / np.maximum(AA_PIXELS * fp, 1e-9) + 0.5, 0.0, 1.0)


def _cells(s, q, size, seed, fp):
  """A random tone per ``size`` cell, in [0, 1], faded to 0.5 when cells are
  too small to resolve."""
  ix, iy = np.floor(s / size).astype(np.int64), np.floor(q / size).astype(np.int64)
  return 0.5 + _fade(1.0 / size, fp) * (_hash(ix, iy, seed) - 0.5)


def _mix(a, b, w):
  return a + (b - a) * w[:, None]


# ----------------------------------------------------------------------------
# Materials. Each takes flat per-pixel arrays of texture coordinates (s along
# the surface, q up for vertical faces), footprints, seeds, the box's two
# colours [n, 2, 3] and parameters [n, 3], and returns linear RGB [n, 3].


def _building(s, q, fs, fq, seed, colors, params):
  fp = np.maximum(fs, fq)
  win_period, floor_h, brick = params[:, 0], params[:, 1], params[:, 2]
  plaster = _fbm(s, q, fp, seed, 0.3, 8)
  row = np.floor(q / 0.25)
  s_brick = s + 0.25 * (row % 2)  # Half-brick shift on alternate courses.
  bricks = _pulse(q, 0.25, 0.85, fq) * _pulse(s_brick, 0.5, 0.9, fs)
  tone = _cells(s_brick, q, 0.5, seed, fp)
  brick_shade = (0.55 + 0.45 * bricks) * (0.8 + 0.4 * tone * bricks)
  shade = (0.8 + 0.9 * plaster) * (1 + brick * (brick_shade - 1))
  col = colors[:, 0] * shade[:, None]
  windows = (_pulse(s - 0.3 * win_period, win_period, 0.5, fs)
             * _pulse(q - 0.6, floor_h, 0.55, fq) * _step(q, floor_h, fq))
  frames = _pulse(s - 0.3 * win_period + 0.08, win_period, 0.5 + 0.16 / win_period, fs)
  # Glass: vertically streaked reflections, one tone per window.
  reflect = _fbm(s, 0.2 * q, fp, seed + np.uint32(5), 0.4, 6)
  glass = np.array([0.16, 0.2, 0.27]) * (1.0 + 2.2 * reflect
                                         + 0.4 * _cells(s, q, floor_h, seed, fp))[:, None]
  col = _mix(col, 0.9 * col + 0.25, frames * _step(q, floor_h, fq) * (1 - windows) * 0.5)
  col = _mix(col, glass, windows)
  shop = 1 - _step(q, 0.9 * floor_h, fq)
  shop_col = colors[:, 1] * (0.6 + 0.5 * _pulse(s, 1.3, 0.45, fs) + 0.6 * plaster)[:, None]
  return _mix(col, shop_col, shop)


def _car_body(s, q, fs, fq, seed, colors, params):
  fp = np.maximum(fs, fq)
  shade = (0.85 + 0.6 * _fbm(s, q, fp, seed, 0.8, 6)) * _pulse(s, 1.35, 0.95, fs)
  shade *= 1 - 0.6 * (1 - _step(q, 0.15, fq)) - 0.3 * _pulse(q - 0.45, 10.0, 0.005, fq)
  return colors[:, 0] * shade[:, None]


def _car_cabin(s, q, fs, fq, seed, colors, params):
  fp = np.maximum(fs, fq)
  glass = colors[:, 1] * (1.0 + 2.5 * _fbm(s, 3.0 * q, fp, seed, 0.7, 6))[:, None]
  pillar = _pulse(s, 1.15, 0.12, fs)
  return _mix(glass, 0.8 * colors[:, 0], pillar)


def _wheel(s, q, fs, fq, seed, colors, params):
  fp = np.maximum(fs, fq)
  return colors[:, 0] * (1.0 + 1.5 * _fbm(s, q, fp, seed, 2.0, 4))[:, None]


def _pole(s, q, fs, fq, seed, colors, params):
  fp = np.maximum(fs, fq)
  shade = (0.85 + 0.6 * _fbm(s, q, fp, seed, 1.0, 5)) * (1 - 0.35 * _pulse(q, 1.0, 0.15, fq))
  return colors[:, 0] * shade[:, None]


def _hsv_rows(h, s, v):
  """Vectorised ``_hsv``: [n] arrays in [0, 1] to [n, 3] RGB."""
  i = np.floor(h * 6.0).astype(np.int64) % 6
  f = h * 6.0 - np.floor(h * 6.0)
  p, q, r = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
  table = np.stack([np.stack(c, -1) for c in ((v, r, p), (q, v, p), (p, v, r), (p, q, v),
                                               (r, p, v), (v, p, q))], 1)  # [n, 6, 3]
  return table[np.arange(h.size), i]


def _windows(s, q, fs, fq, win_period, floor_h, duty=0.5):
  """Window panes (1 inside a pane) on the floors above the ground floor."""
  return (_pulse(s - 0.3 * win_period, win_period, duty, fs)
          * _pulse(q - 0.6, floor_h, 0.55, fq) * _step(q, floor_h, fq))


def _building_stone(s, q, fs, fq, seed, colors, params):
  """Ashlar: staggered 0.8 x 0.45 m blocks with mortar joints, a tone per block,
  weathering; deep dark windows; wooden doors on the ground floor."""
  fp = np.maximum(fs, fq)
  win_period, floor_h = 1.3 * params[:, 0], params[:, 1]
  row = np.floor(q / 0.45)
  s_block = s + 0.4 * (row % 2)
  joints = _pulse(q, 0.45, 0.88, fq) * _pulse(s_block, 0.8, 0.93, fs)
  tone = _cells(s_block * (0.45 / 0.8), q, 0.45, seed, fp)
  weather = _fbm(s, q, fp, seed + np.uint32(3), 0.4, 8)
  stone = 0.45 * colors[:, 0] + np.array([0.36, 0.33, 0.29])
  col = stone * ((0.5 + 0.5 * joints) * (0.7 + 0.6 * tone) * (1.0 + 0.9 * weather))[:, None]
  glass = np.array([0.08, 0.09, 0.11]) * (1.0 + 2.5 * _fbm(s, 0.3 * q, fp, seed + np.uint32(5),
                                                          0.5, 6))[:, None]
  col = _mix(col, glass, _windows(s, q, fs, fq, win_period, floor_h, 0.4))
  doors = _pulse(s - 1.0, 4.0, 0.3, fs) * (1 - _step(q, 2.2, fq))
  planks = colors[:, 1] * 0.55 * (0.7 + 0.3 * _pulse(s, 0.18, 0.8, fs)
                                  + 0.5 * _fbm(3.0 * s, 0.3 * q, fp, seed, 1.0, 5))[:, None]
  return _mix(col, planks, doors)


def _building_painted(s, q, fs, fq, seed, colors, params):
  """Murals: diagonal stripes, blobs and tiles in three saturated colours per
  building; half the buildings keep a grid of framed windows."""
  fp = np.maximum(fs, fq)
  zero = np.zeros(s.shape, np.int64)
  hues = [_hash(zero + k, zero, seed) for k in range(3)]
  paints = [_hsv_rows(h, np.full(h.shape, 0.85), np.full(h.shape, 0.92 - 0.25 * k))
            for k, h in enumerate(hues)]
  stripes = _pulse(s + 0.7 * q, 2.4, 0.5, fs + 0.7 * fq)
  col = _mix(paints[0], paints[1], stripes)
  blobs = _fbm(s, q, fp, seed + np.uint32(1), 0.3, 3)
  col = _mix(col, paints[2], _step(blobs, 0.08, 1.5 * fp))
  tiles = _cells(s, q, 0.6, seed + np.uint32(2), fp)
  col = col * (0.75 + 0.5 * tiles + 0.6 * _fbm(s, q, fp, seed + np.uint32(4), 1.5, 5))[:, None]
  win_period, floor_h, framed = params[:, 0], params[:, 1], params[:, 2]
  windows = _windows(s, q, fs, fq, win_period, floor_h) * framed
  frames = _pulse(s - 0.3 * win_period + 0.1, win_period, 0.5 + 0.2 / win_period, fs)
  frames = frames * _pulse(q - 0.5, floor_h, 0.55 + 0.2 / floor_h, fq) * _step(q, floor_h, fq)
  col = _mix(col, np.array([0.95, 0.95, 0.92]), frames * framed)
  glass = np.array([0.1, 0.12, 0.16]) * (1.0 + 2.0 * _fbm(s, 0.2 * q, fp, seed + np.uint32(5),
                                                         0.4, 6))[:, None]
  return _mix(col, glass, windows)


def _building_plain(s, q, fs, fq, seed, colors, params):
  """Smooth plaster with weak, coarse blotches and faint windows (a hard case)."""
  fp = np.maximum(fs, fq)
  col = colors[:, 0] * (1.0 + 0.3 * _fbm(s, q, fp, seed, 0.2, 4))[:, None]
  windows = _windows(s, q, fs, fq, params[:, 0], params[:, 1])
  return _mix(col, 0.85 * col, windows)


def _bark(s, q, fs, fq, seed, colors, params):
  fp = np.maximum(fs, fq)
  streaks = _fbm(6.0 * s, 0.5 * q, np.maximum(6.0 * fs, 0.5 * fq), seed, 1.0, 6)
  return colors[:, 0] * (1.0 + 1.2 * streaks + 0.4 * _fbm(s, q, fp, seed + np.uint32(1), 2.0,
                                                          4))[:, None]


def _foliage(s, q, fs, fq, seed, colors, params):
  """Leaf clumps in two greens with dark gaps between them."""
  fp = np.maximum(fs, fq)
  clumps = _fbm(s, q, fp, seed, 0.8, 8)
  col = _mix(colors[:, 0], colors[:, 1], np.clip(0.5 + 2.0 * clumps, 0.0, 1.0))
  tone = _cells(s, q, 0.3, seed + np.uint32(1), fp)
  return col * np.maximum(0.55 + 1.4 * clumps + 0.5 * (tone - 0.5), 0.1)[:, None]


def _person(s, q, fs, fq, seed, colors, params):
  """Trousers below 0.85 m, a shirt above, a head in the top 0.25 m."""
  fp = np.maximum(fs, fq)
  col = _mix(colors[:, 1], colors[:, 0], _step(q, 0.85, fq))
  col = _mix(col, np.array([0.72, 0.55, 0.45]), _step(q, params[:, 0] - 0.25, fq))
  return col * (1.0 + 0.8 * _fbm(s, q, fp, seed, 3.0, 4))[:, None]


_MATERIALS = {BUILDING: _building, CAR_BODY: _car_body, CAR_CABIN: _car_cabin, WHEEL: _wheel,
              POLE: _pole, BARK: _bark, FOLIAGE: _foliage, PERSON: _person}
# Facade material per texture family (the other materials are shared).
_FACADES = {"urban": _building, "stone": _building_stone, "painted": _building_painted,
            "plain": _building_plain}
# "plain" keeps this fraction of the other materials' texture, around their
# base colour (the glass colour for cabins, else the first colour).
_PLAIN_CONTRAST = 0.35


def _cobbles(x, z, fx, fz, fp, seed, size):
  """Staggered square setts of ``size`` metres: joints and one tone per sett."""
  row = np.floor(z / size)
  x_sett = x + 0.5 * size * (row % 2)
  joints = _pulse(z, size, 0.84, fz) * _pulse(x_sett, size, 0.84, fx)
  return joints, _cells(x_sett, z, size, seed, fp)


def _road(scene, x, z, fx, fz, fp, seed, grit):
  """Colours [n, 3] of the driving lanes and of the parking strip or shoulder."""
  cfg, pal, tex = scene.config, scene.palette, scene.config.texture
  if tex == "stone":
    joints, tone = _cobbles(x, z, fx, fz, fp, seed + np.uint32(6), 0.24)
    big = _cells(x, z, 1.1, seed + np.uint32(7), fp)
    sett = (0.45 + 0.55 * joints) * (0.7 + 0.45 * tone + 0.25 * big) * (1.0 + 0.9 * grit)
    lanes = (pal[0] * np.array([1.25, 1.15, 1.0])) * sett[:, None]
  elif tex == "plain":
    lanes = pal[0] * (1.0 + 0.25 * grit + 0.2 * _fbm(x, z, fp, seed + np.uint32(2), 0.08,
                                                     2))[:, None]
  else:
    # Tyre streaks: stretched along the road, so filtered with the z footprint scaled.
    streaks = _fbm(1.5 * x, 0.1 * z, np.maximum(1.5 * fx, 0.1 * fz), seed + np.uint32(1), 1.0, 4)
    patches = _fbm(x, z, fp, seed + np.uint32(2), 0.08, 2)
    asphalt = (1.0 + 1.3 * grit + 0.5 * streaks + 0.8 * patches)[:, None]
    lanes = pal[0] * asphalt
    if LAYOUTS[cfg.layout].kerb:
      return lanes, pal[1] * asphalt
  if LAYOUTS[cfg.layout].kerb:
    return lanes, (pal[1] / pal[0]) * lanes
  stones = _fbm(x, z, fp, seed + np.uint32(8), 0.5, 9)
  ruts = _fbm(3.0 * x, 0.2 * z, np.maximum(3.0 * fx, 0.2 * fz), seed + np.uint32(16), 1.0, 5)
  gravel = pal[7] * (1.0 + 2.5 * stones + 1.5 * ruts + 0.8 * grit)[:, None]
  if tex == "plain":
    gravel = pal[7] * (1.0 + 0.25 * stones)[:, None]
  return lanes, gravel


def _markings(scene, x, z, fx, fz, grit):
  """Weight in [0, 1] and colour [n, 3] of the paint on the road."""
  cfg, tex = scene.config, scene.config.texture
  ax = np.abs(x)
  centre = _pulse(x + 0.075, 1000.0, 0.15 / 1000.0, fx) * _pulse(z, 9.0, 1.0 / 3.0, fz)
  edge = _pulse(ax - cfg.road_half_width + 0.2, 1000.0, 0.12 / 1000.0, fx)
  slots = _pulse(z, 6.5, 0.02, fz) * _step(ax, cfg.road_half_width + 0.2, fx)
  if LAYOUTS[cfg.layout].kerb:
    marks = np.maximum(np.maximum(centre, edge), 0.8 * slots)
  else:  # Lane dashes between same-direction lanes; solid edges, no slots.
    marks = np.maximum(centre, edge)
    for lane_edge in np.arange(2 * cfg.lane_x, cfg.road_half_width - 1.0, 2 * cfg.lane_x):
      dashes = (_pulse(ax - lane_edge + 0.06, 1000.0, 0.12 / 1000.0, fx)
                * _pulse(z + 3.0, 12.0, 0.25, fz))
      marks = np.maximum(marks, dashes)
  paint = np.array([0.88, 0.88, 0.85]) * (1 + 0.3 * grit)[:, None]
  if tex == "painted":  # Yellow lines and zebra crossings every 60 m.
    paint = np.array([0.95, 0.78, 0.12]) * (1 + 0.3 * grit)[:, None]
    zebra = (_pulse(x, 1.0, 0.5, fx) * _pulse(z - 20.0, 60.0, 4.0 / 60.0, fz)
             * (1 - _step(ax, cfg.road_half_width - 0.3, fx)))
    paint = _mix(paint, np.array([0.95, 0.95, 0.93]) * (1 + 0.3 * grit)[:, None], zebra)
    marks = np.maximum(marks, zebra)
  elif tex == "plain":
    marks = 0.3 * marks
  return marks, paint


def _sidewalk(scene, x, z, fx, fz, fp, seed, grit):
  """Colours [n, 3] of the sidewalk beyond the kerb."""
  pal, tex = scene.palette, scene.config.texture
  if tex == "stone":  # Flagstones, 0.9 x 0.6 m.
    joints = _pulse(x, 0.6, 0.93, fx) * _pulse(z + 0.45 * (np.floor(x / 0.6) % 2), 0.9, 0.95, fz)
    tone = _cells(x * 1.5, z, 0.9, seed + np.uint32(9), fp)
    return pal[3] * ((0.5 + 0.5 * joints) * (0.75 + 0.5 * tone) * (1 + 0.9 * grit))[:, None]
  joints = _pulse(x, 0.5, 0.9, fx) * _pulse(z, 0.5, 0.9, fz)
  if tex == "plain":
    return pal[3] * ((0.9 + 0.1 * joints) * (1 + 0.2 * grit))[:, None]
  tone = _cells(x, z, 0.5, seed, fp)
  if tex == "painted":  # Tiles in random saturated hues.
    hue = 0.5 + _fade(2.0, fp) * (_hash(np.floor(x / 0.5).astype(np.int64),
                                        np.floor(z / 0.5).astype(np.int64), seed + np.uint32(10))
                                  - 0.5)
    tiles = _hsv_rows(hue, np.full(hue.shape, 0.7), np.full(hue.shape, 0.85))
    return tiles * ((0.55 + 0.45 * joints) * (1 + 0.6 * grit))[:, None]
  return pal[3] * ((0.55 + 0.45 * joints) * (0.75 + 0.5 * tone) * (1 + 0.9 * grit))[:, None]


def _verge(scene, x, z, fx, fz, fp, seed, grit):
  """Grass beyond an open road's shoulder: blades, clumps and dry patches."""
  pal = scene.palette
  # Strong detail near the band limit would not survive a bilinear warp: the
  # grass fades out at twice the usual period.
  fx, fz, fp = 2.0 * fx, 2.0 * fz, 2.0 * fp
  blades = _fbm(x, z, fp, seed + np.uint32(11), 0.7, 9)
  dry = np.clip(0.5 + 3.0 * _fbm(x, z, fp, seed + np.uint32(12), 0.04, 3), 0.0, 1.0)
  col = _mix(pal[6], pal[6] * np.array([1.45, 1.2, 0.8]), dry)
  if scene.config.texture == "plain":
    return col * (1.0 + 0.25 * blades)[:, None]
  # Verges are seen from 7 m on, at grazing angles (footprints of 0.2 to 5 m):
  # coarse clumps carry the texture there, streaks along z nearer. (Smooth noise
  # only: the hard edges of _cells alias at such footprints.)
  clumps = _fbm(x, z, fp, seed + np.uint32(13), 0.1, 6)
  streaks = _fbm(2.0 * x, 0.2 * z, np.maximum(2.0 * fx, 0.2 * fz), seed + np.uint32(15), 1.0, 6)
  return col * (1.0 + 4.5 * clumps + 2.0 * blades + 2.0 * streaks + 0.4 * grit)[:, None]


def _ground(scene, x, z, fx, fz):
  """Road (asphalt or cobbles, lane markings), parking strips or shoulders, then
  a kerb and a sidewalk ("street", "alley") or grass ("open_road")."""
  cfg, pal = scene.config, scene.palette
  layout = LAYOUTS[cfg.layout]
  seed = np.full(x.shape, scene.seed, np.uint32)
  ax, fp = np.abs(x), np.maximum(fx, fz)
  grit = _fbm(x, z, fp, seed, 0.25, 9)
  lanes, parking = _road(scene, x, z, fx, fz, fp, seed, grit)
  col = _mix(lanes, parking, _step(ax, cfg.road_half_width, fx))
  if layout.markings:
    marks, paint = _markings(scene, x, z, fx, fz, grit)
    col = _mix(col, paint, marks)
  curb = cfg.road_half_width + cfg.parking_width
  if not layout.kerb:
    return _mix(col, _verge(scene, x, z, fx, fz, fp, seed, grit), _step(ax, curb, fx))
  kerb = pal[2] * (1.0 + (0.2 if cfg.texture == "plain" else 0.8) * grit)[:, None]
  col = _mix(col, kerb, _step(ax, curb, fx))
  tiles = _sidewalk(scene, x, z, fx, fz, fp, seed, grit)
  return _mix(col, tiles, _step(ax, curb + 0.3, fx))


def _backdrop(scene, rays, f):
  """Sky, clouds and a distant skyline (city blocks or hills), a function of
  world ray direction only."""
  pal = scene.palette
  _, _, cloud_col, cover, skyline_col = _SKIES[scene.config.sky]
  az = np.arctan2(rays[:, 0], rays[:, 2])
  el = np.arctan2(-rays[:, 1], np.hypot(rays[:, 0], rays[:, 2]))
  fp = np.full(az.shape, 1.0 / f)  # Radians per pixel (at the image centre).
  seed = np.full(az.shape, scene.seed + 99, np.uint32)
  sky = _mix(pal[4], pal[5], np.clip(el / 0.3, 0.0, 1.0))
  clouds = _fbm(4.0 * az, 12.0 * el, 12.0 * fp, seed, 1.0, 7)
  col = _mix(sky, np.array(cloud_col), np.clip(4.0 * clouds + cover, 0.0, 1.0))
  if LAYOUTS[scene.config.layout].skyline == "hills":
    ridge = _fbm(5.0 * az, np.zeros_like(az), 5.0 * fp, seed + np.uint32(2), 1.0, 6)
    top = 0.035 + 0.07 * (ridge + 0.5)
    hills = 0.5 + 0.8 * _fbm(50.0 * az, 50.0 * el, 50.0 * fp, seed + np.uint32(3), 1.0, 6)
    hill_col = (np.array(skyline_col) * np.array([0.95, 1.15, 0.85])) * hills[:, None]
    return _mix(col, hill_col, _step(top - el, 0.0, fp))
  cell = np.floor(az * 40.0).astype(np.int64)
  top = 0.01 + 0.06 * _hash(cell, np.zeros_like(cell), seed) ** 2
  city = (0.45 + 0.4 * _cells(az, el, 0.004, seed + np.uint32(1), fp))
  city_col = np.array(skyline_col) * city[:, None]
  return _mix(col, city_col, _step(top - el, 0.0, fp))


# ----------------------------------------------------------------------------
# Ray casting.


def _screen_rects(lo, hi, rot, center, f, cx, cy, height, width):
  """Conservative pixel rectangles of boxes, clipped to the near plane.

  Returns:
    ``(index, u0, u1, v0, v1)`` int arrays (end-exclusive) for boxes that may
    be visible in front of the camera and closer than BACKDROP_DEPTH.
  """
  corners = lo[:, None] + (hi - lo)[:, None] * _CORNER_BITS[None]  # [N, 8, 3]
  cam = (corners - center) @ rot  # R^T (X - c), row vectors.
  z = cam[..., 2]
  keep = np.nonzero((z.max(1) > NEAR_DEPTH) & (z.min(1) < BACKDROP_DEPTH))[0]
  cam, z = cam[keep], z[keep]
  # The clipped box is the hull of its corners in front of the near plane and
  # of its edges' crossings with it.
  a, b = cam[:, _BOX_EDGES[:, 0]], cam[:, _BOX_EDGES[:, 1]]
  za, zb = a[..., 2] - NEAR_DEPTH, b[..., 2] - NEAR_DEPTH
  cross = za * zb < 0
  frac = np.where(cross, -za / np.where(cross, zb - za, 1.0), 0.0)
  pts = np.concatenate([cam, a + frac[..., None] * (b - a)], 1)
  valid = np.concatenate([z >= NEAR_DEPTH, cross], 1)
  pz = np.where(valid, np.maximum(pts[..., 2], NEAR_DEPTH), 1.0)
  pu = np.clip(f * pts[..., 0] / pz + cx, -2.0, width + 2.0)
  pv = np.clip(f * pts[..., 1] / pz + cy, -2.0, height + 2.0)
  big = width + height + 10.0
  u0 = np.floor(np.where(valid, pu, big).min(1)).astype(np.int64) - 1
  u1 = np.ceil(np.where(valid, pu, -big).max(1)).astype(np.int64) + 2
  v0 = np.floor(np.where(valid, pv, big).min(1)).astype(np.int64) - 1
  v1 = np.ceil(np.where(valid, pv, -big).max(1)).astype(np.int64) + 2
  u0, u1 = np.clip(u0, 0, width), np.clip(u1, 0, width)
  v0, v1 = np.clip(v0, 0, height), np.clip(v1, 0, height)
  ok = (u1 > u0) & (v1 > v0)
  return keep[ok], u0[ok], u1[ok], v0[ok], v1[ok]


def _cast(lo, hi, rot, center, k, height, width):
  """Casts one ray per pixel; rays are scaled to camera z = 1, so the hit
  distance along a ray is its z-depth.

  Returns:
    ``depth`` [H, W] (m), ``ids`` [H, W] (box index, GROUND_ID or
    BACKDROP_ID), ``axis`` [H, W] (axis of the hit face's normal) and world
    ``rays`` [H, W, 3].
  """
  f, cx, cy = float(k[0, 0]), float(k[0, 2]), float(k[1, 2])
  u = (np.arange(width) - cx) / f
  v = (np.arange(height) - cy) / f
  d_cam = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((1, 1))), -1)
  rays = d_cam @ rot.T
  # Per-axis [H, W] planes: reductions over a trailing axis of 3 are slow.
  inv = [1.0 / np.where(np.abs(r) < 1e-12, 1e-12, r) for r in np.moveaxis(rays, -1, 0)]
  depth = np.full((height, width), BACKDROP_DEPTH)
  ids = np.full((height, width), BACKDROP_ID, np.int64)
  axis = np.ones((height, width), np.int64)
  t_ground = -center[1] * inv[1]  # Plane y = 0; the camera is at y < 0.
  ground = (rays[..., 1] > 0) & (t_ground < BACKDROP_DEPTH)
  depth[ground], ids[ground] = t_ground[ground], GROUND_ID
  for i, u0, u1, v0, v1 in zip(*_screen_rects(lo, hi, rot, center, f, cx, cy, height, width)):
    blk = (slice(v0, v1), slice(u0, u1))
    t_lo, t_hi = [], []
    for a in range(3):
      ta, tb = (lo[i, a] - center[a]) * inv[a][blk], (hi[i, a] - center[a]) * inv[a][blk]
      t_lo.append(np.minimum(ta, tb))
      t_hi.append(np.maximum(ta, tb))
    t_near = np.maximum(np.maximum(t_lo[0], t_lo[1]), t_lo[2])
    t_far = np.minimum(np.minimum(t_hi[0], t_hi[1]), t_hi[2])
    hit = (t_near <= t_far) & (t_near > NEAR_DEPTH) & (t_near < depth[blk])
    if hit.any():
      depth[blk][hit] = t_near[hit]
      ids[blk][hit] = i
      # The entry face is the slab entered last.
      axis[blk][hit] = np.where(t_lo[0] == t_near, 0, np.where(t_lo[1] == t_near, 1, 2))[hit]
  return depth, ids, axis, rays


def render_frame(scene: Scene, t: float, height: int, width: int) -> Dict[str, np.ndarray]:
  """Renders the frame at time ``t`` (frame index, may be fractional).

  Args:
    scene: from ``make_scene``.
    t: time in frames, ``0 <= t <= scene.config.max_frames``.
    height, width: image size in pixels (any).

  Returns:
    A dict with ``image`` [H, W, 3] uint8 RGB; ``depth`` [H, W] float32 z-depth
    in metres, in (0, BACKDROP_DEPTH]; ``K`` [3, 3] float32 pixel intrinsics;
    ``K_norm`` [4, 4] float32 KITTI-normalised intrinsics; ``pose`` [4, 4]
    float32 camera-to-world; ``dynamic`` [H, W] bool (moving cars and
    backdrop); ``backdrop`` [H, W] bool; ``object_id`` [H, W] int32, the
    index of the box hit into this ``scene``'s ``box_*`` arrays (GROUND_ID =
    -1, BACKDROP_ID = -2); unlike the rest it depends on ``max_frames``.
  """
  if not 0 <= t <= scene.config.max_frames:
    raise ValueError(f"t={t} is outside [0, {scene.config.max_frames}] (SceneConfig.max_frames)")
  cfg = scene.config
  k, k_norm = intrinsics(height, width, cfg.focal_norm)
  pose = camera_pose(scene, t)
  rot, center = pose[:3, :3], pose[:3, 3]
  lo = scene.box_min + t * scene.box_velocity
  hi = scene.box_max + t * scene.box_velocity
  depth, ids, axis, rays = _cast(lo, hi, rot, center, k, height, width)
  depth, ids, axis, rays = depth.ravel(), ids.ravel(), axis.ravel(), rays.reshape(-1, 3)
  n = depth.size
  f = float(k[0, 0])
  ray_c = [np.ascontiguousarray(rays[:, a]) for a in range(3)]
  point = [center[a] + depth * ray_c[a] for a in range(3)]
  is_ax = [axis == a for a in range(3)]
  d_axis = np.where(is_ax[0], ray_c[0], np.where(is_ax[1], ray_c[1], ray_c[2]))
  d_axis = np.where(np.abs(d_axis) < 1e-9, 1e-9, d_axis)
  # Footprint: |d(hit point)/du| + |d(hit point)/dv| from the ray differentials
  # d(ray)/du = R[:, 0] / f, d(ray)/dv = R[:, 1] / f, restricted to the hit plane.
  foot = [np.zeros(n) for _ in range(3)]
  for e in (rot[:, 0] / f, rot[:, 1] / f):
    ratio = depth * np.where(is_ax[0], e[0], np.where(is_ax[1], e[1], e[2])) / d_axis
    for a in range(3):
      foot[a] += np.abs(depth * e[a] - ray_c[a] * ratio)
  rgb = np.zeros((n, 3))
  sel = np.nonzero(ids == GROUND_ID)[0]
  rgb[sel] = _ground(scene, point[0][sel], point[2][sel], foot[0][sel], foot[2][sel])
  sel = np.nonzero(ids == BACKDROP_ID)[0]
  rgb[sel] = _backdrop(scene, rays[sel], f)
  box = np.nonzero(ids >= 0)[0]
  bid, bax = ids[box], axis[box]
  # Object-local coordinates from the box's bottom (max y) min-x min-z corner,
  # so textures move with their box and "up" starts at its base.
  local = [point[0][box] - lo[bid, 0], point[1][box] - hi[bid, 1], point[2][box] - lo[bid, 2]]
  bfoot = [foot[a][box] for a in range(3)]
  on_x = bax == 0
  s = np.where(on_x, local[2], local[0])  # Along the face.
  q = np.where(bax == 1, local[2], -local[1])  # Up on vertical faces.
  fs = np.where(on_x, bfoot[2], bfoot[0])
  fq = np.where(bax == 1, bfoot[2], bfoot[1])
  material = scene.box_material[bid]
  for mat, fn in {**_MATERIALS, BUILDING: _FACADES[cfg.texture]}.items():
    m = np.nonzero(material == mat)[0]
    if m.size:
      b = bid[m]
      rgb[box[m]] = fn(s[m], q[m], fs[m], fq[m], scene.box_seed[b], scene.box_colors[b],
                       scene.box_params[b])
      if cfg.texture == "plain" and mat != BUILDING:
        base = scene.box_colors[b, 1 if mat == CAR_CABIN else 0]
        rgb[box[m]] = base + _PLAIN_CONTRAST * (rgb[box[m]] - base)
  # Constant light per outward face normal (the normal opposes the ray).
  face_light = _FACE_LIGHT
  if cfg.light_contrast != 1.0:
    face_light = np.maximum(1.0 + cfg.light_contrast * (_FACE_LIGHT - 1.0), 0.05)
  backdrop = ids == BACKDROP_ID
  light = np.where(backdrop, 1.0, face_light[2 * axis + (d_axis > 0)])
  if cfg.exposure != 1.0 or tuple(cfg.tint) != (1.0, 1.0, 1.0):
    rgb = rgb * (cfg.exposure * np.where(backdrop[:, None], 1.0, np.array(cfg.tint)))
  image = np.clip(np.rint(255.0 * rgb * light[:, None]), 0, 255).astype(np.uint8)
  moving = np.zeros(n, bool)
  moving[box] = scene.box_moving[bid]
  return {
      "image": image.reshape(height, width, 3),
      "depth": depth.reshape(height, width).astype(np.float32),
      "K": k,
      "K_norm": k_norm,
      "pose": pose.astype(np.float32),
      "dynamic": (moving | backdrop).reshape(height, width),
      "backdrop": backdrop.reshape(height, width),
      "object_id": ids.reshape(height, width).astype(np.int32),
  }


def render_flow(scene: Scene, t: float, t_to: float, height: int, width: int) -> np.ndarray:
  """The exact optical flow from the frame at ``t`` to the frame at ``t_to``.

  Each pixel's surface point at time ``t`` is moved with its box (moving cars;
  the ground and everything else is static) to time ``t_to`` and projected
  into that frame's camera; the backdrop, a scene at infinity, moves with the
  camera's rotation only. Where the point is hidden at ``t_to`` the flow still
  points to where it would be seen (no occlusion test), as a ground-truth flow.

  Args:
    scene: from ``make_scene``.
    t, t_to: times in frames (fractional allowed), both in ``[0, max_frames]``.
    height, width: image size in pixels.

  Returns:
    ``[H, W, 2]`` float32 flow in pixels, channel 0 horizontal (x), 1 vertical
    (y): pixel (row i, column j) of frame ``t`` is seen at ``(j + flow[i, j, 0],
    i + flow[i, j, 1])`` in frame ``t_to`` (pixel centres at integers, as
    ``render_frame`` and ``mono_vifi_jax.warp``). The backward flows of IFRNet
    (``flow0``: from the middle frame to frame 0) are ``render_flow(scene,
    t_mid, t_0, ...)``.
  """
  for name, value in (("t", t), ("t_to", t_to)):
    if not 0 <= value <= scene.config.max_frames:
      raise ValueError(f"{name}={value} is outside [0, {scene.config.max_frames}] "
                       "(SceneConfig.max_frames)")
  k, _ = intrinsics(height, width, scene.config.focal_norm)
  f, cx, cy = float(k[0, 0]), float(k[0, 2]), float(k[1, 2])
  pose = camera_pose(scene, t)
  lo = scene.box_min + t * scene.box_velocity
  hi = scene.box_max + t * scene.box_velocity
  depth, ids, _, rays = _cast(lo, hi, pose[:3, :3], pose[:3, 3], k, height, width)
  point = pose[:3, 3] + depth[..., None] * rays  # rays have camera z = 1: depth is the distance
  on_box = ids >= 0
  velocity = np.where(on_box[..., None], scene.box_velocity[np.where(on_box, ids, 0)], 0.0)
  point = point + (float(t_to) - float(t)) * velocity
  pose_to = camera_pose(scene, t_to)
  cam = (point - pose_to[:3, 3]) @ pose_to[:3, :3]  # R^T (X - c), row vectors
  backdrop = ids == BACKDROP_ID
  cam = np.where(backdrop[..., None], rays @ pose_to[:3, :3], cam)  # a direction: rotation only
  z = np.maximum(cam[..., 2], NEAR_DEPTH)
  u = f * cam[..., 0] / z + cx
  v = f * cam[..., 1] / z + cy
  flow = np.stack([u - np.arange(width)[None, :], v - np.arange(height)[:, None]], -1)
  return flow.astype(np.float32)


def render_sequence(seed: int, num_frames: int, height: int, width: int,
                    config: Optional[SceneConfig] = None, start: int = 0) -> Dict[str, np.ndarray]:
  """Renders frames ``start .. start + num_frames - 1`` of world ``seed``.

  Returns:
    The keys of ``render_frame``, each stacked on a leading ``[T]`` axis, plus
    ``frame_index`` [T] int32.
  """
  scene = make_scene(seed, config)
  frames = [render_frame(scene, t, height, width) for t in range(start, start + num_frames)]
  out = {key: np.stack([fr[key] for fr in frames]) for key in frames[0]}
  out["frame_index"] = np.arange(start, start + num_frames, dtype=np.int32)
  return out


def exit_with_parent(parent_pid: int, poll_seconds: float = 1.0) -> None:
  """A worker's initializer: the worker ends itself when ``parent_pid`` is gone (a build
  interrupted by a kill leaves no rendering processes behind)."""

  def watch():
    while os.getppid() == parent_pid:
      time.sleep(poll_seconds)
    os._exit(1)  # pylint: disable=protected-access

  threading.Thread(target=watch, daemon=True).start()


# Builds of at least this many pixels (frames x H x W) render in worker processes.
PARALLEL_MIN_PIXELS = 4_000_000


def render_sequences(seeds: Sequence[int], num_frames: int, height: int, width: int,
                     world: SceneConfig, workers: Optional[int] = None
                     ) -> Iterator[Dict[str, np.ndarray]]:
  """``render_sequence`` of every seed, in order, rendered ``workers`` at a time.

  Worker processes are spawned (a fresh interpreter each, which imports only
  NumPy and ``synthetic``), so they are safe beside JAX's threads; each
  renders whole sequences, and at most two per worker wait to be consumed.
  The frames are those of a serial render, bit for bit. ``workers`` None: one
  per CPU core for builds of ``PARALLEL_MIN_PIXELS`` or more, else serial.
  """
  seeds = [int(s) for s in seeds]
  if workers is None:
    big = len(seeds) * num_frames * height * width >= PARALLEL_MIN_PIXELS
    workers = min(os.cpu_count() or 1, len(seeds)) if big else 1
  if workers <= 1:
    for seed in seeds:
      yield render_sequence(seed, num_frames, height, width, world)
    return
  ctx = multiprocessing.get_context("spawn")
  with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx, initializer=exit_with_parent,
                                              initargs=(os.getpid(),)) as pool:
    pending = collections.deque()
    for seed in seeds:
      pending.append(pool.submit(render_sequence, seed, num_frames, height, width,
                                 world))
      if len(pending) >= 2 * workers:
        yield pending.popleft().result()
    while pending:
      yield pending.popleft().result()


# ----------------------------------------------------------------------------
# Families: named worlds that differ along the axes of variation.

FAMILIES: Dict[str, SceneConfig] = {
    # Today's world: a street of facades, parked cars and lamp posts in daylight.
    "city": SceneConfig(),
    # Fields and far houses under hills, trees and marker posts; fast, sparse traffic.
    "open_road": SceneConfig(
        layout="open_road", speed=1.6, parking_width=2.5, sidewalk_width=3.0, parked_prob=0.04,
        moving_every=40.0, tree_every=14.0, lateral_amp=0.2),
    # A narrow cobbled alley between tall ashlar walls, overcast; slow, pedestrians, wide FOV.
    "alley": SceneConfig(
        layout="alley", texture="stone", sky="overcast", exposure=0.9, light_contrast=0.8,
        camera_height=1.5, speed=0.5, speed_jitter=0.2, lane_x=0.0, road_half_width=2.2,
        parking_width=0.0, sidewalk_width=0.8, parked_prob=0.0, moving_every=0.0,
        walker_every=10.0, focal_norm=0.5, lateral_amp=0.08, yaw_amp_deg=1.0),
    # The city at dusk: dim warm light, strong shading, an orange and violet sky.
    "dusk": SceneConfig(sky="dusk", exposure=0.6, light_contrast=1.6, tint=(1.0, 0.8, 0.58)),
    # A four-lane road through fields: 1.8-2.2 m/frame, narrow FOV, busy traffic both ways.
    "highway": SceneConfig(
        layout="open_road", speed=2.0, speed_jitter=0.1, focal_norm=0.75, lane_x=1.875,
        road_half_width=7.5, parking_width=3.0, parked_prob=0.0, moving_every=8.0,
        oncoming_lanes=2, num_ahead=3, ahead_speed=(1.05, 1.2), overtake_every=12.0,
        tree_every=30.0, lateral_amp=0.15, yaw_amp_deg=0.8, pitch_amp_deg=0.3),
    # A van's camera (2.35 m, wide FOV) in a street of painted murals; more traffic.
    "van": SceneConfig(
        texture="painted", camera_height=2.35, focal_norm=0.45, moving_every=15.0, num_ahead=2,
        walker_every=25.0),
    # The city with weak, low-contrast texture in flat overcast light (a hard case).
    "plain": SceneConfig(texture="plain", sky="overcast", light_contrast=0.5, exposure=1.05,
                         speed=1.25),
}
# Families a recipe is tuned on, and those it is reported on: every held-out
# family differs from every tuning family on at least two axes (``axes``).
TUNING_FAMILIES = ("city", "open_road", "alley", "dusk")
HELD_OUT_FAMILIES = ("highway", "van", "plain")


def family(name: str) -> SceneConfig:
  """The ``SceneConfig`` of family ``name`` (``ValueError`` naming the known ones)."""
  if name not in FAMILIES:
    raise ValueError(f"unknown synthetic family {name!r}; the families are "
                     f"{', '.join(FAMILIES)}")
  return FAMILIES[name]


def axes(config: SceneConfig) -> Dict[str, Any]:
  """The axes of variation of a world (two worlds differ on an axis when its
  values differ): texture, lighting, camera height, speed, field of view,
  layout and moving objects."""
  c = config
  return {
      "texture": c.texture,
      "lighting": (c.sky, c.exposure, c.light_contrast, tuple(c.tint)),
      "camera_height": c.camera_height,
      "speed": c.speed,
      "field_of_view": c.focal_norm,
      "layout": (c.layout, c.road_half_width, c.parking_width, c.sidewalk_width, c.lane_x,
                 c.tree_every),
      "moving_objects": (c.num_ahead, tuple(c.ahead_speed), c.moving_every, c.oncoming_lanes,
                         c.overtake_every, c.walker_every, c.parked_prob),
  }


def frame_statistics(frame: Dict[str, np.ndarray]) -> Dict[str, float]:
  """Summary statistics of a ``render_frame`` result (docs/worlds.md).

  Returns:
    ``image_std``: std of the uint8 image (all channels); ``texture``: mean
    absolute luminance difference (grey levels) between horizontally or
    vertically adjacent pixels of the same surface, backdrop excluded (how much
    texture photometric losses see); ``ground_below_horizon``: the fraction of
    the pixels below the image centre row that see the ground plane;
    ``backdrop``: fraction of backdrop pixels; ``moving``: fraction of pixels
    on moving objects; ``depth_median``: median z-depth (m) off the backdrop.
  """
  ids, image = frame["object_id"], frame["image"].astype(np.float64)
  lum = image @ np.array([0.299, 0.587, 0.114])
  same_x = (ids[:, 1:] == ids[:, :-1]) & (ids[:, 1:] != BACKDROP_ID)
  same_y = (ids[1:] == ids[:-1]) & (ids[1:] != BACKDROP_ID)
  diffs = np.concatenate([np.abs(np.diff(lum, axis=1))[same_x],
                          np.abs(np.diff(lum, axis=0))[same_y]])
  height = ids.shape[0]
  backdrop = frame["backdrop"]
  return {
      "image_std": float(frame["image"].std()),
      "texture": float(diffs.mean()) if diffs.size else 0.0,
      "ground_below_horizon": float(np.mean(ids[(height + 1) // 2:] == GROUND_ID)),
      "backdrop": float(backdrop.mean()),
      "moving": float(np.mean(frame["dynamic"] & ~backdrop)),
      "depth_median": float(np.median(frame["depth"][~backdrop])) if (~backdrop).any() else 0.0,
  }
