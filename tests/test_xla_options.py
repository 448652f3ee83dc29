"""``xla_options.jit``: the CPU compile options at top level, a plain jit when nested."""

import jax
import jax.numpy as jnp
import numpy as np

from mono_vifi_jax import xla_options


def test_jit_works_at_top_level_and_inside_other_transformations():
  f = xla_options.jit(lambda x: jnp.sin(x) * 2.0)
  x = jnp.linspace(0.0, 1.0, 5)
  want = np.sin(np.asarray(x)) * 2.0
  xla_options.compiler_options()  # probe first, as a long-lived process would have
  np.testing.assert_allclose(f(x), want, rtol=1e-6)
  assert jax.eval_shape(f, x).shape == (5,)
  np.testing.assert_allclose(jax.jit(lambda x: f(x) + 1.0)(x), want + 1.0, rtol=1e-6)
  np.testing.assert_allclose(jax.grad(lambda x: jnp.sum(f(x)))(x), 2.0 * np.cos(np.asarray(x)), rtol=1e-6)
  np.testing.assert_allclose(jax.vmap(f)(x[:, None])[:, 0], want, rtol=1e-6)


def _compiled_options(lowered):
  """The compiler options a lowered program is compiled with (jax keeps them on the lowering)."""
  return dict(lowered._lowering._compiler_options_kvs or ())  # pylint: disable=protected-access


def test_lowering_keeps_the_cpu_options(monkeypatch):
  x = jnp.zeros(3)
  lowered = xla_options.jit(lambda x: x + 1.0).lower(x)
  if jax.default_backend() == "cpu":
    # This jaxlib knows the option (the probe compiled with it), so the program carries it.
    assert xla_options.compiler_options() == xla_options.CPU_OPTIONS
    assert _compiled_options(lowered) == xla_options.CPU_OPTIONS
  else:
    assert _compiled_options(lowered) == {}
  assert lowered.compile()(x).shape == (3,)
  assert _compiled_options(jax.jit(lambda x: x + 1.0).lower(x)) == {}  # a plain jit has none
  # MONO_VIFI_XLA_DEFAULTS=0 compiles with XLA's defaults.
  monkeypatch.setenv("MONO_VIFI_XLA_DEFAULTS", "0")
  xla_options.compiler_options.cache_clear()
  try:
    assert _compiled_options(xla_options.jit(lambda x: x + 2.0).lower(x)) == {}
  finally:
    monkeypatch.undo()
    xla_options.compiler_options.cache_clear()

def test_the_probe_gives_the_same_answer_under_a_trace():
  """A process whose first use of the options is inside another function's trace gets them
  too (a nested jit may not take compiler options, so the probe must not be one)."""
  xla_options.compiler_options.cache_clear()
  seen = []

  def f(x):
    seen.append(xla_options.compiler_options())
    return x + 1.0

  try:
    jax.jit(f)(jnp.zeros(3))
  finally:
    xla_options.compiler_options.cache_clear()
  assert seen == [xla_options.compiler_options()]
  if jax.default_backend() == "cpu":
    assert seen == [xla_options.CPU_OPTIONS]
