"""Shared, deterministic inputs for the Mono-ViFI loss and train-step tests.

Both ``test_mono_vifi.py`` and ``test_train_step.py`` (and its 2-device
subprocess, ``two_device_main`` below, in a fresh process) build the same tiny
problem from here: random-init ResNet18 networks with a small IFRNet, and a
batch of smooth random frames at 64×64 with real affine-augmentation entries.
The expensive jitted functions are cached per process so that the two test
files share their compiles.

64×64 is the smallest convenient size: H and W are multiples of 32 (ResNet),
the IFRNet internal size (H, W/2) = (64, 32) is a multiple of 16, and the
deepest encoder map (2×2) can still be reflection-padded.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mono_vifi_jax import mono_vifi
from mono_vifi_jax.data import affine_params

B, H, W = 2, 64, 64
VFI_SIZE = "small"
# KITTI-like normalised intrinsics, scaled to pixels at H×W.
K_NORM = np.array([[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]], np.float32)
INIT_SEED = 0
BATCH_SEED = 1
LOSS_SEED = 2


@functools.lru_cache(maxsize=None)
def nets() -> mono_vifi.Networks:
  return mono_vifi.Networks.resnet18(VFI_SIZE)


def _fill(path, leaf, rng: np.random.Generator) -> np.ndarray:
  """A random value for one variable of ``Networks.init``'s tree, by its name.

  Conv kernels get PyTorch's default bound ``U(±1/√fan_in)``; biases small
  uniforms; BatchNorm scales U(0.8, 1.2) and shifts N(0, 0.05²); running means
  N(0, 0.1²) and variances U(0.5, 1.5) (not the zeros/ones defaults, so that an
  error in the running-average recursion cannot hide behind them); PReLU 0.25.
  """
  name = path[-1].key
  collection = path[1].key
  shape = leaf.shape
  if collection == "batch_stats":
    if name == "var":
      return rng.uniform(0.5, 1.5, shape)
    return rng.normal(0.0, 0.1, shape)
  if name in ("kernel", "transpose_kernel"):
    bound = 1.0 / np.sqrt(np.prod(shape[:-1]))
    return rng.uniform(-bound, bound, shape)
  if name == "scale":
    return rng.uniform(0.8, 1.2, shape)
  if name == "alpha":
    return np.full(shape, 0.25)
  if name == "bias":
    return rng.normal(0.0, 0.05, shape) if path[0].key in mono_vifi.WITH_BATCH_STATS \
        else rng.uniform(-0.05, 0.05, shape)
  raise ValueError(f"unexpected variable {jax.tree_util.keystr(path)}")


@functools.lru_cache(maxsize=None)
def variables():
  """Random ``{name: variables}`` with the tree of ``Networks.init``.

  The tree comes from ``jax.eval_shape(Networks.init)`` and the values from
  numpy (``_fill``): compiling the real initialiser costs minutes on a busy CPU,
  and these tests only need some well-scaled random networks.
  """
  shapes = jax.eval_shape(lambda key: nets().init(key, H, W), jax.random.PRNGKey(INIT_SEED))
  rng = np.random.default_rng(INIT_SEED)
  return jax.tree_util.tree_map_with_path(
      lambda path, leaf: jnp.asarray(_fill(path, leaf, rng), jnp.float32), shapes)


def split_variables(vs):
  """(params, batch_stats, vfi variables) as ``compute_losses`` takes them."""
  params = {k: vs[k]["params"] for k in mono_vifi.TRAINED}
  stats = {k: vs[k]["batch_stats"] for k in mono_vifi.WITH_BATCH_STATS}
  return params, stats, vs["vfi"]


def _smooth_images(rng: np.random.Generator, n: int, shift: int = 3) -> np.ndarray:
  """``n`` sequences of 3 frames ``[n, 3, H, W, 3]`` in [0, 1]: a smooth random
  texture seen through a window that moves by ``shift`` pixels per frame (so the
  frames look like a short video), plus a little fine detail."""
  big_h, big_w = H + 2 * shift, W + 2 * shift
  coarse = rng.uniform(0.0, 1.0, (n, 6, 6, 3)).astype(np.float32)
  tex = np.asarray(jax.image.resize(coarse, (n, big_h, big_w, 3), "cubic"))
  tex = tex + 0.05 * rng.standard_normal(tex.shape).astype(np.float32)
  frames = [tex[:, shift + d:shift + d + H, shift + d // 2:shift + d // 2 + W]
            for d in (-shift, 0, shift)]
  return np.clip(np.stack(frames, 1), 0.0, 1.0).astype(np.float32)


def _jitter(rng: np.random.Generator, x: np.ndarray) -> np.ndarray:
  """A per-image brightness/gamma change, standing in for ColorJitter."""
  shape = x.shape[:-3] + (1, 1, 1)
  gain = rng.uniform(0.8, 1.2, shape).astype(np.float32)
  gamma = rng.uniform(0.8, 1.25, shape).astype(np.float32)
  return np.clip(gain * np.power(x, gamma), 0.0, 1.0).astype(np.float32)


@functools.lru_cache(maxsize=None)
def batch(seed: int = BATCH_SEED):
  """The flat batch of ``mono_vifi.compute_losses`` (numpy arrays)."""
  rng = np.random.default_rng(seed)
  frames = _smooth_images(rng, B)
  k3 = K_NORM.copy()
  k3[0] *= W
  k3[1] *= H
  k3 = np.broadcast_to(k3, (B, 3, 3)).astype(np.float32).copy()
  params = affine_params.sample_affine_params(rng, B, H, W)
  entries = affine_params.host_affine_entries(params, k3, H, W)
  # Stand-ins for the affine views r_k (the pipeline renders them with PIL from
  # the native frames): another short smooth sequence. Real views have black,
  # masked-out corners where target, sources and reprojections are all exactly
  # zero, so the auto-mask minimum is a pure tie there, decided by float noise;
  # that is harmless for the loss (mask 0), but the flipped winners moved the
  # automask counts by a few pixels and the pose gradients by ~2.5e-4.
  frames_affine = _smooth_images(rng, B)
  return {
      "frames": frames,
      "frames_aug": _jitter(rng, frames),
      "frames_affine": frames_affine,
      "frame_affine_aug": _jitter(rng, frames_affine[:, 1]),
      "K": k3,
      **entries,
  }


def loss_key():
  return jax.random.PRNGKey(LOSS_SEED)


@functools.lru_cache(maxsize=None)
def jit_loss_and_grad(use_affine: bool = True):
  """Jitted ``value_and_grad`` of ``compute_losses`` (train mode) w.r.t. params."""
  fn = functools.partial(mono_vifi.compute_losses, nets=nets(), use_affine=use_affine, train=True)
  return jax.jit(jax.value_and_grad(fn, has_aux=True))


def to_numpy(tree):
  return jax.tree_util.tree_map(np.asarray, tree)


def rel_err(a, b) -> float:
  """max|a − b| / max(max|b|, tiny)."""
  a = np.asarray(a, np.float64)
  b = np.asarray(b, np.float64)
  return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


# ---------------------------------------------------------------------------
# The real train step, on one device or data-parallel over a mesh.
# ---------------------------------------------------------------------------

REAL_LR = 1e-3
# Adam's epsilon for the real-model runs. With the official 1e-8 the first Adam
# step is ±lr on every component whatever |g|, so float noise in the near-zero
# gradient components (different XLA programs, 1 vs 2 devices) flips signs and
# moves those components by 2·lr; the next step's gradient norm then differed
# by 2e-4 between 1 and 2 devices. With eps = 1 (above every |g| here) the
# update is a smooth function of the gradient and comparisons are tight. The
# official epsilon is checked exactly on a toy problem in test_train_step.py.
REAL_EPS = 1.0


def run_real_steps(n_steps: int, seed: int, mesh=None):
  """``n_steps`` of ``jit_train_step`` from a fresh state, on ``batch()`` each time.

  Returns:
    (snapshots, metrics): ``n_steps + 1`` host copies of the state without its
    optimiser state (taken before each step and after the last; the step
    donates its input), and the host metrics of every step.
  """
  from mono_vifi_jax import train_step  # pylint: disable=g-import-not-at-top
  tx = train_step.make_optimizer(lr=REAL_LR, eps=REAL_EPS)
  schedule = train_step.step_decay_schedule(REAL_LR, 1000, [15])
  fresh = jax.tree_util.tree_map(jnp.array, variables())  # copies: the step donates its input
  state = train_step.create_train_state(fresh, jax.random.PRNGKey(seed), tx)
  step = train_step.jit_train_step(mesh=mesh, nets=nets(), tx=tx, schedule=schedule)
  data = {k: jnp.asarray(v) for k, v in batch().items()}
  if mesh is not None:
    spec = jax.sharding.PartitionSpec
    state = jax.device_put(state, jax.sharding.NamedSharding(mesh, spec()))
    data = jax.device_put(data, jax.sharding.NamedSharding(mesh, spec("data")))
    assert len(data["frames"].sharding.device_set) == mesh.size
  snapshot = lambda s: jax.device_get(s.replace(opt_state=None))
  snapshots, metrics = [snapshot(state)], []
  for _ in range(n_steps):
    state, m = step(state, data)
    snapshots.append(snapshot(state))
    metrics.append(jax.device_get(m))
  return snapshots, metrics


def flatten_state(snapshot):
  """``{"params/net/.../leaf": array, "batch_stats/...": array}`` of a snapshot."""
  out = {}
  for group in ("params", "batch_stats"):
    for path, x in jax.tree_util.tree_leaves_with_path(getattr(snapshot, group)):
      out[group + "/" + "/".join(str(p.key) for p in path)] = np.asarray(x)
  return out


def two_device_main(out_path: str, n_steps: int, seed: int):
  """Entry point of the 2-device subprocess of ``test_train_step.py``.

  Needs ``--xla_force_host_platform_device_count=2`` in ``XLA_FLAGS``. Writes the
  parameters and statistics after every step (``step{k}/params/...``) and every
  step's metrics (``metrics/{k}/...``) to ``out_path`` (npz).
  """
  jax.config.update("jax_default_matmul_precision", "highest")  # as tests/conftest.py
  devices = jax.devices()
  assert len(devices) == 2, devices
  mesh = jax.sharding.Mesh(np.array(devices), ("data",))
  snapshots, metrics = run_real_steps(n_steps, seed, mesh)
  out = {}
  for k, snap in enumerate(snapshots[1:]):
    out.update({f"step{k + 1}/{name}": v for name, v in flatten_state(snap).items()})
  for k, m in enumerate(metrics):
    for name, v in m.items():
      out[f"metrics/{k}/{name}"] = np.asarray(v)
  np.savez(out_path, **out)
