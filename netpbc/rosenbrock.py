"""A linearly-implicit Rosenbrock-W stepper for stiff arms, with a cheap per-agent W matrix.

Method: ROS34PW2 of Rang & Angermann (2005), "New Rosenbrock W-methods of order 3 for partial
differential algebraic equations of index 1", BIT 45, 761-787 (Table 4.2): four stages, order 3
with an embedded order-2 solution, L-stable, stiffly accurate, and a *W-method*: it keeps
order 3 for any matrix ``T`` in place of the Jacobian ``f_y``. In the transformed form of
Hairer & Wanner (Solving ODEs II, Sec. IV.7, eq. (7.25)), one step of ``h`` from ``(t, y)``::

    (I / (h gamma) - T) u_i = f(t + alpha_i h, y + sum_{j<i} a_ij u_j) + sum_{j<i} (c_ij / h) u_j
    y_1 = y + sum_i m_i u_i,        err = sum_i (m_i - mhat_i) u_i

(``a = A Gamma^-1``, ``C = diag(1/gamma) - Gamma^-1``, ``m = b Gamma^-1`` from the published
``A``, ``Gamma``, ``b``, ``bhat``; :data:`ROS34PW2`). ``f_t`` is taken as 0, which a W-method
allows (the time column of the augmented system's ``T``).

``T`` here: the *per-agent* Jacobian of the accelerations, obtained by seeding the same local
coordinate of ALL agents at once (``2 n`` JVPs, one batched evaluation of the field, instead
of ``2 N n``): agent ``i``'s rows get ``J_ii + sum_k J_ik``, for the Laplacian couplings of the
laws the decoupled agent's Jacobian. The stiff modes of an arm (a light wrist under the damping
gain ``K``: rate ``~ K / I_wrist``) are agent-local, so they are treated implicitly; the
couplings are not stiff. With the mechanical structure ``T_i = [[0, I], [A_i, B_i]]`` the stage
solve is one ``n x n`` solve per agent and sample::

    (c^2 I - c B_i - A_i) u_v = c r_v + A_i r_q,    u_q = (r_q + u_v) / c,    c = 1 / (h gamma)

by an unrolled LU factorisation with partial pivoting (array operations over agents and
samples, no LAPACK call inside the loop), factored once per step. Edge states (``zeta``,
the laws that have them) are treated explicitly (``T = 0`` in their rows).

Step-size control: an I-controller on the embedded error (RMS over the state of
``err / (atol + rtol max(|y|, |y_1|))``, step factor ``0.9 err^(-1/3)`` clipped to
``[0.2, 5]``, no growth after a rejection), inside each saved block (the steps end exactly on
the block's end; the proposed step carries over to the next block). ``per_sample=False``: one
step size for the whole batch (the largest sample error decides; a sample whose error is not
finite is left out, and flagged by the guard); ``True``: every sample has its own.
``adaptive=False``: fixed steps of the rollout's ``dt`` (order studies; no error control).

Shapes: the rollout's batch-last state ``q, v: (N, n, B)`` (rad, rad/s), ``zeta: (E, n, B)``;
``dt`` and times in s; ``rtol`` dimensionless, ``atol`` in state units.
"""

from __future__ import annotations

from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .network import Network, State
from .steppers import Stepper, guard


# ---------------------------------------------------------------------- the tableau
def _transformed(gamma: float, A, Gamma, b, bhat):
    """``(alpha, a, c, m, e)`` of the transformed form from the published ``A, Gamma, b, bhat``."""
    A, Gamma, b, bhat = (np.asarray(x, float) for x in (A, Gamma, b, bhat))
    Gi = np.linalg.inv(Gamma)
    a = A @ Gi
    c = np.diag(np.full(len(b), 1.0 / gamma)) - Gi
    return A.sum(1), a, c, b @ Gi, (b - bhat) @ Gi


_G = 0.435866521508459  # gamma of ROS34PW2
ROS34PW2 = dict(
    gamma=_G,
    A=[[0, 0, 0, 0], [0.87173304301691801, 0, 0, 0], [0.84457060015369423, -0.11299064236484185, 0, 0],
       [0, 0, 1.0, 0]],
    Gamma=[[_G, 0, 0, 0], [-0.87173304301691801, _G, 0, 0], [-0.90338057013044082, 0.054180672388095326, _G, 0],
           [0.24212380706095346, -1.2232505839045147, 0.54526025533510214, _G]],
    b=[0.24212380706095346, -1.2232505839045147, 1.5452602553351020, _G],
    bhat=[0.37810903145819369, -0.096042292212423178, 0.5, 0.2179332607542295],
    order=3,
)  #: Rang & Angermann (2005), Table 4.2 (the published Rosenbrock form)


