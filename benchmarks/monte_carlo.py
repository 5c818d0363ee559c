"""Monte Carlo at equal accuracy: netpbc against the tools researchers use instead (issue 6, item 2).

Problems (float64, 10 s, outputs every 0.1 s, so 101 saved times):

* **point masses**: the paper's Section 5 network (examples/paper_section5.toml: ring of six unit
  point masses, q_d = 0.36, the paper's gains) under each of the four laws, 10 000 initial
  conditions (the scenario's sampler, seed 0). Reference: the exact solution, the closed loop
  assembled in numpy from each law's definition by ``tests/_reference.py`` (not by netpbc),
  made linear by augmenting the state with a constant 1, ``scipy.linalg.expm(0.1 G)`` applied 100
  times to every sample.
* **arms**: six unequal two-link arms (closed-form ``TwoLinkArm``, examples/mjcf_ring.toml's
  link masses, inertia scaled with mass) on a ring under ``BacksteppingSync`` (Prop. 2:
  Pi = 3.5, Delta = 1, K = 12) tracking q_d = 0.5 sin t on both joints. Reference: DOP853 at
  rtol = atol = 1e-12 of an independent numpy vector field (written here from Spong's formulas
  and checked against ``tests/_reference.NumpyNetwork``) on the first ``--arm-ref`` samples,
  stacked as one system.

Error = max over samples, saved times and state entries (q, v and the edge state) of
``|x - x_ref|`` (all entries are O(1)). Each method is timed at its **cheapest setting that meets
the target** (1e-8 point masses, 1e-7 arms), searched on a small ladder: ``dt`` = 0.1/k for
fixed-step methods (the first rung's error predicts the next by RK4's order 4), rtol = atol in
half decades for adaptive ones. The setting is reported with the measured error.

Methods (peers written here, in the most natural way for each):

* ``scipy loop``: ``scipy.integrate.solve_ivp`` (RK45 and DOP853) per trajectory, ``t_eval`` the
  saved times; a Python loop, so a subset is timed and extrapolated linearly (the table says so).
  The vector field is ``A @ x + c`` (point masses) or the numpy arm network.
* ``python-control``: ``control.forced_response`` of the LTI closed loop ``x' = A x + c u``,
  ``u = 1`` (exact discretisation by ``expm``; point masses only); a loop, timed on a subset.
* ``numpy RK4``: classical RK4 vectorised over the whole batch, batch axis last (``A @ X`` with
  ``X: (nx, B)``; 15x faster than ``X @ A.T`` with OpenBLAS here), no Python loop over samples.
* ``diffrax``: ``diffeqsolve`` with ``PIDController(rtol, atol)``, ``dt0=None``,
  ``SaveAt(ts=...)``, jitted; *batched*: the whole batch as one system ``(nx, B)`` (one shared
  step size) and *vmapped*: ``jax.vmap`` of a per-trajectory solve; Tsit5 and Dopri8.
* ``netpbc``: ``npc.simulate`` with ``method="exact"``, ``"rk4"``, ``"tsit5"`` (arms: ``"tsit5"``;
  ``--netpbc-methods`` selects others, e.g. ``"rk4,dopri5,dopri8"``), default ``workers``
  ``check_dt="off"`` (all cores when the process has one CPU device per core: run with
  ``XLA_FLAGS=--xla_force_host_platform_device_count=2``; older checkouts: default ``workers``);
  the winner is also timed on one core (``workers=1``) where the checkout has ``workers``.

Wall times exclude compilation (the "first call" column has it); each is the best of up to 3 calls.
CPU/wall is the number of cores a method kept busy. Writes its tables between
``<!-- monte_carlo:start -->`` and ``<!-- monte_carlo:end -->`` of benchmarks/RESULTS.md
(``monte_carlo_arms`` for ``--laws arms``). ``EQX_ON_ERROR=nan`` is set unless the environment
sets it (see :mod:`netpbc.parallel`: without it netpbc's adaptive batch split runs its parts one
after the other).

    python benchmarks/monte_carlo.py                 # the four laws, about 5 min on 2 cores
    python benchmarks/monte_carlo.py --laws arms     # the arms, about 4 min
    python benchmarks/monte_carlo.py --quick         # smoke run, seconds
    python benchmarks/monte_carlo.py --arm-samples 10000 --laws arms
"""

from __future__ import annotations

import argparse
import math
import os
import time
import warnings

# equinox's documented switch: diffrax's runtime checks compile to a plain cond instead of a host
# callback, so XLA runs the parts of netpbc's batch split concurrently (netpbc.parallel). It is
# process-wide: the diffrax peers run with it too. Set before equinox is imported.
os.environ.setdefault("EQX_ON_ERROR", "nan")

import _bench as bench  # noqa: E402

H = 0.1  # output spacing (s)
ADAPTIVE_RUNGS = [1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9, 3e-10, 1e-10, 3e-11, 1e-11, 3e-12, 1e-12, 3e-13]
DT_RUNGS = [H / k for k in (2, 4, 5, 8, 10, 16, 20, 25, 32, 40, 50, 64, 80, 100, 125, 160, 200, 250, 320, 400, 500)]
POINT_LAWS = ("arcak", "artificial_spring", "slotine_li_sync", "backstepping_sync")


