"""The Mono-ViFI step with the Lite-Mono and D-HRNet backbones.

ResNet18's step is checked term by term in test_mono_vifi.py; the step code is
backbone-agnostic, so here each other backbone runs one real train step and
the two backbone-specific rules are checked: Lite-Mono's drop path draws an
independent mask in each encoder call, and its never-read ``norm`` parameters
get no update (no weight decay), as in PyTorch where they have no gradient.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

import step_fixtures as fx
from mono_vifi_jax import mono_vifi, pretrained_io, train_step
from mono_vifi_jax.evaluation import predictor as predictor_lib
from mono_vifi_jax.models import litemono

# Lite-Mono is built for an official training size (its dilation schedule) and,
# as in PyTorch, runs at any input size; here the 64×64 test batch.
BUILD_SIZE = {"litemono": (192, 640), "dhrnet": (fx.H, fx.W)}


def _nets(name):
  h, w = BUILD_SIZE[name]
  return mono_vifi.Networks.build(name, height=h, width=w, vfi_size=fx.VFI_SIZE)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["litemono", "dhrnet"])
def test_one_train_step_then_predict(name, tmp_path):
  nets = _nets(name)
  variables = nets.init(jax.random.PRNGKey(0), fx.H, fx.W)
  tx = train_step.make_optimizer(lr=1e-3)
  state = train_step.create_train_state(variables, jax.random.PRNGKey(1), tx)
  before = jax.device_get(state)
  step = train_step.jit_train_step(nets=nets, tx=tx,
                                   schedule=train_step.step_decay_schedule(1e-3, 100, [15]))
  new, metrics = step(state, {k: jnp.asarray(v) for k, v in fx.batch().items()})
  metrics = jax.device_get(metrics)
  bad = [k for k, v in metrics.items() if not np.isfinite(v)]
  assert not bad, bad
  assert metrics["loss"] > 0 and metrics["grad_norm"] > 0
  new = jax.device_get(new)
  for net in mono_vifi.TRAINED:
    changed = [not np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(before.params[net]),
                                                         jax.tree_util.tree_leaves(new.params[net]))]
    if not (name == "litemono" and net == "encoder"):
      assert all(changed), net
  for net in mono_vifi.WITH_BATCH_STATS:
    assert not np.array_equal(jax.tree_util.tree_leaves(before.batch_stats[net])[0],
                              jax.tree_util.tree_leaves(new.batch_stats[net])[0])
  if name == "litemono":
    old = traverse_util.flatten_dict(before.params["encoder"], sep=".")
    upd = traverse_util.flatten_dict(new.params["encoder"], sep=".")
    unused = tuple(p + "." for p in litemono.unused_param_paths())
    frozen = [k for k in old if k.startswith(unused)]
    assert len(frozen) == 2 * 15  # scale and bias of 15 DilatedConv norms
    for k in old:
      same = np.array_equal(old[k], upd[k])
      assert same == k.startswith(unused), k

  # The trained weights, exported as training does, load in the predictor,
  # which builds the backbone named in the metadata.
  variables = predictor_lib.variables_from_state(new.params, new.batch_stats, new.vfi)
  h, w = BUILD_SIZE[name]
  pretrained_io.save_pretrained(str(tmp_path / "w"), variables,
                                {"backbone": name, "height": h, "width": w, "vfi_size": fx.VFI_SIZE})
  model = "both" if name == "dhrnet" else "single"  # Lite-Mono: one forward at 192×640
  pred = predictor_lib.Predictor(str(tmp_path / "w"), model=model, batch_size=1)
  assert pred.nets.backbone.name == name
  out = pred.predict(fx.batch()["frames"][:1] if model == "both" else fx.batch()["frames"][:1, 1])
  for v in out.values():
    assert v.shape == (1, h, w) and np.all((v > 0) & (v < 1))


def test_litemono_drop_path_is_drawn_per_encoder_call():
  """Identical inputs in the stacked encoder calls: different outputs with the
  per-call keys (training), identical ones in evaluation."""
  nets = _nets("litemono")
  x = jnp.asarray(fx.batch()["frames"][:, 1])
  enc = nets.encoder.init(jax.random.PRNGKey(0), x, train=False)
  xs = jnp.stack([x, x, x])
  keys = jax.random.split(jax.random.PRNGKey(3), 3)
  run = jax.jit(lambda xs, keys: mono_vifi._stacked_calls(  # pylint: disable=protected-access
      nets.encoder, enc, xs, train=True, rngs=keys)[0])
  feats = run(xs, keys)
  assert not np.allclose(feats[-1][0], feats[-1][1])
  np.testing.assert_array_equal(run(xs, keys)[-1], feats[-1])  # deterministic given the keys
  same = run(xs, jnp.stack([keys[0]] * 3))
  np.testing.assert_allclose(same[-1][0], same[-1][1], rtol=1e-6, atol=1e-6)
  evals = jax.jit(lambda xs: mono_vifi._stacked_calls(  # pylint: disable=protected-access
      nets.encoder, enc, xs, train=False)[0])(xs)
  np.testing.assert_allclose(evals[-1][0], evals[-1][2], rtol=1e-6, atol=1e-6)
