"""Shared test settings: small CPU compiles, deterministic numpy seeds."""

import os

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
