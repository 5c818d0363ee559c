"""Test configuration: float64 everywhere (the tests assert accuracy), headless matplotlib,
and JAX's persistent compilation cache (:func:`netpbc.compile_cache.enable_compilation_cache`):
compile time dominates the suite, so a second run loads what the first compiled.

The cache lives in ``.pytest_cache/jax-compilation-cache/<worker>`` (one folder per
pytest-xdist worker: JAX writes an entry without a lock, and a worker must never read another's
half-written file; ``main`` without xdist), or under ``$NETPBC_CACHE_DIR`` when set.
``NETPBC_COMPILATION_CACHE=0`` (or the older ``NETPBC_TEST_NO_JAX_CACHE=1``) turns it off.

``NETPBC_TEST_FAST_COMPILE=1`` compiles with LLVM's optimisations off (``FAST_COMPILE`` appended to
``XLA_FLAGS``, inherited by the notebook kernels and the command-line subprocesses): about 28 % less
CPU time on the compile-bound gradient tests. It is off by default: with it, XLA's backend compile
crashed (a segmentation fault inside ``backend_compile_and_load``) on a tuning gradient program in two
clean-clone CI runs out of two, on different tests, while no earlier CI without it ever crashed.
"""

import os
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if os.environ.get("NETPBC_TEST_FAST_COMPILE", "") in ("1", "true", "yes") and \
        "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # before netpbc is imported (just below)

from netpbc.compile_cache import ENV_DIR, disabled_by_env, enable_compilation_cache  # noqa: E402

if not (disabled_by_env() or os.environ.get("NETPBC_TEST_NO_JAX_CACHE")):
    _root = Path(os.environ[ENV_DIR]) if os.environ.get(ENV_DIR) else \
        Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax-compilation-cache"
    enable_compilation_cache(_root / os.environ.get("PYTEST_XDIST_WORKER", "main"))
