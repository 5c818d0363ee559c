"""A linearly-implicit Rosenbrock-W stepper for stiff arms (``method="rosw"``).

Method: ROS34PW2 of Rang & Angermann (2005), "New Rosenbrock W-methods of order 3 for partial
differential algebraic equations of index 1", BIT 45, 761-787 (Table 4.2): four stages, order 3
with an embedded order-2 solution, L-stable, stiffly accurate, and a *W-method*: it keeps
order 3 for any matrix ``T`` in place of the Jacobian ``f_y``. In the transformed form of
Hairer & Wanner (Solving ODEs II, Sec. IV.7, eq. (7.25)), one step of ``h`` from ``(t, y)``::

    (I / (h gamma) - T) u_i = f(t + alpha_i h, y + sum_{j<i} a_ij u_j) + sum_{j<i} (c_ij / h) u_j
                              + gamma_i h f_t
    y_1 = y + sum_i m_i u_i,        err = sum_i (m_i - mhat_i) u_i

(``a = A Gamma^-1``, ``C = diag(1/gamma) - Gamma^-1``, ``m = b Gamma^-1`` from the published
``A``, ``Gamma``, ``b``, ``bhat``; ``gamma_i`` the row sums of ``Gamma``; :data:`ROS34PW2`).

``T``: the Jacobian of the closed loop, refreshed once per saved block (``refresh="block"``;
the W property makes the lag harmless to the order), with the field's time derivative ``f_t``
(one JVP in ``t``; a W-method would allow 0, but the reference's rate enters the stiff rows
through ``K``, and leaving it out cost 1.5x the steps). With the mechanical structure
``T = [[0, I], [A, B]]`` (``A = d a / d q``, ``B = d a / d v`` of the accelerations ``a``) the
stage solve reduces to half the size::

    (c^2 I - c B - A) u_v = c r_v + A r_q,    u_q = (r_q + u_v) / c,    c = 1 / (h gamma)

factored once per step (LAPACK LU of a small dense matrix per sample). Two choices of ``T``:

* ``jacobian="network"`` (default): the exact ``A, B`` of the whole network, ``N n x N n`` per
  sample, from ``2 N n`` JVPs (one ``vmap``-ed JVP of the field per block);
* ``jacobian="agent"``: seed the same local coordinate of ALL agents at once (``2 n`` JVPs):
  agent ``i``'s rows get ``J_ii + sum_k J_ik``, for the laws' Laplacian couplings the decoupled
  agent's Jacobian, and the solve is ``N`` separate ``n x n`` ones. Cheaper per block, but it
  misses the couplings' stiff part (under Cor. 1, ``d a_i / d q_k = -M_i^-1 K Delta_ik``, of the
  size of the wrist's own rate), so the error control takes about twice as many steps on a
  ring of 7-joint arms (benchmarks/RESULTS.md, stiff_7joint): for networks too large for a
  dense per-sample solve.

Edge states (``zeta``, the laws that have them) and a law's agent state (``xi``) are treated explicitly (``T = 0`` in their
rows and columns).

Error estimate: the embedded difference filtered as in RADAU5 (Hairer & Wanner, Sec. IV.8):
``(I - h gamma T)^-1 err`` (one more stage solve). Unfiltered, the embedded method's
``Rhat(-inf) = 0.478`` (against ``R(-inf) = 0`` for the L-stable main method) makes the estimate
of a decaying stiff mode about 0.48 of its amplitude whatever the step, so the decay of a light
wrist's transient would be resolved to the tolerance at steps of ``~ tol^(1/4) / |lambda|``;
filtered, it is ``~ 1 / (gamma |h lambda|)`` times that, close to the true error (``R(z) - e^z``).
(On the iiwa14-like ring the steps are set by the non-stiff motion, and the filter saves a few
per cent of them.)

Step-size control: an I-controller on that error (RMS over the state of
``err / (atol + rtol max(|y|, |y_1|))``, step factor ``0.9 err^(-1/3)`` clipped to
``[0.2, 5]``, no growth after a rejection), inside each saved block (the steps end exactly on
the block's end; the proposed step carries over to the next block). ``per_sample=True``
(default): every sample has its own step size (a ``vmap`` of the block's while loop: the loop
runs as long as the slowest sample, the others masked, so it is as wide as a shared step, and
a failing sample cannot shrink the others' steps); ``False``: one step size for the whole
batch (the largest sample error decides; a sample whose error is not finite is left out and
flagged by the guard, but a finite, badly-scaled sample can exhaust ``max_steps`` for all).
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

from .state import State
from .steppers import Stepper, guard


# ---------------------------------------------------------------------- the tableau
def _transformed(gamma: float, A, Gamma, b, bhat):
    """``(alpha, gamma_i, a, c, m, e)`` of the transformed form from the published ``A, Gamma, b, bhat``."""
    A, Gamma, b, bhat = (np.asarray(x, float) for x in (A, Gamma, b, bhat))
    Gi = np.linalg.inv(Gamma)
    a = A @ Gi
    c = np.diag(np.full(len(b), 1.0 / gamma)) - Gi
    return A.sum(1), Gamma.sum(1), a, c, b @ Gi, (b - bhat) @ Gi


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


# ---------------------------------------------------------------------- the stepper
def _tree(f, *xs):
    return jax.tree_util.tree_map(f, *xs)


class RosenbrockW(Stepper):
    """Adaptive Rosenbrock-W method ROS34PW2 (order 3(2), L-stable) for stiff arms.

    ``simulate(net, q0, v0, dt=..., save_every=..., method="rosw")`` (``rtol = atol = 1e-10``) or
    ``method=RosenbrockW(rtol, atol)``: each saved block of ``save_every * dt`` seconds is
    integrated with steps chosen by the error control (``dt`` then only sets the output
    spacing), see the module docstring for the method, the W matrix and the shapes.

    Attributes:
        rtol: relative tolerance (traced: new values reuse the compiled rollout).
        atol: absolute tolerance (traced, likewise).
        max_steps: step budget (accepted plus rejected) of the whole rollout, as for
            :class:`~netpbc.steppers.Diffrax` (checked after each block; a block itself may take
            up to ``max_steps``); a sample that runs out is flagged (status 1).
        per_sample: one step size per sample (True, default: a sample's failure stays its own,
            and the vmapped loop is as wide as a shared one) or one for the batch (False).
        jacobian: ``"network"`` (default): ``T`` is the exact Jacobian of the whole network per
            sample (``2 N n`` JVPs, the stage solve one dense ``N n x N n`` LU per sample);
            ``"agent"``: the per-agent Jacobian (``2 n`` JVPs, ``N`` solves of ``n x n``), for
            large networks (see the module docstring for what it misses).
        refresh: ``"block"`` (default): ``T`` and ``f_t`` once per saved block, at its start (a
            W-method keeps its order with a lagged matrix); ``"step"``: at every step.
        adaptive: False: fixed steps of ``dt`` (no error control), for order studies.
        filter_error: True (default): the error estimate is ``(I - h gamma T)^-1 err``
            (module docstring); False: the raw embedded difference.

    Differentiable in reverse mode (``jax.grad``: a checkpointed while loop,
    ``equinox.internal.while_loop``) and ``vmap``-able; forward mode (``jax.jvp``) only with
    ``adaptive=False``.
    """

    remat_block: ClassVar[bool] = False  # the checkpointed while loop checkpoints itself
    rtol: Any = 1e-8
    atol: Any = 1e-8
    max_steps: int = eqx.field(static=True, default=100_000)
    per_sample: bool = eqx.field(static=True, default=True)
    jacobian: str = eqx.field(static=True, default="network")
    refresh: str = eqx.field(static=True, default="block")
    adaptive: bool = eqx.field(static=True, default=True)
    filter_error: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        if self.jacobian not in ("network", "agent"):
            raise ValueError(f"RosenbrockW(jacobian={self.jacobian!r}): use 'network' or 'agent'.")
        if self.refresh not in ("block", "step"):
            raise ValueError(f"RosenbrockW(refresh={self.refresh!r}): use 'block' or 'step'.")
        if not (isinstance(self.max_steps, (int, np.integer)) and self.max_steps >= 1):
            raise ValueError(f"RosenbrockW(max_steps={self.max_steps!r}): give a positive integer.")

    tableau: ClassVar[dict] = ROS34PW2

    @property
    def name(self) -> str:
        return "RosenbrockW(ROS34PW2)"

    field_effects: ClassVar[bool] = False

    def effects_refusal(self, names: str) -> str:
        return (f"method='rosw' (RosenbrockW) does not step networks with effects ({names}); use method='rk4' "
                "for them.")

    @property
    def shared_step(self) -> bool:
        return not self.per_sample

    # -------------------------------------------------------------- pieces
    def _coefficients(self):
        tab = self.tableau
        return _transformed(tab["gamma"], tab["A"], tab["Gamma"], tab["b"], tab["bhat"])

    def _jacobian(self, net, t, x: State):
        """``(A, B)``, the Jacobians of the accelerations in ``q`` and ``v`` as batches of
        matrices: ``"network"``: ``(B, Nn, Nn)`` per sample (``2 N n`` JVPs, one seed per
        coordinate); ``"agent"``: ``(N, B, n, n)``, agent ``i``'s ``sum_k d a_i / d q_k`` (``2 n``
        JVPs, the same coordinate of all agents seeded at once). One ``vmap`` over the seeds of
        one JVP of the field (the primal is evaluated once)."""
        N, n, Bs = x.q.shape
        accel = lambda q, v: net.vector_field(t, x._replace(q=q, v=v))[0].v  # noqa: E731
        if self.jacobian == "network":
            eye = jnp.eye(N * n, dtype=x.q.dtype).reshape(N * n, N, n, 1)
        else:
            eye = jnp.broadcast_to(jnp.eye(n, dtype=x.q.dtype)[:, None, :, None], (n, N, n, 1))
        seeds = jnp.broadcast_to(eye, eye.shape[:-1] + (Bs,))
        zero = jnp.zeros_like(seeds)
        cols = jax.vmap(lambda a, b: jax.jvp(accel, (x.q, x.v), (a, b))[1])(
            jnp.concatenate([seeds, zero]), jnp.concatenate([zero, seeds]))  # (2m, N, n, B)
        m = seeds.shape[0]
        if self.jacobian == "network":
            cols = cols.reshape(2 * m, N * n, Bs)
            to_mat = lambda c: jnp.transpose(c, (2, 1, 0))  # noqa: E731  (col, row, B) -> (B, row, col)
        else:
            to_mat = lambda c: jnp.transpose(c, (1, 3, 2, 0))  # noqa: E731  (col, N, row, B) -> (N, B, row, col)
        return to_mat(cols[:m]), to_mat(cols[m:])

    def _vec(self, y):
        """``(N, n, B)`` to the matrices' vector layout."""
        N, n, Bs = y.shape
        return y.reshape(N * n, Bs).T if self.jacobian == "network" else jnp.transpose(y, (0, 2, 1))

    def _unvec(self, u, shape):
        N, n, Bs = shape
        return u.T.reshape(N, n, Bs) if self.jacobian == "network" else jnp.transpose(u, (0, 2, 1))

    def linearize(self, net, t, x: State):
        """``(A, B, f_t)``: the W matrix's Jacobians (:meth:`_jacobian`) and the field's time
        derivative ``f_t`` (a :class:`State`, one JVP in ``t``: the reference's rate enters the
        stiff rows, so it is kept rather than set to 0)."""
        Aq, Bv = self._jacobian(net, t, x)
        t = jnp.asarray(t, x.q.dtype)
        ft = jax.tree_util.tree_map(jnp.asarray, jax.jvp(lambda s: net.vector_field(s, x)[0], (t,), (jnp.ones_like(t),))[1])
        return Aq, Bv, ft

    def _w_factor(self, Aq, Bv, c):
        """LU factors of ``c^2 I - c B - A`` (a batch of small dense matrices)."""
        m = Aq.shape[-1]
        return jax.scipy.linalg.lu_factor((c * c) * jnp.eye(m, dtype=Aq.dtype) - c * Bv - Aq)

    def _w_solve(self, fac, Aq, c, r: State) -> State:
        """The stage solve ``(I / (h gamma) - T) u = r`` in the mechanical reduction."""
        rq = self._vec(r.q)
        rhs = c * self._vec(r.v) + jnp.einsum("...ij,...j->...i", Aq, rq)
        lu, piv = fac
        lead = lu.shape[:-2]
        solve = lambda l, p, y: jax.scipy.linalg.lu_solve((l, p), y)  # noqa: E731
        for _ in lead:
            solve = jax.vmap(solve)
        uv = self._unvec(solve(lu, piv, rhs), r.q.shape)
        return State((r.q + uv) / c, uv, None if r.zeta is None else r.zeta / c, None if r.xi is None else r.xi / c)

    def _step(self, net, t, x: State, h, jac):
        """One step of ``h`` (scalar or ``(B,)``): ``(x_1, err)``.

        The stages run in a ``lax.fori_loop`` over the tableau's rows, so the compiled program
        holds one copy of the vector field (not one per stage: a 7-joint ring compiles about
        that much faster); the stage increments ``u_j`` ride in the loop stacked along a leading
        stage axis, zero until computed, so the row sums over ``j < i`` are dense contractions.
        """
        alpha, gsum, a, cc, m, e = self._coefficients()
        gamma = self.tableau["gamma"]
        Aq, Bv, ft = jac if jac is not None else self.linearize(net, t, x)
        c = 1.0 / (h * gamma)
        fac = self._w_factor(Aq, Bv, c)
        S = len(m)
        dtype = x.q.dtype
        a_, cc_, alpha_, gsum_ = (jnp.asarray(np.asarray(v, dtype=float), dtype) for v in (a, cc, alpha, gsum))
        rows = lambda w, us: _tree(lambda u: jnp.tensordot(w, u, axes=1), us)  # noqa: E731  sum_j w_j u_j

        def stage(i, us):
            xi = _tree(jnp.add, x, rows(a_[i], us))
            fi = net.vector_field(t + alpha_[i] * h, xi)[0]
            ri = _tree(lambda f, d, cu: f + (gsum_[i] * h) * d + cu / h, fi, ft, rows(cc_[i], us))
            ui = self._w_solve(fac, Aq, c, ri)
            return _tree(lambda U, u: U.at[i].set(u), us, ui)

        us = jax.lax.fori_loop(0, S, stage, _tree(lambda leaf: jnp.zeros((S,) + leaf.shape, leaf.dtype), x))
        x1 = _tree(jnp.add, x, rows(jnp.asarray(np.asarray(m, dtype=float), dtype), us))
        err = rows(jnp.asarray(np.asarray(e, dtype=float), dtype), us)
        if self.filter_error:  # (I - h gamma T)^-1 err = c (I / (h gamma) - T)^-1 err
            err = _tree(lambda u: c * u, self._w_solve(fac, Aq, c, err))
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
        jac0 = None if self.refresh == "step" else self.linearize(net, t0, x)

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
        def one(carry, _):
            x, j = carry
            x1, _ = self._step(net, t0 + j.astype(dt.dtype) * dt, x, dt, None)
            return (x1, j + 1), None

        (x1, _), _ = jax.lax.scan(one, (x, jnp.zeros((), jnp.int32)), None, length=block)
        return x1

    def _per_sample(self, fn, *args):
        """``fn`` on every sample alone (batch axis last in, leading per-sample axis out)."""
        def one(x, *rest):
            return fn(_tree(lambda a: a[..., None], x), *rest)

        return jax.vmap(one, in_axes=(-1,) + (0,) * (len(args) - 1), out_axes=0)(*args)

    # -------------------------------------------------------------- the contract
    def init(self, net, x0, t0, dt, block):
        """``aux = (h, steps)``: the proposed step (s) and the steps taken so far (accepted and
        rejected), each ``(B,)`` per sample (``per_sample=True``) or scalars."""
        h_block = block * dt
        if not self.adaptive:
            return (jnp.asarray(dt), jnp.zeros((), jnp.int32))
        if self.per_sample:
            h = self._per_sample(lambda x: self._initial_step(net, t0, x, h_block), x0)
        else:
            h = self._initial_step(net, t0, x0, h_block)
        return (h, jnp.zeros(jnp.shape(h), jnp.int32))

    def advance(self, net, aux, t, x, dt, block, status, tfail):
        h, used = aux
        t1 = t + block * dt
        if not self.adaptive:
            x1 = self._fixed_block(net, t, x, dt, block)
            x_new, status, tfail = guard(t, block * dt, x, x1, status, tfail)
            return x_new, None, (h, used + block), status, tfail
        if self.per_sample:
            x1, h, steps, ok = self._per_sample(lambda xx, hh: self._solve_block(net, t, t1, xx, hh), x, h)
            x1 = _tree(lambda a: jnp.moveaxis(a, 0, -1)[..., 0, :], x1)  # steps: (B,)
        else:
            x1, h, steps, ok = self._solve_block(net, t, t1, x, h)
            ok = jnp.broadcast_to(ok, status.shape)
        used = used + steps
        x_new, status, tfail = guard(t, block * dt, x, x1, status, tfail, ~ok | (used > self.max_steps))
        return x_new, None, (h, used), status, tfail
