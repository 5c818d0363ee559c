"""The pure core: jit, grad and vmap of ``simulate`` at every batch size and for every stepper,
gradients against central finite differences on the nonlinear path, and which changes recompile.

References: central finite differences of the same (plain, un-jitted) cost for gradients; a
plain call for jit and vmap; ``netpbc.trace_count()`` for recompilation.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import netpbc as npc
from netpbc import steppers

ROOT = Path(__file__).resolve().parent.parent
ARM = dict(m1=np.array([2.0, 1.5, 2.5]), m2=np.array([1.5, 2.0, 1.8]), lc1=0.5, lc2=0.5, I1=0.4,
           I2=np.array([0.4, 0.5, 0.3]))
STEPS, DT = 8, 0.02  # small horizons: compile time dominates


def arm_net(K=3.0):
    return npc.Network(npc.Graph.ring(3), npc.models.TwoLinkArm(**ARM),
                       npc.controllers.BacksteppingSync(Pi=2.0, Delta=1.0, K=K), npc.reference.Sinusoid(0.4, 1.5))


def arm_ics(B, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.6, 0.6, (B, 3, 2)), rng.uniform(-0.5, 0.5, (B, 3, 2))


def _cost(net, q0, v0, K, method):
    if method == "tsit5-per-sample":  # the adaptive stepper, one solve per sample
        import diffrax

        method = steppers.Diffrax(diffrax.Tsit5(), 1e-11, 1e-11, per_sample=True)
    if isinstance(method, str) and method in ("tsit5", "dopri5", "dopri8"):
        method = getattr(steppers, method.capitalize())(rtol=1e-11, atol=1e-11)
    tr = npc.simulate(net.replace(K=K), q0, v0, dt=DT, num_steps=STEPS, save_every=STEPS // 2, method=method,
                      check_dt="off")
    return jnp.mean(jnp.sum(tr.q[..., -1, :, :] ** 2, axis=(-1, -2))) + jnp.mean(tr.storage)


def _fd(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


@pytest.mark.parametrize("B, method", [(1, "rk4"), (300, "rk4"), (128, "tsit5-per-sample")])
@pytest.mark.slow
def test_grad_through_simulate_equals_finite_differences(B, method):
    """jax.jit(jax.grad) of a rollout cost of a ring of two-link arms w.r.t. the gain K, at batch
    sizes 1 and 300 (the plain call at 300 runs in two threads of 150, the second padded; a
    traced call in one program: threads inside simulate once raised UnexpectedTracerError),
    equals central differences of the plain cost; the jitted value equals the plain one. The
    adaptive case solves per sample (the shared-step solve under jit is the same driver plus a
    lax.cond, exercised by test_jit_of_a_shared_step_adaptive_solve_with_a_failing_sample)."""
    net = arm_net()
    q0, v0 = arm_ics(B)
    f = lambda K: _cost(net, q0, v0, K, method)  # noqa: E731
    K0 = 3.0
    val, g = jax.jit(jax.value_and_grad(f))(K0)
    plain = float(f(K0))
    np.testing.assert_allclose(float(val), plain, rtol=1e-13)
    fd = _fd(lambda k: float(f(k)), K0, 1e-4)
    np.testing.assert_allclose(float(g), fd, rtol=2e-6 if method == "rk4" else 1e-5)
    assert abs(float(g)) > 1e-4


@pytest.mark.slow
def test_jit_of_a_shared_step_adaptive_solve_with_a_failing_sample():
    """Under jit the re-solve of a failed shared-step solve is a lax.cond inside the program: the
    jitted call gives the plain call's numbers, the failing sample flagged alone."""
    net = npc.Network(npc.Graph.ring(3), npc.models.Pendulum(), npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=12.0), 0.0)
    q0 = np.array([[[0.1], [0.2], [0.3]], [[0.2], [0.1], [-0.1]], [[0.3], [0.0], [0.1]]])
    v0 = np.zeros_like(q0)
    v0[2, 0, 0] = 300.0  # needs many more steps than the budget allows
    run = lambda q: npc.simulate(net, q, v0, t_final=1.0, dt=0.1, save_every=1,  # noqa: E731
                                 method=steppers.Tsit5(rtol=1e-8, atol=1e-8, max_steps=65))
    plain = run(q0)
    jitted = jax.jit(run)(q0)
    assert list(np.asarray(plain.status)) == [0, 0, 1] and list(np.asarray(jitted.status)) == [0, 0, 1]
    np.testing.assert_array_equal(np.asarray(jitted.q), np.asarray(plain.q))


