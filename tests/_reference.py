"""Independent numpy references for the test suite (no netpbc imports here).

Everything below is written from ``docs/THEORY.md`` and textbook formulas:

* dense incidence ``B`` (``B[tail, k] = -1``, ``B[head, k] = +1``) and Kronecker products;
* :func:`point_mass_closed_loop`: the closed loop of a point-mass network under each law as
  one matrix, assembled from the *law* (``tau = ...``) and the plant ``M v' = tau`` with
  selection matrices, not from the closed-loop equations the library documents;
* :class:`NumpyNetwork`: a nonlinear numpy vector field for any agent model given by numpy
  ``M(q)``, ``dM/dq`` and ``g(q)`` (the Coriolis matrix is built from Christoffel symbols),
  with the four laws of docs/THEORY.md and their storage functions;
* Spong's two-link arm (angles from the horizontal, gravity along ``-y``).

State layout of the references: ``x = [q.ravel(), v.ravel(), zeta.ravel()]`` with ``q, v``
of shape ``(N, n)`` (agent-major) and ``zeta`` of shape ``(E, n)`` (edge laws only).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

EDGE_LAWS = ("arcak", "artificial_spring")
LAWS = ("arcak", "artificial_spring", "slotine_li_sync", "backstepping_sync")


# ---------------------------------------------------------------------- graphs and gains
def incidence(N: int, edges) -> np.ndarray:
    """Dense ``N x E`` incidence matrix with ``B[tail, k] = -1`` and ``B[head, k] = +1``."""
    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    B = np.zeros((N, len(edges)))
    for k, (t, h) in enumerate(edges):
        B[t, k] -= 1.0
        B[h, k] += 1.0
    return B


def full(x, count: int, n: int) -> np.ndarray:
    """A gain given as scalar, ``(count,)`` or ``(count, n)`` broadcast to ``(count, n)``."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 1 and a.shape[0] == count:
        a = a[:, None]
    return np.broadcast_to(a, (count, n)).copy()


