"""Every core by default, still pure (issue 25 item 4), and worker processes that inherit the
compilation-cache setting (issue 26).

A plain ``simulate`` of a concrete batch splits it over threads (``netpbc.parallel``); every
test compares with the one-thread call (``Execution(threads=1)``) sample by sample, bit for bit
or to 1e-13, for batches that the threads do not divide, B = 1, and effects that draw random
numbers; under ``jit``/``grad``/``vmap`` nothing is split, and the numbers are the plain call's
(gradients against central differences)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import netpbc as npc
import netpbc.parallel as par
from netpbc import _procworker, compile_cache
from netpbc.parallel import Execution
from netpbc.simulation import simulate_with

FIELDS = ("q", "v", "zeta", "tau", "storage", "status", "failure_time")
KW = dict(t_final=0.2, dt=1e-2, save_every=5)


def spring_net(effects=()):
    return npc.Network(npc.Graph.ring(3), npc.models.Pendulum(), npc.controllers.ArtificialSpring(), 0.1,
                       effects=effects)


def states(B, seed=1):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (B, 3, 1)), rng.uniform(-1, 1, (B, 3, 1))


def assert_same(a, b, tol=0.0):
    assert a.batch_shape == b.batch_shape
    for name in FIELDS:
        if getattr(a, name) is None or getattr(b, name) is None:
            assert getattr(a, name) is None and getattr(b, name) is None, name
            continue
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.shape == y.shape, name
        if tol:
            np.testing.assert_allclose(x, y, rtol=0, atol=tol, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)
    np.testing.assert_allclose(np.asarray(a.t), np.asarray(b.t), rtol=0, atol=tol)
    assert (a.monitors is None) == (b.monitors is None)
    for k in (a.monitors or {}):
        np.testing.assert_array_equal(np.asarray(a.monitors[k]), np.asarray(b.monitors[k]), err_msg=k)


@pytest.fixture
def splits(monkeypatch):
    """Count the threaded runs; every batch of two samples or more is split by the default."""
    calls = []
    real = par.run_threaded

    def spy(*args):
        out = real(*args)
        calls.append(args[-1] if out is not None else 0)
        return out

    monkeypatch.setattr(par, "run_threaded", spy)
    monkeypatch.setattr(par, "MIN_SHARE", 1)
    monkeypatch.setattr(par, "default_workers", lambda: 2)
    return calls


@pytest.mark.parametrize("B", [1, 2, 7])
@pytest.mark.slow
def test_default_split_equals_one_thread(B, splits):
    """B = 1 (not split), 2 and 7 (odd: the last share padded) over two threads by default, and 7
    over three: the one-thread call's trajectory, status and saved times bit for bit."""
    net = spring_net()
    q0, v0 = states(B)
    one = simulate_with(Execution(threads=1), net, q0, v0, **KW)
    assert splits == []
    a = npc.simulate(net, q0, v0, **KW)
    assert splits == ([] if B == 1 else [2])
    assert_same(a, one)
    if B == 7:
        assert_same(simulate_with(Execution(threads=3), net, q0, v0, **KW), one)
        assert splits[-1] == 3
        single = npc.simulate(net, q0[3], v0[3], **KW)  # no batch axis: one sample
        assert single.batch_shape == () and single.q.shape == one.q.shape[1:]
        np.testing.assert_array_equal(np.asarray(single.q), np.asarray(one.q[3]))


@pytest.mark.slow
def test_random_effects_draw_the_same_numbers_split_or_not(splits):
    """Measurement noise (one stream per sample: its keys are sliced with the shares) on sampled
    data, saturated: the split gives the one-thread call's numbers and monitors."""
    net = spring_net((npc.effects.SampledData(0.02), npc.effects.MeasurementNoise(q_std=0.01, v_std=0.02),
                      npc.effects.Saturation(limit=0.5)))
    q0, v0 = states(5, seed=2)
    key = jax.random.key(3)
    one = simulate_with(Execution(threads=1), net, q0, v0, key=key, **KW)
    a = npc.simulate(net, q0, v0, key=key, **KW)
    assert splits == [2]
    assert_same(a, one)
    assert a.monitors is not None
    # and a sample's rollout is the one it has alone, whatever batch it is in (stream fold_in(key, b))
    other = npc.simulate(net, q0[::-1], v0[::-1], key=key, **KW)
    assert not np.array_equal(np.asarray(other.q[0]), np.asarray(a.q[4]))  # sample index picks the stream


