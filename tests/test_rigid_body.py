"""The recursive rigid-body kernel of MJCF agents (``netpbc.models.rigid_body``, issue 11).

Independent references, all float64 (tests/conftest.py enables x64):
* Pinocchio (``pin``, built from the same MJCF by ``pin.buildModelFromMJCF``): ``crba`` for ``M``,
  ``computeGeneralizedGravity`` for ``g``, ``rnea`` for ``M a + C(q, v) v + g``, ``aba`` for the
  forward dynamics (passive force added to the torque: Pinocchio's ``aba`` has none) and
  ``computeCoriolisMatrix`` for ``C(q, v)`` as a matrix;
* MuJoCo's C API: ``mj_fullM``, ``mj_rne`` (``g`` at zero velocity; ``C(q, v) w`` by the
  polarisation ``1/4 [rne(v + w) - rne(v - w)]``), ``mj_inverse`` and ``mj_forward``'s ``qacc``
  with ``qfrc_applied``;
* JAX's own derivatives of ``M``: the Christoffel ``C`` from ``jax.jacfwd(M)`` and ``Mdot`` by a
  JVP (``Mdot - 2C`` skew); central differences for the gradient of the inverse dynamics.

Models are written here: a planar 2-link chain, a 7-joint chain (rotated body and inertial
frames, joint anchors, ``ref``, armature, full inertias) and a branching tree (a torso on a slide
with two arms, a body with two hinges, a welded body, springs and dampers, tilted gravity).
Tolerance 1e-11 absolute (entries are O(0.1-10); round-off is ~1e-15).
"""

from __future__ import annotations

import itertools
import os
import re
import tempfile

import equinox as eqx
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import netpbc as npc
from netpbc.controllers.base import agent_map

pin = pytest.importorskip("pinocchio")

ATOL = 1e-11


def _mjcf(body: str, option: str = "") -> str:
    """An MJCF with named bodies and joints (Pinocchio's parser needs names) and a motor per joint."""
    c = itertools.count()
    body = re.sub(r"<body(?= |>)", lambda _: f'<body name="b{next(c)}"', body)
    c = itertools.count()
    body = re.sub(r"<joint(?= |/)", lambda _: f'<joint name="j{next(c)}"', body)
    joints = re.findall(r'<joint name="(j\d+)"', body)
    act = "".join(f'<motor joint="{j}"/>' for j in joints)
    return (f'<mujoco model="probe"><compiler angle="radian" inertiafromgeom="false"/>{option}'
            f"<worldbody>{body}</worldbody><actuator>{act}</actuator></mujoco>")


def _inertial(m, pos="0.1 0.02 0.3", quat="0.8 0.2 0.1 0.4", diag="0.05 0.07 0.09"):
    return f'<inertial pos="{pos}" quat="{quat}" mass="{m}" diaginertia="{diag}"/>'


CHAIN2 = _mjcf(
    '<body><joint axis="0 0 1"/><inertial pos="0.5 0 0" mass="1" diaginertia="0.1 0.1 0.1"/>'
    '<body pos="1 0 0"><joint axis="0 0 1"/><inertial pos="0.5 0 0" mass="1" diaginertia="0.1 0.1 0.1"/>'
    "</body></body>"
)


def chain7(scale: float = 1.0, welded: bool = False) -> str:
    """A 7-joint chain; ``scale`` changes lengths, masses and one axis (same tree); ``welded`` adds
    jointless bodies: a pedestal welded to the world, a bracket on link 3 and a flange with a
    camera welded below it on link 7 (the same hinge chain, other bodies)."""
    axes = ["0 0 1", "0 1 0", "0 0 1", f"0 {-scale:g} 0.3", "0 0 1", "1 0 0.2", "0 0 1"]
    quats = ["1 0 0 0", "0.9 0.1 0.3 0.2", "1 -1 0 0", "1 1 0 0", "0.8 0.2 0.1 0.4", "1 0 1 0", "1 0 0 0"]
    body, close = "", ""
    for i in range(7):
        pos = f"{0.02 * i:g} {0.01 * scale:g} {0.3 * scale:g}"
        jpos = f'pos="0.01 {0.02 * scale:g} 0"' if i % 3 == 1 else ""
        extra = f' ref="{0.2 * scale:g}"' if i == 2 else ""
        body += (f'<body pos="{pos}" quat="{quats[i]}"><joint axis="{axes[i]}" {jpos} armature="{0.01 * (i + 1):g}"{extra}/>'
                 + _inertial(round(scale * (2.0 - 0.2 * i), 6), pos=f"0.01 {0.02 * scale:g} 0.1",
                             diag=f"{0.02 * scale:g} 0.03 0.025"))
        if welded and i == 3:
            body += ('<body pos="0.05 -0.02 0.1" quat="0.9 0.3 0.1 0.2">'
                     + _inertial(0.7, pos="0.02 0.01 0.03", diag="0.004 0.006 0.005") + "</body>")
        if welded and i == 6:
            body += ('<body pos="0 0 0.12" quat="1 0 0 1">' + _inertial(0.4, pos="0 0.01 0.02", diag="0.002 0.003 0.001")
                     + '<body pos="0.03 0 0.05">' + _inertial(0.25, pos="0.01 0 0", quat="1 0 0 0", diag="0.001 0.001 0.002")
                     + "</body></body>")
        close += "</body>"
    pedestal = f'<body pos="0 0 -0.2">{_inertial(20.0)}</body>' if welded else ""
    return _mjcf(pedestal + body + close)


