"""MJX support for the MJCF models: the hashable ``mjx.Model``, the conversion from MuJoCo, the
import and the fusion guard.

* :class:`StaticMJX`: an ``mjx.Model`` held as numpy arrays, hashable by content, so it can be a
  static field of :class:`~netpbc.models.mjcf_model.MJCFModel`; its leaves enter traces as
  ``jnp`` constants (:meth:`StaticMJX.traced`: MJX indexes them with traced indices, which numpy
  leaves broke for joint limits and for sibling bodies with different frames).
* :func:`put_mjx`: ``mjx.put_model`` with actuation disabled, ``integrator="implicit"`` stepped as
  ``"implicitfast"``, and MJX's refusals kept as data (``StaticMJX.error``) with the MJCF edit
  that fixes them, plus a dynamics-only copy for ``backend="mjx"``.
* :func:`unfused_mjx_scans`: the context every MJX call is traced in (without it XLA's CPU fusion
  recomputes MJX's tree levels exponentially: about 7 ms per ``M(q)`` of a 7-joint arm instead
  of 0.2 ms).
* :func:`import_mjx`: ``mujoco.mjx`` without the lines it prints when ``warp`` is absent.
* :class:`MJCFError`: the error every MJCF front end raises (a ``ValueError``).

MuJoCo is imported on first use, so ``import netpbc`` stays fast.
"""

from __future__ import annotations

import contextlib
import re
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

MJX_INTEGRATORS = ("euler", "rk4", "implicitfast")  # what mjx.step (JAX backend) implements


class MJCFError(ValueError):
    """An MJCF model netpbc cannot use. ``mujoco_message`` holds MuJoCo's own text, if any."""

    def __init__(self, message: str, mujoco_message: str | None = None):
        super().__init__(message)
        self.mujoco_message = mujoco_message


class StaticMJX:
    """An ``mjx.Model`` held as numpy arrays, hashable by content: a static field of a PyTree.

    Attributes:
        model: the wrapped ``mjx.Model`` (numpy leaves), or None when MJX cannot load the model at
            all (then ``error`` says why).
        error: None when ``mjx.step`` can step ``model``; otherwise why ``plant="mjx"`` is refused
            (MJX's own message and the fix). ``model`` is then either None or a copy without what
            MJX lacks (contacts, MuJoCo-only solver options), good for ``M``, ``C``, ``g`` only
            (``backend="mjx"``).

    Two wrappers are equal when every array and every static setting agree (a SHA-256 digest),
    so the same MJCF loaded twice reuses compilations.
    """

    __slots__ = ("model", "error", "_digest", "mjb")

    def __init__(self, mx: Any, error: str | None = None, mjb: bytes | None = None):
        import hashlib

        self.model = None if mx is None else jax.tree_util.tree_map(np.asarray, mx)
        self.error = error
        #: the compiled ``mujoco.MjModel`` in MuJoCo's binary format (what MuJoCo's renderer loads,
        #: :mod:`netpbc.mujoco_render`), or None; not part of the equality (``model`` is)
        self.mjb = mjb
        h = hashlib.sha256()
        _digest(self.model, h)
        h.update(repr(error).encode())
        self._digest = h.hexdigest()

    @property
    def can_step(self) -> bool:
        """``mjx.step`` can step ``model`` (``plant="mjx"`` is available)."""
        return self.model is not None and self.error is None

    def traced(self, dtype) -> Any:
        """``model`` with its array leaves as ``jnp`` arrays of float dtype ``dtype`` (inside a trace:
        constants of the compiled program).

        MJX indexes these leaves with traced indices (``vmap`` over joints, bodies, limits), which
        numpy arrays do not allow; MJX's own static fields (joint types, tree structure, limit flags)
        stay numpy, as ``mjx.put_model`` leaves them.
        """
        if self.model is None:  # pragma: no cover - callers check require_mjx first
            raise MJCFError(self.error or "no MJX model")

        def leaf(x):
            x = np.asarray(x)
            return jnp.asarray(x, dtype) if np.issubdtype(x.dtype, np.floating) else jnp.asarray(x)

        return jax.tree_util.tree_map(leaf, self.model)

    def __hash__(self) -> int:
        return hash(self._digest)

    def __eq__(self, other) -> bool:
        return isinstance(other, StaticMJX) and other._digest == self._digest

    def __repr__(self) -> str:
        return f"StaticMJX({self._digest[:12]})"