# ---------------------------------------------------------------------- small dense algebra
def lu_factor(rows: list) -> tuple:
    """LU with partial pivoting of ``n x n`` matrices given as ``n`` rows ``(..., n, B)`` (the
    matrix index second to last), written out as array operations over the leading and batch
    axes. Returns ``(U rows, multipliers, pivot choices, inverse pivots)`` for :func:`lu_solve`."""
    n = len(rows)
    rows = list(rows)
    L, picks, inv = {}, [], []
    for k in range(n):
        best, pick = rows[k], jnp.zeros(rows[k].shape[:-2] + rows[k].shape[-1:], jnp.int32) + k
        for i in range(k + 1, n):
            take = jnp.abs(rows[i][..., k, :]) > jnp.abs(best[..., k, :])
            best = jnp.where(take[..., None, :], rows[i], best)
            pick = jnp.where(take, i, pick)
        old_k = rows[k]
        rows[k] = best
        for i in range(k + 1, n):
            rows[i] = jnp.where((pick == i)[..., None, :], old_k, rows[i])
        picks.append(pick)
        inv.append(1.0 / rows[k][..., k, :])
        for i in range(k + 1, n):
            L[i, k] = rows[i][..., k, :] * inv[k]
            rows[i] = rows[i] - L[i, k][..., None, :] * rows[k]
    return rows, L, picks, inv


def lu_solve(fac: tuple, rhs: list) -> list:
    """Solve with :func:`lu_factor`'s factors; ``rhs``: ``n`` entries ``(..., B)``."""
    U, L, picks, inv = fac
    n = len(U)
    y = list(rhs)
    for k in range(n):  # the row swaps and the forward elimination, in factorisation order
        old_k = y[k]
        y[k] = sum(jnp.where(picks[k] == i, y[i], 0.0) for i in range(k, n))
        for i in range(k + 1, n):
            y[i] = jnp.where(picks[k] == i, old_k, y[i])
        for i in range(k + 1, n):
            y[i] = y[i] - L[i, k] * y[k]
    x = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for j in range(i + 1, n):
            acc = acc - U[i][..., j, :] * x[j]
        x[i] = acc * inv[i]
    return x


# ---------------------------------------------------------------------- the stepper
def _tree(f, *xs):
    return jax.tree_util.tree_map(f, *xs)


def _combine(x: State, coefs, us) -> State:
    """``x + sum_j coefs[j] us[j]`` (Python-float coefficients; zeros skipped)."""
    out = x
    for cj, uj in zip(coefs, us):
        if cj != 0.0:
            out = _tree(lambda o, u, cj=cj: o + cj * u, out, uj)
    return out


