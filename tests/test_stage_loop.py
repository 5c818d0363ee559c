"""RK4's four stages as one loop (``RK4(stage_loop=True)``, chosen by default for large fields in
small batches) and the rollout's one copy of the field: the same numbers as the unrolled stages,
and the saved torque and storage equal to the law's and the storage function's own evaluations at
the saved states (what the rollout now takes from its first step and computes after the loop)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import netpbc as npc
from netpbc import rk4, steppers
from netpbc.state import State


def _arm_ring(N=3):
    arm = npc.models.TwoLinkArm(m1=np.linspace(0.9, 1.3, N), m2=np.linspace(0.7, 1.1, N))
    law = npc.controllers.SlotineLiSync(Pi=2.0, K=4.0, Delta=1.5)
    ref = npc.reference.Sinusoid(amplitude=0.3, omega=3.0, offset=0.2)  # a time-varying stage time
    return npc.Network(npc.Graph.ring(N), arm, law, ref)


def _initial(net, B, seed=0):
    rng = np.random.default_rng(seed)
    N, n = net.num_agents, net.dim
    return rng.uniform(-0.6, 0.6, (B, N, n)), rng.uniform(-0.4, 0.4, (B, N, n))


@pytest.mark.parametrize("B", [1, 3])
def test_stage_loop_gives_the_unrolled_trajectory(B):
    net = _arm_ring()
    q0, v0 = _initial(net, B)
    opts = dict(t_final=0.6, dt=2e-3, save_every=15, check_dt="off")
    loop = npc.simulate(net, q0, v0, method=steppers.RK4(stage_loop=True), **opts)
    flat = npc.simulate(net, q0, v0, method=steppers.RK4(stage_loop=False), **opts)
    for name in ("q", "v", "tau", "storage"):
        a, b = np.asarray(getattr(loop, name)), np.asarray(getattr(flat, name))
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13 * np.max(np.abs(b)), err_msg=name)


def test_saved_torque_and_storage_are_the_laws_at_the_saved_states():
    """tau at a block start comes from the block's first step (carried through the loop) and the
    storage from a pass after it: both equal the network's own functions at the saved (t, x)."""
    net = _arm_ring()
    q0, v0 = _initial(net, 2, seed=1)
    r = npc.simulate(net, q0, v0, t_final=0.5, dt=1e-3, save_every=20, check_dt="off")
    q, v, t = np.asarray(r.q), np.asarray(r.v), np.asarray(r.t)  # (B, T, N, n), (T,)
    for k in (0, 7, q.shape[1] - 1):
        x = State(jnp.asarray(np.moveaxis(q[:, k], 0, -1)), jnp.asarray(np.moveaxis(v[:, k], 0, -1)), None)
        tau = np.moveaxis(np.asarray(net.applied_torque(t[k], x)), -1, 0)
        S = np.asarray(net.storage(t[k], x))
        np.testing.assert_allclose(np.asarray(r.tau)[:, k], tau, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(r.storage)[:, k], S, rtol=1e-12, atol=1e-14)


@pytest.mark.slow
def test_stage_loop_gradient_equals_the_unrolled_gradient():
    """Reverse mode through the stage loop (inside the per-step remat) is the unrolled stages'."""
    net = _arm_ring(N=2)
    q0, v0 = _initial(net, 2, seed=2)

    def loss(K, loop):
        r = npc.simulate(net.replace(K=K), q0, v0, t_final=0.2, dt=2e-3, save_every=10, check_dt="off",
                         method=steppers.RK4(stage_loop=loop))
        return jnp.sum(r.q[:, -1] ** 2) + jnp.sum(r.storage[:, -1])

    g_loop = jax.grad(loss)(jnp.asarray(4.0), True)
    g_flat = jax.grad(loss)(jnp.asarray(4.0), False)
    assert np.isfinite(g_loop) and abs(g_loop) > 0
    np.testing.assert_allclose(g_loop, g_flat, rtol=1e-11)


def test_the_default_loops_the_stages_of_large_fields_in_small_batches():
    """``RK4()`` asks the field's size: point masses (tens of equations) keep the unrolled stages,
    a 7-joint MJCF arm (well over a thousand) gets the loop."""
    pm = npc.Network(npc.Graph.ring(4), npc.models.PointMass(mass=np.ones(4)), npc.controllers.ArtificialSpring(), 0.3)
    x = State(jnp.zeros((4, 1, 2)), jnp.zeros((4, 1, 2)), jnp.zeros((4, 1, 2)))
    assert steppers.field_size(pm, 0.0, x) < steppers.STAGE_LOOP_EQNS
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import rigid_body as rb

    arm = npc.models.from_mjcf(rb.iiwa14(), warn_constraints=False)
    net = npc.Network(npc.Graph.ring(2), arm, npc.controllers.SlotineLiSync(K=npc.gains.InertiaScaled(12.0)), 0.2)
    xa = State(jnp.zeros((2, 7, 1)), jnp.zeros((2, 7, 1)), None)
    assert steppers.field_size(net, 0.0, xa) > steppers.STAGE_LOOP_EQNS
    assert steppers.loops_stages(net, 0.0, xa) and not steppers.loops_stages(pm, 0.0, x)
    big = rk4.STAGE_LOOP_MAX_BATCH + 1  # a large batch: the run dominates, the stages stay unrolled
    assert not steppers.loops_stages(net, 0.0, State(jnp.zeros((2, 7, big)), jnp.zeros((2, 7, big)), None))