# ====================================================================== problems
class Case:
    """One problem: network, initial states ``X0 (B, nx)``, saved times, reference, tolerance."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def point_case(law: str, B: int, t_final: float) -> Case:
    import numpy as np
    from _reference import point_mass_closed_loop

    sc = bench.section5()
    net = sc.network(law)
    N, E, n = net.num_agents, net.num_edges, net.dim
    gains = {k: np.asarray(getattr(net.controller, k)) for k in net.controller.node_gains + net.controller.edge_gains + net.controller.setpoints}
    edges = net.graph.edges
    masses = np.broadcast_to(np.asarray(net.model.m, float), (N,))
    F, L = point_mass_closed_loop(law, N, edges, n, masses, gains)
    qd = float(np.asarray(sc.reference.value))
    r = L.reference_vector(qd, 0.0, 0.0)
    A, c = F[:, : L.nx], F[:, L.nx:] @ r
    q0, v0 = sc.initial_state(num=B, seed=0)
    if law == "arcak":
        zeta0 = q0[:, edges[:, 1]] - q0[:, edges[:, 0]]  # z(0) = B^T q(0)
    elif law == "artificial_spring":
        zeta0 = np.broadcast_to(np.asarray(gains["zeta_d"], float), (B, E, n)).copy()
    else:
        zeta0 = None
    parts = [q0.reshape(B, -1), v0.reshape(B, -1)] + ([zeta0.reshape(B, -1)] if zeta0 is not None else [])
    X0 = np.concatenate(parts, axis=1)
    return Case(name=law, kind="linear", net=net, A=A, c=c, nx=L.nx, q0=q0, v0=v0, zeta0=zeta0, X0=X0,
                t_final=t_final, T=int(round(t_final / H)) + 1, B=B, tol=1e-8, title=net.controller.title)


def arm_case(B: int, t_final: float) -> Case:
    import numpy as np

    net, p = bench.arm_network()
    N = net.num_agents
    Lap = np.asarray(net.graph.laplacian(np.full(net.num_edges, p["Delta"])))
    Amat = p["Pi"] * np.eye(N) + Lap
    rng = np.random.default_rng(0)
    q0 = rng.uniform(-1.0, 1.0, (B, N, 2))
    v0 = rng.uniform(-0.5, 0.5, (B, N, 2))
    X0 = np.concatenate([q0.reshape(B, -1), v0.reshape(B, -1)], axis=1)
    P = {k: np.broadcast_to(np.asarray(p[k], float), (N,)).copy() for k in ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2", "g", "K")}
    P.update(A=Amat, amplitude=p["amplitude"], omega=p["omega"])
    return Case(name="arms", kind="arm", net=net, P=P, nx=4 * N, N=N, q0=q0, v0=v0, zeta0=None, X0=X0,
                t_final=t_final, T=int(round(t_final / H)) + 1, B=B, tol=1e-7,
                title="six two-link arms, Prop. 2, sinusoid")


def arm_closed_loop(xp, t, q, v, P):
    """Six arms under Prop. 2 (backstepping sync), any backend ``xp`` (numpy or jax.numpy).

    ``q, v: (N, 2, *batch)``; returns ``(q', v')``. Spong's arm: ``h = -m2 l1 lc2 sin q2``,
    ``C w = [h (v2 w1 + (v1 + v2) w2), -h v1 w1]``; the law ``tau = M v_r' + C v_r + g - K s - A q~``
    with ``A = Pi I + Delta L`` (dense 6 x 6), ``v_r = q_d' - A q~``, ``s = v - v_r``,
    ``v_r' = q_d'' - A (v - q_d')``; then ``M a = tau - C v - g`` by the 2 x 2 inverse.
    """
    N = q.shape[0]
    shp = (N,) + (1,) * (q.ndim - 2)
    m1, m2, l1, lc1, lc2, I1, I2, g, K = (xp.reshape(P[k], shp) for k in ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2", "g", "K"))
    A = P["A"]
    a, w = P["amplitude"], P["omega"]
    sw, cw = xp.sin(w * t), xp.cos(w * t)
    qd, dqd, ddqd = a * sw, a * w * cw, -a * w * w * sw
    apply_A = lambda x: (A @ xp.reshape(x, (N, -1))).reshape(x.shape)  # noqa: E731  (A x), any batch
    q1, q2, v1, v2 = q[:, 0], q[:, 1], v[:, 0], v[:, 1]
    c2, s2 = xp.cos(q2), xp.sin(q2)
    m11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + I1 + I2
    m12 = m2 * (lc2**2 + l1 * lc2 * c2) + I2
    m22 = m2 * lc2**2 + I2
    h = -m2 * l1 * lc2 * s2
    g2 = m2 * lc2 * g * xp.cos(q1 + q2)
    g1 = (m1 * lc1 + m2 * l1) * g * xp.cos(q1) + g2
    Aqt = apply_A(q - qd)
    vr = dqd - Aqt
    s = v - vr
    vrd = ddqd - apply_A(v - dqd)
    tau1 = m11 * vrd[:, 0] + m12 * vrd[:, 1] + h * (v2 * vr[:, 0] + (v1 + v2) * vr[:, 1]) + g1 - K * s[:, 0] - Aqt[:, 0]
    tau2 = m12 * vrd[:, 0] + m22 * vrd[:, 1] - h * v1 * vr[:, 0] + g2 - K * s[:, 1] - Aqt[:, 1]
    r1 = tau1 - h * (v2 * v1 + (v1 + v2) * v2) - g1
    r2 = tau2 + h * v1 * v1 - g2
    det = m11 * m22 - m12 * m12
    acc = xp.stack([(m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det], axis=1)
    return v, acc


def check_arm_field(case: Case) -> float:
    """The numpy arm field against tests/_reference.NumpyNetwork (Spong, Christoffel C); max |diff|."""
    import numpy as np
    from _reference import NumpyNetwork, SpongArms, sinusoid

    P, N = case.P, case.N
    arms = SpongArms(N, m1=P["m1"], m2=P["m2"], l1=1.0, l2=1.0, lc1=0.5, lc2=0.5, I1=P["I1"], I2=P["I2"], gravity=9.81)
    ref = NumpyNetwork("backstepping_sync", arms, case.net.graph.edges, dict(Pi=3.5, Delta=1.0, K=12.0),
                       lambda t: sinusoid(t, 0.5, 1.0, 0.0, 0.0, 2))
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(3):
        x, t = rng.uniform(-1, 1, 4 * N), rng.uniform(0, 10)
        q, v = x[: 2 * N].reshape(N, 2), x[2 * N:].reshape(N, 2)
        dq, dv = arm_closed_loop(np, t, q, v, P)
        worst = max(worst, float(np.abs(np.concatenate([dq.ravel(), dv.ravel()]) - ref.rhs(t, x)).max()))
    return worst


def arm_rhs_flat(P, N, R=None):
    """``f(t, x)`` for solve_ivp: ``x = [q, v]`` of one sample (R None) or R stacked samples."""
    import numpy as np

    def f(t, x):
        if R is None:
            q, v = x[: 2 * N].reshape(N, 2), x[2 * N:].reshape(N, 2)
        else:
            y = x.reshape(2, N, 2, R)
            q, v = y[0], y[1]
        dq, dv = arm_closed_loop(np, t, q, v, P)
        return np.concatenate([dq.ravel(), dv.ravel()])

    return f


# ---------------------------------------------------------------------- references
def reference_linear(case: Case):
    """Exact: ``[x, 1]' = G [x, 1]``, ``expm(0.1 G)`` applied to every sample; ``(B, T, nx)``."""
    import numpy as np
    import scipy.linalg

    nx = case.nx
    G = np.zeros((nx + 1, nx + 1))
    G[:nx, :nx], G[:nx, nx] = case.A, case.c
    Phi = scipy.linalg.expm(H * G)
    Y = np.concatenate([case.X0.T, np.ones((1, case.B))], axis=0)
    out = np.empty((case.T, nx, case.B))
    out[0] = Y[:nx]
    for k in range(1, case.T):
        Y = Phi @ Y
        out[k] = Y[:nx]
    return np.ascontiguousarray(out.transpose(2, 0, 1))


