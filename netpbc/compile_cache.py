"""Compile once per machine: JAX's persistent compilation cache, in one call.

Every new Python process compiles every jitted program again (tens of seconds for a scenario
on a small machine). JAX can keep the compiled programs on disk and load them in the next
process instead; :func:`enable_compilation_cache` turns that on::

    import netpbc
    netpbc.enable_compilation_cache()          # ~/.cache/netpbc/jax, or $NETPBC_CACHE_DIR

netpbc never calls it on import (it changes JAX's global configuration). The ``netpbc`` command
calls it unless ``--no-compilation-cache`` is given; the test suite's ``tests/conftest.py``
calls it too. The environment variable ``NETPBC_COMPILATION_CACHE=0`` turns it off everywhere
(this call then changes nothing and returns None); ``NETPBC_CACHE_DIR`` moves the directory.

The cache is keyed by the program, the JAX/XLA versions, the backend and the compile options,
so a changed program or an upgrade compiles afresh; old entries stay until deleted (``rm -r``
the directory at any time). As JAX's documentation warns, a compilation cache is trusted code:
keep it in a directory only you can write (the default one is created with mode 0700).

This module imports JAX only inside :func:`enable_compilation_cache`, so the command can read
the settings before JAX starts.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

ENV_SWITCH = "NETPBC_COMPILATION_CACHE"  #: "0", "off", "false" or "no" turns the cache off
ENV_DIR = "NETPBC_CACHE_DIR"  #: the cache directory (default: ``$XDG_CACHE_HOME/netpbc/jax`` or ``~/.cache/netpbc/jax``)

#: Programs compiling faster than this (s) are not written. 0: every one. A scenario compiles dozens of
#: small programs besides its rollout: one simulate of the paper example took 6.4 s, then 2.7 s with
#: every program cached, but 5.7 s then 4.7 s when only programs over 0.1 s were (2 loaded cores).
MIN_COMPILE_TIME_S = 0.0

_OFF = ("0", "off", "false", "no")


def disabled_by_env() -> bool:
    """True when ``NETPBC_COMPILATION_CACHE`` is ``0``, ``off``, ``false`` or ``no`` (any case)."""
    return os.environ.get(ENV_SWITCH, "").strip().lower() in _OFF


def default_dir() -> Path:
    """The per-user cache directory: ``$NETPBC_CACHE_DIR``, else ``$XDG_CACHE_HOME/netpbc/jax``,
    else ``~/.cache/netpbc/jax``."""
    env = os.environ.get(ENV_DIR, "").strip()
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(base).expanduser() if base else Path.home() / ".cache") / "netpbc" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None, *,
                             min_compile_time_secs: float = MIN_COMPILE_TIME_S,
                             min_entry_size_bytes: int = 0) -> Path | None:
    """Keep JAX's compiled programs on disk so that the next process loads them instead of compiling.

    Call it before the first compilation of the process (the first ``simulate``, say); calling
    it again with another ``path`` moves the cache (programs already loaded stay in memory).

    Args:
        path: the directory (created when missing, mode 0700). Default: :func:`default_dir`
            (``$NETPBC_CACHE_DIR``, else ``~/.cache/netpbc/jax``).
        min_compile_time_secs: programs that compiled faster than this (s) are not written
            (JAX's own default is 1 s; netpbc's is 0: all).
        min_entry_size_bytes: compiled programs smaller than this (bytes) are not written.

    Returns:
        The cache directory, or None when ``NETPBC_COMPILATION_CACHE=0`` turns the cache off or
        the directory cannot be created (then a warning says why and nothing changes).

    Raises:
        ValueError: a negative ``min_compile_time_secs`` or ``min_entry_size_bytes``.
    """
    if isinstance(min_compile_time_secs, bool) or not isinstance(min_compile_time_secs, (int, float)) \
            or not min_compile_time_secs >= 0:
        raise ValueError(f"min_compile_time_secs must be a number >= 0 (s), got {min_compile_time_secs!r}")
    if isinstance(min_entry_size_bytes, bool) or not isinstance(min_entry_size_bytes, int) or min_entry_size_bytes < 0:
        raise ValueError(f"min_entry_size_bytes must be an integer >= 0, got {min_entry_size_bytes!r}")
    if disabled_by_env():
        return None
    where = Path(path).expanduser() if path is not None else default_dir()
    try:
        where.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as err:
        warnings.warn(f"netpbc: compilation cache off: cannot create {where} ({err}); set {ENV_DIR} to a writable "
                      f"directory or {ENV_SWITCH}=0", RuntimeWarning, stacklevel=2)
        return None
    where = where.resolve()

    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    current = jax.config.jax_compilation_cache_dir
    if current is not None and Path(current) != where:
        cc.reset_cache()  # JAX opens its cache once per process; reopen it at the new place
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_secs))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", int(min_entry_size_bytes))
    return where


def cache_entries(path: str | os.PathLike | None = None) -> int:
    """The number of compiled programs stored in ``path`` (default :func:`default_dir`); 0 when missing."""
    where = Path(path).expanduser() if path is not None else default_dir()
    if not where.is_dir():
        return 0
    return sum(1 for p in where.iterdir() if p.is_file() and p.name.endswith("-cache"))  # JAX's LRUCache naming


def current_setting() -> tuple | None:
    """This process's cache setting as a picklable tuple ``(directory, min_compile_time_secs,
    min_entry_size_bytes)``, or None when the cache is off (or JAX is not imported yet): what a
    worker process is given (:func:`apply_setting`, :class:`netpbc.executors.ProcessPool`)."""
    import sys

    if "jax" not in sys.modules:
        return None
    import jax

    where = jax.config.jax_compilation_cache_dir
    if where is None:
        return None
    return (str(where), float(jax.config.jax_persistent_cache_min_compile_time_secs),
            int(jax.config.jax_persistent_cache_min_entry_size_bytes))


def apply_setting(setting: tuple | None) -> None:
    """Give this process the cache setting :func:`current_setting` returned in another (a worker's
    initialiser): that directory and thresholds, or (None) the cache off, whatever the environment
    says (``JAX_COMPILATION_CACHE_DIR``, ``NETPBC_COMPILATION_CACHE``)."""
    import jax

    if setting is None:
        jax.config.update("jax_compilation_cache_dir", None)
        return
    where, min_time, min_size = setting
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_time))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", int(min_size))