@contextlib.contextmanager
def unfused_mjx_scans():
    """While tracing MJX inside this block, MJX's tree scans keep each level's result unfused.

    MJX walks the kinematic tree level by level and gathers every level's outputs back into body
    order (``mjx._src.scan._take``). XLA's CPU loop fusion inlines the producers of those gathers
    into each consumer, recomputing the chain of levels above every element: the work grows
    exponentially with the tree depth (a 7-joint arm: ~7 ms per ``M(q)``, ~20 ms per state at a
    batch of 256). An ``optimization_barrier`` (the identity, also under ``vmap`` and AD) on each
    gathered operand stops that (~0.2 ms, ~8 us per state). Only MJX calls traced inside the
    block see it (MJX's private ``_take`` is swapped and restored); without that private function
    (another MJX version) this does nothing.
    """
    try:
        import_mjx()
        from mujoco.mjx._src import scan
    except ImportError:  # pragma: no cover - MJX reorganised
        yield
        return
    take = getattr(scan, "_take", None)
    if take is None or getattr(take, "_netpbc_unfused", False):
        yield
        return

    def unfused_take(obj, idx):
        if isinstance(obj, np.ndarray):
            return take(obj, idx)
        barrier = lambda x: x if isinstance(x, np.ndarray) else jax.lax.optimization_barrier(x)  # noqa: E731
        return take(jax.tree_util.tree_map(barrier, obj), idx)

    unfused_take._netpbc_unfused = True
    scan._take = unfused_take
    try:
        yield
    finally:
        scan._take = take


def _digest(x: Any, h) -> None:
    """Feed the content of an ``mjx`` dataclass tree (arrays, enums, numbers) into ``h``."""
    import dataclasses

    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        h.update(type(x).__name__.encode())
        for f in dataclasses.fields(x):
            h.update(f.name.encode())
            _digest(getattr(x, f.name), h)
    elif isinstance(x, (list, tuple)):
        h.update(f"seq{len(x)}".encode())
        for y in x:
            _digest(y, h)
    elif isinstance(x, (np.ndarray, np.generic, jax.Array)):
        a = np.asarray(x)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    else:
        h.update(repr(x).encode())


_MJX_IMPORT_NOISE = re.compile(r"^Failed to import (warp|mujoco_warp): No module named 'warp'\s*$")


def import_mjx():
    """``mujoco.mjx``, imported without the lines it prints when the optional ``warp`` package (MJX's
    GPU backend, unused by netpbc) is absent; anything else it prints is passed on."""
    if "mujoco.mjx" not in sys.modules:
        import io

        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            from mujoco import mjx  # noqa: F401
        kept = [line for line in buf.getvalue().splitlines() if not _MJX_IMPORT_NOISE.match(line)]
        if kept:
            print("\n".join(kept))
    return sys.modules["mujoco.mjx"]


