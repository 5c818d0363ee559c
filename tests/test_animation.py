"""Animations: a GIF of the network moving, its frame count bounded by ``max_frames``, frames
that differ; the arms' forward kinematics against the closed form of the two-link arm."""

import os
from pathlib import Path

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

import netpbc as npc  # noqa: E402
from netpbc import animation, plotting  # noqa: E402

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
KEEP = os.environ.get("NETPBC_KEEP_ANIMATIONS")  # a folder: keep the GIFs there to look at them


def _frames(path):
    from PIL import Image

    with Image.open(path) as im:
        out = []
        for k in range(im.n_frames):
            im.seek(k)
            out.append(np.asarray(im.convert("RGB"), dtype=np.int16))
    return out


def _check(path, expected):
    frames = _frames(path)
    assert len(frames) == expected
    for a, b in zip(frames, frames[1:]):
        assert np.abs(a - b).sum() > 0  # consecutive frames differ
    assert np.abs(frames[0] - frames[-1]).mean() > np.abs(frames[-2] - frames[-1]).mean()  # the network moved


def _out(tmp_path, name):
    return (Path(KEEP) if KEEP else tmp_path) / name


def _sim(net, q0, v0, t_final=1.0):
    return npc.simulate(net, q0, v0, t_final=t_final, dt=2e-3, save_every=10, check_dt="off")


def test_frame_indices_bounded_even_first_and_last():
    np.testing.assert_array_equal(animation.frame_indices(5, 150), np.arange(5))
    idx = animation.frame_indices(501, 150)
    assert len(idx) == 150 and idx[0] == 0 and idx[-1] == 500 and np.all(np.diff(idx) > 0)
    with pytest.raises(ValueError, match="max_frames = 0"):
        animation.frame_indices(10, 0)


def test_ring_of_point_masses_gif(tmp_path):
    g = npc.Graph.ring(4)
    net = npc.Network(graph=g, model=npc.models.PointMass(dim=1), controller=npc.controllers.SlotineLiSync(),
                      reference=npc.reference.Constant(0.3))
    q0 = np.array([[-0.5], [0.2], [0.8], [0.0]])
    traj = _sim(net, q0, np.zeros((4, 1)))  # 101 saved points
    p = plotting.animate(net, traj, _out(tmp_path, "ring4.gif"), max_frames=12, figsize=(3, 3), dpi=50)
    assert p.is_file()
    _check(p, 12)
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        plotting.animate(net, traj, tmp_path / "x.avi")
    from matplotlib import animation as mpl_animation

    if not mpl_animation.writers.is_available("ffmpeg"):
        with pytest.raises(ValueError, match="ffmpeg"):
            plotting.animate(net, traj, tmp_path / "x.mp4")
    else:
        mp4 = plotting.animate(net, traj, tmp_path / "x.mp4", max_frames=4, figsize=(3, 3), dpi=50)
        assert mp4.stat().st_size > 0
    assert animation.check_path(tmp_path / "a.GIF") == tmp_path / "a.GIF"


def test_planar_point_masses_gif(tmp_path):
    net = npc.Network(graph=npc.Graph.path(3), model=npc.models.PointMass(dim=2),
                      controller=npc.controllers.ArtificialSpring(), reference=npc.reference.Constant(np.array([0.3, -0.2])))
    q0 = np.array([[-0.5, 0.5], [0.2, 0.1], [0.8, -0.7]])
    traj = _sim(net, q0, np.zeros((3, 2)), t_final=0.5)
    p = plotting.animate(net, traj, _out(tmp_path, "plane3.gif"), max_frames=6, figsize=(3, 3), dpi=50)
    _check(p, 6)


def test_two_link_arm_points_match_closed_form():
    arm = npc.models.TwoLinkArm(l1=[1.0, 0.8], l2=[0.5, 0.7])
    q = np.array([[[0.3, -0.4], [1.1, 0.2]]])  # (F=1, N=2, n=2)
    pts, segs, up = animation.chain(arm, q)
    assert segs == [(0, 1), (1, 2)] and np.allclose(up, [0, 1, 0])
    for i, (l1, l2) in enumerate([(1.0, 0.5), (0.8, 0.7)]):
        q1, q2 = q[0, i]
        elbow = l1 * np.array([np.cos(q1), np.sin(q1), 0])
        tip = elbow + l2 * np.array([np.cos(q1 + q2), np.sin(q1 + q2), 0])
        np.testing.assert_allclose(pts[0, i], [np.zeros(3), elbow, tip], atol=1e-14)


def test_mjcf_tree_kinematics_match_the_two_link_closed_form():
    """examples/two_link_arm.xml is TwoLinkArm() in MJCF: the tree's joints and tip are Spong's."""
    arm = npc.models.from_mjcf(str(EXAMPLES / "two_link_arm.xml"))
    q = np.random.default_rng(0).uniform(-2, 2, (5, 3, 2))
    pts, segs, up = animation.chain(arm, q)
    ref, _, _ = animation.chain(npc.models.TwoLinkArm(), q)
    np.testing.assert_allclose(pts, ref, atol=1e-12)
    assert segs == [(0, 1), (1, 2)] and np.allclose(up, [0, 9.81, 0])


