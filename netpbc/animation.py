"""Animations of a network moving (GIF always, MP4 where ffmpeg is installed): MuJoCo's own
renderer for MJCF/URDF networks where OpenGL works (:mod:`netpbc.mujoco_render`), matplotlib's
drawings always (``renderer=``).

:func:`animate` draws one sample of a trajectory, a frame per saved point (at most
``max_frames``, evenly subsampled):

* **point masses** and other models with ``n <= 3`` dofs and no kinematic chain: markers with the
  graph's edges between them. ``n = 1``: agent ``i`` sits on the ``i``-th spoke of a circle,
  its position read along the spoke (radius ``R0 + q_i - q_mid``); ``n = 2``: in the plane;
  ``n = 3``: in 3-D. ``q_d``'s ghost: a dashed circle and hollow markers (``n = 1``), a star.
* **arms**: MJCF/URDF models (:class:`~netpbc.models.MJCFModel`, forward kinematics of the
  kernel's :class:`~netpbc.models.rigid_body.RigidBodyTree`), the library's
  :class:`~netpbc.models.TwoLinkArm` and :class:`~netpbc.models.Pendulum`: links as lines in 3-D
  (the model's "up", against gravity, drawn as ``z``), one robot per agent, the bases on a
  circle (each robot turned to face outward), the graph's edges between the bases, and each
  robot's ghost at ``q_d`` in grey.

Leaf links of a tree are drawn from their joint to twice their bodies' centre of mass (the tip
of a uniform link); the geoms are not read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .figure_base import (_plt, _sample, agent_colorbar, agent_colors, check_sample, dof_units, law_title,
                          reference_path, sample_label)

MAX_FRAMES = 150  #: default bound on an animation's frames (saved points are subsampled evenly)


def frame_indices(T: int, max_frames: int = MAX_FRAMES) -> np.ndarray:
    """The saved points an animation shows: ``min(T, max_frames)`` indices from ``0`` to ``T - 1``,
    evenly spaced, first and last included."""
    if isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer)) or max_frames < 1:
        raise ValueError(f"max_frames = {max_frames!r}: expected an integer >= 1 (e.g. 150).")
    F = min(int(T), int(max_frames))
    return np.unique(np.round(np.linspace(0, T - 1, F)).astype(int))


def check_path(path: str | Path) -> Path:
    """``path`` as a :class:`~pathlib.Path` when :func:`animate` can write it (``.gif``; ``.mp4``
    with ffmpeg on ``PATH``); a ValueError names the path and the fix otherwise. Cheap (no JAX):
    check a ``--animate PATH`` before simulating."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".mp4":
        from matplotlib import animation

        if not animation.writers.is_available("ffmpeg"):
            raise ValueError(f"path = {str(path)!r}: writing MP4 needs ffmpeg, which is not installed (not on PATH); "
                             "write a .gif instead, or install ffmpeg.")
    elif suffix != ".gif":
        raise ValueError(f"path = {str(path)!r}: expected a .gif or .mp4 file (the suffix picks the format).")
    return path


def _writer(path: Path, fps: float):
    from matplotlib import animation

    check_path(path)
    return animation.PillowWriter(fps=fps) if path.suffix.lower() == ".gif" else animation.FFMpegWriter(fps=fps)