BRANCH = _mjcf(
    '<body pos="0 0 0.5"><joint type="slide" axis="0 0.2 1" armature="0.5" damping="0.3" stiffness="2" springref="0.1"/>'
    + _inertial(5.0)
    + '<body pos="0 0.3 0.1" euler="0.2 0.3 0.1"><joint axis="0 1 0" pos="0.05 0 0.02" damping="0.1"/>' + _inertial(1.2)
    + '<body pos="0.4 0 0"><joint axis="1 0 1" armature="0.02"/>' + _inertial(0.8) + "</body></body>"
    + '<body pos="0 -0.3 0.1"><joint axis="0 0 1"/><joint axis="0 1 0" pos="0 0.03 0" stiffness="0.5"/>' + _inertial(1.1)
    + '<body pos="0.2 0 0" euler="0.3 0 0">' + _inertial(0.4, quat="1 0 0 0")
    + '<body pos="0.3 0 0"><joint type="slide" axis="1 0 0"/>' + _inertial(0.3) + "</body></body></body></body>",
    option='<option gravity="0.3 -2 -9.81"/>',
)

MODELS = {"chain2": CHAIN2, "chain7": chain7(), "branch": BRANCH}


def states(n: int, seed: int, count: int = 12):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1.5, 1.5, (count, n)) for _ in range(4)]  # q, v, a (also tau), w


@jax.jit
def kernel_terms(model, Q, V, A, W):
    def one(q, v, a, w):
        tau, acc = model.computed_torque_dynamics(q, v, a, w, 0.1 * a)
        return dict(M=model.mass(q), g=model.gravity(q), Cw=model.coriolis_times(q, v, w), C=model.coriolis(q, v),
                    bias=model.bias(q, v), ID=model.inverse_dynamics(q, v, a, w),
                    ID_v=model.inverse_dynamics(q, v, a, v), FD=model.forward_dynamics(q, v, a),
                    passive=model.passive(q, v), ct_tau=tau, ct_acc=acc)

    return jax.vmap(one)(Q, V, A, W)


def mujoco_terms(mj, Q, V, A, W):
    d = mujoco.MjData(mj)
    n = mj.nv
    out = {k: [] for k in ("M", "g", "Cw", "bias", "ID", "FD", "passive")}

    def rne(q, v):
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_forward(mj, d)
        r = np.zeros(n)
        mujoco.mj_rne(mj, d, 0, r)
        return r

    for q, v, a, w in zip(Q, V, A, W):
        out["g"].append(rne(q, 0 * v))
        out["Cw"].append(0.25 * (rne(q, v + w) - rne(q, v - w)))
        out["bias"].append(rne(q, v))
        M = np.zeros((n, n))
        mujoco.mj_fullM(mj, d, M)
        out["M"].append(M)
        d.qpos[:], d.qvel[:], d.qacc[:] = q, v, a
        mujoco.mj_inverse(mj, d)
        out["ID"].append(d.qfrc_inverse + d.qfrc_passive)  # mj_inverse subtracts the passive force
        out["passive"].append(d.qfrc_passive.copy())
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = q, v, a  # a used as a torque
        mujoco.mj_forward(mj, d)
        out["FD"].append(d.qacc.copy())
        d.qfrc_applied[:] = 0
    return {k: np.stack(x) for k, x in out.items()}