@pytest.fixture(scope="module")
def arms():
    """A ring of 2 two-link arms tracking a sinusoid, a batch of 2 initial conditions, 1 s."""
    net = npc.Network(graph=npc.Graph.ring(2), model=npc.models.TwoLinkArm(), controller=npc.controllers.SlotineLiSync(),
                      reference=npc.reference.Sinusoid(amplitude=0.5, omega=2.0))
    q0 = np.array([[[0.5, -0.3], [-0.4, 0.6]], [[-0.8, 0.2], [0.3, 0.9]]])
    return net, _sim(net, q0, np.zeros_like(q0))


@pytest.mark.slow
def test_ring_of_two_link_arms_gif(tmp_path, arms):
    net, traj = arms
    p = plotting.animate(net, traj, _out(tmp_path, "arms2.gif"), max_frames=8, figsize=(3, 3), dpi=50)
    _check(p, 8)


def test_mjcf_arms_gif(tmp_path, arms):
    """The MJCF twin of TwoLinkArm() drawn from its rigid-body tree (the trajectory is the
    closed form's: the same arm, no MJCF compile in the test)."""
    net, traj = arms
    mjcf = net.replace(model=npc.models.from_mjcf(str(EXAMPLES / "two_link_arm.xml")))
    p = plotting.animate(mjcf, traj, _out(tmp_path, "mjcf2.gif"), sample=1, max_frames=5, figsize=(3, 3), dpi=50,
                         renderer="matplotlib")
    _check(p, 5)
    with pytest.raises(ValueError, match="sample = 2"):
        plotting.animate(mjcf, traj, tmp_path / "y.gif", sample=2)


# ---------------------------------------------------------------------- MuJoCo's own renderer
def _mujoco_or_skip(net, q, qd=None):
    from netpbc.mujoco_render import RendererUnavailable, render_frames

    try:
        return render_frames(net, q, qd, size=(120, 160))
    except RendererUnavailable as err:
        pytest.skip(f"no OpenGL backend for MuJoCo here: {err}")


def test_mujoco_renderer_draws_the_arms_their_ghost_and_writes_the_gif(tmp_path, arms):
    """renderer="mujoco" on the MJCF twin of the ring: a GIF of max_frames frames that differ; each
    frame is MuJoCo's picture (robots on the backdrop); the ghost at q_d adds pixels, moving one agent
    changes the picture, and the same q gives the same picture (a deterministic render)."""
    net, traj = arms
    mjcf = net.replace(model=npc.models.from_mjcf(str(EXAMPLES / "two_link_arm.xml")))
    q = np.asarray(traj.q)[0, [0, -1]]  # (2, N, n)
    plain = _mujoco_or_skip(mjcf, q)
    assert plain.shape == (2, 120, 160, 3) and plain.dtype == np.uint8
    again = _mujoco_or_skip(mjcf, q)
    np.testing.assert_array_equal(plain, again)
    backdrop = plain[0, 0, 0]
    drawn = lambda f: int((np.abs(f.astype(int) - backdrop).sum(-1) > 60).sum())  # noqa: E731 - pixels off the backdrop
    assert drawn(plain[0]) > 100
    ghost = _mujoco_or_skip(mjcf, q, np.zeros((2, 2)))
    assert drawn(ghost[0]) > drawn(plain[0])
    moved = q.copy()
    moved[0, 0] += np.array([1.0, -1.0])
    assert np.abs(_mujoco_or_skip(mjcf, moved)[0].astype(int) - plain[0]).sum() > 0
    p = plotting.animate(mjcf, traj, _out(tmp_path, "mjcf_mujoco.gif"), max_frames=6, figsize=(3, 2.4), dpi=50,
                         renderer="mujoco")
    _check(p, 6)


def test_renderer_choice_is_checked_and_auto_falls_back_to_matplotlib(tmp_path, arms, monkeypatch):
    """A bad renderer= is refused by name; renderer="mujoco" on a library model is refused with the
    fix; without a working OpenGL backend (MUJOCO_GL set to a value MuJoCo refuses) "mujoco" raises
    and names the fix, and "auto" warns once and draws with matplotlib."""
    net, traj = arms
    with pytest.raises(ValueError, match="renderer = 'blender'"):
        plotting.animate(net, traj, tmp_path / "a.gif", renderer="blender")
    with pytest.raises(ValueError, match="not an MJCF/URDF model.*renderer='matplotlib'"):
        plotting.animate(net, traj, tmp_path / "a.gif", renderer="mujoco")
    mjcf = net.replace(model=npc.models.from_mjcf(str(EXAMPLES / "two_link_arm.xml")))
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    with pytest.raises(RuntimeError, match="MUJOCO_GL=no-such-backend.*MUJOCO_GL=egl or osmesa"):
        plotting.animate(mjcf, traj, tmp_path / "b.gif", max_frames=3, renderer="mujoco")
    monkeypatch.setattr(animation, "_WARNED", set())
    with pytest.warns(RuntimeWarning, match="drawing with matplotlib"):
        p = plotting.animate(mjcf, traj, tmp_path / "c.gif", max_frames=4, figsize=(3, 3), dpi=50)
    _check(p, 4)