# ---------------------------------------------------------------------- kinematic chains
def _up_rotation(up) -> np.ndarray:
    """The rotation taking the unit vector ``up (3,)`` to ``z``."""
    u = np.asarray(up, dtype=float)
    u = u / np.linalg.norm(u)
    z = np.array([0.0, 0.0, 1.0])
    c = float(u @ z)
    if c < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(u, z)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def tree_points(tree, q) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Forward kinematics of one agent's :class:`~netpbc.models.rigid_body.RigidBodyTree`.

    Args:
        tree: one agent's geometry (not stacked).
        q: ``(F, n)`` joint positions (rad for hinges, m for slides).

    Returns:
        ``points (F, P, 3)`` (m, world frame of the model): each link's joint anchor, then the tip
        of each leaf link's bodies (joint + 2 (centre of mass - joint)); and the segments
        ``[(a, b)]`` between points that draw the links.
    """
    a = lambda x: np.asarray(x, dtype=float)  # noqa: E731
    rot0, pos0, axis, jpos, qpos0 = a(tree.rot0), a(tree.pos0), a(tree.axis), a(tree.jpos), a(tree.qpos0)
    hm = np.asarray(tree.hinge, dtype=float)
    q = np.asarray(q, dtype=float)
    F, n = q.shape
    th = q - qpos0
    c, s = np.cos(th * hm), np.sin(th * hm)
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K -= np.swapaxes(K, -1, -2)
    aa = axis[:, :, None] * axis[:, None, :]
    Rj = c[..., None, None] * np.eye(3) + s[..., None, None] * K + (1 - c)[..., None, None] * aa  # (F, n, 3, 3)
    tj = jpos - np.einsum("fnij,nj->fni", Rj, jpos) + axis * (th * (1 - hm))[..., None]
    R = np.einsum("nij,fnjk->fnik", rot0, Rj)
    t = np.einsum("nij,fnj->fni", rot0, tj) + pos0
    Rw, pw = np.zeros_like(R), np.zeros_like(t)
    for k, par in enumerate(tree.parent):
        if par < 0:
            Rw[:, k], pw[:, k] = R[:, k], t[:, k]
        else:
            Rw[:, k] = Rw[:, par] @ R[:, k]
            pw[:, k] = np.einsum("fij,fj->fi", Rw[:, par], t[:, k]) + pw[:, par]
    anchor = pw + np.einsum("fnij,nj->fni", Rw, jpos)  # (F, n, 3)
    points, segments = [anchor[:, k] for k in range(n)], []
    for k, par in enumerate(tree.parent):
        if par >= 0:
            segments.append((par, k))
    body_pos = a(tree.body_pos)
    leaves = [k for k in range(n) if k not in tree.parent]
    for b, link in enumerate(tree.body_link):
        if link in leaves:
            com = pw[:, link] + np.einsum("fij,j->fi", Rw[:, link], body_pos[b])
            tip = anchor[:, link] + 2 * (com - anchor[:, link])
            if np.max(np.linalg.norm(tip - anchor[:, link], axis=-1)) > 1e-9:
                points.append(tip)
                segments.append((link, len(points) - 1))
    return np.stack(points, 1), segments


def chain(model, q) -> tuple[np.ndarray, list[tuple[int, int]], np.ndarray] | None:
    """The links of agent models drawn as a chain: ``(points (F, N, P, 3), segments, up (3,))``
    for ``q (F, N, n)``, or None when the model is not an arm (no kinematic chain known)."""
    q = np.asarray(q, dtype=float)
    F, N, n = q.shape
    name = type(model).__name__
    if name == "TwoLinkArm":
        l1 = np.broadcast_to(np.asarray(model.l1, dtype=float), (N,))
        l2 = np.broadcast_to(np.asarray(model.l2, dtype=float), (N,))
        q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
        elbow = np.stack([l1 * np.cos(q1), l1 * np.sin(q1), 0 * q1], -1)
        tip = elbow + np.stack([l2 * np.cos(q12), l2 * np.sin(q12), 0 * q1], -1)
        return np.stack([np.zeros_like(elbow), elbow, tip], 2), [(0, 1), (1, 2)], np.array([0.0, 1.0, 0.0])
    if name == "Pendulum":
        ln = np.broadcast_to(np.asarray(model.length, dtype=float), (N,))
        th = q[..., 0]
        bob = np.stack([ln * np.sin(th), -ln * np.cos(th), 0 * th], -1)
        return np.stack([np.zeros_like(bob), bob], 2), [(0, 1)], np.array([0.0, 1.0, 0.0])
    tree = getattr(model, "tree", None)
    if tree is None:
        return None
    stacked = tree.num_models is not None
    pts, segs = [], None
    for i in range(N):
        p, segs = tree_points(tree.agent(i) if stacked else tree, q[:, i])
        pts.append(p)
    g = np.asarray(tree.agent(0).gravity if stacked else tree.gravity, dtype=float)
    up = -g if np.linalg.norm(g) > 0 else np.array([0.0, 0.0, 1.0])
    return np.stack(pts, 1), segs, up


def _polyline(p, segments) -> np.ndarray:
    """``(P, 3)`` points and their segments as one ``(3 S, 3)`` polyline with NaN breaks."""
    out = np.full((3 * len(segments), 3), np.nan)
    for j, (a, b) in enumerate(segments):
        out[3 * j], out[3 * j + 1] = p[a], p[b]
    return out


# ---------------------------------------------------------------------- scenes
def _arm_scene(fig, net, pts, ghost, segments, up, tk, colors, title):
    """Robots around a circle in 3-D; returns the per-frame update."""
    F, N, P, _ = pts.shape
    Ru = _up_rotation(up)
    pts, ghost = pts @ Ru.T, None if ghost is None else ghost @ Ru.T
    base = pts[0, :, 0]
    reach = float(np.nanmax(np.linalg.norm(pts - pts[:, :, :1], axis=-1))) or 1.0
    radius = 0.0 if N == 1 else 0.8 * reach / np.sin(np.pi / N)
    ang = 2 * np.pi * np.arange(N) / N
    place = np.stack([np.stack([np.cos(ang), -np.sin(ang), 0 * ang], -1),
                      np.stack([np.sin(ang), np.cos(ang), 0 * ang], -1),
                      np.tile([0.0, 0.0, 1.0], (N, 1))], 1)  # (N, 3, 3): z-rotation by ang
    shift = radius * np.stack([np.cos(ang), np.sin(ang), 0 * ang], -1) - np.einsum("nij,nj->ni", place, base)
    world = lambda x: np.einsum("nij,fnpj->fnpi", place, x) + shift[None, :, None]  # noqa: E731
    pts = world(pts)
    ghost = None if ghost is None else world(ghost)
    ax = fig.add_subplot(projection="3d")
    allp = pts.reshape(-1, 3) if ghost is None else np.concatenate([pts.reshape(-1, 3), ghost.reshape(-1, 3)])
    lo, hi = np.nanmin(allp, 0), np.nanmax(allp, 0)
    pad = 0.05 * max(float(np.max(hi - lo)), 1e-3)
    lo, hi = lo - pad, hi + pad
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(hi - lo), zoom=1.15)  # metres equal on every axis
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z (up) [m]")
    b = pts[0, :, 0]
    for i, j in np.asarray(net.graph.edges):
        ax.plot(*np.stack([b[i], b[j]]).T, color="0.7", lw=1.0, zorder=1)
    ax.scatter(*b.T, color="k", marker="s", s=12)
    arms = [ax.plot([], [], [], "-o", color=c, lw=2.2, ms=3, label=f"agent {i + 1}" if N <= 10 else None)[0]
            for i, c in enumerate(colors)]
    ghosts = [] if ghost is None else [ax.plot([], [], [], "--", color="0.3", lw=1.8, alpha=0.55,
                                               label="$q_d$ (ghost)" if i == 0 else None)[0] for i in range(N)]
    txt = ax.text2D(0.02, 0.99, "", transform=ax.transAxes, fontsize=9)
    ax.set_title(title, fontsize=9)

    def update(k):
        for i in range(N):
            p = _polyline(pts[k, i], segments)
            arms[i].set_data_3d(p[:, 0], p[:, 1], p[:, 2])
            if ghosts:
                g = _polyline(ghost[k, i], segments)
                ghosts[i].set_data_3d(g[:, 0], g[:, 1], g[:, 2])
        txt.set_text(f"t = {tk[k]:.2f} s")
        return arms + ghosts + [txt]

    fig.subplots_adjust(left=0.02, right=0.9, bottom=0.05, top=0.92)
    if N <= 10:
        ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(0.0, 0.95), ncol=4, frameon=False)
    else:
        agent_colorbar(fig, N, ax)
    return update


def _legend(fig, ax, N) -> None:
    """The agents' legend outside the axes, on the right (a colour bar beyond 10 agents)."""
    fig.subplots_adjust(left=0.12, right=0.78, bottom=0.1, top=0.9)
    if N <= 10:
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5), frameon=False)
    else:
        agent_colorbar(fig, N, ax)