def assert_each_agent_is_its_mjcf(net, xmls, Q, V, A, W):
    """Agent ``i``'s inverse and forward dynamics in the network (``Q...: (N, n, B)``) equal MuJoCo's
    C API on ``xmls[i]``; returns the inverse dynamics ``(N, n, B)``."""

    @jax.jit
    def per_agent(net, Q, V, A, W):
        ID = agent_map(net, lambda m, q, v, a, w: m.inverse_dynamics(q, v, a, w), Q, V, A, W)
        FD = agent_map(net, lambda m, q, v, u: m.forward_dynamics(q, v, u), Q, V, A)
        return ID, FD

    ID, FD = (np.asarray(x) for x in per_agent(net, *(jnp.asarray(x) for x in (Q, V, A, W))))
    for i, xml in enumerate(xmls):
        ref = mujoco_terms(mujoco.MjModel.from_xml_string(xml), Q[i].T, V[i].T, A[i].T, W[i].T)
        np.testing.assert_allclose(ID[i].T, np.einsum("bij,bj->bi", ref["M"], A[i].T) + ref["Cw"] + ref["g"], atol=ATOL)
        np.testing.assert_allclose(FD[i].T, ref["FD"], atol=1e-10)
    return ID


def assert_mjx_plant_steps_each_agent_with_its_own_mjcf(net, xmls, Q, V, dt=1e-3):
    """One ``plant="mjx"`` step of a network of stacked robots (``Q, V: (N, n, B)``) equals MuJoCo's
    ``mj_step`` of each agent's own MJCF under the law's torque held as ``qfrc_applied``."""
    from netpbc.plants import check_plant, mjx_step

    check_plant(net, "mjx")
    x = npc.State(jnp.asarray(Q), jnp.asarray(V), None)
    x1, tau = jax.jit(mjx_step)(net, jnp.asarray(0.0), x, jnp.asarray(dt))
    q1, v1, tau = (np.asarray(a) for a in (x1.q, x1.v, tau))
    for i, xml in enumerate(xmls):
        mj = mujoco.MjModel.from_xml_string(xml)
        mj.opt.timestep = dt
        mj.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        d = mujoco.MjData(mj)
        for b in range(Q.shape[-1]):
            mujoco.mj_resetData(mj, d)
            d.qpos[:], d.qvel[:], d.qfrc_applied[:] = Q[i, :, b], V[i, :, b], tau[i, :, b]
            mujoco.mj_step(mj, d)
            np.testing.assert_allclose(q1[i, :, b], d.qpos, atol=1e-10)
            np.testing.assert_allclose(v1[i, :, b], d.qvel, atol=1e-8)


def pinocchio_model(xml: str, gravity):
    """Pinocchio's model of ``xml`` (its MJCF parser keeps the default gravity: set MuJoCo's)."""
    with tempfile.NamedTemporaryFile("w", suffix=".xml", delete=False) as fh:
        fh.write(xml)
    try:
        pm = pin.buildModelFromMJCF(fh.name)
    finally:
        os.unlink(fh.name)
    pm.gravity.linear = np.asarray(gravity, dtype=float)
    return pm, pm.createData()


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.slow
def test_kernel_equals_mujoco_and_pinocchio(name):
    xml = MODELS[name]
    model = npc.models.from_mjcf(xml)
    mj = mujoco.MjModel.from_xml_string(xml)
    assert model.backend == "tree" and model.dim == mj.nv
    Q, V, A, W = states(mj.nv, seed=len(name))
    ours = {k: np.asarray(x) for k, x in kernel_terms(model, *(jnp.asarray(x) for x in (Q, V, A, W))).items()}
    ref = mujoco_terms(mj, Q, V, A, W)
    # inverse dynamics with w = v is the ID of the C API; with w != v it is M a + C(q, v) w + g
    np.testing.assert_allclose(ours["ID"], np.einsum("bij,bj->bi", ref["M"], A) + ref["Cw"] + ref["g"], atol=ATOL)
    np.testing.assert_allclose(ours["ID_v"], ref["ID"], atol=ATOL)
    for k in ("M", "g", "Cw", "bias", "FD", "passive"):
        np.testing.assert_allclose(ours[k], ref[k], rtol=0, atol=ATOL, err_msg=k)
    # the one-pass computed torque: tau = M a_r + C w + g + f, a = the forward dynamics of tau
    f = 0.1 * A
    np.testing.assert_allclose(ours["ct_tau"], ours["ID"] + f, atol=ATOL)
    d = mujoco.MjData(mj)
    for i, (q, v) in enumerate(zip(Q, V)):
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = q, v, ours["ct_tau"][i]
        mujoco.mj_forward(mj, d)
        np.testing.assert_allclose(ours["ct_acc"][i], d.qacc, atol=1e-10)
    # Pinocchio, an independent implementation
    pm, pd = pinocchio_model(xml, mj.opt.gravity)
    assert pm.nv == mj.nv
    for i, (q, v, a) in enumerate(zip(Q, V, A)):
        np.testing.assert_allclose(ours["M"][i], pin.crba(pm, pd, q), atol=ATOL)
        np.testing.assert_allclose(ours["g"][i], pin.computeGeneralizedGravity(pm, pd, q), atol=ATOL)
        np.testing.assert_allclose(ours["bias"][i], pin.rnea(pm, pd, q, v, 0 * a), atol=ATOL)
        if name != "branch":  # Pinocchio makes a body with two hinges one composite joint, whose
            # computeCoriolisMatrix misses C v = rnea(q, v, 0) - g by ~1e-2 (its rnea agrees with ours
            # and MuJoCo's above); the branch's C is checked against the Christoffel symbols instead
            np.testing.assert_allclose(ours["C"][i], pin.computeCoriolisMatrix(pm, pd, q, v), atol=ATOL)
        np.testing.assert_allclose(ours["FD"][i], pin.aba(pm, pd, q, v, a + ours["passive"][i]), atol=1e-10)