@pytest.mark.slow
def test_vmap_over_gains_masses_and_initial_states_equals_a_loop():
    """jax.vmap of simulate over gains, a model parameter (pendulum masses) and the initial
    state (and of its gradient) gives the numbers of one plain call per value."""
    net = npc.Network(npc.Graph.ring(3), npc.models.Pendulum(mass=np.ones(3)),
                      npc.controllers.BacksteppingSync(Pi=2.0, Delta=1.0, K=3.0), npc.reference.Sinusoid(0.4, 1.5))
    q0, v0 = arm_ics(2)
    q0, v0 = q0[..., :1], v0[..., :1]
    Ks = jnp.array([2.0, 3.0, 4.5])
    m1s = jnp.array([[2.0, 1.5, 2.5], [1.0, 1.2, 3.0], [2.2, 2.2, 2.2]])
    q0s = jnp.stack([q0, 0.5 * q0, -q0])

    def run(K, m1, q):
        n = net.replace(K=K, model=npc.models.Pendulum(mass=m1))
        return npc.simulate(n, q, v0, dt=DT, num_steps=STEPS, save_every=STEPS, check_dt="off").q

    batched = jax.vmap(run)(Ks, m1s, q0s)
    for j in range(3):
        np.testing.assert_allclose(np.asarray(batched[j]), np.asarray(run(Ks[j], m1s[j], q0s[j])), rtol=0, atol=1e-13)
    grads = jax.vmap(jax.grad(lambda K, q: jnp.sum(run(K, m1s[0], q)[..., -1, :, :] ** 2)))(Ks, q0s)
    for j in range(3):
        one = jax.grad(lambda K: jnp.sum(run(K, m1s[0], q0s[j])[..., -1, :, :] ** 2))(Ks[j])
        np.testing.assert_allclose(float(grads[j]), float(one), rtol=1e-12)


@pytest.mark.parametrize("stepper", [steppers.TransitionMatrix(), steppers.Exact(), steppers.RK4()],
                         ids=lambda s: s.name)
@pytest.mark.slow
def test_jit_and_grad_of_every_linear_stepper(stepper):
    """Point masses (affine closed loop) at a batch of 128: jit equals the plain call and grad
    w.r.t. a per-agent gain equals central differences, for each stepper."""
    net = npc.Network(npc.Graph.ring(4), npc.models.PointMass(mass=np.array([1.0, 1.5, 0.7, 1.2]), dim=1),
                      npc.controllers.ArtificialSpring(Pi=3.5, K=12.0, K_zeta=5.0), 0.36)
    rng = np.random.default_rng(1)
    q0, v0 = rng.uniform(-1, 1, (128, 4, 1)), rng.uniform(-0.5, 0.5, (128, 4, 1))

    def f(Pi):
        tr = npc.simulate(net.replace(Pi=Pi), q0, v0, dt=0.01, num_steps=20, save_every=10, method=stepper)
        return jnp.mean(tr.storage)

    Pi0 = np.array([3.5, 2.0, 4.0, 3.0])
    val, g = jax.jit(jax.value_and_grad(f))(Pi0)
    np.testing.assert_allclose(float(val), float(f(Pi0)), rtol=1e-13)
    for i in range(4):
        e = np.zeros(4)
        e[i] = 1e-5
        np.testing.assert_allclose(float(g[i]), _fd(lambda x: float(f(Pi0 + x * e / 1e-5)), 0.0, 1e-5), rtol=1e-7)


@pytest.mark.slow
def test_what_recompiles():
    """Values (gain values, masses, dt, q0, tolerances) reuse the compiled rollout; sizes (N,
    batch), the step count and the stepper recompile it."""
    net = npc.Network(npc.Graph.ring(4), npc.models.Pendulum(mass=np.ones(4)),
                      npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=12.0), 0.1)
    q0 = np.array([[0.1], [0.4], [-0.2], [0.3]])

    def run(n=net, q=q0, dt=1e-2, steps=10, method="rk4", **kw):
        return npc.simulate(n, q, 0 * q, dt=dt, num_steps=steps, save_every=5, method=method, check_dt="off", **kw)

    run()
    run(method="tsit5")
    count = npc.trace_count()
    run(net.replace(K=20.0, Pi=1.0))
    run(net.replace(model=npc.models.Pendulum(mass=np.array([1.0, 2.0, 1.5, 0.5]))))
    run(dt=2e-3)
    run(q=-q0)
    run(method=npc.steppers.Tsit5(rtol=1e-6, atol=1e-6))  # tolerances are traced leaves of the stepper
    assert npc.trace_count() == count
    changes = [
        lambda: run(steps=20),  # step count
        lambda: run(q=np.stack([q0, q0])),  # batch
        lambda: run(npc.Network(npc.Graph.ring(5), npc.models.Pendulum(mass=np.ones(5)), net.controller, 0.1),
                    q=np.zeros((5, 1))),  # N
        lambda: run(method="dopri5"),  # stepper
    ]
    for change in changes:
        before = npc.trace_count()
        change()
        assert npc.trace_count() > before