def _point_scene(fig, net, q, qd, tk, colors, unit, title, show_ghost=True):
    """Point masses (n = 1 on spokes of a circle, n = 2 in the plane, n = 3 in 3-D)."""
    F, N, n = q.shape
    edges = np.asarray(net.graph.edges)
    if n == 1:
        vals = np.concatenate([q.ravel(), qd.ravel()])
        qmid, span = float((vals.max() + vals.min()) / 2), float(vals.max() - vals.min()) or 1.0
        R0 = 1.2 * span
        ang = np.pi / 2 - 2 * np.pi * np.arange(N) / N
        e = np.stack([np.cos(ang), np.sin(ang)], -1)  # (N, 2)
        xy = (R0 + q[..., 0] - qmid)[..., None] * e  # (F, N, 2)
        ax = fig.add_subplot()
        ax.set_aspect("equal")
        rmax = R0 + span * 0.6
        for i in range(N):
            ax.plot([0, rmax * e[i, 0]], [0, rmax * e[i, 1]], color="0.85", lw=0.8, zorder=0)
            ax.annotate(f"{i + 1}", rmax * e[i] * 1.04, ha="center", va="center", fontsize=7, color="0.4")
        ax.set_xlim(-rmax * 1.12, rmax * 1.12)
        ax.set_ylim(-rmax * 1.12, rmax * 1.12)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_xlabel(f"agent $i$ on spoke $i$ at radius {R0:.3g} + $q_i$ {-qmid:+.3g} [{unit[0]}]", fontsize=8)
        circ = np.linspace(0, 2 * np.pi, 200)
        ghost_ring, = ax.plot([], [], "--", color="0.45", lw=1.0, label="$q_d$ (ghost)")
        ghost_pts = ax.scatter(np.zeros(N), np.zeros(N), facecolors="none", edgecolors="0.45", s=50, zorder=2)

        def ghost(k):
            r = R0 + qd[k, 0] - qmid
            ghost_ring.set_data(r * np.cos(circ), r * np.sin(circ))
            ghost_pts.set_offsets(r * e)
    else:
        xy = q
        ax = fig.add_subplot(projection="3d" if n == 3 else None)
        vals = np.concatenate([q.reshape(-1, n), qd])
        lo, hi = vals.min(0), vals.max(0)
        pad = 0.08 * float(np.max(hi - lo) or 1.0)
        for setter, a, b in zip((ax.set_xlim, ax.set_ylim, getattr(ax, "set_zlim", None)), lo, hi):
            setter(a - pad, b + pad)
        for setter, d in zip((ax.set_xlabel, ax.set_ylabel, getattr(ax, "set_zlabel", None)), range(n)):
            setter(f"$q_{{i,{d + 1}}}$ [{unit[d]}]")
        if n == 2:
            ax.set_aspect("equal", adjustable="box")
        ghost_pt, = ax.plot(*([[]] * n), "*", color="0.3", ms=12, mfc="none", label="$q_d$ (ghost)")

        def ghost(k):
            if n == 2:
                ghost_pt.set_data([qd[k, 0]], [qd[k, 1]])
            else:
                ghost_pt.set_data_3d([qd[k, 0]], [qd[k, 1]], [qd[k, 2]])
    dim = xy.shape[-1]
    lines = [ax.plot(*([[]] * dim), color="0.6", lw=1.0, zorder=1)[0] for _ in edges]
    marks = [ax.plot(*([[]] * dim), "o", color=c, ms=8, zorder=3, label=f"agent {i + 1}" if N <= 10 else None)[0]
             for i, c in enumerate(colors)]
    txt = ax.text2D(0.02, 0.95, "", transform=ax.transAxes) if dim == 3 else ax.text(
        0.02, 0.95, "", transform=ax.transAxes)
    ax.set_title(title, fontsize=9)
    _legend(fig, ax, N)

    def update(k):
        p = xy[k]
        for ln, (i, j) in zip(lines, edges):
            seg = np.stack([p[i], p[j]])
            ln.set_data(seg[:, 0], seg[:, 1]) if dim == 2 else ln.set_data_3d(*seg.T)
        for i, m in enumerate(marks):
            m.set_data([p[i, 0]], [p[i, 1]]) if dim == 2 else m.set_data_3d([p[i, 0]], [p[i, 1]], [p[i, 2]])
        if show_ghost:
            ghost(k)
        txt.set_text(f"t = {tk[k]:.2f} s")
        return lines + marks + [txt]

    return update