@pytest.mark.parametrize("name", ["chain7", "branch"])
@pytest.mark.slow
def test_coriolis_is_christoffel_and_mdot_minus_2c_is_skew(name):
    model = npc.models.from_mjcf(MODELS[name])
    Q, V, _, W = (jnp.asarray(x) for x in states(model.dim, seed=7, count=8))

    @jax.jit
    def check(model, Q, V, W):
        def one(q, v, w):
            dM = jax.jacfwd(model.mass)(q)  # dM[i, j, k] = dM_ij / dq_k
            gamma = 0.5 * (dM + jnp.swapaxes(dM, 1, 2) - jnp.transpose(dM, (2, 0, 1)))  # Gamma_ijk
            Mdot = jax.jvp(model.mass, (q,), (v,))[1]
            C = model.coriolis(q, v)
            return C, gamma @ v, model.coriolis_times(q, v, w), Mdot - 2 * C

        return jax.vmap(one)(Q, V, W)

    C, C_christoffel, Cw, N = (np.asarray(x) for x in check(model, Q, V, W))
    np.testing.assert_allclose(C, C_christoffel, atol=ATOL)
    np.testing.assert_allclose(Cw, np.einsum("bij,bj->bi", C, np.asarray(W)), atol=ATOL)
    np.testing.assert_allclose(N, -np.swapaxes(N, 1, 2), atol=ATOL)