def full_setpoint(x, E: int, n: int) -> np.ndarray:
    """An edge set point given as scalar, ``(n,)`` or ``(E, n)`` broadcast to ``(E, n)``."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    return np.broadcast_to(a, (E, n)).copy()


def sync_matrix(B: np.ndarray, Pi_d: np.ndarray, Delta_d: np.ndarray) -> np.ndarray:
    """``A_d = diag(Pi_d) + B diag(Delta_d) B^T`` for one dof."""
    return np.diag(Pi_d) + (B * Delta_d) @ B.T


def sinusoid(t, amplitude, omega, phase, offset, n):
    """``(q_d, q_d', q_d'')`` of ``offset + amplitude sin(omega t + phase)``, each ``(n,)``."""
    a, w, p, o = (np.broadcast_to(np.asarray(x, float), (n,)) for x in (amplitude, omega, phase, offset))
    arg = w * t + p
    return o + a * np.sin(arg), a * w * np.cos(arg), -a * w**2 * np.sin(arg)


# ---------------------------------------------------------------------- point masses: one matrix
class LinearLayout:
    """Column layout of the extended vector ``w = [q, v, zeta, Qd, dQd, ddQd, 1]``.

    ``Qd = 1_N (x) q_d`` etc. The closed loop is ``x' = F w``: :attr:`nx` state columns, then
    the reference columns. Every quantity below is a matrix with ``W`` columns (a linear map of ``w``).
    """

    def __init__(self, N: int, E: int, n: int, edge_state: bool):
        self.N, self.E, self.n = N, E, n
        self.nq, self.ne = N * n, (E * n if edge_state else 0)
        self.nx = 2 * self.nq + self.ne
        self.W = self.nx + 3 * self.nq + 1
        I = np.eye(self.W)
        nq, ne = self.nq, self.ne
        o = 0
        self.q = I[o:o + nq]; o += nq  # noqa: E702
        self.v = I[o:o + nq]; o += nq  # noqa: E702
        self.zeta = I[o:o + ne]; o += ne  # noqa: E702
        self.Qd = I[o:o + nq]; o += nq  # noqa: E702
        self.dQd = I[o:o + nq]; o += nq  # noqa: E702
        self.ddQd = I[o:o + nq]; o += nq  # noqa: E702
        self.one = I[o:o + 1]

    def const(self, c: np.ndarray) -> np.ndarray:
        """The constant vector ``c`` as a linear map of ``w`` (through the trailing 1)."""
        return np.asarray(c, float).reshape(-1, 1) * self.one

    def reference_vector(self, qd, dqd, ddqd) -> np.ndarray:
        """``[Qd, dQd, ddQd, 1]`` for reference values of shape ``(n,)``."""
        k = lambda x: np.kron(np.ones(self.N), np.broadcast_to(np.asarray(x, float), (self.n,)))  # noqa: E731
        return np.concatenate([k(qd), k(dqd), k(ddqd), [1.0]])


def point_mass_closed_loop(law: str, N: int, edges, n: int, masses, gains: dict):
    """The closed loop of ``N`` point masses (``M_i = m_i I_n``, ``C = 0``, ``g = 0``).

    Args:
        law: one of :data:`LAWS`.
        gains: as the controllers take them (scalar, per agent/edge, per dof), keys
            ``K, K_z, z_d`` (arcak), ``Pi, K, K_zeta, zeta_d`` (artificial_spring),
            ``Pi, Delta, K`` (sync laws).

    Returns:
        ``(F, layout)`` with ``x' = F @ [x, r]``, ``r = layout.reference_vector(...)[...]``.
    """
    B = incidence(N, edges)
    E = B.shape[1]
    L = LinearLayout(N, E, n, law in EDGE_LAWS)
    Bn = np.kron(B, np.eye(n))  # (N n, E n), agent-major / edge-major
    node = lambda key: np.diag(full(gains[key], N, n).ravel())  # noqa: E731
    edge = lambda key: np.diag(full(gains[key], E, n).ravel())  # noqa: E731
    m = np.kron(np.asarray(np.broadcast_to(masses, (N,)), float), np.ones(n))
    M, Minv = np.diag(m), np.diag(1.0 / m)
    q, v, zeta, Qd, dQd, ddQd = L.q, L.v, L.zeta, L.Qd, L.dQd, L.ddQd
    qt = q - Qd
    if law == "arcak":
        K, Kz = node("K"), edge("K_z")
        zd = L.const(full_setpoint(gains["z_d"], E, n).ravel())
        s = v - dQd
        psi = Kz @ (zeta - zd)
        tau = M @ ddQd - K @ s - Bn @ psi  # C q_d' = 0 and g = 0 for point masses
        zdot = Bn.T @ v
    elif law == "artificial_spring":
        Pi, K, Kz = node("Pi"), node("K"), edge("K_zeta")
        zd = L.const(full_setpoint(gains["zeta_d"], E, n).ravel())
        vr = dQd - Pi @ qt
        s = v - vr
        vr_dot = ddQd - Pi @ (v - dQd)
        gradP = Kz @ (zeta - zd)
        u = -Bn @ gradP
        tau = M @ vr_dot - K @ s - Pi @ qt + u
        zdot = Bn.T @ s - gradP
    elif law in ("slotine_li_sync", "backstepping_sync"):
        Pi, K, Dl = node("Pi"), node("K"), edge("Delta")
        A = Pi + Bn @ Dl @ Bn.T  # per-dof Delta acts on its own dof (diagonal Dl)
        vr = dQd - A @ qt
        s = v - vr
        vr_dot = ddQd - A @ (v - dQd)
        tau = M @ vr_dot - K @ s
        if law == "backstepping_sync":
            tau = tau - A @ qt
        zdot = np.zeros((0, L.W))
    else:
        raise KeyError(law)
    F = np.vstack([v, Minv @ tau, zdot])
    return F, L


def expm_trajectory(F: np.ndarray, L: LinearLayout, x0: np.ndarray, r: np.ndarray, h: float, T: int) -> np.ndarray:
    """``x(k h)``, ``k = 0..T-1``, of ``x' = F [x, r]`` for a constant ``r``.

    The affine system ``x' = F_x x + c`` (``c = F_r r``) is made linear by augmenting the state
    with a constant 1: ``[x, 1]' = G [x, 1]``, ``G = [[F_x, c], [0, 0]]``; ``Phi = expm(h G)``
    is applied ``T - 1`` times. Returns ``(T, nx)``.
    """
    nx = L.nx
    G = np.zeros((nx + 1, nx + 1))
    G[:nx, :nx] = F[:, :nx]
    G[:nx, nx] = F[:, nx:] @ r
    Phi = scipy.linalg.expm(h * G)
    y = np.concatenate([x0, [1.0]])
    out = [y[:nx]]
    for _ in range(T - 1):
        y = Phi @ y
        out.append(y[:nx])
    return np.array(out)


def split_state(x: np.ndarray, N: int, E: int, n: int, edge_state: bool):
    """``x (..., nx)`` to ``q (..., N, n)``, ``v``, ``zeta (..., E, n)`` or None."""
    nq = N * n
    q = x[..., :nq].reshape(x.shape[:-1] + (N, n))
    v = x[..., nq:2 * nq].reshape(x.shape[:-1] + (N, n))
    zeta = x[..., 2 * nq:].reshape(x.shape[:-1] + (E, n)) if edge_state else None
    return q, v, zeta


# ---------------------------------------------------------------------- agents in numpy
def christoffel_C(dM: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``C_ij = sum_k Gamma_ijk v_k``, ``Gamma_ijk = 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i)``.

    ``dM[..., k, i, j] = dM_ij / dq_k`` (``(..., n, n, n)``), ``v (..., n)``; returns ``(..., n, n)``.
    """
    d = np.asarray(dM)
    gamma = 0.5 * (np.einsum("...kij->...ijk", d) + np.einsum("...jik->...ijk", d) - d)
    return np.einsum("...ijk,...k->...ij", gamma, v)


class SpongArms:
    """``N`` of Spong's planar two-link arms (Spong, Hutchinson & Vidyasagar, *Robot Modeling and
    Control*, Sec. 7.4): ``q1`` from the horizontal, ``q2`` relative to link 1, gravity along
    ``-y``. Each parameter is a scalar or ``(N,)``; methods take ``q, v`` of shape ``(N, 2)``."""

    dim = 2

    def __init__(self, N, m1=1.0, m2=1.0, l1=1.0, l2=1.0, lc1=0.5, lc2=0.5, I1=1 / 12, I2=1 / 12, gravity=9.81):
        b = lambda x: np.broadcast_to(np.asarray(x, float), (N,))  # noqa: E731
        self.N = N
        self.m1, self.m2, self.l1, self.l2 = b(m1), b(m2), b(l1), b(l2)
        self.lc1, self.lc2, self.I1, self.I2, self.g = b(lc1), b(lc2), b(I1), b(I2), b(gravity)

    def M(self, q):
        m1, m2, l1, lc1, lc2, I1, I2 = self.m1, self.m2, self.l1, self.lc1, self.lc2, self.I1, self.I2
        c2 = np.cos(q[:, 1])
        d11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + I1 + I2
        d12 = m2 * (lc2**2 + l1 * lc2 * c2) + I2
        d22 = m2 * lc2**2 + I2
        return np.stack([np.stack([d11, d12], -1), np.stack([d12, d22], -1)], -2)

    def dM(self, q):
        """``dM/dq_k`` on axis 1, ``(N, k, i, j)``: only ``q2`` enters ``M``."""
        a = -self.m2 * self.l1 * self.lc2 * np.sin(q[:, 1])
        out = np.zeros((self.N, 2, 2, 2))
        out[:, 1, 0, 0], out[:, 1, 0, 1], out[:, 1, 1, 0] = 2 * a, a, a
        return out

    def C(self, q, v):
        return christoffel_C(self.dM(q), v)

    def g_vec(self, q):
        g, m1, m2, l1, lc1, lc2 = self.g, self.m1, self.m2, self.l1, self.lc1, self.lc2
        c1, c12 = np.cos(q[:, 0]), np.cos(q[:, 0] + q[:, 1])
        return np.stack([(m1 * lc1 + m2 * l1) * g * c1 + m2 * lc2 * g * c12, m2 * lc2 * g * c12], -1)


class PointMasses:
    """``N`` point masses: ``M_i = m_i I_n``, ``C = 0``, ``g = 0``."""

    def __init__(self, masses, dim):
        self.m, self.dim = np.asarray(masses, float), dim
        self.N = self.m.shape[0]

    def M(self, q):
        return self.m[:, None, None] * np.eye(self.dim)

    def dM(self, q):
        return np.zeros((self.N,) + (self.dim,) * 3)

    def C(self, q, v):
        return np.zeros((self.N, self.dim, self.dim))

    def g_vec(self, q):
        return np.zeros((self.N, self.dim))


# ---------------------------------------------------------------------- the laws in numpy
def _mv(M, x):
    return np.einsum("nij,nj->ni", M, x)


class NumpyNetwork:
    """A network of agents under one law of docs/THEORY.md, in plain numpy with dense matrices.

    Args:
        law: one of :data:`LAWS`.
        agents: batched agents (:class:`SpongArms`, :class:`PointMasses`): ``M(q) (N, n, n)``,
            ``C(q, v) (N, n, n)``, ``g_vec(q) (N, n)``, attributes ``N``, ``dim``.
        edges: ``(tail, head)`` pairs.
        gains: as the controllers take them (see :func:`point_mass_closed_loop`).
        reference: ``t -> (q_d, q_d', q_d'')``, each ``(n,)``.
    """

    def __init__(self, law, agents, edges, gains, reference):
        self.law, self.agents, self.ref = law, agents, reference
        self.N, self.n = agents.N, agents.dim
        self.B = incidence(self.N, edges)
        self.E = self.B.shape[1]
        N, E, n = self.N, self.E, self.n
        g = {}
        for key in ("Pi", "K"):
            if key in gains:
                g[key] = full(gains[key], N, n)
        for key in ("K_z", "K_zeta", "Delta"):
            if key in gains:
                g[key] = full(gains[key], E, n)
        for key in ("z_d", "zeta_d"):
            if key in gains:
                g[key] = full_setpoint(gains[key], E, n)
        self.g = g
        if law in ("slotine_li_sync", "backstepping_sync"):
            self.A = [sync_matrix(self.B, g["Pi"][:, d], g["Delta"][:, d]) for d in range(n)]
        self.edge_state = law in EDGE_LAWS

    def apply_A(self, x):
        return np.stack([self.A[d] @ x[:, d] for d in range(self.n)], axis=1)

    def split(self, x):
        return split_state(x, self.N, self.E, self.n, self.edge_state)

    def control(self, t, q, v, zeta):
        """``(tau (N, n), zeta' (E, n) or None)`` from the law's definition in docs/THEORY.md."""
        qd, dqd, ddqd = self.ref(t)
        g, B, ag = self.g, self.B, self.agents
        M, C, grav = ag.M(q), ag.C(q, v), ag.g_vec(q)
        qt = q - qd
        if self.law == "arcak":
            s = v - dqd
            psi = g["K_z"] * (zeta - g["z_d"])
            u = -B @ psi
            tau = _mv(M, np.broadcast_to(ddqd, q.shape)) + _mv(C, np.broadcast_to(dqd, q.shape)) + grav
            return tau - g["K"] * s + u, B.T @ v
        if self.law == "artificial_spring":
            Pi = g["Pi"]
            vr = dqd - Pi * qt
            s = v - vr
            vr_dot = ddqd - Pi * (v - dqd)
            gradP = g["K_zeta"] * (zeta - g["zeta_d"])
            u = -B @ gradP
            tau = _mv(M, vr_dot) + _mv(C, vr) + grav
            return tau - g["K"] * s - Pi * qt + u, B.T @ s - gradP
        Aqt = self.apply_A(qt)
        vr = dqd - Aqt
        s = v - vr
        vr_dot = ddqd - self.apply_A(v - dqd)
        tau = _mv(M, vr_dot) + _mv(C, vr) + grav - g["K"] * s
        if self.law == "backstepping_sync":
            tau = tau - Aqt
        return tau, None

    def rhs(self, t, x):
        """``dx/dt`` of the flat state (for ``solve_ivp``): ``M v' = tau - C v - g``."""
        q, v, zeta = self.split(x)
        tau, zdot = self.control(t, q, v, zeta)
        ag = self.agents
        acc = np.linalg.solve(ag.M(q), (tau - _mv(ag.C(q, v), v) - ag.g_vec(q))[..., None])[..., 0]
        parts = [v.ravel(), acc.ravel()] + ([zdot.ravel()] if zdot is not None else [])
        return np.concatenate(parts)

    def storage(self, t, q, v, zeta):
        """The law's storage function (docs/THEORY.md) at one state."""
        qd, dqd, _ = self.ref(t)
        g = self.g
        M = self.agents.M(q)
        qt = q - qd
        kin = lambda s: 0.5 * np.sum(s * _mv(M, s))  # noqa: E731
        if self.law == "arcak":
            return kin(v - dqd) + 0.5 * np.sum(g["K_z"] * (zeta - g["z_d"]) ** 2)
        if self.law == "artificial_spring":
            s = v - dqd + g["Pi"] * qt
            return 0.5 * np.sum(g["Pi"] * qt**2) + kin(s) + 0.5 * np.sum(g["K_zeta"] * (zeta - g["zeta_d"]) ** 2)
        Aqt = self.apply_A(qt)
        s = v - dqd + Aqt
        if self.law == "slotine_li_sync":
            return kin(s)
        return 0.5 * np.sum(qt * Aqt) + kin(s)

    def storage_rate(self, t, q, v, zeta):
        """The closed form of ``dS/dt`` (docs/THEORY.md, ``u = 0``)."""
        qd, dqd, _ = self.ref(t)
        g = self.g
        qt = q - qd
        if self.law == "arcak":
            return -np.sum(g["K"] * (v - dqd) ** 2)
        if self.law == "artificial_spring":
            s = v - dqd + g["Pi"] * qt
            gradP = g["K_zeta"] * (zeta - g["zeta_d"])
            return -np.sum(g["Pi"] ** 2 * qt**2) - np.sum(g["K"] * s**2) - np.sum(gradP**2)
        Aqt = self.apply_A(qt)
        s = v - dqd + Aqt
        if self.law == "slotine_li_sync":
            return -np.sum(g["K"] * s**2)
        return -np.sum(Aqt**2) - np.sum(g["K"] * s**2)


def rk4_dt_limit_bisect(eigs) -> float:
    """Largest ``dt`` with ``|R(lambda dt)| <= 1`` for every eigenvalue with ``Re(lambda) < 0``,
    ``R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24``: along each ray ``z = lambda dt`` find the first exit
    from the stability region on a fine grid of ``|z|`` in (0, 4], then bisect the crossing."""
    R = lambda z: np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)  # noqa: E731
    lam = np.asarray(eigs, complex).ravel()
    lam = lam[np.abs(lam) > 1e-9 * np.abs(lam).max()]
    best = np.inf
    grid = np.linspace(0.0, 4.0, 40001)[1:]
    for u in lam:
        ray = u / abs(u)
        out = R(grid * ray) > 1 + 1e-13
        if not out.any():
            continue
        j = int(np.argmax(out))
        lo, hi = (grid[j - 1] if j else 0.0), grid[j]
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if R(mid * ray) <= 1 else (lo, mid)
        best = min(best, lo / abs(u))
    return best