RENDERERS = ("auto", "matplotlib", "mujoco")
_WARNED: set = set()


def _image_scene(fig, frames, tk, title):
    """The frames MuJoCo rendered, one image per frame, with the time stamp."""
    ax = fig.add_axes([0, 0, 1, 0.92])
    ax.set_axis_off()
    img = ax.imshow(frames[0], interpolation="nearest")
    fig.suptitle(title, fontsize=9, y=0.985)
    txt = ax.text(0.02, 0.96, "", transform=ax.transAxes, fontsize=9, va="top", color="white",
                  bbox=dict(facecolor="black", alpha=0.4, lw=0, pad=2))

    def update(k):
        img.set_data(frames[k])
        txt.set_text(f"t = {tk[k]:.2f} s")
        return [img, txt]

    return update


def _mujoco_frames(renderer: str, net, q, qd, size):
    """MuJoCo's frames, or None where ``renderer="auto"`` falls back to matplotlib (warned once)."""
    import warnings

    from .mujoco_render import RendererUnavailable, render_frames, why_not

    reason = why_not(net.model)
    if reason is not None:
        if renderer == "mujoco":
            raise ValueError(f"renderer = 'mujoco': {reason}; use renderer='matplotlib' (or 'auto').")
        return None
    try:
        return render_frames(net, q, qd, size=size)
    except RendererUnavailable as err:
        if renderer == "mujoco":
            raise RuntimeError(f"renderer = 'mujoco': {err}") from err
        if "auto" not in _WARNED:
            _WARNED.add("auto")
            warnings.warn(f"animate: MuJoCo's renderer is unavailable ({err}); drawing with matplotlib. "
                          "Pass renderer='matplotlib' to choose it.", RuntimeWarning, stacklevel=3)
        return None