def reference_arm(case: Case, R: int):
    """DOP853, rtol = atol = 1e-12, the first ``R`` samples stacked as one system; ``(R, T, nx)``."""
    import numpy as np
    from scipy.integrate import solve_ivp

    N = case.N
    X0 = case.X0[:R]
    y0 = np.concatenate([X0[:, : 2 * N].reshape(R, N, 2).transpose(1, 2, 0).ravel(),
                         X0[:, 2 * N:].reshape(R, N, 2).transpose(1, 2, 0).ravel()])
    ts = np.arange(case.T) * H
    sol = solve_ivp(arm_rhs_flat(case.P, N, R), (0.0, ts[-1]), y0, method="DOP853", rtol=1e-12, atol=1e-12, t_eval=ts)
    if not sol.success:
        raise RuntimeError(f"reference DOP853 failed: {sol.message}")
    y = sol.y.reshape(2, N, 2, R, case.T)  # (qv, N, 2, R, T)
    return np.ascontiguousarray(y.transpose(3, 4, 0, 1, 2).reshape(R, case.T, 4 * N))


def max_error(ys, ref) -> float:
    import numpy as np

    ys = np.asarray(ys)
    if ys.shape != ref.shape:
        raise ValueError(f"shape {ys.shape} against reference {ref.shape}")
    d = np.abs(ys - ref)
    return float("inf") if not np.all(np.isfinite(d)) else float(d.max())


# ====================================================================== methods
class Method:
    """A method: ``run(setting) -> ys (B or subset, T, nx)``; ``kind`` "fixed", "adaptive", "exact"
    or "loop" (timed on a subset, extrapolated)."""

    def __init__(self, label, family, kind, run, cores="1", note="", steps=None):
        self.label, self.family, self.kind, self.run, self.cores, self.note = label, family, kind, run, cores, note
        self.steps = steps  # setting -> number of steps (or None)
        self.info = {}


# ---------------------------------------------------------------------- scipy and python-control loops
def scipy_method(case: Case, integrator: str):
    import numpy as np
    from scipy.integrate import solve_ivp

    ts = np.arange(case.T) * H
    if case.kind == "linear":
        A, c = case.A, case.c
        f = lambda t, x: A @ x + c  # noqa: E731
    else:
        f = arm_rhs_flat(case.P, case.N)

    def run(tol, idx):
        out, nfev = [], 0
        for i in idx:
            sol = solve_ivp(f, (0.0, ts[-1]), case.X0[i], method=integrator, rtol=tol, atol=tol, t_eval=ts)
            nfev += sol.nfev
            out.append(sol.y.T if sol.success else np.full((case.T, case.nx), np.nan))
        run.nfev = nfev / max(1, len(idx))
        return np.stack(out)

    m = Method(f"scipy solve_ivp {integrator} loop", "scipy", "loop", run, note="per trajectory, Python loop")
    m.start = {"RK45": 0.1, "DOP853": 0.01}[integrator]
    return m


def control_method(case: Case):
    import control
    import numpy as np

    ts = np.arange(case.T) * H
    sys_ = control.ss(case.A, case.c[:, None], np.eye(case.nx), np.zeros((case.nx, 1)))
    u = np.ones(case.T)

    def run(_, idx):
        return np.stack([control.forced_response(sys_, ts, u, case.X0[i], return_states=True).states.T for i in idx])

    m = Method("python-control forced_response loop", "control", "loop", run, note="per trajectory (expm)")
    m.exact = True  # no setting to search: exact discretisation
    return m


# ---------------------------------------------------------------------- numpy RK4 over the batch
def numpy_rk4_method(case: Case):
    import numpy as np

    if case.kind == "linear":
        A, c = case.A, case.c[:, None]

        def f(t, Y):
            return A @ Y + c
    else:
        N, P = case.N, case.P

        def f(t, Y):
            q, v = Y[: 2 * N].reshape(N, 2, -1), Y[2 * N:].reshape(N, 2, -1)
            dq, dv = arm_closed_loop(np, t, q, v, P)
            return np.concatenate([dq.reshape(2 * N, -1), dv.reshape(2 * N, -1)])

    def run(dt, idx):
        se = int(round(H / dt))
        Y = np.ascontiguousarray(case.X0[idx].T)  # (nx, B): batch last
        out = np.empty((case.T, case.nx, Y.shape[1]))
        out[0] = Y
        for k in range(1, case.T):
            for j in range(se):
                tk = ((k - 1) * se + j) * dt
                k1 = f(tk, Y)
                k2 = f(tk + 0.5 * dt, Y + (0.5 * dt) * k1)
                k3 = f(tk + 0.5 * dt, Y + (0.5 * dt) * k2)
                k4 = f(tk + dt, Y + dt * k3)
                Y = Y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            out[k] = Y
        return out.transpose(2, 0, 1)

    return Method("numpy RK4, vectorised (batch last)", "numpy", "fixed", run,
                  steps=lambda dt: int(round(case.t_final / dt)))


# ---------------------------------------------------------------------- diffrax
def diffrax_method(case: Case, solver_name: str, mode: str):
    import diffrax
    import jax
    import jax.numpy as jnp
    import numpy as np

    ts = jnp.asarray(np.arange(case.T) * H)
    solver = {"tsit5": diffrax.Tsit5, "dopri8": diffrax.Dopri8}[solver_name]()
    if case.kind == "linear":
        args = (jnp.asarray(case.A), jnp.asarray(case.c))
        if mode == "batched":
            vf = lambda t, y, a: a[0] @ y + a[1][:, None]  # noqa: E731
        else:
            vf = lambda t, y, a: a[0] @ y + a[1]  # noqa: E731
        y0_all = case.X0.T if mode == "batched" else case.X0
    else:
        N = case.N
        args = {k: jnp.asarray(v) for k, v in case.P.items()}

        def vf(t, y, P):
            return arm_closed_loop(jnp, t, y[0], y[1], P)

        if mode == "batched":
            y0_all = (case.X0[:, : 2 * N].reshape(-1, N, 2).transpose(1, 2, 0), case.X0[:, 2 * N:].reshape(-1, N, 2).transpose(1, 2, 0))
        else:
            y0_all = (case.X0[:, : 2 * N].reshape(-1, N, 2), case.X0[:, 2 * N:].reshape(-1, N, 2))
    y0_all = jax.tree_util.tree_map(jnp.asarray, y0_all)

    def solve(y0, a, tol):
        sol = diffrax.diffeqsolve(diffrax.ODETerm(vf), solver, 0.0, ts[-1], None, y0, args=a,
                                  saveat=diffrax.SaveAt(ts=ts),
                                  stepsize_controller=diffrax.PIDController(rtol=tol, atol=tol),
                                  max_steps=1_000_000)
        return sol.ys, sol.stats["num_steps"]

    fn = jax.jit(solve if mode == "batched" else jax.vmap(solve, in_axes=(0, None, None)))

    def run(tol, idx=None):
        ys, steps = fn(y0_all, args, jnp.asarray(tol))
        run.steps = int(np.max(np.asarray(steps)))
        return ys

    def to_np(ys):
        if case.kind == "linear":
            y = np.asarray(ys)
            return y.transpose(2, 0, 1) if mode == "batched" else y
        q, v = (np.asarray(a) for a in ys)
        if mode == "batched":  # (T, N, 2, B)
            q, v = q.transpose(3, 0, 1, 2), v.transpose(3, 0, 1, 2)
        B, T = q.shape[:2]
        return np.concatenate([q.reshape(B, T, -1), v.reshape(B, T, -1)], axis=2)

    m = Method(f"diffrax {solver_name.capitalize()} {mode}", "diffrax", "adaptive", run, note=mode)
    m.start = {"tsit5": 0.1, "dopri8": 0.003}[solver_name]
    m.to_np = to_np
    return m