@pytest.mark.slow
def test_gradient_of_inverse_dynamics_matches_central_differences():
    model = npc.models.from_mjcf(MODELS["chain7"])
    Q, V, A, W = (jnp.asarray(x[0]) for x in states(7, seed=3, count=1))
    weights = jnp.linspace(0.5, 1.5, 7)

    def loss(q, mass):
        return weights @ model.with_body_mass(mass).inverse_dynamics(q, V, A, W)

    mass0 = jnp.asarray(model.body_mass)
    gq, gm = jax.jit(jax.grad(loss, argnums=(0, 1)))(Q, mass0)
    f = jax.jit(loss)
    h = 1e-6
    eye = np.eye(7)
    fd_q = np.array([(f(Q + h * e, mass0) - f(Q - h * e, mass0)) / (2 * h) for e in eye])
    fd_m = np.array([(f(Q, mass0 + h * e) - f(Q, mass0 - h * e)) / (2 * h) for e in eye])
    np.testing.assert_allclose(gq, fd_q, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(gm, fd_m, rtol=1e-7, atol=1e-7)


@pytest.mark.slow
def test_network_mixing_robot_models_uses_each_agents_dynamics():
    xmls = [chain7(1.0), chain7(1.3), chain7(0.8)]
    model = npc.models.from_mjcf(xmls)  # one model per agent
    assert model.tree.num_models == 3 and model.num_agents_given() == 3 and len(model.mixed) == 3
    net = npc.Network(npc.Graph.ring(3), model, npc.controllers.SlotineLiSync())
    rng = np.random.default_rng(5)
    B = 4
    Q, V, A, W = (rng.uniform(-1, 1, (3, 7, B)) for _ in range(4))
    ID = assert_each_agent_is_its_mjcf(net, xmls, Q, V, A, W)
    for i, xml in enumerate(xmls):
        ref = mujoco_terms(mujoco.MjModel.from_xml_string(xml), Q[i].T, V[i].T, A[i].T, W[i].T)
        one = model.agent(i)
        np.testing.assert_allclose(np.asarray(one.mass(jnp.asarray(Q[i, :, 0]))), ref["M"][0], atol=ATOL)
    # the agents really differ, and a mismatch of N or of topology is refused clearly
    assert np.abs(ID[0] - ID[1]).max() > 1e-2
    with pytest.raises(npc.models.MJCFError, match="N = 4"):
        npc.Network(npc.Graph.ring(4), model, npc.controllers.SlotineLiSync())
    with pytest.raises(npc.models.MJCFError, match="kinematic trees differ"):
        npc.models.stack_mjcf([npc.models.from_mjcf(chain7()), npc.models.from_mjcf(BRANCH, warn_constraints=False)])


@pytest.mark.slow
def test_arms_differing_only_by_welded_bodies_stack_with_each_agents_dynamics():
    """Issue 25 item 6: an arm and the same hinge chain with a pedestal welded to the world, a
    bracket and a flange-and-camera (welded) stack into one network; each agent's inverse and
    forward dynamics (the welded arm's after merging) equal MuJoCo's C API on its own unmerged
    MJCF, as does the merged regressor; plant="mjx" steps each kind with its own MJCF; arms whose
    joints differ are still refused."""
    xmls = [chain7(1.0), chain7(1.3, welded=True), chain7(1.0)]  # agents 0 and 2: one kind
    welded = npc.models.from_mjcf(xmls[1])
    assert len(welded.body_names) == 11
    merged = npc.models.merge_welded_bodies(welded)
    assert len(merged.body_names) == 7 and merged.tree.body_link == tuple(range(7))
    assert merged.body_names == ("b1", "b2", "b3", "b4", "b6", "b7", "b8")  # the bodies carrying the joints
    np.testing.assert_allclose(float(merged.body_mass.sum()), float(welded.body_mass.sum()) - 20.0, rtol=1e-14)
    rng = np.random.default_rng(11)
    Q, V, A, W = (rng.uniform(-1, 1, (5, 7)) for _ in range(4))
    ref = mujoco_terms(mujoco.MjModel.from_xml_string(xmls[1]), Q, V, A, W)
    # the merged model's M, C w, g and forward dynamics: agent 1 of the stacked ring below; its
    # regressor (merged bodies) still reproduces the unmerged MJCF's inverse dynamics
    th = merged.inertial_parameters()
    Y = jax.vmap(merged.regressor)(*(jnp.asarray(x) for x in (Q, V, A, W)))
    np.testing.assert_allclose(np.einsum("bij,j->bi", np.asarray(Y), np.asarray(th)),
                               np.einsum("bij,bj->bi", ref["M"], A) + ref["Cw"] + ref["g"], atol=1e-10)

    model = npc.models.from_mjcf(xmls)  # one model per agent, welded bodies merged
    assert model.tree.num_models == 3 and len(model.body_names) == 7 and model.body_mass.shape == (3, 7)
    net = npc.Network(npc.Graph.ring(3), model, npc.controllers.SlotineLiSync())
    Qn, Vn, An, Wn = (rng.uniform(-1, 1, (3, 7, 3)) for _ in range(4))
    assert_each_agent_is_its_mjcf(net, xmls, Qn, Vn, An, Wn)
    # plant="mjx" steps each kind with its own MJCF (the welded arm with its unmerged bodies)
    assert_mjx_plant_steps_each_agent_with_its_own_mjcf(net, xmls, 0.5 * Qn[..., :2], Vn[..., :2])
    heavier = eqx.tree_at(lambda n: n.model, net, model.with_body_mass(1.1 * model.body_mass))
    with pytest.raises(npc.models.MJCFError, match="welded bodies merged"):
        npc.simulate(heavier, 0.1 * Qn[..., 0], np.zeros((3, 7)), num_steps=2, dt=1e-4, check_dt="off", plant="mjx")
    with pytest.raises(npc.models.MJCFError, match="kinematic trees differ"):
        npc.models.stack_mjcf([npc.models.from_mjcf(chain7()), npc.models.from_mjcf(BRANCH, warn_constraints=False)])
    with pytest.raises(npc.models.MJCFError, match="per-agent"):
        npc.models.merge_welded_bodies(model)
