"""MuJoCo's own renderer for :func:`netpbc.animation.animate` (``renderer="mujoco"``).

An MJCF/URDF network (:class:`~netpbc.models.MJCFModel`, one model for every agent) is drawn by
MuJoCo's OpenGL renderer: each agent a copy of the model's geoms, placed on a circle, the model's
"up" (against gravity) as the picture's vertical, ``q_d``'s ghost light grey, the graph's edges
between the bases. MuJoCo chooses its OpenGL backend when it is imported (``MUJOCO_GL``), so the
frames are rendered in a fresh Python (``netpbc/_mjrender_worker.py``: numpy and mujoco only) whose
``MUJOCO_GL`` is the user's when set, else the first of ``egl``, ``osmesa``, ``glfw`` that works
(headless machines need EGL or OSMesa). The frames come back as an array; :func:`animate` writes
them with matplotlib (time stamp, title, GIF or MP4), as it writes its own drawings.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

WORKER = Path(__file__).resolve().parent / "_mjrender_worker.py"
BACKENDS = ("egl", "osmesa", "glfw")
_WORKING: dict = {}  # MUJOCO_GL that rendered in this process (the first success is tried first)


class RendererUnavailable(RuntimeError):
    """MuJoCo's renderer cannot draw this network here (no OpenGL backend, or not an MJCF model)."""


def model_bytes(model) -> bytes | None:
    """The compiled MuJoCo model of an MJCF/URDF network's agents (MuJoCo's binary format), or None
    when the model is not one (a library model) or its agents have different models."""
    static = getattr(model, "mjx_model", None)
    if static is None or getattr(model, "mixed", ()):
        return None
    return getattr(static, "mjb", None)


def why_not(model) -> str | None:
    """None when :func:`render_frames` can draw ``model``'s agents; else why not (for messages)."""
    static = getattr(model, "mjx_model", None)
    if static is None:
        return f"model {type(model).__name__} is not an MJCF/URDF model (netpbc.models.from_mjcf, from_urdf)"
    if getattr(model, "mixed", ()):
        return "the agents have different MJCF models (stack_mjcf); MuJoCo's renderer draws one model's copies"
    if getattr(static, "mjb", None) is None:
        return "the model does not carry its compiled MuJoCo model"
    return None


def _candidates() -> list[str]:
    user = os.environ.get("MUJOCO_GL", "").strip().lower()
    if user:
        return [user]
    first = [_WORKING["gl"]] if "gl" in _WORKING else []
    return first + [b for b in BACKENDS if b not in first]


def render_frames(net, q: np.ndarray, qd: np.ndarray | None, size: tuple[int, int] = (360, 480),
                  timeout: float = 600.0) -> np.ndarray:
    """MuJoCo's pictures of the network at each frame.

    Args:
        net: an MJCF/URDF network (:func:`why_not` says whether it can be drawn).
        q: ``(F, N, n)`` joint positions per frame (rad for hinges, m for slides).
        qd: ``(F, n)`` the reference per frame (its ghost), or None.
        size: ``(height, width)`` of a frame, pixels.
        timeout: seconds the rendering process may take.

    Returns:
        ``(F, height, width, 3)`` ``uint8`` frames.

    Raises:
        RendererUnavailable: the model cannot be drawn by MuJoCo, or no OpenGL backend worked (the
            message gives each backend's error and the fix).
    """
    reason = why_not(net.model)
    if reason is not None:
        raise RendererUnavailable(reason)
    edges = np.stack([np.asarray(net.graph.tail), np.asarray(net.graph.head)], axis=1).astype(np.int64)
    errors = []
    with tempfile.TemporaryDirectory(prefix="netpbc-mjrender-") as tmp:
        src, out = Path(tmp) / "in.npz", Path(tmp) / "frames.npy"
        np.savez(src, mjb=np.frombuffer(model_bytes(net.model), np.uint8), q=np.asarray(q, np.float64),
                 qd=np.zeros(0) if qd is None else np.asarray(qd, np.float64), edges=edges,
                 size=np.asarray(size, np.int64))
        for gl in _candidates():
            env = dict(os.environ, MUJOCO_GL=gl)
            if gl == "egl":
                env.setdefault("PYOPENGL_PLATFORM", "egl")
            elif gl == "osmesa":
                env.setdefault("PYOPENGL_PLATFORM", "osmesa")
            try:
                run = subprocess.run([sys.executable, str(WORKER), str(src), str(out)], env=env, capture_output=True,
                                     text=True, timeout=timeout)
            except subprocess.TimeoutExpired:
                errors.append(f"MUJOCO_GL={gl}: no frames after {timeout:g} s")
                continue
            if run.returncode == 0 and out.exists():
                _WORKING["gl"] = gl
                return np.load(out)
            last = (run.stderr.strip().splitlines() or [f"exit status {run.returncode}"])[-1]
            errors.append(f"MUJOCO_GL={gl}: {last}")
    raise RendererUnavailable("no OpenGL backend rendered (" + "; ".join(errors) + "); on a headless machine install "
                              "EGL (libegl1) or OSMesa (libosmesa6) and set MUJOCO_GL=egl or osmesa, or use "
                              "renderer='matplotlib'")