# ---------------------------------------------------------------------- netpbc
_STEPPERS = {"tsit5": "Tsit5", "dopri5": "Dopri5", "dopri8": "Dopri8"}  # method name -> netpbc.steppers / diffrax class


def netpbc_method(case: Case, method: str, feats: dict, workers=None):
    import numpy as np

    import netpbc as npc

    kw = bench.simulate_kwargs(feats, workers=workers, check_dt="off")

    def run(setting, idx=None):
        if method == "rk4":
            dt, se, stepper = setting, int(round(H / setting)), method
        elif method == "exact":
            dt, se, stepper = H, 1, method
        else:  # an adaptive pair at this tolerance: its stepper object (the name alone means rtol = atol = 1e-10)
            dt, se, stepper = H, 1, getattr(npc.steppers, _STEPPERS[method])(rtol=setting, atol=setting)
        return npc.simulate(case.net, case.q0, case.v0, case.t_final, dt, zeta0=case.zeta0, save_every=se,
                            method=stepper, **kw)

    def to_np(traj):
        t = np.asarray(traj.t)
        want = np.arange(case.T) * H
        if t.shape != want.shape or np.abs(t - want).max() > 1e-9:
            raise RuntimeError(f"netpbc method={method}: saved times {t[:3]}... are not the 0.1 s grid")
        if not np.all(np.asarray(traj.status) == 0):
            bad = int(np.sum(np.asarray(traj.status) != 0))
            warnings.warn(f"netpbc {method}: {bad} samples diverged", stacklevel=2)
        B = case.B
        parts = [np.asarray(traj.q).reshape(B, case.T, -1), np.asarray(traj.v).reshape(B, case.T, -1)]
        if traj.zeta is not None:
            parts.append(np.asarray(traj.zeta).reshape(B, case.T, -1))
        return np.concatenate(parts, axis=2)

    kind = {"rk4": "fixed", "exact": "exact"}.get(method, "adaptive")
    label = f"netpbc method=\"{method}\"" + (" (1 core)" if workers == 1 else "")
    m = Method(label, "netpbc", kind, run, cores="all" if workers is None else str(workers),
               steps=(lambda dt: int(round(case.t_final / dt))) if method == "rk4" else None)
    m.to_np = to_np
    m.method = method
    m.start = 0.003 if method == "dopri8" else 0.1
    return m


# ====================================================================== calibration and timing
def fmt_setting(kind, s):
    if s is None:
        return "exact (expm), h = 0.1" if kind == "loop" else f"exact, h = {H:g}"
    if kind == "fixed":
        return f"dt = {s:.4g}"
    return f"rtol = atol = {s:.0e}"


def search(err, kind: str, tol: float, hint=None, start=0.1):
    """Cheapest passing rung: ``err(setting) -> max error``; ``(setting or None, error)``.

    Fixed step (dt = 0.1/k, descending): start at ``hint`` or dt = 0.01, predict the passing dt
    from RK4's order 4, then walk to the largest passing rung. Adaptive (rtol = atol in half
    decades): start at ``hint`` or ``start x tol``, walk looser while passing, else tighter.
    """
    tried = {}

    def e(r):
        if r not in tried:
            tried[r] = err(r)
        return tried[r]

    if kind == "fixed":
        rungs = DT_RUNGS
        if hint in rungs:
            j = rungs.index(hint)
        else:
            i0 = rungs.index(H / 10)
            e0 = e(rungs[i0])
            if e0 <= tol:
                j = i0
            else:
                pred = rungs[i0] * (tol / e0) ** 0.25 * 0.9 if math.isfinite(e0) else rungs[i0] / 4
                fits = [k for k, r in enumerate(rungs) if r <= pred]
                j = fits[0] if fits else len(rungs) - 1
    else:
        rungs = ADAPTIVE_RUNGS
        start = hint if hint in rungs else tol * start
        j = min(range(len(rungs)), key=lambda k: abs(math.log10(rungs[k] / start)))
    if e(rungs[j]) <= tol:
        while j > 0 and e(rungs[j - 1]) <= tol:
            j -= 1
        return rungs[j], tried[rungs[j]]
    while j + 1 < len(rungs):
        j += 1
        if e(rungs[j]) <= tol:
            return rungs[j], tried[rungs[j]]
    return None, float("inf")


