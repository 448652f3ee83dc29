"""Shared test settings: small CPU compiles, deterministic numpy seeds."""

import ctypes
import gc
import os
import warnings

# Tests run two xdist workers on two cores: one compute thread each.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")
# Several tests compile the same programs (the full train step above all), also
# in different xdist workers and subprocesses: share compiled executables on disk.
_CACHE = os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".pytest_cache",
                 "jax_compilation_cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


@pytest.fixture
def rng():
  return np.random.default_rng(0)


try:
  _LIBC = ctypes.CDLL("libc.so.6")
  _LIBC.malloc_trim  # pylint: disable=pointless-statement
except (OSError, AttributeError):  # not glibc
  _LIBC = None


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
  """Frees each module's compiled executables and traces when it ends.

  An xdist worker runs dozens of modules, each compiling its own steps; kept
  alive, their executables grow the worker by gigabytes, and a worker that is
  the largest process when the subprocess tests (jax.distributed, resume,
  scaling) start is the one the kernel's OOM killer ends.
  """
  yield
  jax.clear_caches()
  with warnings.catch_warnings():
    # A handle a test left open would warn here, at a time of the collector's choosing,
    # and be reported against whichever test runs next.
    warnings.simplefilter("ignore", ResourceWarning)
    gc.collect()
  # glibc keeps freed heap pages mapped: without a trim a worker stays at the peak of the
  # largest compile it has seen (5.8 GB measured), with one it drops to what is still live
  # (a train step's module: 2.7 GB -> 0.7 GB).
  if _LIBC is not None:
    _LIBC.malloc_trim(0)