@pytest.mark.slow
def test_threaded_executor_equals_one_call():
    """netpbc.executors.simulate_threaded: an odd batch over 2 threads (shares padded to one size)
    gives the plain call's trajectory, edge states and status bit for bit, in one compilation."""
    import netpbc.executors as par

    net = npc.Network(npc.Graph.ring(3), npc.models.Pendulum(), npc.controllers.ArtificialSpring(), 0.1)
    rng = np.random.default_rng(1)
    q0 = rng.uniform(-1, 1, (11, 3, 1))  # (a batch no other test uses: its shares' program is new here)
    v0 = rng.uniform(-1, 1, (11, 3, 1))
    a = npc.simulate(net, q0, v0, t_final=0.2, dt=1e-2, save_every=5)
    before = npc.trace_count()
    b = par.simulate_threaded(net, q0, v0, t_final=0.2, dt=1e-2, save_every=5, workers=2)
    assert npc.trace_count() - before == 1  # both threads share the shape (6 samples each)
    for name in ("q", "v", "zeta", "tau", "storage", "status"):
        np.testing.assert_array_equal(np.asarray(getattr(b, name)), np.asarray(getattr(a, name)), err_msg=name)
    np.testing.assert_array_equal(np.asarray(b.t), np.asarray(a.t))
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        par.simulate_threaded(net, q0, v0, t_final=0.2, dt=1e-2, workers=0)
    noisy = net.replace(effects=(npc.effects.MeasurementNoise(q_std=0.01, v_std=0.0),))
    with pytest.raises(ValueError, match="random effects"):
        par.simulate_threaded(noisy, q0, v0, t_final=0.2, dt=1e-2, workers=2, key=jax.random.key(0))


@pytest.mark.slow
def test_sub_batches_give_the_one_call_numbers():
    """Execution(sub_batch=): the batch in sub-batches inside the one program (lax.map; the last one
    padded) gives the plain call's numbers, under grad too; simulate_threaded's default runs each
    share of more than SUB_BATCH samples in sub-batches, with the plain call's trajectory; a
    shared-step solve and a bad value are refused by name."""
    import netpbc.executors as par
    from netpbc.parallel import SUB_BATCH, Execution
    from netpbc.simulation import simulate_with

    net = npc.Network(npc.Graph.ring(3), npc.models.Pendulum(), npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=12.0), 0.1)
    q0 = np.random.default_rng(0).uniform(-1, 1, (7, 3, 1))
    kw = dict(t_final=0.2, dt=1e-2, save_every=5)
    a = simulate_with(Execution(sub_batch=0), net, q0, 0 * q0, **kw)
    b = simulate_with(Execution(sub_batch=3), net, q0, 0 * q0, **kw)  # 3 + 3 + (1 + 2 copies of sample 0)
    for name in ("q", "v", "tau", "storage", "status", "failure_time"):
        np.testing.assert_array_equal(np.asarray(getattr(b, name)), np.asarray(getattr(a, name)), err_msg=name)

    def cost(K, sub):
        return simulate_with(Execution(sub_batch=sub), net.replace(K=K), q0, 0 * q0, **kw).storage[:, -1].sum()

    np.testing.assert_allclose(float(jax.grad(cost)(12.0, 3)), float(jax.grad(cost)(12.0, 0)), rtol=1e-13)
    pm = npc.Network(npc.Graph.ring(4), npc.models.PointMass(dim=1), npc.controllers.ArtificialSpring(), 0.2)
    qb = np.random.default_rng(1).uniform(-1, 1, (2 * SUB_BATCH + 10, 4, 1))  # shares of SUB_BATCH + 5
    c = npc.simulate(pm, qb, 0 * qb, method=npc.steppers.RK4(), **kw)
    d = par.simulate_threaded(pm, qb, 0 * qb, method=npc.steppers.RK4(), workers=2, **kw)
    np.testing.assert_array_equal(np.asarray(d.q), np.asarray(c.q))
    with pytest.raises(ValueError, match="does not act on each sample alone"):
        simulate_with(Execution(sub_batch=3), net, q0, 0 * q0, method="tsit5", **kw)
    with pytest.raises(ValueError, match="sub_batch must be None or an integer"):
        Execution(sub_batch=-1)
    with pytest.raises(ValueError, match="unknown option"):
        simulate_with(Execution(), net, q0, 0 * q0, sub_batch=3, **kw)
    with pytest.raises(TypeError, match="sub_batch"):
        npc.simulate(net, q0, 0 * q0, sub_batch=3, **kw)