def animate(net, traj, path: str | Path, sample: int = 0, fps: float = 15, max_frames: int = MAX_FRAMES,
            figsize=(6.0, 4.8), dpi: int = 80, ghost: bool = True, title: str | None = None,
            renderer: str = "auto") -> Path:
    """Write an animation of one sample of ``traj`` (a GIF, or an MP4 where ffmpeg is installed).

    Args:
        net: the network simulated (its model picks the drawing: see the module docstring).
        traj: its trajectory (``q: (..., T, N, n)``).
        path: ``*.gif`` (matplotlib's ``PillowWriter``) or ``*.mp4`` (``FFMpegWriter``; a
            ValueError when ffmpeg is missing); folders are created.
        sample: which sample of a batch (flat index over the batch axes).
        fps: frames per second of the file.
        max_frames: at most this many frames (saved points subsampled evenly,
            :func:`frame_indices`).
        figsize, dpi: the frame's size (inches) and resolution.
        ghost: draw ``q_d(t)``'s ghost.
        title: the frames' title (default: the law and the sample).
        renderer: ``"mujoco"``: MuJoCo's own OpenGL renderer (MJCF/URDF networks with one model
            for every agent; :mod:`netpbc.mujoco_render`: EGL, OSMesa or a display); ``"matplotlib"``:
            the drawings of the module docstring (every model, no OpenGL); ``"auto"`` (default):
            MuJoCo's where it can draw the network and an OpenGL backend works, else matplotlib
            (warned once per process when OpenGL fails).

    Returns:
        The path written.

    Raises:
        ValueError: a bad ``path`` suffix, ``sample``, ``max_frames`` or ``renderer``, a model with
            more than 3 dofs and no kinematic chain to draw, or ``renderer="mujoco"`` for a model
            MuJoCo cannot draw.
        RuntimeError: ``renderer="mujoco"`` and no OpenGL backend works (the message says how to
            get one).
    """
    from matplotlib import animation

    if renderer not in RENDERERS:
        raise ValueError(f"renderer = {renderer!r}: expected one of {', '.join(map(repr, RENDERERS))}.")
    path = Path(path)
    writer = _writer(path, fps)
    sample = check_sample(traj, sample)
    t = np.asarray(traj.t)
    idx = frame_indices(len(t), max_frames)
    q = _sample(traj, traj.q, sample)[idx]  # (F, N, n)
    tk = t[idx]
    qd = reference_path(net, tk)  # (F, n)
    F, N, n = q.shape
    colors = agent_colors(N)
    title = title or f"{law_title(net)} ({sample_label(traj, sample)})"
    frames = None
    if renderer != "matplotlib":
        frames = _mujoco_frames(renderer, net, q, qd if ghost else None,
                                (int(round(figsize[1] * dpi * 0.92)), int(round(figsize[0] * dpi))))
    plt = _plt()
    fig = plt.figure(figsize=figsize, dpi=dpi)
    arm = None if frames is not None else chain(net.model, q)
    if frames is not None:
        update = _image_scene(fig, frames, tk, title)
    elif arm is not None:
        pts, segments, up = arm
        gpts = chain(net.model, np.broadcast_to(qd[:, None, :], q.shape))[0] if ghost else None
        update = _arm_scene(fig, net, pts, gpts, segments, up, tk, colors, title)
    elif n <= 3:
        update = _point_scene(fig, net, q, qd, tk, colors, dof_units(net.model), title, ghost)
    else:
        plt.close(fig)
        raise ValueError(f"animate: model {type(net.model).__name__} has n = {n} dofs and no kinematic chain to draw; "
                         "animations draw point masses (n <= 3), netpbc.models.TwoLinkArm, Pendulum and MJCF/URDF "
                         "models (their rigid-body tree).")
    path.parent.mkdir(parents=True, exist_ok=True)
    anim = animation.FuncAnimation(fig, update, frames=len(idx), blit=False)
    try:
        anim.save(str(path), writer=writer, dpi=dpi)
    finally:
        plt.close(fig)
    return path
