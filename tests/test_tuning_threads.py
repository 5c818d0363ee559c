"""The tuning batch split over threads (``tuning.Rollout(threads=...)``, ``cost_and_grad(threads=)``):
each thread runs the one compiled gradient program on an equal share of the samples, with the
batch's divisor, and the shares' costs, gradients and torque statistics add up to the one-thread
call's, for the mean cost, the torque-limit penalty and the CVaR over model draws (whose gradient
is taken through the risk measure on the summed per-draw costs)."""

import jax.numpy as jnp
import numpy as np
import pytest

import netpbc as npc
import tuning
from tuning import compiled

SHAPE = dict(t_final=0.3, dt=5e-3, save_every=2)


def _net(N=4):
    return npc.Network(npc.Graph.ring(N), npc.models.PointMass(mass=np.linspace(0.6, 1.4, N)),
                       npc.controllers.ArtificialSpring(Pi=2.0, K=3.0, K_zeta=1.5), 0.3)


def _batch(B, N=4, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (B, N, 1)), rng.uniform(-0.5, 0.5, (B, N, 1))


@pytest.mark.parametrize("grad_mode", ["forward", "reverse"])
def test_shares_add_up_to_the_one_thread_cost_and_gradient(grad_mode):
    net = _net()
    q0, v0 = _batch(6)
    J1, g1 = tuning.cost_and_grad(net, q0, v0, **SHAPE, grad_mode=grad_mode, threads=1)
    for k in (2, 3):
        Jk, gk = tuning.cost_and_grad(net, q0, v0, **SHAPE, grad_mode=grad_mode, threads=k)
        assert Jk == pytest.approx(J1, rel=1e-13)
        for name in g1:
            np.testing.assert_allclose(gk[name], g1[name], rtol=1e-11, atol=1e-14 * abs(J1), err_msg=(k, name))


def test_shares_add_up_with_the_torque_penalty_and_torque_statistics():
    net = _net()
    q0, v0 = _batch(4, seed=1)
    q0, v0, z0 = (jnp.asarray(a) if a is not None else None for a in tuning.objectives.flatten_batch(net, q0, v0, None))
    gains = {k: jnp.asarray(net.controller.gains[k]) for k in ("Pi", "K")}
    torque = {"threshold": jnp.full((4, 1), 0.8), "weight": jnp.asarray(3.0)}
    args = (gains, net, q0, v0, z0, jnp.asarray(SHAPE["dt"]), jnp.asarray(2.0), jnp.asarray(1e-2))
    kw = dict(num_steps=60, save_every=2, objective="storage", forward=True, torque=torque)
    J1, g1, a1 = compiled._value_and_grad(*args, threads=1, **kw)
    J2, g2, a2 = compiled._value_and_grad(*args, threads=2, **kw)
    assert float(J2) == pytest.approx(float(J1), rel=1e-13)
    penalty_free = compiled._value_and_grad(*args, threads=1, **dict(kw, torque=None))[0]
    assert float(J1) > float(penalty_free) * 1.01  # the penalty is active, so its sum over shares is tested
    for name in g1:
        np.testing.assert_allclose(g2[name], g1[name], rtol=1e-11)
    for i in range(3):  # effort, S0, status per sample, joined in order
        np.testing.assert_allclose(np.asarray(a2[i]), np.asarray(a1[i]), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(a2[4][0]), np.asarray(a1[4][0]), rtol=1e-14)  # peak |tau|
    np.testing.assert_allclose(np.asarray(a2[4][1]), np.asarray(a1[4][1]), rtol=1e-12)  # mean square


def test_cvar_over_draws_split_over_threads():
    net = _net()
    q0, v0 = _batch(4, seed=2)
    dr = tuning.sample_models(net.model, 4, 5, seed=0, scale={"m": 0.3})
    kw = dict(**SHAPE, draws=dr, risk="cvar", alpha=0.4, grad_mode="forward")
    J1, g1 = tuning.cost_and_grad(net, q0, v0, **kw, threads=1)
    J2, g2 = tuning.cost_and_grad(net, q0, v0, **kw, threads=2)
    assert J2 == pytest.approx(J1, rel=1e-13)
    for name in g1:
        np.testing.assert_allclose(g2[name], g1[name], rtol=1e-11)
    # reverse mode has no per-draw Jacobians: one thread, whatever is asked
    assert compiled.tuning_threads(net, q0, dr, forward=False, threads=2) == 1


def test_tune_with_threads_takes_the_one_thread_steps():
    net = _net()
    q0, v0 = _batch(4, seed=3)
    runs = [tuning.tune(net, q0, v0, t_final=SHAPE["t_final"], dt=SHAPE["dt"], steps=3, progress=False,
                        rollout=tuning.Rollout(refine=False, threads=k, save_every=SHAPE["save_every"])) for k in (1, 2)]
    for name in runs[0].gains:
        np.testing.assert_allclose(runs[1].gains[name], runs[0].gains[name], rtol=1e-10)
    assert len(runs[0].history.cost) == 4 and np.all(np.isfinite(runs[0].history.cost))
    np.testing.assert_allclose(runs[1].history.cost, runs[0].history.cost, rtol=1e-12)


def test_the_default_splits_arm_batches_not_small_point_mass_batches(monkeypatch):
    """Auto: an arm's samples (a field of thousands of equations) pay for a thread each; a small
    batch of point masses stays on one thread; a batch the cores do not divide is not split."""
    import sys
    from pathlib import Path

    import netpbc.parallel

    monkeypatch.setattr(netpbc.parallel, "default_workers", lambda: 2)
    net = _net()
    assert compiled.tuning_threads(net, np.zeros((4, 4, 1))) == 1
    assert compiled.tuning_threads(net, np.zeros((2 * netpbc.parallel.MIN_SHARE, 4, 1))) == 2
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import rigid_body as rb

    arm = npc.models.from_mjcf(rb.iiwa14(), warn_constraints=False)
    arms = npc.Network(npc.Graph.ring(2), arm, npc.controllers.SlotineLiSync(K=npc.gains.InertiaScaled(12.0)), 0.2)
    assert compiled.tuning_threads(arms, np.zeros((4, 2, 7))) == 2
    assert compiled.tuning_threads(arms, np.zeros((3, 2, 7))) == 1
    assert compiled.tuning_threads(arms, np.zeros((4, 2, 7)), threads=1) == 1
    with pytest.raises(ValueError, match="threads"):
        tuning.Rollout(threads=0)
