"""A memory estimate of a rollout, checked by :func:`netpbc.simulate` before it starts.

A run that cannot fit is refused with one line (``ValueError``) instead of running for minutes
and ending in XLA's out-of-memory error. The estimate counts, in the run's float size:

* the state ``q, v: (N, n, B)`` and the edge state ``(E, n, B)``;
* RK4's working set: the four stages and the stage input (5 more states), the law's node
  temporaries (about 8 node arrays, plus two ``(N, n, n, B)`` mass matrices) and edge temporaries
  (about 6 edge arrays: gathers, differences, the spring forces);
* the saved trajectory ``q, v, tau: (T, N, n, B)``, ``zeta: (T, E, n, B)``, ``storage: (T, B)``,
  twice (the scan's output and its batch-first copy);
* the edge index arrays ``tail, head`` (int32) and ``weights``.

It is a floor (XLA may need more), so a refused run would certainly not fit. It is compared with
the memory available now: the accelerator's free memory when JAX runs on one, else the host's
(``psutil`` when installed, else ``MemAvailable`` of ``/proc/meminfo``, else ``os.sysconf``).
``NETPBC_MEMORY_LIMIT`` (bytes, or with a unit: ``"8G"``, ``"512M"``) replaces the available
memory; ``simulate(..., check_memory="off")`` skips the check.
"""

from __future__ import annotations

import os
import re


def estimate_bytes(N: int, n: int, E: int, B: int, T: int, itemsize: int, edge_state: bool) -> dict[str, int]:
    """The estimate's parts in bytes: ``state``, ``rk4_stages``, ``law_temporaries``, ``edges``,
    ``saved_trajectory`` (and ``total``), for ``N`` agents of ``n`` dofs, ``E`` edges, a batch of
    ``B``, ``T`` saved points and floats of ``itemsize`` bytes."""
    nodes, edges = N * n * B, E * n * B
    state = 2 * nodes + (edges if edge_state else 0)
    parts = {
        "state": state * itemsize,
        "rk4_stages": 5 * state * itemsize,
        "law_temporaries": (8 * nodes + 2 * N * n * n * B) * itemsize,
        "edges": 6 * edges * itemsize + E * (8 + itemsize),
        "saved_trajectory": 2 * T * (3 * nodes + (edges if edge_state else 0) + B) * itemsize,
    }
    parts["total"] = sum(parts.values())
    return parts


def _parse_size(text: str) -> int:
    m = re.fullmatch(r"\s*([0-9.eE+]+)\s*([kKmMgGtT]?)i?[bB]?\s*", text)
    if not m:
        raise ValueError(f"NETPBC_MEMORY_LIMIT = {text!r} is not a size; give bytes or e.g. '8G', '512M'.")
    return int(float(m.group(1)) * 1024 ** " KMGT".index(m.group(2).upper() or " "))


def available_bytes() -> tuple[int | None, str]:
    """``(bytes, where from)``: memory a new run may use now, or ``(None, why)`` when unknown."""
    env = os.environ.get("NETPBC_MEMORY_LIMIT")
    if env:
        return _parse_size(env), "NETPBC_MEMORY_LIMIT"
    import jax

    dev = jax.devices()[0]
    if dev.platform != "cpu":
        stats = dev.memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)), f"free memory of {dev.device_kind}"
    try:
        import psutil

        return int(psutil.virtual_memory().available), "available host memory"
    except ImportError:
        pass
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "available host memory"
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "free host memory"
    except (ValueError, OSError, AttributeError):
        return None, "unknown"


def _gb(x: int) -> str:
    return f"{x / 1e9:.3g} GB"


def check(N: int, n: int, E: int, B: int, T: int, itemsize: int, edge_state: bool, mode: str = "raise") -> None:
    """Refuse (``mode="raise"``) or warn about (``"warn"``) a run whose estimate exceeds the
    available memory; ``"off"`` does nothing."""
    if mode == "off":
        return
    parts = estimate_bytes(N, n, E, B, T, itemsize, edge_state)
    have, where = available_bytes()
    if have is None or parts["total"] <= have:
        return
    big = max((k for k in parts if k != "total"), key=parts.get)
    msg = (
        f"this run needs at least {_gb(parts['total'])} (N = {N} agents, B = {B} samples, {T} saved points; "
        f"the largest part is {big.replace('_', ' ')}, {_gb(parts[big])}) but {_gb(have)} is available ({where}): "
        "save fewer points (a larger save_every), or simulate fewer agents or samples at a time; "
        "check_memory='off' (or NETPBC_MEMORY_LIMIT) overrides this estimate."
    )
    if mode == "raise":
        raise ValueError(msg)
    import warnings

    warnings.warn(msg, UserWarning, stacklevel=3)