def bench_method(m: Method, case: Case, ref, ref_idx, args, log, hint=None):
    """Find ``m``'s cheapest setting that meets the target and time it; a result dict.

    Jitted methods run the whole batch at every rung (the error is that of the timed batch);
    each rung's run after the first call is also a timing sample. numpy RK4 searches on
    ``--numpy-ladder`` samples and is timed on ``--numpy-samples`` (extrapolated; it is
    vectorised, so its cost is linear in the batch). Loops search on ``--loop-ladder``
    trajectories and are timed on up to ``--loop-time`` (extrapolated).
    """
    import numpy as np

    tol = case.tol
    res = {"label": m.label, "family": m.family, "kind": m.kind, "cores": m.cores}
    exact = m.kind == "exact" or getattr(m, "exact", False)
    skind = "fixed" if m.kind == "fixed" else "adaptive"
    samples = {}  # setting -> list of (wall, cpu) timing samples (compilation excluded)
    first = {}

    def log_rung(s, err, wall):
        log(f"    {m.label}: {fmt_setting(m.kind, s)} -> error {err:.2e} ({wall:.1f} s)")

    if m.kind == "loop":
        sub = ref_idx[: min(args.loop_ladder if case.kind == "linear" else args.arm_loop_ladder, len(ref_idx))]

        def err_of(s):
            t0 = time.perf_counter()
            e = max_error(m.run(s, sub), ref[: len(sub)])
            log_rung(s, e, time.perf_counter() - t0)
            return e
    elif m.family == "numpy":
        sub = ref_idx[: min(len(ref_idx), args.numpy_ladder)]

        def err_of(s):
            t0 = time.perf_counter()
            e = max_error(m.run(s, sub), ref[: len(sub)])
            log_rung(s, e, time.perf_counter() - t0)
            return e
    else:
        def err_of(s):
            out, wall, cpu = bench.timed(m.run, s)
            if not first:
                first["wall"] = wall
            else:
                samples.setdefault(s, []).append((wall, cpu, getattr(m.run, "steps", None)))
            e = max_error(m.to_np(out)[ref_idx], ref)
            log_rung(s, e, wall)
            return e

    try:
        if exact:
            setting, err = None, err_of(None)
        else:
            setting, err = search(err_of, skind, tol, hint, getattr(m, "start", 0.1))
        if setting is None and not exact:
            res.update(error=err, failed="no setting on the ladder met the target")
            return res
        # ---- time it at that setting (loops and numpy: verify on the timed subset, else go tighter)
        for _attempt in range(3):
            if m.kind == "loop":
                n_time = min(args.loop_time, len(ref_idx))
                idx = ref_idx[:n_time]
                t0, c0 = time.perf_counter(), time.process_time()
                done, parts = 0, []
                while done < n_time:
                    part = idx[done: done + 10]
                    parts.append(m.run(setting, part))
                    done += len(part)
                    if time.perf_counter() - t0 > args.loop_budget:
                        break
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                err = max_error(np.concatenate(parts), ref[:done])
                res.update(timed_on=done, wall_s=wall / done * case.B, cpu_ratio=cpu / wall, traj_per_s=done / wall,
                           extrapolated=True, nfev=getattr(m.run, "nfev", None))
            elif m.family == "numpy":
                n_time = min(case.B, args.numpy_samples)
                out, wall, cpu, reps = bench.best_of(lambda: m.run(setting, np.arange(n_time)), k=args.repeats,
                                                     budget_s=args.numpy_budget)
                keep = ref_idx[ref_idx < n_time]
                err = max_error(out[keep], ref[: len(keep)])
                res.update(timed_on=n_time, wall_s=wall / n_time * case.B, cpu_ratio=cpu / wall, traj_per_s=n_time / wall,
                           extrapolated=n_time < case.B, reps=reps, steps=m.steps(setting))
            else:
                have = samples.get(setting, [])
                need = max(0, args.repeats - len(have))
                spent = sum(w for w, _, _ in have)
                while need > 0 and (spent < args.jit_budget or not have):
                    out, wall, cpu = bench.timed(m.run, setting)
                    have.append((wall, cpu, getattr(m.run, "steps", None)))
                    spent += wall
                    need -= 1
                wall, cpu, steps = min(have)
                if m.steps is not None and setting is not None:
                    steps = m.steps(setting)
                res.update(wall_s=wall, cpu_ratio=cpu / wall, traj_per_s=case.B / wall, reps=len(have), steps=steps,
                           extrapolated=False)
            if err <= tol or exact or m.kind not in ("loop", "fixed"):
                break
            log(f"    {m.label}: error {err:.1e} on the timed samples exceeds the target; one rung tighter")
            rungs = DT_RUNGS if skind == "fixed" else ADAPTIVE_RUNGS
            if rungs.index(setting) + 1 >= len(rungs):
                break
            setting = rungs[rungs.index(setting) + 1]
    except Exception as exc:  # noqa: BLE001 -- a peer that fails is reported, not fatal
        log(f"    {m.label}: failed ({type(exc).__name__}: {exc})")
        res.update(error=None, failed=f"{type(exc).__name__}: {str(exc)[:120]}")
        return res
    res.update(error=err, setting=fmt_setting(m.kind, setting), setting_value=setting, first_call_s=first.get("wall"))
    if err > tol:
        res["failed"] = f"error {err:.1e} exceeds the target"
    return res


# ====================================================================== one case
def hint_key(m: Method):
    if m.kind == "fixed":
        return "rk4"
    if m.family == "diffrax":
        return m.label.split()[1].lower()
    if m.family == "netpbc":
        return {"dopri5": "tsit5"}.get(m.method, m.method)
    return None


def run_case(case: Case, feats, args, log):
    import numpy as np

    log(f"== {case.name}: {case.title}, B = {case.B}, T = {case.t_final:g} s, target {case.tol:g}")
    t0 = time.perf_counter()
    if case.kind == "linear":
        ref = reference_linear(case)
        ref_idx = np.arange(case.B)
        ref_note = "exact (`scipy.linalg.expm`), every sample"
    else:
        d = check_arm_field(case)
        if d > 1e-10:
            raise RuntimeError(f"numpy arm field differs from tests/_reference by {d:.2e}")
        R = min(args.arm_ref, case.B)
        ref = reference_arm(case, R)
        ref_idx = np.arange(R)
        ref_note = (f"DOP853 rtol = atol = 1e-12 on the first {R} samples, against which every method's error is "
                    f"measured (the numpy field equals tests/_reference's to {d:.0e})")
    log(f"  reference: {ref_note} ({time.perf_counter() - t0:.1f} s)")
    methods = []
    want = set(args.peers)
    if "scipy" in want:
        methods += [scipy_method(case, "RK45"), scipy_method(case, "DOP853")]
    if "control" in want and case.kind == "linear":
        methods.append(control_method(case))
    if "numpy" in want:
        methods.append(numpy_rk4_method(case))
    if "diffrax" in want:
        for solver in (args.diffrax_solvers or (["tsit5", "dopri8"] if case.kind == "linear" else ["tsit5"])):
            for mode in ("batched", "vmapped"):
                if mode == "vmapped" and (solver not in args.diffrax_vmapped or
                                          (args.vmapped_cases != "all" and case.name not in args.vmapped_cases.split(","))):
                    continue
                methods.append(diffrax_method(case, solver, mode))
    if "netpbc" in want:
        for meth in feats["methods"]:
            if meth == "exact" and case.kind != "linear":
                continue
            wanted = args.netpbc_methods or (["exact", "rk4", "tsit5"] if case.kind == "linear" else ["tsit5"])
            if meth not in wanted:
                continue
            methods.append(netpbc_method(case, meth, feats))
    results, hints = [], {}
    for m in methods:
        key = hint_key(m)
        r = bench_method(m, case, ref, ref_idx, args, log, hint=hints.get(key))
        if key and r.get("setting_value") is not None and not r.get("failed") and key not in hints:
            hints[key] = r["setting_value"]
        results.append(r)
        log(f"  {r['label']}: {r.get('setting', '-')}, error {bench.fmt(r.get('error'))}, "
            f"{bench.fmt(r.get('traj_per_s'))} traj/s" + (f"  [{r['failed']}]" if r.get("failed") else ""))
    # the winning netpbc method, also on one core
    ok = lambda r: r.get("traj_per_s") and not r.get("failed")  # noqa: E731
    nb = [r for r in results if r["family"] == "netpbc" and ok(r)]
    if nb and feats.get("workers") and not args.no_one_core:
        best = max(nb, key=lambda r: r["traj_per_s"])
        m1 = netpbc_method(case, best["label"].split('"')[1], feats, workers=1)
        s = best["setting_value"]
        m1.run(s)  # same shapes per worker differ: compile outside the clock
        out, wall, cpu, reps = bench.best_of(lambda: m1.run(s), k=args.repeats, budget_s=args.jit_budget)
        err = max_error(m1.to_np(out)[ref_idx], ref)
        results.append({"label": m1.label, "family": "netpbc-1core", "kind": m1.kind, "cores": "1",
                        "setting": best["setting"], "error": err, "wall_s": wall, "cpu_ratio": cpu / wall,
                        "traj_per_s": case.B / wall, "reps": reps, "steps": best.get("steps")})
        log(f"  {m1.label}: {case.B / wall:,.0f} traj/s")
    prof = None
    if args.profile:
        try:
            if case.kind == "linear" and case.name == args.profile_law and "exact" in feats["methods"]:
                prof = {"exact": profile_exact(case, feats, log)}
            elif case.kind == "arm":
                prof = {"arms": profile_arms(case, results, log)}
        except Exception as exc:  # noqa: BLE001 -- profiling must not sink the benchmark
            log(f"  profile failed: {type(exc).__name__}: {exc}")
    return {"case": case.name, "title": case.title, "B": case.B, "tol": case.tol, "ref_note": ref_note,
            "results": results, "seconds": time.perf_counter() - t0, "profile": prof}