@pytest.mark.slow
def test_process_pool_equals_one_call():
    """netpbc.executors.ProcessPool: an odd batch of an edge-state law over 2 worker processes
    (fresh Pythons, single-threaded XLA, the parent's float64) gives the plain call's trajectory
    and status bit for bit; a second call reuses the workers' compiled rollout; a worker's
    validation error reaches the caller; random effects are refused."""
    import netpbc.executors as par

    net = npc.Network(npc.Graph.ring(3), npc.models.Pendulum(), npc.controllers.ArtificialSpring(), 0.1)
    rng = np.random.default_rng(2)
    q0 = rng.uniform(-1, 1, (5, 3, 1))
    v0 = rng.uniform(-1, 1, (5, 3, 1))
    a = npc.simulate(net, q0, v0, t_final=0.2, dt=1e-2, save_every=5)
    with par.ProcessPool(2) as pool:
        b = pool.simulate(net, q0, v0, t_final=0.2, dt=1e-2, save_every=5)
        c = pool.simulate(net.replace(K=2.0), q0, v0, t_final=0.2, dt=1e-2, save_every=5)
        with pytest.raises(ValueError, match="t_final"):
            pool.simulate(net, q0, v0, t_final=-1.0, dt=1e-2)
        noisy = net.replace(effects=(npc.effects.MeasurementNoise(q_std=0.01, v_std=0.0),))
        with pytest.raises(ValueError, match="random effects"):
            pool.simulate(noisy, q0, v0, t_final=0.2, dt=1e-2, key=jax.random.key(0))
    assert b.q.dtype == np.float64
    for name in ("q", "v", "zeta", "tau", "storage", "status"):
        np.testing.assert_array_equal(np.asarray(getattr(b, name)), np.asarray(getattr(a, name)), err_msg=name)
    ref = npc.simulate(net.replace(K=2.0), q0, v0, t_final=0.2, dt=1e-2, save_every=5)
    np.testing.assert_array_equal(np.asarray(c.q), np.asarray(ref.q))
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        par.ProcessPool(0)


@pytest.mark.slow
def test_sharded_over_cpu_devices_equals_one_device():
    """netpbc.parallel: in a process given two CPU devices (use_cpu_devices before JAX starts),
    simulate_sharded of an odd batch equals the plain call sample by sample; with
    ``shard="per_device"`` a shared-step tsit5 solve runs one solve per device."""
    code = textwrap.dedent("""
        import sys
        import netpbc.parallel as par
        import netpbc.executors as ex
        par.use_cpu_devices(2)
        import jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        import netpbc as npc
        assert jax.device_count() == 2
        net = npc.Network(npc.Graph.ring(3), npc.models.Pendulum(), npc.controllers.SlotineLiSync(Pi=3.5, Delta=1.0, K=12.0), 0.1)
        rng = np.random.default_rng(0)
        q0 = rng.uniform(-1, 1, (7, 3, 1))
        from netpbc.simulation import simulate_with
        one = par.Execution(shard=False)
        a = simulate_with(one, net, q0, 0 * q0, t_final=0.2, dt=1e-2, save_every=5)
        b = ex.simulate_sharded(net, q0, 0 * q0, t_final=0.2, dt=1e-2, save_every=5)
        assert b.q.shape == a.q.shape, (a.q.shape, b.q.shape)
        print(float(np.abs(np.asarray(a.q) - np.asarray(b.q)).max()))
        # a shared-step solve, one per device: within the tolerance of the one-device solve, and
        # device 0's share (samples 0-3 of 7, padded to 8) is exactly the solve of those samples alone
        tol = dict(method=npc.steppers.Tsit5(rtol=1e-9, atol=1e-9), t_final=0.2, dt=1e-2, save_every=5)
        c = ex.simulate_sharded(net, q0, 0 * q0, shard="per_device", **tol)
        d = simulate_with(one, net, q0, 0 * q0, **tol)
        e = simulate_with(one, net, q0[:4], 0 * q0[:4], **tol)
        print(float(np.abs(np.asarray(c.q) - np.asarray(d.q)).max()), float(np.abs(np.asarray(c.q)[:4] - np.asarray(e.q)).max()))
        for bad in ("yes", 2):
            try:
                par.Execution(shard=bad)
            except ValueError as err:
                print("bad shard:", "'per_device'" in str(err))
        try:
            par.use_cpu_devices(3)
        except RuntimeError as err:
            print("refused:", "already initialised" in str(err))
    """)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("XLA_FLAGS", None)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.strip().splitlines()
    assert float(lines[0]) <= 1e-14
    to_one_device, share_alone = map(float, lines[1].split())
    assert 0 < to_one_device <= 1e-7 and share_alone <= 1e-14, lines[1]
    assert lines[2:4] == ["bad shard: True"] * 2
    assert lines[4] == "refused: True"