@pytest.mark.slow
def test_jit_grad_vmap_through_simulate_are_not_split(splits):
    """Traced inputs run the plain pure program: jit equals the (split) plain call, grad of the
    final storage in K equals central differences, vmap over K equals a loop; no split."""
    net = npc.Network(npc.Graph.ring(3), npc.models.Pendulum(), npc.controllers.SlotineLiSync(Pi=2.0, Delta=1.0,
                                                                                             K=3.0), 0.1)
    q0, v0 = states(6)
    kw = dict(KW, check_dt="off")
    plain = npc.simulate(net, q0, v0, **kw)
    assert splits == [2]
    jitted = jax.jit(lambda q: npc.simulate(net, q, v0, **kw))(q0)
    assert_same(jitted, plain, tol=1e-13)

    def final(K):
        return npc.simulate(net.replace(K=K), q0, v0, **kw).storage[:, -1].sum()

    g = jax.grad(final)(3.0)
    h = 1e-4
    fd = (float(final(3.0 + h)) - float(final(3.0 - h))) / (2 * h)
    np.testing.assert_allclose(float(g), fd, rtol=1e-6)
    Ks = jnp.array([2.0, 3.0])
    vm = jax.vmap(final)(Ks)
    np.testing.assert_allclose(np.asarray(vm), [float(final(float(k))) for k in Ks], rtol=1e-13)
    assert splits == [2] + [2] * 4  # only the concrete calls of final (fd and the loop) were split


def test_what_is_never_split(splits):
    """A shared-step adaptive solve, an opt-out, a share already running beside others
    (cores_busy), and the default below MIN_SHARE samples per thread stay on one thread."""
    net = spring_net()
    q0, v0 = states(4)
    simulate_with(Execution(threads=1), net, q0, v0, **KW)
    simulate_with(Execution(cores_busy=True), net, q0, v0, **KW)
    assert splits == []
    from netpbc.simulation import prepare_state

    x0, _ = prepare_state(net, q0, v0, None)
    t0, dt = jnp.asarray(0.0), jnp.asarray(1e-2)
    assert par.thread_count(Execution(), npc.steppers.Tsit5(), net, x0, t0, dt) == 1  # one shared step
    assert par.thread_count(Execution(), npc.steppers.RK4(), net, x0, t0, dt) == 2
    assert par.thread_count(Execution(threads=3), npc.steppers.RK4(), net, x0, t0, dt) == 3
    par.MIN_SHARE = 3  # (restored by the fixture) 4 samples: fewer than 3 per thread on two threads
    npc.simulate(net, q0, v0, **KW)
    assert splits == []
    with pytest.raises(ValueError, match="threads must be None"):
        Execution(threads=0)


@pytest.mark.slow
def test_process_workers_inherit_the_compilation_cache_setting(tmp_path, monkeypatch):
    """ProcessPool workers use the parent's cache directory (and store what they compile there),
    or none when the parent has it off, whatever the environment says."""
    old = compile_cache.current_setting()
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "from_env"))
    try:
        compile_cache.apply_setting((str(tmp_path / "cache"), 0.0, 0))
        assert compile_cache.current_setting() == (str(tmp_path / "cache"), 0.0, 0)
        pool_on = npc.executors.ProcessPool(1)
        compile_cache.apply_setting(None)
        assert compile_cache.current_setting() is None
        pool_off = npc.executors.ProcessPool(1)
    finally:
        compile_cache.apply_setting(old)
    with pool_on, pool_off:
        on = pool_on.executor.submit(_procworker.settings).result()
        off = pool_off.executor.submit(_procworker.settings).result()
        assert on == {"x64": True, "cache_dir": str(tmp_path / "cache"), "min_compile_time": 0.0}
        assert off["cache_dir"] is None and off["x64"]
        q0, v0 = states(2)
        pool_on.simulate(spring_net(), q0, v0, **KW)
    assert compile_cache.cache_entries(tmp_path / "cache") > 0
    assert not (tmp_path / "from_env").exists()


def test_arm_batches_split_from_two_samples(monkeypatch):
    """Arms (a field of thousands of equations: every sample is milliseconds a step) split from two
    samples; point masses below MIN_SHARE samples a thread do not; the opt-out holds."""
    import sys
    from pathlib import Path

    from netpbc.simulation import prepare_state

    monkeypatch.setattr(par, "default_workers", lambda: 2)
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import rigid_body as rb

    arm = npc.models.from_mjcf(rb.iiwa14(), warn_constraints=False)
    arms = npc.Network(npc.Graph.ring(2), arm, npc.controllers.SlotineLiSync(K=npc.gains.InertiaScaled(12.0)), 0.2)
    t0, dt = jnp.asarray(0.0), jnp.asarray(1e-3)
    x3, _ = prepare_state(arms, np.zeros((3, 2, 7)), np.zeros((3, 2, 7)), None)
    assert par.heavy_samples(arms, x3, t0)
    assert par.thread_count(Execution(), npc.steppers.RK4(), arms, x3, t0, dt) == 2
    assert par.thread_count(Execution(threads=1), npc.steppers.RK4(), arms, x3, t0, dt) == 1
    x1, _ = prepare_state(arms, np.zeros((1, 2, 7)), np.zeros((1, 2, 7)), None)
    assert par.thread_count(Execution(), npc.steppers.RK4(), arms, x1, t0, dt) == 1
    net = spring_net()
    x4, _ = prepare_state(net, *states(4), None)
    assert not par.heavy_samples(net, x4, t0)
    assert par.thread_count(Execution(), npc.steppers.RK4(), net, x4, t0, dt) == 1
