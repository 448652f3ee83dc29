"""``jit`` with the XLA compile options this project uses for its large programs.

On the CPU, XLA (jaxlib 0.10) hands convolutions to YNNPACK fusions by
default; for the convolutions here (3×3, VALID on pre-padded inputs, and their
gradients) that path is 2–9× slower than XLA's Eigen kernels, and the whole
Mono-ViFI step 1.25× slower (measured on a 2-core x86 CPU, 64×192, batch 4).
``jit`` below therefore compiles with ``xla_cpu_experimental_ynn_fusion_type``
set to empty (no YNNPACK fusions) when the backend is the CPU and this jaxlib
knows the option; GPU and TPU compiles are unchanged. The option changes which
kernels run, not what is computed (results agree to float32 rounding).

The train steps (``jit(..., training=True)``) also get ``xla_cpu_scheduler_type``
= ``CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED``: XLA's default CPU schedule orders
the program for concurrency and holds more intermediate buffers at once (the
ResNet18 step at 192×640, batch 2: 5.20 instead of 4.23 GB of them, at the
same speed), while single-frame inference is 7–17% slower with it
(docs/performance.md). Each option is probed on its own and left out where
this jaxlib does not know it.

Set ``MONO_VIFI_XLA_DEFAULTS=0`` to compile with XLA's defaults instead.

``use_compilation_cache`` keeps compiled programs on disk (JAX's persistent
compilation cache), so that running a program again, a resumed run above all,
loads it instead of compiling it.

``release_host_memory`` hands the heap that the compiler freed back to the
operating system. XLA's CPU compiler peaks at gigabytes for the train step;
glibc keeps what it frees, and the step's own buffers are then allocated on
top of it, so the process's peak RSS is the compiler's leftovers plus the
running step. The trainer and the benchmarks compile through
``compile_and_release``, which calls it after each compile.
"""

import ctypes
import ctypes.util
import functools
import os
import time
from typing import Any, Callable, Dict, Optional, Tuple

import jax
import jax.numpy as jnp

CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
# Added for the train steps (``jit(..., training=True)``).
TRAINING_OPTIONS = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}
CACHE_MIN_COMPILE_SECS = 2.0  # programs that compile faster are not written


def use_compilation_cache(path: Optional[str]) -> Optional[str]:
  """Turns on JAX's persistent compilation cache in ``path`` (None or "": off; the entry
  points' default is ``cli.COMPILATION_CACHE_DIR``).

  An explicit ``JAX_COMPILATION_CACHE_DIR`` in the environment wins over
  ``path``. The cache is keyed by the program, its compile options, the
  backend and the jaxlib version, so a stale entry is never used; programs
  that compile in under ``CACHE_MIN_COMPILE_SECS`` are not written.

  Returns:
    The directory in use, or None.
  """
  path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or path
  if not path:
    return None
  os.makedirs(path, exist_ok=True)
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_SECS)
  return path


@functools.lru_cache(maxsize=None)
def _libc():
  name = ctypes.util.find_library("c")
  try:
    libc = ctypes.CDLL(name) if name else None
  except OSError:
    return None
  return libc if libc is not None and hasattr(libc, "malloc_trim") else None


def release_host_memory() -> bool:
  """Returns the freed part of the C heap to the operating system (glibc's
  ``malloc_trim(0)``); a no-op where the C library has none (macOS, musl).

  Nothing that is in use is touched: only pages the allocator holds free, which
  after an XLA compile are most of the compiler's peak (at 192×640 the
  train step's process holds 1.4 instead of 2.6 GiB after compiling).

  Returns:
    Whether the C library offered the call.
  """
  libc = _libc()
  if libc is None:
    return False
  libc.malloc_trim(0)
  return True


def compile_and_release(fn: Callable, *args, **kwargs) -> Tuple[Any, float]:
  """``fn.lower(*args, **kwargs).compile()``, then ``release_host_memory()``.

  What every ahead-of-time compile in the project goes through (the trainer,
  the benchmarks), so that the compiler's freed heap is not kept under the
  program's buffers.

  Returns:
    ``(compiled, seconds)``: the compiled program and the wall time of
    lowering and compiling it (the release not included).
  """
  t0 = time.time()
  compiled = fn.lower(*args, **kwargs).compile()
  seconds = time.time() - t0
  release_host_memory()
  return compiled, seconds


@functools.lru_cache(maxsize=None)
def compiler_options(training: bool = False) -> Optional[Dict[str, str]]:
  """The options for the default backend (probed once per process), or None;
  with ``training``, those of a train step."""
  if os.environ.get("MONO_VIFI_XLA_DEFAULTS", "1") == "0" or jax.default_backend() != "cpu":
    return None
  known = {}
  for name, value in {**CPU_OPTIONS, **(TRAINING_OPTIONS if training else {})}.items():
    try:  # an option this jaxlib does not know is an error at compile time
      # Lowered and compiled on its own, so that a first call made while another
      # function is being traced probes the same (a nested jit may not take options).
      jax.jit(lambda x: x + 1, compiler_options={name: value}).trace(
          jax.ShapeDtypeStruct((), jnp.float32)).lower().compile()
    except Exception:  # pylint: disable=broad-except
      continue
    known[name] = value
  return known or None


class _Jit:
  """``jax.jit(fun, **kwargs)`` built at first use, so that importing a module
  that defines one does not initialise the backend (``jax.distributed``
  must be initialised first).

  Called inside another trace (a ``jit``, ``eval_shape`` or ``grad`` of its
  caller), it is a nested jit, which JAX refuses to give compiler options:
  that call goes to a plain ``jax.jit`` of the same function, and the
  options are those of the outer program."""

  def __init__(self, fun: Callable, kwargs: Dict[str, Any], training: bool = False):
    functools.update_wrapper(self, fun)
    self._fun, self._kwargs, self._jitted, self._plain = fun, kwargs, None, None
    self._training = training

  def _get(self):
    if self._jitted is None:
      self._jitted = jax.jit(self._fun, compiler_options=compiler_options(self._training),
                             **self._kwargs)
    return self._jitted

  def _nested(self):
    if self._plain is None:
      self._plain = jax.jit(self._fun, **self._kwargs)
    return self._plain

  def __call__(self, *args, **kwargs):
    if compiler_options() is not None and _under_trace(args, kwargs):
      return self._nested()(*args, **kwargs)
    return self._get()(*args, **kwargs)

  def lower(self, *args, **kwargs):
    return self._get().lower(*args, **kwargs)

  def __getattr__(self, name):  # the rest of the jitted function's API (trace, _cache_size, ...)
    if name.startswith("__") or name in ("_fun", "_kwargs", "_jitted", "_plain", "_training"):
      raise AttributeError(name)
    return getattr(self._get(), name)


def _under_trace(args, kwargs) -> bool:
  """Whether any argument is a tracer of an enclosing transformation."""
  return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs)))


def jit(fun: Optional[Callable] = None, *, training: bool = False, **kwargs):
  """``jax.jit`` plus ``compiler_options(training)``; usable as ``@jit`` or
  ``@jit(static_argnames=...)``. ``training``: a train step (the memory-optimised schedule)."""
  if fun is None:
    return functools.partial(jit, training=training, **kwargs)
  return _Jit(fun, kwargs, training)
