"""The child side of :mod:`netpbc.mujoco_render`: MuJoCo's own renderer, in a fresh process.

Run as ``python _mjrender_worker.py IN.npz OUT.npy`` (by file path, so that neither netpbc nor JAX
is imported: only numpy and mujoco). MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when it is
imported, which is why the rendering runs here, in a process whose ``MUJOCO_GL`` the parent chose.

``IN.npz`` holds ``mjb`` (the compiled model, MuJoCo's binary format, ``uint8``), ``q (F, N, n)``
(each agent's joint positions per frame), ``qd (F, n)`` or an empty array (the ghost at ``q_d``),
``edges (E, 2)``, ``size = (height, width)``; ``OUT.npy`` gets the frames, ``(F, height, width, 3)``
``uint8``. Each agent is one copy of the model: its geoms (MuJoCo's dynamic geoms of the model's
bodies) moved rigidly to its place on a circle, the model's "up" (against gravity) as ``z``; the
ghost copies light grey and thinner; the graph's edges as thin capsules between the bases.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np


def _rot_to_z(up: np.ndarray) -> np.ndarray:
    """The rotation taking the unit vector ``up`` to ``e_z`` (Rodrigues)."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(up @ z)
    k = np.cross(up, z)
    s = float(np.linalg.norm(k))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = k / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def _rz(phi: float) -> np.ndarray:
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def render(mjb: bytes, q: np.ndarray, qd: np.ndarray | None, edges: np.ndarray, height: int, width: int) -> np.ndarray:
    import mujoco

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.mjb"
        path.write_bytes(mjb)
        m = mujoco.MjModel.from_binary_path(str(path))
    if m.nq != m.nv:
        raise ValueError(f"the model has nq = {m.nq} != nv = {m.nv} (a free or ball joint): only hinge and slide "
                         "joints are drawn")
    F, N, n = q.shape
    if n != m.nq:
        raise ValueError(f"q has n = {n} dofs per agent, the model {m.nq}")
    m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), width)
    m.vis.global_.offheight = max(int(m.vis.global_.offheight), height)
    d = mujoco.MjData(m)
    g = np.asarray(m.opt.gravity, float)
    U = _rot_to_z(-g / np.linalg.norm(g)) if np.linalg.norm(g) > 0 else np.eye(3)
    reach = max(float(m.stat.extent), 1e-3)
    R = reach * max(1.0, 1.2 * N / (2 * np.pi)) if N > 1 else 0.0
    phis = 2 * np.pi * np.arange(N) / N
    rot = [_rz(p) @ U for p in phis]
    base = [np.array([R * np.cos(p), R * np.sin(p), 0.0]) for p in phis]
    opt = mujoco.MjvOption()
    pert = mujoco.MjvPerturb()
    cam = mujoco.MjvCamera()
    cam.type = int(mujoco.mjtCamera.mjCAMERA_FREE)
    cam.lookat[:] = [0.0, 0.0, 0.1 * reach]
    cam.distance = 2.5 * (R + reach)
    cam.elevation = -35.0
    cam.azimuth = 110.0
    per_agent = max(int(m.ngeom), 1)
    max_geom = 2 * N * per_agent + len(edges) + 16
    renderer = mujoco.Renderer(m, height, width, max_geom=max_geom)
    scn = renderer.scene
    frames = np.empty((F, height, width, 3), np.uint8)
    shade = np.linspace(0.0, 1.0, height)[:, None, None]  # a light vertical gradient behind the robots
    sky = np.broadcast_to((np.array([236, 240, 246]) * (1 - shade) + np.array([200, 206, 216]) * shade).astype(np.uint8),
                          (height, width, 3))
    dyn = int(mujoco.mjtCatBit.mjCAT_DYNAMIC)
    for k in range(F):
        mujoco.mj_forward(m, d)
        renderer.update_scene(d, camera=cam)
        scn.ngeom = 0
        copies = [(q[k, i], i, None) for i in range(N)]
        if qd is not None:
            copies += [(qd[k], i, (0.78, 0.78, 0.8, 1.0)) for i in range(N)]  # opaque: blending needs a backdrop
        for qi, i, rgba in copies:
            d.qpos[:] = qi
            mujoco.mj_kinematics(m, d)
            start = scn.ngeom
            mujoco.mjv_addGeoms(m, d, opt, pert, dyn, scn)
            for j in range(start, scn.ngeom):
                geom = scn.geoms[j]
                geom.pos[:] = rot[i] @ np.asarray(geom.pos) + base[i]
                geom.mat[:] = rot[i] @ np.asarray(geom.mat).reshape(3, 3)
                if rgba is not None:  # the ghost: light grey, thinner
                    geom.rgba[:] = rgba
                    geom.size[:2] = 0.6 * np.asarray(geom.size[:2])
                    geom.emission = 0.7  # light whatever the lighting
                    geom.segid = -1
        for a, b in edges:
            if scn.ngeom >= scn.maxgeom:
                break
            geom = scn.geoms[scn.ngeom]
            mujoco.mjv_initGeom(geom, int(mujoco.mjtGeom.mjGEOM_CAPSULE), np.zeros(3), np.zeros(3), np.eye(3).ravel(),
                                np.array([0.62, 0.62, 0.68, 1.0], np.float32))
            mujoco.mjv_connector(geom, int(mujoco.mjtGeom.mjGEOM_CAPSULE), 0.008 * reach, base[a], base[b])
            scn.ngeom += 1
        img = renderer.render()
        empty = (img == 0).all(axis=-1)  # nothing drawn: the background (MuJoCo clears to black)
        frames[k] = np.where(empty[..., None], sky, img)
    renderer.close()
    return frames


def main(argv: list[str]) -> int:
    src, out = argv
    with np.load(src) as z:
        qd = z["qd"] if z["qd"].size else None
        frames = render(z["mjb"].tobytes(), z["q"], qd, z["edges"].reshape(-1, 2), *(int(s) for s in z["size"]))
    np.save(out, frames)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