def put_mjx(mj, desc: str) -> tuple[StaticMJX, list]:
    """``mjx.put_model`` (JAX backend), actuation disabled: ``(StaticMJX, notes for the warning)``.

    What MJX cannot step does not refuse the model: ``integrator="implicit"`` steps as
    ``"implicitfast"``; on any other MJX refusal the ``StaticMJX`` records MJX's message (so only
    ``plant="mjx"`` is refused) and holds, when MJX accepts it, a copy stripped of contacts and
    MuJoCo-only options for ``backend="mjx"`` (``M``, ``C``, ``g`` do not depend on them).
    """
    import mujoco

    mjx = import_mjx()
    notes = []
    mj.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)  # torques enter as qfrc_applied
    if int(mj.opt.integrator) == int(mujoco.mjtIntegrator.mjINT_IMPLICIT):
        mj.opt.integrator = int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)
        notes.append(
            "integrator='implicit': MJX has no such integrator, so plant='mjx' steps with 'implicitfast' (the same "
            "implicit joint damping, without the velocity derivatives of the Coriolis forces); set "
            "<option integrator=\"implicitfast\"/> (or \"RK4\") in the MJCF to make this explicit"
        )
    mjb = model_binary(mj)
    try:
        return StaticMJX(mjx.put_model(mj, impl="jax"), mjb=mjb), notes
    except Exception as err:  # NotImplementedError for features MJX lacks
        reason = f"{type(err).__name__}: {err}"
    error = f"MJX cannot step {desc} ({reason}); {_mjx_fix(reason)}."
    try:
        mx = mjx.put_model(_dynamics_only(mj), impl="jax")
    except Exception:  # MJX lacks something M, C, g depend on too (tendon wraps, flex, ...)
        mx = None
    notes.append(
        f"MJX cannot step this model ({reason}): simulate(..., plant='mjx') is refused"
        + ("" if mx is not None else " and so is backend='mjx'")
        + "; the laws and plant='model' do not need MJX"
    )
    return StaticMJX(mx, error, mjb=mjb), notes


def model_binary(mj) -> bytes | None:
    """``mj`` (a ``mujoco.MjModel``) in MuJoCo's binary format (MJB), or None if MuJoCo cannot save it."""
    import mujoco

    try:
        buf = np.empty(int(mujoco.mj_sizeModel(mj)), np.uint8)
        mujoco.mj_saveModel(mj, None, buf)
    except Exception:  # noqa: BLE001 - the renderer is optional; the model works without it
        return None
    return buf.tobytes()


def _mjx_fix(reason: str) -> str:
    """The MJCF edit that makes MJX accept a model it refused with ``reason``."""
    if "collisions not implemented" in reason or "margin/gap" in reason:
        return ("for plant='mjx', change the type of one geom of that pair, or exclude the pair from collisions "
                "(contype=\"0\" conaffinity=\"0\" on the geom, or <contact><exclude body1=... body2=.../>)")
    if "fluid" in reason:
        return "for plant='mjx', set <option integrator=\"RK4\"/> or \"Euler\" (MJX's implicitfast lacks fluid drag)"
    if "Flex" in reason or "Plasticity" in reason:
        return "MJX's JAX backend has no deformable (flex) bodies; remove them for plant='mjx'"
    return "for plant='mjx', remove or replace that MJCF feature (see MuJoCo's MJX documentation, 'Feature parity')"


def _dynamics_only(mj):
    """A copy of ``mj`` without what only MuJoCo's stepping uses: no contacts, default solver
    options and integrator, no actuator dynamics (actuation is disabled anyway)."""
    import copy

    import mujoco

    m = copy.copy(mj)
    m.geom_contype[:] = 0
    m.geom_conaffinity[:] = 0
    m.opt.integrator = int(mujoco.mjtIntegrator.mjINT_EULER)
    m.opt.cone = int(mujoco.mjtCone.mjCONE_PYRAMIDAL)
    m.opt.solver = int(mujoco.mjtSolver.mjSOL_NEWTON)
    m.opt.jacobian = int(mujoco.mjtJacobian.mjJAC_DENSE)
    m.opt.enableflags = 0
    m.opt.density = m.opt.viscosity = 0.0
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    if m.nu:
        m.actuator_dyntype[:] = int(mujoco.mjtDyn.mjDYN_NONE)
        m.actuator_gaintype[:] = int(mujoco.mjtGain.mjGAIN_FIXED)
        m.actuator_biastype[:] = int(mujoco.mjtBias.mjBIAS_NONE)
    return m


def num_constraints(static: StaticMJX) -> int:
    """MJX's constraint rows (limits, contacts, equality, friction loss) of the plant; 0 without one."""
    from mujoco import mjx

    if not static.can_step:
        return 0
    try:
        return int(mjx.make_data(static.model, impl="jax")._impl.nefc)
    except Exception:  # pragma: no cover - private field moved in another MJX version
        return 0
