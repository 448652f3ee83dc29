"""``xla_options``: the CPU compile options at top level, a plain jit when nested; the heap release."""

import ctypes
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mono_vifi_jax import xla_options

ROOT = pathlib.Path(__file__).resolve().parents[1]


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


def test_an_option_this_jaxlib_lacks_is_left_out_alone(monkeypatch):
  """Each option is probed on its own: an unknown one does not cost the others."""
  if jax.default_backend() != "cpu":
    pytest.skip("the options are the CPU's")
  known = dict(xla_options.CPU_OPTIONS)
  training = {**known, **xla_options.TRAINING_OPTIONS}
  monkeypatch.setitem(xla_options.CPU_OPTIONS, "xla_cpu_no_such_option_anywhere", "1")
  xla_options.compiler_options.cache_clear()
  try:
    assert xla_options.compiler_options() == known
    assert xla_options.compiler_options(training=True) == training
  finally:
    monkeypatch.undo()
    xla_options.compiler_options.cache_clear()


def test_train_steps_get_the_memory_optimised_schedule():
  x = jnp.zeros(3)
  lowered = xla_options.jit(lambda x: x + 1.0, training=True).lower(x)
  if jax.default_backend() == "cpu":
    assert _compiled_options(lowered) == {**xla_options.CPU_OPTIONS, **xla_options.TRAINING_OPTIONS}
    assert _compiled_options(xla_options.jit(lambda x: x + 1.0).lower(x)) == xla_options.CPU_OPTIONS
  np.testing.assert_allclose(lowered.compile()(x), 1.0)
  step = xla_options.jit(static_argnames=("k",), training=True)(lambda x, k: x * k)
  np.testing.assert_allclose(step(x + 1.0, k=3), 3.0)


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


def test_the_compilation_cache_keeps_a_compiled_program(tmp_path):
  """use_compilation_cache: a program compiled in one process is written to the directory,
  and the next process with the same program reads it instead of writing another."""
  script = ("import sys, jax, jax.numpy as jnp\n"
            "from mono_vifi_jax import xla_options\n"
            "xla_options.CACHE_MIN_COMPILE_SECS = 0.0\n"
            "print(xla_options.use_compilation_cache(sys.argv[1]))\n"
            "f = xla_options.jit(lambda x: jnp.sin(x) @ x.T)\n"
            "print(float(f(jnp.ones((8, 8))).sum()))\n")
  env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
  cache = tmp_path / "cache"
  outs = []
  for _ in range(2):
    proc = subprocess.run([sys.executable, "-c", script, str(cache)], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=300, check=True)
    outs.append(proc.stdout.split())
    if len(outs) == 1:
      first = sorted(p.name for p in cache.iterdir())
  assert outs[0] == outs[1] and outs[0][0] == str(cache)
  assert first and sorted(p.name for p in cache.iterdir()) == first  # read, not written again
  assert xla_options.use_compilation_cache("") in (None, os.environ.get("JAX_COMPILATION_CACHE_DIR"))


def _rss_bytes():
  with open("/proc/self/statm") as f:
    return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not sys.platform.startswith("linux") or xla_options._libc() is None,
                    reason="needs glibc's malloc_trim")
def test_release_host_memory_returns_the_freed_heap():
  """Small blocks freed below a block still in use stay in the process until the heap is trimmed."""
  libc = xla_options._libc()
  libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
  libc.free.argtypes = [ctypes.c_void_p]
  blocks = [libc.malloc(4096) for _ in range(40_000)]  # ~160 MB on the heap, not mmap'd
  for b in blocks:
    ctypes.memset(b, 1, 4096)  # touched, so resident
  keep = libc.malloc(4096)  # holds the heap's top, so free() alone cannot shrink it
  for b in blocks:
    libc.free(b)
  before = _rss_bytes()
  assert xla_options.release_host_memory()
  after = _rss_bytes()
  libc.free(keep)
  assert before - after > 100 * 2 ** 20, (before, after)


def test_compile_and_release_compiles_ahead_of_time_then_releases(monkeypatch):
  calls = []
  monkeypatch.setattr(xla_options, "release_host_memory", lambda: calls.append(1) or True)
  f = xla_options.jit(lambda x, *, scale: x * scale, static_argnames="scale")
  x = jnp.arange(3.0)
  compiled, seconds = xla_options.compile_and_release(f, x, scale=2.0)
  assert calls == [1] and seconds > 0
  np.testing.assert_array_equal(compiled(x), [0.0, 2.0, 4.0])
  assert compiled.as_text() == f.lower(x, scale=2.0).compile().as_text()
