"""Test configuration: float64 everywhere (the tests assert accuracy), headless matplotlib,
and JAX's persistent compilation cache (:func:`netpbc.compile_cache.enable_compilation_cache`):
compile time dominates the suite, so a second run loads what the first compiled.

The cache lives in ``.pytest_cache/jax-compilation-cache/<worker>`` (one folder per
pytest-xdist worker: JAX writes an entry without a lock, and a worker must never read another's
half-written file; ``main`` without xdist), or under ``$NETPBC_CACHE_DIR`` when set.
``NETPBC_COMPILATION_CACHE=0`` (or the older ``NETPBC_TEST_NO_JAX_CACHE=1``) turns it off.

The suite compiles with LLVM's optimisations off (``FAST_COMPILE`` appended to ``XLA_FLAGS``,
inherited by the command-line subprocesses; ``NETPBC_TEST_FAST_COMPILE=0`` turns it off): most tests
are compile-bound (10-30 % less CPU time on the gradient and MJCF tests; the full suite 17.5-18.0 min
on a clean clone with it against 19.6 without, 2 cores), and what they check does not depend on it
(XLA keeps IEEE semantics at every optimisation level). The notebook kernels run as a user's would,
with the optimisations on (tests/test_notebooks.py): with the flags their compile-bound cells ran
faster and their long rollouts slower, about even in all (notebook 06: 154 s against 157 s).

A worker compiles thousands of programs (every jitted rollout, every eager operation on a new shape),
and XLA keeps each one's machine code in memory maps of its own (about three per program) for as long
as JAX's caches hold the program. Linux allows a process ``vm.max_map_count`` maps (65,530 by
default); a worker past it cannot map memory, and XLA aborts or segfaults inside its next compile
(how four full runs of this suite lost a worker near ``tests/test_tuning.py``, with 48,905 maps
counted on the surviving worker). :func:`_release_compiled_programs` drops JAX's caches
(``jax.clear_caches()``) after any test that leaves the worker past half the limit; a program needed
again is compiled again (or loaded from the persistent cache). A worker that still dies is replaced
and its test run once more (``pytest-rerunfailures``, ``--reruns=1`` in pyproject.toml; a test that
fails in Python is not rerun).
"""

import gc
import os
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if os.environ.get("NETPBC_TEST_FAST_COMPILE", "1").strip().lower() not in ("0", "false", "no", "off") and \
        "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)  # before netpbc is imported (just below)

from netpbc.compile_cache import ENV_DIR, disabled_by_env, enable_compilation_cache  # noqa: E402

if not (disabled_by_env() or os.environ.get("NETPBC_TEST_NO_JAX_CACHE")):
    _root = Path(os.environ[ENV_DIR]) if os.environ.get(ENV_DIR) else \
        Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax-compilation-cache"
    enable_compilation_cache(_root / os.environ.get("PYTEST_XDIST_WORKER", "main"))


def _map_count() -> int:
    """How many memory maps this process holds (``/proc/self/maps``; 0 where there is none)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def _map_limit() -> int:
    try:
        return int(Path("/proc/sys/vm/max_map_count").read_text())
    except (OSError, ValueError):
        return 65530


MAP_BUDGET = _map_limit() // 2


@pytest.fixture(autouse=True)
def _release_compiled_programs():
    """After each test: past half of ``vm.max_map_count`` memory maps, drop JAX's caches of
    compiled programs (and their machine code's maps) so that the worker's next compile can map
    memory (the module docstring says why)."""
    yield
    if _map_count() > MAP_BUDGET:
        jax.clear_caches()
        gc.collect()