class RosenbrockW(Stepper):
    """Adaptive Rosenbrock-W method ROS34PW2 (order 3(2), L-stable) with a per-agent W matrix.

    ``simulate(net, q0, v0, dt=..., save_every=..., method="rosw", rtol=..., atol=...)`` or
    ``stepper=RosenbrockW(rtol, atol)``: each saved block of ``save_every * dt`` seconds is
    integrated with steps chosen by the error control (``dt`` then only sets the output
    spacing), see the module docstring for the method, the W matrix and the shapes.

    Attributes:
        rtol, atol: tolerances (traced: new values reuse the compiled rollout).
        max_steps: step budget (accepted plus rejected) of one saved block; a block that runs
            out flags every sample still in it (status 1).
        per_sample: one step size per sample (True) or one for the batch (False, default).
        jacobian: ``"step"`` (default): the W matrix's Jacobian at every step; ``"block"``: once
            per saved block at its start (a W-method keeps its order with a lagged matrix).
        adaptive: False: fixed steps of ``dt`` (no error control), for order studies.

    Differentiable in reverse mode (``jax.grad``: a checkpointed while loop,
    ``equinox.internal.while_loop``) and ``vmap``-able; forward mode (``jax.jvp``) only with
    ``adaptive=False``.
    """

    remat_block: ClassVar[bool] = False  # the checkpointed while loop checkpoints itself
    rtol: Any = 1e-8
    atol: Any = 1e-8
    max_steps: int = eqx.field(static=True, default=20_000)
    per_sample: bool = eqx.field(static=True, default=False)
    jacobian: str = eqx.field(static=True, default="step")
    adaptive: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        if self.jacobian not in ("step", "block"):
            raise ValueError(f"RosenbrockW(jacobian={self.jacobian!r}): use 'step' or 'block'.")
        if not (isinstance(self.max_steps, (int, np.integer)) and self.max_steps >= 1):
            raise ValueError(f"RosenbrockW(max_steps={self.max_steps!r}): give a positive integer.")

    tableau: ClassVar[dict] = ROS34PW2

    @property
    def name(self) -> str:
        return "RosenbrockW(ROS34PW2)"

    def check(self, net: Network) -> None:
        if net.effects:
            raise ValueError(
                "method='rosw' (RosenbrockW) does not step networks with effects (saturation, delay, packet "
                f"loss, noise: {[type(e).__name__ for e in net.effects]}); use method='rk4' for them."
            )

    # -------------------------------------------------------------- pieces
    def _coefficients(self):
        tab = self.tableau
        return _transformed(tab["gamma"], tab["A"], tab["Gamma"], tab["b"], tab["bhat"])

    def block_jacobian(self, net: Network, t, x: State):
        """The per-agent Jacobian of the accelerations, ``(A, B)``: ``A[i][:, a, :, s]`` =
        ``sum_k d a_(i,a) / d q_(k,b)`` as rows ``A[a]: (N, n, B)`` over ``b`` (likewise ``B``
        for ``v``), from ``2 n`` JVPs with the same coordinate of all agents seeded."""
        n = x.q.shape[1]
        accel = lambda q, v: net.vector_field(t, State(q, v, x.zeta))[0].v  # noqa: E731
        eye = jnp.eye(n, dtype=x.q.dtype)
        seeds = jnp.broadcast_to(eye[:, None, :, None], (n,) + x.q.shape)  # (n_b, N, n, B)
        zero = jnp.zeros_like(seeds)
        tq = jnp.concatenate([seeds, zero])
        tv = jnp.concatenate([zero, seeds])
        cols = jax.vmap(lambda a, b: jax.jvp(accel, (x.q, x.v), (a, b))[1])(tq, tv)  # (2n, N, n_a, B)
        Aq = jnp.moveaxis(cols[:n], 0, 2)  # (N, n_a, n_b, B)
        Bv = jnp.moveaxis(cols[n:], 0, 2)
        return Aq, Bv

    def _w_factor(self, Aq, Bv, c):
        """Factor ``c^2 I - c B - A`` per agent and sample; ``c``: scalar or ``(B,)``."""
        n = Aq.shape[1]
        eye = jnp.eye(n, dtype=Aq.dtype)[None, :, :, None]
        Mw = (c * c) * eye - c * Bv - Aq
        return lu_factor([Mw[:, a] for a in range(n)])

    def _w_solve(self, fac, Aq, c, r: State) -> State:
        n = Aq.shape[1]
        Ar = sum(Aq[:, :, b] * r.q[:, None, b] for b in range(n))  # (N, n, B)
        rhs = c * r.v + Ar
        uv = jnp.stack(lu_solve(fac, [rhs[:, a] for a in range(n)]), axis=1)
        uq = (r.q + uv) / c
        uz = None if r.zeta is None else r.zeta / c
        return State(uq, uv, uz)

    def _step(self, net, t, x: State, h, jac):
        """One step of ``h`` (scalar or ``(B,)``): ``(x_1, err)``."""
        alpha, a, cc, m, e = self._coefficients()
        gamma = self.tableau["gamma"]
        Aq, Bv = jac if jac is not None else self.block_jacobian(net, t, x)
        c = 1.0 / (h * gamma)
        fac = self._w_factor(Aq, Bv, c)
        us = []
        for i in range(len(m)):
            xi = _combine(x, a[i, :i], us)
            fi = net.vector_field(t + alpha[i] * h, xi)[0]
            ri = fi
            for j in range(i):
                if cc[i, j] != 0.0:
                    ri = _tree(lambda r, u, cij=cc[i, j]: r + (cij / h) * u, ri, us[j])
            us.append(self._w_solve(fac, Aq, c, ri))
        x1 = _combine(x, m, us)
        err = _combine(_tree(jnp.zeros_like, x), e, us)
        return x1, err

    def _error_norm(self, x, x1, err):
        """RMS of the scaled error per sample, ``(B,)``."""
        sq, count = 0.0, 0
        for y0, y1, ey in zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(x1),
                              jax.tree_util.tree_leaves(err)):
            if not y0.size:
                continue
            sc = self.atol + self.rtol * jnp.maximum(jnp.abs(y0), jnp.abs(y1))
            r = (ey / sc).reshape(-1, y0.shape[-1])
            sq = sq + jnp.sum(r * r, axis=0)
            count += r.shape[0]
        return jnp.sqrt(sq / count)

    def _initial_step(self, net, t, x, h_block):
        """Hairer-Norsett-Wanner's first guess ``0.01 |x| / |f|`` (scaled norms), at most the block."""
        f0 = net.vector_field(t, x)[0]
        d0 = self._error_norm(x, x, x)
        d1 = self._error_norm(x, x, f0)
        h0 = jnp.where((d0 > 1e-5) & (d1 > 1e-5), 0.01 * d0 / jnp.where(d1 > 0, d1, 1.0), 1e-6)
        return jnp.min(jnp.minimum(h0, h_block))

    # -------------------------------------------------------------- the block
    def _solve_block(self, net, t0, t1, x: State, h):
        """Adaptive steps from ``t0`` to ``t1``: ``(x_1, h_next, steps, ok)``."""
        import equinox.internal as eqxi

        span = t1 - t0
        order = self.tableau["order"]
        jac0 = self.block_jacobian(net, t0, x) if self.jacobian == "block" else None

        def cond(carry):
            t, _, _, steps, ok = carry
            return (t < t1) & ok & (steps < self.max_steps)

        def body(carry):
            t, x, h, steps, ok = carry
            remaining = t1 - t
            last = h >= remaining * (1 - 1e-9) / 1.05  # stretch a step by up to 5% to end on t1
            hh = jnp.where(last, remaining, h)
            x1, err = self._step(net, t, x, hh, jac0)
            en = self._error_norm(x, x1, err)
            fin = jnp.isfinite(en)
            en = jnp.max(jnp.where(fin, en, 0.0))  # a non-finite sample: left to the guard
            accept = en <= 1.0
            fac = jnp.clip(0.9 * jnp.where(en > 0, en, 1e-10) ** (-1.0 / order), 0.2, 5.0)
            fac = jnp.where(accept, fac, jnp.minimum(fac, 1.0))
            h_new = jnp.where(accept & last, jnp.maximum(h, hh * fac), hh * fac)
            x = _tree(lambda a, b: jnp.where(accept, b, a), x, x1)
            t = jnp.where(accept, jnp.where(last, t1, t + hh), t)
            ok = ok & (h_new > 1e-12 * span)
            return t, x, h_new, steps + 1, ok

        # per_sample: B = 1 here (vmapped), so the shared step is that sample's own
        carry = (t0, x, h, jnp.zeros((), jnp.int32), jnp.ones((), bool))
        t, x1, h, steps, ok = eqxi.while_loop(cond, body, carry, max_steps=self.max_steps, kind="checkpointed")
        ok = ok & (t >= t1)
        return x1, h, steps, ok

    def _fixed_block(self, net, t0, x, dt, block):
        def one(x, j):
            x1, _ = self._step(net, t0 + j.astype(dt.dtype) * dt, x, dt, None)
            return x1, None

        x1, _ = jax.lax.scan(one, x, jnp.arange(block))
        return x1

    def _per_sample(self, fn, *args):
        """``fn`` on every sample alone (batch axis last in, leading per-sample axis out)."""
        def one(x, *rest):
            return fn(_tree(lambda a: a[..., None], x), *rest)

        return jax.vmap(one, in_axes=(-1,) + (0,) * (len(args) - 1), out_axes=0)(*args)

    # -------------------------------------------------------------- the contract
    def init(self, net, x0, t0, dt, block):
        """``aux = (h, steps)``: the proposed step (s; ``(B,)`` per sample) and the steps taken."""
        h_block = block * dt
        if not self.adaptive:
            return (jnp.asarray(dt), jnp.zeros((), jnp.int32))
        if self.per_sample:
            h = self._per_sample(lambda x: self._initial_step(net, t0, x, h_block), x0)
        else:
            h = self._initial_step(net, t0, x0, h_block)
        return (h, jnp.zeros((), jnp.int32))

    def advance(self, net, aux, t, x, dt, block, status, tfail):
        h, used = aux
        t1 = t + block * dt
        if not self.adaptive:
            x1 = self._fixed_block(net, t, x, dt, block)
            x_new, status, tfail = guard(t, block * dt, x, x1, status, tfail)
            return x_new, None, (h, used + block), status, tfail
        if self.per_sample:
            x1, h, steps, ok = self._per_sample(lambda xx, hh: self._solve_block(net, t, t1, xx, hh), x, h)
            x1 = _tree(lambda a: jnp.moveaxis(a, 0, -1)[..., 0, :], x1)
            steps = jnp.max(steps)
        else:
            x1, h, steps, ok = self._solve_block(net, t, t1, x, h)
            ok = jnp.broadcast_to(ok, status.shape)
        x_new, status, tfail = guard(t, block * dt, x, x1, status, tfail, ~ok)
        return x_new, None, (h, used + steps), status, tfail