# ====================================================================== profiles of netpbc's winners
def _cost(compiled):
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    return {k: float(ca.get(k, 0.0)) for k in ("flops", "transcendentals", "bytes accessed")}


def profile_exact(case: Case, feats, log) -> dict:
    """Where netpbc's ``method="exact"`` spends its time: the public call against the same
    computation as one jitted program and against a bare JAX loop of the exact transition."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import scipy.linalg

    import netpbc as npc

    out = {}
    kw = dict(zeta0=case.zeta0, save_every=1, method="exact", check_dt="off")
    pub = lambda **k: npc.simulate(case.net, case.q0, case.v0, case.t_final, H, **kw, **k)  # noqa: E731
    _, out["public_all"], _, _ = bench.best_of(pub, k=3, budget_s=5)
    if feats.get("workers"):
        pub(workers=1)
        _, out["public_1"], _, _ = bench.best_of(lambda: pub(workers=1), k=3, budget_s=5)
    # the same call traced into one program (no thread split; all fields)
    z0 = None if case.zeta0 is None else jnp.asarray(case.zeta0)
    jitted = jax.jit(lambda q, v, z: npc.simulate(case.net, q, v, case.t_final, H, zeta0=z, save_every=1,
                                                   method="exact", check_dt="off"))
    args = (jnp.asarray(case.q0), jnp.asarray(case.v0), z0)
    comp = jitted.lower(*args).compile()
    comp(*args)
    _, out["one_program"], _, _ = bench.best_of(lambda: comp(*args), k=3, budget_s=5)
    out["one_program_cost"] = _cost(comp)
    # bare: [x, 1] <- expm(h G) [x, 1] in a scan over the saves, batch last, states only
    nx = case.nx
    G = np.zeros((nx + 1, nx + 1))
    G[:nx, :nx], G[:nx, nx] = case.A, case.c
    Phi = jnp.asarray(scipy.linalg.expm(H * G))
    Y0 = jnp.asarray(np.concatenate([case.X0.T, np.ones((1, case.B))]))

    def bare(Y):
        def f(Y, _):
            Y = Phi @ Y
            return Y, Y[:nx]
        _, ys = jax.lax.scan(f, Y, None, length=case.T - 1)
        return ys

    bc = jax.jit(bare).lower(Y0).compile()
    bc(Y0)
    _, out["bare"], _, _ = bench.best_of(lambda: bc(Y0), k=3, budget_s=5)
    bt = jax.jit(lambda Y: jnp.moveaxis(bare(Y), -1, 0)).lower(Y0).compile()
    bt(Y0)
    _, out["bare_batch_first"], _, _ = bench.best_of(lambda: bt(Y0), k=3, budget_s=5)
    log(f"  profile exact: {out}")
    return out


def profile_arms(case: Case, results, log, B: int = 1000) -> dict:
    """netpbc's arm vector field against the hand-written one (time per call, XLA cost), and the
    adaptive step counts (netpbc's internal ``rollout_adaptive`` reports them)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from netpbc.network import State

    B = min(B, case.B)
    net, N = case.net, case.N
    q = jnp.asarray(case.q0[:B].transpose(1, 2, 0))
    v = jnp.asarray(case.v0[:B].transpose(1, 2, 0))
    P = {k: jnp.asarray(val) for k, val in case.P.items()}
    t = jnp.asarray(0.3)
    out = {}
    fns = {"netpbc": jax.jit(lambda t, q, v: net.vector_field(t, State(q, v, None))[0]),
           "hand-written": jax.jit(lambda t, q, v: arm_closed_loop(jnp, t, q, v, P))}
    for name, f in fns.items():
        c = f.lower(t, q, v).compile()
        c(t, q, v)
        _, w, _, _ = bench.best_of(lambda c=c: c(t, q, v), k=50, budget_s=2)
        cost = _cost(c)
        txt = c.as_text()
        out[name] = {"us_per_call": w * 1e6, "ns_per_agent": w / (B * N) * 1e9,
                     "flop_per_agent": cost["flops"] / (B * N), "transcendentals_per_agent": cost["transcendentals"] / (B * N),
                     "bytes_per_agent": cost["bytes accessed"] / (B * N), "kernels": txt[txt.index("ENTRY"):].count(" fusion(")}
    # adaptive steps at each solver's chosen setting: a diffrax solve of the same problem as
    # netpbc's shared-step Diffrax stepper (one system, batch last), which reports them
    try:
        import diffrax

        from netpbc.simulation import prepare_state

        x0, _ = prepare_state(net, case.q0[:B], case.v0[:B], None)
        for r in results:
            if r["family"] == "netpbc" and r["kind"] == "adaptive" and r.get("setting_value"):
                meth = r["label"].split('"')[1]
                tol = r["setting_value"]
                term = diffrax.ODETerm(lambda t, y, a: net.vector_field(t, y)[0])
                sol = diffrax.diffeqsolve(term, getattr(diffrax, _STEPPERS[meth])(), 0.0, H * (case.T - 1), H, x0,
                                          stepsize_controller=diffrax.PIDController(rtol=tol, atol=tol),
                                          max_steps=100000, throw=False)
                r["steps"] = int(np.asarray(sol.stats["num_steps"]))
                out[f"steps_{meth}"] = r["steps"]
    except Exception as exc:  # noqa: BLE001 -- profile only
        out["steps_error"] = f"{type(exc).__name__}: {exc}"[:100]
    log(f"  profile arms: {out}")
    return out


def summarise(cr):
    """Best of each family and the target ratios."""
    ok = [r for r in cr["results"] if r.get("traj_per_s") and not r.get("failed")]
    best = {}
    for r in ok:
        f = r["family"]
        if f not in best or r["traj_per_s"] > best[f]["traj_per_s"]:
            best[f] = r
    nb = best.get("netpbc")
    out = {"best": {f: {"label": r["label"], "traj_per_s": r["traj_per_s"], "setting": r.get("setting")} for f, r in best.items()}}
    if nb:
        for f in ("scipy", "diffrax", "numpy", "control"):
            if f in best:
                out[f"vs_{f}"] = nb["traj_per_s"] / best[f]["traj_per_s"]
    return out


def case_markdown(cr, summ):
    rows = []
    nb = summ["best"].get("netpbc")
    for r in cr["results"]:
        tps = r.get("traj_per_s")
        speed = (nb["traj_per_s"] / tps) if (nb and tps) else None
        wall = r.get("wall_s")
        wall_s = "-" if wall is None else (bench.fmt(wall) + (f" (extrap. from {r['timed_on']:,})" if r.get("extrapolated") else ""))
        cores = r.get("cores", "1")
        cpu = r.get("cpu_ratio")
        rows.append([
            r["label"] + (f" — {r['failed']}" if r.get("failed") else ""),
            r.get("setting", "-"),
            bench.fmt(r.get("error")),
            bench.fmt(r.get("steps")) if r.get("steps") else "-",
            wall_s,
            bench.fmt(tps),
            "-" if cpu is None else f"{cpu:.2f}",
            "-" if speed is None else f"{speed:,.1f}x",
            bench.fmt(r.get("first_call_s")),
        ])
    head = ["method", "cheapest setting meeting the target", "max error", "steps", f"wall for {cr['B']:,} (s)",
            "trajectories/s", "CPU/wall", "netpbc's best is", "first call (s)"]
    return bench.table(head, rows, "llrrrrrrr")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=10000, help="point-mass initial conditions (default 10000)")
    ap.add_argument("--arm-samples", type=int, default=1000, help="arm initial conditions (default 1000; 10000 takes ~15 min)")
    ap.add_argument("--arm-ref", type=int, default=20, help="arm samples with a DOP853 reference (default 20)")
    ap.add_argument("--t-final", type=float, default=10.0)
    ap.add_argument("--laws", default=",".join(POINT_LAWS), help="comma list of point-mass laws and/or 'arms' (default: "
                    "the four laws; `--laws arms` writes its own section, so the two runs each stay under 5 min)")
    ap.add_argument("--peers", default="scipy,control,numpy,diffrax,netpbc")
    ap.add_argument("--netpbc-methods", default="", help="comma list (default: exact, rk4, tsit5 on point masses; tsit5 "
                    "on arms, where rk4 at dt = 1e-3 was 1.8x slower and costs 90 s to time; dopri5 and dopri8 were never "
                    "netpbc's fastest here)")
    ap.add_argument("--diffrax-solvers", default="", help="comma list (default: tsit5, dopri8 on point masses; tsit5 on "
                    "arms, where Dopri8 was 2.8x slower than Tsit5)")
    ap.add_argument("--diffrax-vmapped", default="tsit5", help="solvers also run vmapped (default tsit5; Dopri8 vmapped "
                    "was 8x slower than batched here)")
    ap.add_argument("--vmapped-cases", default="artificial_spring,arms", help="problems on which the vmapped variants run "
                    "(they were 3x slower than batched on every point-mass law here; 'all' for every problem)")
    ap.add_argument("--no-one-core", action="store_true", help="skip the one-core run of netpbc's winner")
    ap.add_argument("--loop-time", type=int, default=200, help="trajectories timed per scipy/control loop (at most)")
    ap.add_argument("--loop-ladder", type=int, default=10, help="trajectories for the loops' tolerance search")
    ap.add_argument("--arm-loop-ladder", type=int, default=3, help="the same for the arms (about 1 s per trajectory)")
    ap.add_argument("--loop-budget", type=float, default=3.0, help="seconds per timed loop before extrapolating")
    ap.add_argument("--numpy-ladder", type=int, default=200, help="samples for numpy RK4's dt search")
    ap.add_argument("--numpy-samples", type=int, default=1000, help="samples numpy RK4 is timed on (extrapolated)")
    ap.add_argument("--numpy-budget", type=float, default=8.0)
    ap.add_argument("--jit-budget", type=float, default=3.0, help="seconds of repeats per jitted method")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-profile", dest="profile", action="store_false", help="skip the profiles of netpbc's winners")
    ap.add_argument("--profile-law", default="artificial_spring", help="point-mass law whose winner is profiled")
    bench.add_output_args(ap, "smoke run: 1 s horizon, small batches, one law")
    args = ap.parse_args(argv)
    if args.quick:
        args.samples, args.arm_samples, args.arm_ref, args.t_final = 64, 16, 4, 1.0
        args.laws = "artificial_spring" if args.laws == ap.get_default("laws") else args.laws
        args.loop_time, args.loop_ladder, args.loop_budget, args.repeats = 4, 2, 0.5, 1
        args.diffrax_vmapped, args.jit_budget, args.numpy_budget = "", 0.5, 0.5
        args.diffrax_solvers, args.no_one_core = "tsit5", True
        args.netpbc_methods = args.netpbc_methods or "rk4,exact,tsit5"
        args.arm_samples, args.arm_ref = 8, 2
    args.diffrax_solvers = [p.strip() for p in args.diffrax_solvers.split(",") if p.strip()]
    args.diffrax_vmapped = [p.strip() for p in args.diffrax_vmapped.split(",") if p.strip()]
    args.peers = [p.strip() for p in args.peers.split(",") if p.strip()]
    args.netpbc_methods = [p.strip() for p in args.netpbc_methods.split(",") if p.strip()]

    bench.enable_x64()
    t_start = time.perf_counter()
    feats = bench.netpbc_features()
    log = lambda s: print(s, flush=True)  # noqa: E731
    log(f"netpbc methods available: {feats['methods']}; workers: {feats['workers']}; {bench.machine()}")
    laws = [s.strip() for s in args.laws.split(",") if s.strip()]
    crs = []
    for law in laws:
        case = arm_case(args.arm_samples, args.t_final) if law == "arms" else point_case(law, args.samples, args.t_final)
        cr = run_case(case, feats, args, log)
        cr["summary"] = summarise(cr)
        crs.append(cr)
    md = markdown(crs, feats, args, time.perf_counter() - t_start)
    print(md)
    head = headline(crs)
    name = "monte_carlo_arms" if laws == ["arms"] else "monte_carlo"
    bench.save_json(name + (".quick" if args.quick else ""), {"machine": bench.machine_dict(), "cases": crs, "headline": head,
                                    "quick": args.quick, "args": {k: v for k, v in vars(args).items()}})
    if not args.no_write and (args.write or not args.quick):
        bench.write_section(name, md)
        print(f"wrote {bench.RESULTS}")
    return 0


