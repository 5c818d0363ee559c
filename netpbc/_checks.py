"""Validation helpers shared by the public constructors.

Everything here runs *outside* ``jit``. A value that is a JAX tracer (a user
differentiating a rollout with respect to a gain, say) cannot be inspected, so
value checks skip tracers; shape checks never need values and always run.
"""

from __future__ import annotations

import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


class PrecisionWarning(UserWarning):
    """A run in float32 (``jax_enable_x64`` off): certificates and accuracy claims need float64."""


_PRECISION_WARNED = False


def warn_float32_once(dtype, what: str) -> None:
    """Warn once per process when ``dtype`` is float32 (``what`` names the call, e.g. ``"simulate"``)."""
    global _PRECISION_WARNED
    if _PRECISION_WARNED or dtype != jnp.float32:
        return
    _PRECISION_WARNED = True
    warnings.warn(
        f"{what} runs in float32 because jax_enable_x64 is off: round-off is about 1e-7, certify's tolerances "
        "loosen to 1e-4 and its verdicts and the paper's digits are not reliable. Accuracy claims need float64: "
        'call jax.config.update("jax_enable_x64", True) before building the network (the netpbc command does '
        "unless --float32). This warning is shown once per process.",
        PrecisionWarning, stacklevel=3,
    )


def float_dtype():
    """The floating dtype JAX uses now: float64 when x64 is enabled, else float32."""
    return jnp.result_type(float)


def as_float(x: Any, name: str) -> jax.Array:
    """``x`` as a JAX float array of the current default precision.

    Raises:
        ValueError: naming ``name`` when ``x`` is not numeric: a string (``"3.5"``, which NumPy
            would convert), a bool, or anything else that is not a number or an array of numbers.
    """
    if isinstance(x, jax.core.Tracer):
        return x.astype(float_dtype()) if not jnp.issubdtype(x.dtype, jnp.floating) else x
    _refuse_text_and_bools(x, name)
    try:
        arr = np.asarray(x, dtype=float) if not isinstance(x, jax.Array) else x
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a number or an array of numbers, got {x!r}") from err
    return jnp.asarray(arr, dtype=float_dtype())


def _refuse_text_and_bools(x: Any, name: str) -> None:
    """Refuse what ``np.asarray(x, dtype=float)`` would silently accept: strings and bools."""
    if isinstance(x, (str, bytes)):
        text = x.decode(errors="replace") if isinstance(x, bytes) else x
        raise ValueError(f"{name} must be a number or an array of numbers, got the string {x!r}; pass the number "
                         f"itself: {name}={text.strip()}, not {name}={x!r}")
    if isinstance(x, jax.Array):
        kind = "b" if x.dtype == jnp.bool_ else "f"
    elif isinstance(x, (bool, np.bool_)):
        kind = "b"
    elif isinstance(x, (list, tuple, np.ndarray)):
        try:
            kind = np.asarray(x).dtype.kind
        except (TypeError, ValueError):  # ragged: the conversion below names it
            return
    else:
        return
    if kind in ("U", "S"):
        raise ValueError(f"{name} must be a number or an array of numbers, got strings in {x!r}; pass numbers, "
                         "not their text")
    if kind == "b":
        raise ValueError(f"{name} must be a number or an array of numbers, got the bool{'s' if np.ndim(x) else ''} "
                         f"{x!r}; pass numbers (1.0, not True)")


def is_concrete(x: Any) -> bool:
    """True when the values of ``x`` can be read (no tracer among its leaves)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def check_positive(x: jax.Array, name: str, why: str = "the paper's theorems need positive gains") -> None:
    """Refuse a value with a non-positive or non-finite entry (skipped for tracers).

    Args:
        x: the value; name: the argument's name; why: the reason, for the message.
    """
    if not is_concrete(x):
        return
    a = np.asarray(x)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {_short(a)}; pass positive finite values.")
    if np.any(a <= 0):
        bad = a.flat[int(np.argmin(a))]
        raise ValueError(f"{name} must be positive ({why}), got a value {bad:g} in {_short(a)}; pass values > 0.")


def check_finite(x: jax.Array, name: str) -> None:
    """Refuse NaN or infinite entries in a state (skipped for tracers)."""
    if not is_concrete(x):
        return
    a = np.asarray(x)
    if not np.all(np.isfinite(a)):
        idx = np.argwhere(~np.isfinite(a))[0]
        raise ValueError(
            f"{name} contains a non-finite value ({a[tuple(idx)]}) at index {tuple(int(i) for i in idx)}; "
            "initial states must be finite."
        )


def _short(a: np.ndarray) -> str:
    if a.size <= 6:
        return np.array2string(a, precision=4, separator=", ")
    return f"array of shape {a.shape}"


def node_gain_shape_ok(shape: tuple, N: int, n: int) -> bool:
    """A node gain is a scalar, one value per agent ``(N,)`` or per agent and dof ``(N, n)``."""
    return shape in ((), (N,), (N, n))


def check_gain_shape(x: jax.Array, name: str, count: int, n: int, what: str) -> None:
    """Check a gain's shape: scalar, ``(count,)`` or ``(count, n)`` (``what`` = 'agent' or 'edge')."""
    symbol = "N" if what == "agent" else "E"
    if tuple(x.shape) not in ((), (count,), (count, n)):
        raise ValueError(
            f"{name} has shape {tuple(x.shape)}; expected a scalar, ({symbol},) = ({count},) "
            f"(one per {what}) or ({symbol}, n) = ({count}, {n}) (one per {what} and dof)."
        )


def check_setpoint_shape(x: jax.Array, name: str, E: int, n: int) -> None:
    """An edge set point (``zeta_d``, ``z_d``) is a scalar, ``(n,)`` or ``(E, n)``."""
    if tuple(x.shape) not in ((), (n,), (E, n)):
        raise ValueError(
            f"{name} has shape {tuple(x.shape)}; expected a scalar, (n,) = ({n},) or (E, n) = ({E}, {n})."
        )


def per_node(x: jax.Array) -> jax.Array:
    """Reshape a node gain (scalar, ``(N,)`` or ``(N, n)``) so it broadcasts against ``(N, n, B)``."""
    if x.ndim == 0:
        return x
    if x.ndim == 1:
        return x[:, None, None]
    return x[:, :, None]


def per_edge(x: jax.Array) -> jax.Array:
    """Reshape an edge gain (scalar, ``(E,)`` or ``(E, n)``) to broadcast against ``(E, n, B)``."""
    return per_node(x)


def setpoint(x: jax.Array) -> jax.Array:
    """Reshape an edge set point (scalar, ``(n,)`` or ``(E, n)``) to broadcast against ``(E, n, B)``."""
    if x.ndim == 0:
        return x
    if x.ndim == 1:
        return x[None, :, None]
    return x[:, :, None]


def full_node(x: np.ndarray, N: int, n: int) -> np.ndarray:
    """A concrete node gain broadcast to ``(N, n)``."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    return np.broadcast_to(x, (N, n))
