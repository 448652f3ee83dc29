"""mono_vifi.map_calls: repeated network calls run data-parallel, with the one-device results."""

import os
import subprocess
import sys
import textwrap

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mono_vifi_jax import mono_vifi
from mono_vifi_jax.models import layers

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class _ConvBN(nn.Module):

  @nn.compact
  def __call__(self, x, train=True):
    x = layers.Conv2d(5, 3, padding=1, name="conv")(x)
    return nn.relu(layers.BatchNorm(use_running_average=not train, name="bn")(x))


def _calls(rng):
  xs = jnp.asarray(rng.normal(size=(3, 4, 6, 7, 2)), jnp.float32)  # K=3 calls of batch 4
  module = _ConvBN()
  variables = module.init(jax.random.PRNGKey(0), xs[0])
  stats = jax.tree_util.tree_map(lambda v: v + 0.5, variables["batch_stats"])
  return module, {"params": variables["params"], "batch_stats": stats}, xs


@pytest.mark.parametrize("shards", [2, 4])
def test_blocks_give_the_unsplit_calls(rng, shards):
  """Outputs, running statistics and gradients do not depend on the number of blocks."""
  module, variables, xs = _calls(rng)
  cot = jnp.asarray(rng.normal(size=(3, 4, 6, 7, 5)), jnp.float32)

  def run(params, data_shards):
    out, stats = mono_vifi._stacked_calls(  # pylint: disable=protected-access
        module, {"params": params, "batch_stats": variables["batch_stats"]}, xs, train=True,
        data_shards=data_shards)
    return jnp.sum(out * cot), (out, stats)

  grad = jax.jit(jax.grad(run, has_aux=True), static_argnums=1)
  g1, (o1, s1) = grad(variables["params"], 1)
  g2, (o2, s2) = grad(variables["params"], shards)
  np.testing.assert_allclose(o2, o1, rtol=1e-5, atol=1e-5)
  for a, b in zip(jax.tree_util.tree_leaves(s2), jax.tree_util.tree_leaves(s1)):
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
  # The conv's bias has no gradient through BatchNorm (it cancels in x − mean): its entries
  # are float noise, so the bound is relative to the largest gradient.
  scale = max(float(np.max(np.abs(g))) for g in jax.tree_util.tree_leaves(g1))
  for a, b in zip(jax.tree_util.tree_leaves(g2), jax.tree_util.tree_leaves(g1)):
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * scale)
  # Each call keeps its own statistics: the calls differ, so must their outputs' means.
  assert not np.allclose(o1[0].mean((0, 1, 2)), o1[1].mean((0, 1, 2)))


def test_the_running_statistics_count_the_whole_batch(rng):
  """The unbiased variance of the running update uses n = B·H·W, not one block's count."""
  module, variables, xs = _calls(rng)
  _, stats = mono_vifi._stacked_calls(  # pylint: disable=protected-access
      module, variables, xs[:1], train=True, data_shards=2)
  y = layers.Conv2d(5, 3, padding=1).apply({"params": variables["params"]["conv"]}, xs[0])
  y = np.asarray(y, np.float64).reshape(-1, 5)
  want = 0.9 * (np.asarray(variables["batch_stats"]["bn"]["var"])) + 0.1 * y.var(0, ddof=1)
  np.testing.assert_allclose(stats["bn"]["var"], want, rtol=1e-5)


def test_keys_and_invariant_outputs():
  """Per-call keys reach every block folded with its index; invariant outputs come back once."""
  keys = jax.random.split(jax.random.PRNGKey(1), 3)
  xs = jnp.zeros((3, 4, 2))

  def fn(x, key):
    return x + jax.random.uniform(key, x.shape[:1])[:, None], jax.lax.pmean(
        jnp.sum(x), mono_vifi.SHARD_AXIS)

  noisy, total = mono_vifi.map_calls(fn, xs, data_shards=2, keys=keys, invariant=(False, True))
  assert noisy.shape == (3, 4, 2) and total.shape == (3,)
  assert not np.allclose(noisy[:, :2], noisy[:, 2:])  # the two blocks draw differently
  assert not np.allclose(noisy[0], noisy[1])  # and so do the calls


def test_a_batch_that_does_not_split_is_refused():
  with pytest.raises(ValueError, match="batch of 3 does not split over 2 devices"):
    mono_vifi.map_calls(lambda x: x, jnp.zeros((2, 3, 1)), data_shards=2)


def test_two_devices_gather_no_activations(tmp_path):
  """Compiled over two host devices, an encoder's stacked calls communicate only BatchNorm's
  statistics: no activation is gathered, and each device convolves its own half of the batch."""
  code = textwrap.dedent("""
      import jax, jax.numpy as jnp
      from mono_vifi_jax import benchmarking, mono_vifi, training
      from mono_vifi_jax.models.resnet import ResNetEncoder
      mesh = training.make_data_mesh()
      enc = ResNetEncoder()
      xs = jnp.zeros((3, 4, 32, 64, 3))
      variables = enc.init(jax.random.PRNGKey(0), xs[0], train=False)
      sharded = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(None, "data"))
      for shards in (1, 2):
        f = jax.jit(lambda v, x: mono_vifi._stacked_calls(enc, v, x, train=True, data_shards=shards),
                    in_shardings=(None, sharded))
        hlo = f.lower(variables, xs).compile().as_text()
        print(shards, sorted(benchmarking.collective_bytes(hlo).items()),
              "f32[12,32,64,3]" in hlo, "f32[6,32,64,3]" in hlo, flush=True)
      """)
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
             JAX_PLATFORMS="cpu")
  proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                        text=True, timeout=600, check=False)
  assert proc.returncode == 0, proc.stderr[-3000:]
  lines = dict(line.split(" ", 1) for line in proc.stdout.strip().splitlines())
  # Calls merged call-major: the whole batch is gathered onto each device.
  assert "all-gather" in lines["1"], lines
  collectives, rest = lines["2"].rsplit("]", 1)
  assert "all-gather" not in collectives and "all-reduce" in collectives, lines
  # Each device's first convolution sees 3 calls × 2 samples, not 3 × 4.
  assert rest.split() == ["False", "True"], lines