def headline(crs):
    """Worst case over the problems of each target ratio."""
    out = {}
    for key in ("vs_scipy", "vs_diffrax"):
        vals = [(cr["summary"].get(key), cr["case"]) for cr in crs if cr["summary"].get(key)]
        if vals:
            v, where = min(vals)
            out[key] = {"min": v, "where": where, "all": {c: x for x, c in vals}}
    out["winners"] = {cr["case"]: cr["summary"]["best"].get("netpbc", {}).get("label") for cr in crs}
    return out


def profile_markdown(cr) -> str:
    prof = cr.get("profile") or {}
    lines = []
    e = prof.get("exact")
    if e:
        B = cr["B"]
        outside = 1 - e["bare"] / e["public_all"] if e.get("public_all") else None
        c = e.get("one_program_cost", {})
        lines.append(
            f"Profile of netpbc's `method=\"exact\"` here ({B:,} trajectories, best of 3): the public call takes "
            f"{1e3 * e['public_all']:.0f} ms on all cores" + (f" ({1e3 * e['public_1']:.0f} ms with `workers=1`)" if "public_1" in e else "")
            + f"; the same call traced into one jitted program {1e3 * e['one_program']:.0f} ms (XLA: "
            f"{c.get('flops', 0) / 1e9:.2f} GFLOP, {c.get('bytes accessed', 0) / 1e9:.2f} GB of kernel operands); a bare "
            f"JAX scan of the exact transition `[x, 1] <- expm(0.1 G) [x, 1]` on the batch-last ("
            f"nx + 1, B) state {1e3 * e['bare']:.0f} ms ({1e3 * e['bare_batch_first']:.0f} ms with the batch-first copy of "
            "the saved states). "
            + (f"So {100 * outside:.0f} % of netpbc's time is spent outside the transition itself: evaluating the law's "
               "torque and the storage function at every saved point, the divergence/NaN bookkeeping, moving every field "
               "to the batch-first layout `(B, T, N, n)`, and splitting/joining the batch over the worker threads."
               if outside is not None and outside > 0.3 else ""))
    a = prof.get("arms")
    if a and "netpbc" in a:
        nb, hw = a["netpbc"], a["hand-written"]
        dsteps = {r["label"]: r.get("steps") for r in cr["results"] if r["family"] == "diffrax"}
        steps_txt = ", ".join(f"{k.replace('steps_', 'netpbc ')} {v}" for k, v in a.items() if k.startswith("steps_") and isinstance(v, int))
        lines.append(
            f"Profile of the arms (one vector-field evaluation on 1,000 samples, best of 50): netpbc's "
            f"`Network.vector_field` {nb['us_per_call']:.0f} us ({nb['ns_per_agent']:.0f} ns per agent; XLA: "
            f"{nb['flop_per_agent']:.0f} flop, {nb['transcendentals_per_agent']:.0f} transcendentals, "
            f"{nb['bytes_per_agent']:.0f} bytes per agent, {nb['kernels']} kernels) against the hand-written field of the "
            f"peers {hw['us_per_call']:.0f} us ({hw['ns_per_agent']:.0f} ns per agent; {hw['flop_per_agent']:.0f} flop, "
            f"{hw['transcendentals_per_agent']:.0f} transcendentals, {hw['bytes_per_agent']:.0f} bytes, {hw['kernels']} kernels)."
            + (f" Adaptive steps at the chosen settings: {steps_txt}; diffrax: "
               + ", ".join(f"{k.split(' ', 1)[1]} {v}" for k, v in dsteps.items() if v) + "." if steps_txt else ""))
    return "\n\n".join(lines)


