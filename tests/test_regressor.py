"""The inertial-parameter regressor of every model (issue 27, item 2).

``Y(q, v, a, w) @ theta`` against each model's own inverse dynamics at random states (the
library's closed forms, the recursive kernel of the MJCF tree backend), against Pinocchio's
``computeJointTorqueRegressor`` at ``w = v`` (its parameters mapped to the kernel's link frames),
``with_inertial_parameters`` against models built with other masses, and grad / jit / vmap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import netpbc as npc
from netpbc.models import Pendulum, PointMass, TwoLinkArm

LIBRARY = {
    "point_mass": lambda s=1.0: PointMass(2.0 * s, dim=3),
    "pendulum": lambda s=1.0: Pendulum(1.3 * s, 0.7),
    "two_link": lambda s=1.0: TwoLinkArm(1.2 * s, 0.8 * s, 1.1, 0.9, 0.4, 0.35, 0.1 * s, 0.07 * s),
}


def _states(n, seed, count=5):
    rng = np.random.default_rng(seed)
    return [tuple(jnp.asarray(rng.normal(size=n)) for _ in range(4)) for _ in range(count)]


@pytest.mark.parametrize("name", sorted(LIBRARY))
def test_library_regressor_times_parameters_is_inverse_dynamics(name):
    model = LIBRARY[name]()
    theta = model.inertial_parameters()
    assert theta.shape == (len(model.inertial_parameter_names()),)
    for q, v, a, w in _states(model.dim, 1):
        Y = model.regressor(q, v, a, w)
        assert Y.shape == (model.dim, theta.shape[0])
        np.testing.assert_allclose(Y @ theta, model.inverse_dynamics(q, v, a, w), rtol=0, atol=1e-10)
        # the law's identity: Y theta - passive outside Y == inverse dynamics - passive(q, w)
        lhs = Y @ theta - model.passive_outside_regressor(q, w)
        np.testing.assert_allclose(lhs, model.inverse_dynamics(q, v, a, w) - model.passive(q, w), atol=1e-10)


@pytest.mark.parametrize("name", sorted(LIBRARY))
def test_library_with_inertial_parameters_is_the_model_with_other_masses(name):
    nominal, heavy = LIBRARY[name](), LIBRARY[name](1.5)  # masses (and inertias) 1.5 times
    theta = heavy.inertial_parameters()
    other = nominal.with_inertial_parameters(theta)
    assert type(other) is type(nominal)
    np.testing.assert_allclose(other.inertial_parameters(), theta, rtol=1e-13)
    for q, v, a, w in _states(nominal.dim, 2):
        np.testing.assert_allclose(other.inverse_dynamics(q, v, a, w), heavy.inverse_dynamics(q, v, a, w), atol=1e-10)
        np.testing.assert_allclose(nominal.regressor(q, v, a, w) @ theta, heavy.inverse_dynamics(q, v, a, w), atol=1e-10)
        np.testing.assert_allclose(other.mass(q), heavy.mass(q), atol=1e-12)


def test_two_link_regressor_columns_are_the_derivatives_of_inverse_dynamics():
    """Each column is d tau / d theta_k of the model rebuilt from theta (central differences)."""
    model = LIBRARY["two_link"]()
    theta = np.asarray(model.inertial_parameters())
    q, v, a, w = _states(2, 3, 1)[0]
    Y = np.asarray(model.regressor(q, v, a, w))
    h = 1e-6
    for k in range(theta.size):
        e = np.eye(theta.size)[k] * h
        tp = model.with_inertial_parameters(jnp.asarray(theta + e)).inverse_dynamics(q, v, a, w)
        tm = model.with_inertial_parameters(jnp.asarray(theta - e)).inverse_dynamics(q, v, a, w)
        np.testing.assert_allclose((np.asarray(tp) - np.asarray(tm)) / (2 * h), Y[:, k], atol=1e-7)


def test_per_agent_parameters_and_traced_theta():
    model = TwoLinkArm(m1=jnp.array([1.0, 1.4, 1.8]), m2=0.8)
    theta = model.inertial_parameters()
    assert theta.shape == (3, 6)
    back = model.with_inertial_parameters(theta)
    np.testing.assert_allclose(back.m1, model.m1, rtol=1e-14)
    np.testing.assert_allclose(back.agent(2).inertial_parameters(), theta[2], rtol=1e-14)
    q, v, a, w = _states(2, 4, 1)[0]

    @jax.jit
    def tau(th):  # traced theta through with_inertial_parameters
        return model.agent(0).with_inertial_parameters(th).inverse_dynamics(q, v, a, w)

    J = jax.jacfwd(tau)(theta[0])
    np.testing.assert_allclose(J, model.agent(0).regressor(q, v, a, w), atol=1e-10)


def test_regressor_under_jit_vmap_and_grad():
    model = LIBRARY["two_link"]()
    Q, V, A, W = (jnp.asarray(np.random.default_rng(5).normal(size=(7, 2))) for _ in range(4))
    Ys = jax.jit(jax.vmap(model.regressor))(Q, V, A, W)
    assert Ys.shape == (7, 2, 6)
    theta = model.inertial_parameters()
    np.testing.assert_allclose(Ys @ theta, jax.vmap(model.inverse_dynamics)(Q, V, A, W), atol=1e-10)
    # d/dq of a scalar of Y against central differences
    f = lambda q: jnp.sum(model.regressor(q, V[0], A[0], W[0]) ** 2)  # noqa: E731
    g = jax.grad(f)(Q[0])
    h = 1e-6
    fd = [(f(Q[0] + h * e) - f(Q[0] - h * e)) / (2 * h) for e in jnp.eye(2)]
    np.testing.assert_allclose(g, fd, rtol=1e-6)


def test_wrong_theta_shape_names_the_expected_shape():
    with pytest.raises(ValueError, match=r"expected \(6,\) or \(N, 6\)"):
        TwoLinkArm().with_inertial_parameters(jnp.zeros(5))


def test_a_model_without_a_parametrization_says_so():
    model = npc.models.from_lagrangian(lambda q, v: 0.5 * v @ v * (2 + jnp.cos(q[0])), None, 1)
    for call in (model.inertial_parameters, model.inertial_parameter_names):
        with pytest.raises(NotImplementedError, match="LagrangianModel.*gives no regressor"):
            call()
    z = jnp.zeros(1)
    with pytest.raises(NotImplementedError, match="implement inertial_parameters"):
        model.regressor(z, z, z, z)


# ---------------------------------------------------------------------- MJCF models (tree backend)
def _rigid_body_fixtures():
    import test_rigid_body as trb  # the kernel tests' MJCF arms and Pinocchio loader

    return trb


def _heavier(xml: str, factor: float) -> str:
    """The same MJCF with every body mass and principal inertia times ``factor``."""
    import re

    def scale(mt, key):
        vals = " ".join(f"{factor * float(x):.12g}" for x in mt.group(2).split())
        return f'{key}="{vals}"'

    xml = re.sub(r'(mass)="([^"]*)"', lambda mt: scale(mt, "mass"), xml)
    return re.sub(r'(diaginertia)="([^"]*)"', lambda mt: scale(mt, "diaginertia"), xml)


@jax.jit
def _mjcf_terms(model, Q, V, A, W):
    def one(q, v, a, w):
        return dict(Y=model.regressor(q, v, a, w), ID=model.inverse_dynamics(q, v, a, w),
                    extra=model.passive_outside_regressor(q, w) - model.passive(q, w))

    return jax.vmap(one)(Q, V, A, W)


def _mjcf_states(n, seed, count=6):
    rng = np.random.default_rng(seed)
    return tuple(jnp.asarray(rng.uniform(-1.5, 1.5, (count, n))) for _ in range(4))


@pytest.mark.parametrize("name", ["chain7", "branch", "three_link_arm"])
@pytest.mark.slow
def test_mjcf_regressor_times_parameters_is_inverse_dynamics(name):
    """``Y theta = M a + C(q, v) w + g + D w`` (armature in ``M``; dampers in ``Y``, springs not)."""
    if name == "three_link_arm":
        from pathlib import Path

        model = npc.models.from_mjcf(str(Path(__file__).resolve().parent.parent / "examples" / "three_link_arm.xml"))
    else:
        model = npc.models.from_mjcf(_rigid_body_fixtures().MODELS[name])
    theta = model.inertial_parameters()
    names = model.inertial_parameter_names()
    nb = len(model.body_names)
    assert theta.shape == (len(names),) == (10 * nb + model.dim * (2 if model.has_passive else 1),)
    assert names[:10] == tuple(f"{model.body_names[0]}.{k}" for k in
                               ("m", "mc_x", "mc_y", "mc_z", "I_xx", "I_xy", "I_yy", "I_xz", "I_yz", "I_zz"))
    np.testing.assert_allclose(theta[0::10][:nb], model.body_mass)
    Q, V, A, W = _mjcf_states(model.dim, 7)
    out = _mjcf_terms(model, Q, V, A, W)
    # ID + D w = ID - (passive(q, w) - springs); extra = D w
    np.testing.assert_allclose(out["Y"] @ theta, out["ID"] + out["extra"], rtol=0, atol=1e-10)
    if name == "branch":  # dampers in Y: extra is D w, not zero
        D = np.asarray(model.tree.damping)
        np.testing.assert_allclose(out["extra"], D * np.asarray(W), atol=1e-14)
        assert np.abs(D).max() > 0


def test_mjcf_regressor_equals_pinocchio_joint_torque_regressor():
    """``computeJointTorqueRegressor`` at ``w = v``: Pinocchio's ten columns per joint (its joint
    frames) mapped to ours (the MJCF body frames) by the inertia transform between the frames."""
    import mujoco

    trb = _rigid_body_fixtures()
    pin = pytest.importorskip("pinocchio")
    xml = trb.MODELS["chain7"]
    model = npc.models.from_mjcf(xml)
    mj = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(mj)
    pm, pd = trb.pinocchio_model(xml, mj.opt.gravity)
    assert pm.njoints - 1 == mj.nv == mj.nbody - 1  # one joint per body: pin joint i carries body i
    Q, V, A, _ = _mjcf_states(model.dim, 11)
    out = _mjcf_terms(model, Q, V, A, V)  # w = v (the shapes of the test above: its compiled program)
    nb = mj.nbody - 1
    for i in range(len(Q)):
        q, v, a = (np.asarray(x[i]) for x in (Q, V, A))
        Yp = pin.computeJointTorqueRegressor(pm, pd, q, v, a)
        d.qpos[:] = q
        mujoco.mj_kinematics(mj, d)
        pin.forwardKinematics(pm, pd, q)
        ours = np.asarray(out["Y"][i])
        for b in range(nb):
            # the map T (10 x 10) of our parameters (body frame) to Pinocchio's (joint frame): linear
            oMb = pin.SE3(d.xmat[b + 1].reshape(3, 3).copy(), d.xpos[b + 1].copy())
            jMb = pd.oMi[b + 1].inverse() * oMb
            base = pin.Inertia.Random()
            p0 = base.toDynamicParameters()
            T = np.stack([(jMb.act(pin.Inertia.FromDynamicParameters(p0 + e)).toDynamicParameters()
                           - jMb.act(base).toDynamicParameters()) for e in np.eye(10) * 0.5], axis=1) / 0.5
            np.testing.assert_allclose(ours[:, 10 * b:10 * b + 10], Yp[:, 10 * b:10 * b + 10] @ T, rtol=0, atol=1e-9,
                                       err_msg=f"body {b}, state {i}")
        # and the product: Pinocchio's regressor times its own parameters is our inverse dynamics less the armature
        pi = np.concatenate([pm.inertias[j].toDynamicParameters() for j in range(1, pm.njoints)])
        arm = np.asarray(model.tree.armature)
        np.testing.assert_allclose(Yp @ pi + arm * a, pin.rnea(pm, pd, q, v, a), atol=1e-10)
        np.testing.assert_allclose(ours @ np.asarray(model.inertial_parameters()), pin.rnea(pm, pd, q, v, a), atol=1e-10)


@pytest.mark.slow
def test_mjcf_with_inertial_parameters_is_the_model_with_other_masses():
    trb = _rigid_body_fixtures()
    xml = trb.MODELS["branch"]
    nominal, heavy = npc.models.from_mjcf(xml), npc.models.from_mjcf(_heavier(xml, 1.5))
    theta = heavy.inertial_parameters()
    other = nominal.with_inertial_parameters(theta)
    np.testing.assert_allclose(other.body_mass, heavy.body_mass, rtol=1e-14)
    Q, V, A, W = _mjcf_states(nominal.dim, 3, count=4)

    @jax.jit
    def terms(Q, V, A, W):
        def one(q, v, a, w):
            tau_h, acc_h = heavy.computed_torque_dynamics(q, v, a, w, 0.1 * a)
            tau_o, acc_o = other.computed_torque_dynamics(q, v, a, w, 0.1 * a)
            return dict(Yth=nominal.regressor(q, v, a, w) @ theta,
                        ID_h=tau_h - 0.1 * a + heavy.passive_outside_regressor(q, w) - heavy.passive(q, w),
                        FD=other.forward_dynamics(q, v, a) - heavy.forward_dynamics(q, v, a), ct=(tau_o - tau_h, acc_o - acc_h))

        return jax.vmap(one)(Q, V, A, W)

    out = terms(Q, V, A, W)
    np.testing.assert_allclose(out["Yth"], out["ID_h"], atol=1e-10)  # nominal Y, heavy theta: heavy's torque
    np.testing.assert_allclose(out["FD"], 0, atol=1e-9)  # theta's model is the heavy model
    for x in out["ct"]:
        np.testing.assert_allclose(x, 0, atol=1e-9)
    # with_body_mass on a model with theta set scales each body's ten parameters
    again = other.with_body_mass(nominal.body_mass)
    np.testing.assert_allclose(again.inertial_parameters(), nominal.inertial_parameters(), rtol=1e-12, atol=1e-15)
    assert other.mass_upper_bound() is None
    with pytest.raises(npc.models.MJCFError, match="with_inertial_parameters"):
        other.require_mjx()


@pytest.mark.slow
def test_mjcf_regressor_columns_are_jacobians_through_traced_theta():
    """``jacfwd`` of ``with_inertial_parameters(theta).inverse_dynamics`` (theta traced) is ``Y``; and
    ``grad`` of a scalar of ``Y`` in ``q`` against central differences; per-agent ``(N, p)``."""
    trb = _rigid_body_fixtures()
    model = npc.models.from_mjcf(trb.MODELS["chain2"])
    theta = model.inertial_parameters()
    q, v, a, w = (x[0] for x in _mjcf_states(model.dim, 5, count=1))

    @jax.jit
    def both(th, q):
        J = jax.jacfwd(lambda t: model.with_inertial_parameters(t).inverse_dynamics(q, v, a, w))(th)
        f = lambda q: jnp.sum(jnp.sin(model.regressor(q, v, a, w)))  # noqa: E731
        return J, model.regressor(q, v, a, w), jax.grad(f)(q)

    J, Y, g = both(theta, q)
    np.testing.assert_allclose(J, Y, atol=1e-11)
    h = 1e-6
    fd = [(np.sin(both(theta, q + h * e)[1]).sum() - np.sin(both(theta, q - h * e)[1]).sum()) / (2 * h)
          for e in jnp.eye(model.dim)]
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)
    per = model.with_body_mass(jnp.stack([model.body_mass, 2 * model.body_mass]))
    th2 = per.inertial_parameters()
    assert th2.shape == (2, theta.shape[0])
    np.testing.assert_allclose(th2[1, 0::10][:2], 2 * model.body_mass)
    set2 = model.with_inertial_parameters(th2)
    np.testing.assert_allclose(set2.agent(1).inertial_parameters(), th2[1])


def test_mjx_backend_regressor_is_the_kernels_and_refuses_new_parameters():
    from pathlib import Path

    path = str(Path(__file__).resolve().parent.parent / "examples" / "two_link_arm.xml")
    mjx_model, tree_model = npc.models.from_mjcf(path, backend="mjx"), npc.models.from_mjcf(path)
    q, v, a, w = (x[0] for x in _mjcf_states(2, 9, count=1))
    np.testing.assert_allclose(mjx_model.regressor(q, v, a, w), tree_model.regressor(q, v, a, w), rtol=0, atol=0)
    with pytest.raises(NotImplementedError, match="backend='tree'"):
        mjx_model.with_inertial_parameters(mjx_model.inertial_parameters())


def test_lagrangian_model_with_declared_linear_parameters():
    """Energies linear in params: theta = params flattened, Y = the exact Jacobian; against a
    closed form (a cart-pole-like 2-dof system) and against the model rebuilt with other params."""

    def T(q, v, p):
        m11 = p["a"][0] + p["a"][1]
        m12 = p["a"][1] * jnp.cos(q[1])
        return 0.5 * (m11 * v[0] ** 2 + 2 * m12 * v[0] * v[1] + p["J"] * v[1] ** 2)

    def P(q, p):
        return -p["a"][1] * 9.81 * jnp.cos(q[1])

    params = {"a": jnp.array([1.5, 0.4]), "J": jnp.array(0.3)}
    model = npc.models.from_lagrangian(T, P, 2, params=params, linear_params=True)
    assert model.inertial_parameter_names() == ("params['J']", "params['a'][0]", "params['a'][1]")
    theta = model.inertial_parameters()
    np.testing.assert_allclose(theta, [0.3, 1.5, 0.4])
    terms = jax.jit(jax.vmap(lambda q, v, a, w: (model.regressor(q, v, a, w), model.inverse_dynamics(q, v, a, w),
                                                 model.with_inertial_parameters(2 * theta).inverse_dynamics(q, v, a, w))))
    Q, V, A, W = (jnp.stack(x) for x in zip(*_states(2, 8, 3)))
    Y, ID, ID2 = terms(Q, V, A, W)
    np.testing.assert_allclose(Y @ theta, ID, atol=1e-10)
    np.testing.assert_allclose(Y @ (2 * theta), ID2, atol=1e-10)
    # closed form: M = [[a0 + a1, a1 c], [a1 c, J]], C w = [-a1 s v1 w1, 0], g = [0, a1 g s]
    c, s = jnp.cos(Q[:, 1]), jnp.sin(Q[:, 1])
    z = jnp.zeros_like(c)
    Yc = jnp.stack([jnp.stack([z, A[:, 0], A[:, 0] + c * A[:, 1] - s * V[:, 1] * W[:, 1]], -1),
                    jnp.stack([A[:, 1], z, c * A[:, 0] + 9.81 * s], -1)], -2)
    np.testing.assert_allclose(Y, Yc, atol=1e-12)
    with pytest.raises(ValueError, match="not linear in params"):
        npc.models.from_lagrangian(lambda q, v, p: 0.5 * p["l"] ** 2 * v @ v, None, 1, params={"l": 1.2}, linear_params=True)