def markdown(crs, feats, args, seconds):
    lines = [
        "## Monte Carlo at equal accuracy (`benchmarks/monte_carlo.py`)" if args.laws != "arms" else
        "## Monte Carlo at equal accuracy: two-link arms (`benchmarks/monte_carlo.py --laws arms`)",
        "",
        f"`python benchmarks/monte_carlo.py{' --quick' if args.quick else ''}"
        f"{'' if args.laws == ','.join(POINT_LAWS) else ' --laws ' + args.laws}` on {bench.machine()}, "
        f"`EQX_ON_ERROR={os.environ.get('EQX_ON_ERROR', '')}` (equinox's switch: diffrax's runtime checks compile "
        "without a host callback, which lets XLA run netpbc's worker threads concurrently; the diffrax peers run with it "
        "too). "
        f"The whole script took {seconds:.0f} s. netpbc methods in this checkout: "
        f"{', '.join(feats['methods'])}" + ("" if feats["workers"] else " (no `workers` option: one process, XLA's threads)") + ".",
        "",
        f"Horizon {args.t_final:g} s, outputs every {H:g} s; error = max |x - x_ref| over samples, saved times and "
        "state entries (q, v, edge state). Each method runs at the cheapest setting of its ladder that meets the target "
        "(fixed step: dt = 0.1/k; adaptive: rtol = atol in half decades). Wall times exclude compilation (the first "
        "call, which includes it, is listed) and are the best of up to "
        f"{args.repeats} calls; loops (scipy, python-control) are timed on a subset of trajectories and extrapolated "
        "linearly to the batch (they are Python loops over trajectories). CPU/wall: cores kept busy. "
        "\"netpbc's best is\": netpbc's fastest method (all cores) divided by this row's trajectories/s.",
        "",
    ]
    for cr in crs:
        s = cr["summary"]
        lines += [f"### {cr['title']} ({cr['case']}): {cr['B']:,} initial conditions, target error {cr['tol']:g}", "",
                  f"Reference: {cr['ref_note']}.", "", case_markdown(cr, s), ""]
        pm = profile_markdown(cr)
        if pm:
            lines += [pm, ""]
        nb = s["best"].get("netpbc")
        if nb:
            parts = [f"netpbc's winner: {nb['label']} ({nb['setting']})"]
            if "vs_scipy" in s:
                parts.append(f"{s['vs_scipy']:,.0f}x the best scipy loop (target >= 200x: {bench.verdict(s['vs_scipy'] >= 200)})")
            if "vs_diffrax" in s:
                goal = 2.0 if cr["case"] == "arms" else 1.5  # issue 25 item 7 raised the arms' target to 2x
                parts.append(f"{s['vs_diffrax']:.2f}x the best diffrax variant (target >= {goal:g}x: "
                             f"{bench.verdict(s['vs_diffrax'] >= goal)})")
            lines += ["; ".join(parts) + ".", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
