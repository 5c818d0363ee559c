"""The agent-model interface (paper eq. 1), for one agent.

An agent obeys ``M(q) dv/dt + C(q, v) v + g(q) = tau + f_passive(q, v)``, ``dq/dt = v``, with
``q, v, tau`` of shape ``(n,)`` and ``C`` in Christoffel form (``Mdot - 2C`` skew). A model is
an :class:`equinox.Module` whose array fields are physical parameters. Each parameter is a
scalar (all agents alike) or has one extra leading axis of length ``N`` (one value per agent);
:meth:`Model.broadcast_agents` turns both into the per-agent form the network vmaps over.

Subclasses implement :meth:`mass`, :meth:`gravity` and either :meth:`coriolis` or
:meth:`coriolis_times`; they may override :meth:`inverse_dynamics` /
:meth:`forward_dynamics` with cheaper closed forms.

Passive forces (``passive(q, v)``, default zero: joint damping and springs) are applied by the
plant; the laws compensate them in their reference terms (``-passive(q, v_r)``, see
:mod:`netpbc.controllers.base`), so the closed loop sees ``passive(q, v) - passive(q, v_r)``,
``-D s`` for linear dampers ``D``: the theorems hold with ``K + D`` (docs/THEORY.md,
"Certificates and tight rates"). Forces outside ``passive`` (MuJoCo's friction loss, a
constraint) are not covered; :meth:`uncompensated_forces` names them and
:class:`~netpbc.Network` warns.

**Declarations.** What a model claims about its own dynamics is a declaration of the class that
defines the dynamics it is about, never inherited past an override (docs/THEORY.md, "Passive
forces", "What is credited"):

* ``is_linear = True``: ``M`` constant, ``C = 0``, ``g = 0`` and a passive force affine in
  ``(q, v)`` (the affine fast paths of :mod:`netpbc.linear`). A subclass that overrides any of
  :data:`DYNAMICS` (``passive``, ``mass``, ``inverse_dynamics``, ...) is not linear unless its
  own body says ``is_linear = True`` again (:meth:`Model.affine_dynamics`).
* ``passive_linear_damper = True``: ``passive(q, v) = f_0(q) - D v`` with a constant ``D``
  (linear dampers, any springs): the certificates credit ``D``. Without it, a model credits
  only the constant it proves with :meth:`Model.incremental_damping`; otherwise no damping
  (:meth:`Model.damping_matrix`).

:meth:`mass_upper_bound` is a rigorous upper bound of ``lambda_max(M(q))`` over every ``q``
(None when the model has none): the certificates' rates use it, so they hold along the whole
trajectory and not only at the saved points.
"""

from __future__ import annotations

import functools

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import is_concrete


class Model(eqx.Module):
    """Base class of agent models. See the module docstring for the equations.

    Attributes:
        dim: ``n``, degrees of freedom of one agent (static).
    """

    dim: eqx.AbstractVar[int]

    # base ndim of each array parameter (0 = scalar per agent); fields not listed are scalars
    param_ndim: ClassVar[dict] = {}
    # M constant, C = 0, g = 0 and a passive force affine in (q, v): the closed loop of an affine law is
    # affine. Honoured only for the class that declares it (affine_dynamics): not past an override.
    is_linear: ClassVar[bool] = False
    # passive(q, v) = f_0(q) - D v with a constant D (linear dampers, any springs); same rule (passive)
    passive_linear_damper: ClassVar[bool] = False
    # constructor argument name of a field where they differ (for error messages)
    arg_names: ClassVar[dict] = {}

    # ------------------------------------------------------------------ interface (one agent)
    def mass(self, q: jax.Array) -> jax.Array:
        """Inertia matrix ``M(q)``: ``q (n,)`` to ``(n, n)``, symmetric positive definite."""
        raise NotImplementedError

    def coriolis(self, q: jax.Array, v: jax.Array) -> jax.Array:
        """Coriolis matrix ``C(q, v)`` (Christoffel form), ``(n, n)``.

        Default: columns of ``C(q, v) e_j`` from :meth:`coriolis_times`.
        """
        eye = jnp.eye(self.dim, dtype=q.dtype)
        return jax.vmap(lambda e: self.coriolis_times(q, v, e), out_axes=1)(eye)

    def coriolis_times(self, q: jax.Array, v: jax.Array, w: jax.Array) -> jax.Array:
        """``C(q, v) w``, ``(n,)``, without forming ``C`` where that is cheaper. Default ``C @ w``."""
        return self.coriolis(q, v) @ w

    def gravity(self, q: jax.Array) -> jax.Array:
        """Potential force ``g(q) = dP/dq``, ``(n,)`` (N or N m per dof)."""
        raise NotImplementedError

    def passive(self, q: jax.Array, v: jax.Array) -> jax.Array:
        """Passive generalized force the plant adds (damping, springs), ``(n,)``. Default zero."""
        return jnp.zeros_like(v)

    def has_passive_forces(self) -> bool:
        """Whether :meth:`passive` may be non-zero (static; the laws then compensate it): a model's
        ``has_passive`` flag where it has one (MJCF), else whether the class overrides :meth:`passive`."""
        if hasattr(self, "has_passive"):
            return bool(self.has_passive)
        return type(self).passive is not Model.passive

    def declares(self, flag: str) -> bool:
        """Whether this model's class declares ``flag`` (``"is_linear"``, ``"passive_linear_damper"``,
        or a hook such as ``"incremental_damping"``) for the dynamics it actually runs.

        The class that gives ``flag`` its value must be the class, or a subclass of the class,
        that defines each method the flag is about (:data:`DECLARED_ABOUT`): a subclass that
        overrides ``passive`` (``mass``, ...) inherits no claim about it unless its own body
        restates the flag. Static (class attributes only).
        """
        return declared(type(self), flag)

    def affine_dynamics(self) -> bool:
        """The agent dynamics are affine in ``(q, v, tau)`` as declared (``is_linear``, honoured only
        by the class that defines every method of :data:`DYNAMICS`): the condition of
        :func:`netpbc.linear.is_affine`'s fast paths. Static."""
        return self.declares("is_linear")

    def incremental_damping(self, q: jax.Array) -> jax.Array | None:
        """A constant the model proves for its passive force, ``(n, n)`` symmetric positive
        semi-definite: ``(f_p(q, v) - f_p(q, w))^T (v - w) <= -(v - w)^T D_inc (v - w)`` for all
        ``q, v, w`` (an incrementally passive, monotone damper; e.g. ``0`` for any monotone
        ``-c tanh(v / v0)``, ``c_min I`` for ``-c_min v - c tanh(v / v0)``). Default None (no claim).

        Counts only where :meth:`declares` it (the class that overrides ``passive`` states it),
        and only where ``D_inc`` is the same at every ``q`` (the certificates evaluate it once).
        """
        return None

    def damping_matrix(self, q: jax.Array) -> jax.Array:
        """The damping ``D (n, n)`` the certificates' rates add to ``K`` (N s/m or N m s/rad): only
        what is proven. Zero without passive forces; for a passive force declared affine in ``v``
        with a constant ``D`` (``passive_linear_damper``, or ``is_linear``), ``-d passive / d v``
        (exact: an MJCF model's joint dampers on the tree backend); otherwise the model's
        :meth:`incremental_damping` where it states one (the MJX backend's ``dof_damping``), else zero (the rate without damping credit: a nonlinear damper's slope at ``v = 0`` proves
        nothing about the closed loop away from it).
        """
        zero = jnp.zeros((self.dim, self.dim), q.dtype)
        if not self.has_passive_forces():
            return zero
        if self.declares("passive_linear_damper") or self.affine_dynamics():
            return -jax.jacfwd(lambda v: self.passive(q, v))(jnp.zeros_like(q))
        if self.declares("incremental_damping"):
            D = self.incremental_damping(q)
            if D is not None:
                return jnp.broadcast_to(jnp.asarray(D, q.dtype), zero.shape)
        return zero

    def uncompensated_forces(self) -> tuple[str, ...]:
        """Forces the plant applies that are not in :meth:`passive` (so the laws cannot
        compensate them and the theorems do not cover them), one phrase each. Default none."""
        return ()

    def mass_upper_bound(self) -> jax.Array | None:
        """A rigorous upper bound of ``lambda_max(M(q))`` over all ``q`` (kg or kg m^2), scalar or
        ``(N,)`` per agent; None when the model gives none (the certificate then uses the
        largest value met at the saved points, and says so)."""
        return None

    def bias(self, q: jax.Array, v: jax.Array) -> jax.Array:
        """``C(q, v) v + g(q)``, ``(n,)``."""
        return self.coriolis_times(q, v, v) + self.gravity(q)

    def inverse_dynamics(self, q: jax.Array, v: jax.Array, a: jax.Array, w: jax.Array) -> jax.Array:
        """``M(q) a + C(q, v) w + g(q)``, ``(n,)``: the computed-torque part of every law."""
        return self.mass(q) @ a + self.coriolis_times(q, v, w) + self.gravity(q)

    def forward_dynamics(self, q: jax.Array, v: jax.Array, tau: jax.Array) -> jax.Array:
        """Acceleration ``M(q)^{-1} (tau + f_passive - C(q, v) v - g(q))``, ``(n,)``."""
        rhs = tau + self.passive(q, v) - self.bias(q, v)
        return solve_spd(self.mass(q), rhs)

    def computed_torque_dynamics(self, q: jax.Array, v: jax.Array, a_r: jax.Array, w: jax.Array,
                                 f: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(tau, a)`` for ``tau = M(q) a_r + C(q, v) w + g(q) + f`` applied to this agent.

        ``a = M^{-1}(tau + f_passive - C v - g) = a_r + M^{-1}(C(q, v)(w - v) + f_passive + f)``:
        the same acceleration as :meth:`forward_dynamics` of that torque, with ``g`` and ``M a_r``
        cancelled exactly instead of computed twice (``C`` is linear in its vector argument).
        All ``(n,)``; ``f`` is the law's feedback (N or N m per dof).
        """
        M = self.mass(q)
        tau = M @ a_r + self.coriolis_times(q, v, w) + self.gravity(q) + f
        a = a_r + solve_spd(M, self.coriolis_times(q, v, w - v) + self.passive(q, v) + f)
        return tau, a

    def kinetic_energy(self, q: jax.Array, v: jax.Array) -> jax.Array:
        """``1/2 v^T M(q) v`` (J)."""
        return 0.5 * v @ (self.mass(q) @ v)

    # ------------------------------------------------------------------ inertial parameters
    def inertial_parameters(self) -> jax.Array:
        """The parameters ``theta`` the inverse dynamics is linear in, ``(p,)`` (``(N, p)`` for a
        model with per-agent parameters): ``regressor(q, v, a, w) @ theta`` is the Christoffel-form
        inverse dynamics (see :meth:`regressor`). Units per entry: :meth:`inertial_parameter_names`.

        Raises:
            NotImplementedError: the model gives no linear parametrization (:func:`no_regressor`).
        """
        raise no_regressor(self, "inertial_parameters")

    def inertial_parameter_names(self) -> tuple[str, ...]:
        """One name per entry of :meth:`inertial_parameters` (static), e.g. ``"m1*lc1"``."""
        raise no_regressor(self, "inertial_parameter_names")

    def regressor(self, q: jax.Array, v: jax.Array, a: jax.Array, w: jax.Array) -> jax.Array:
        """The regressor ``Y(q, v, a, w)``, ``(n, p)``, of one agent (``q, v, a, w: (n,)``)::

            Y(q, v, a, w) @ inertial_parameters()
                == M(q) a + C(q, v) w + g(q) + [regressed passive terms at w]

        ``M`` includes the armature where the model has one; the passive terms in ``Y`` are those
        :meth:`passive_outside_regressor` does not return (for the MJCF tree backend with joint
        dampers, ``D w``; for every other model none), so that always::

            Y(q, v, a, w) @ theta - passive_outside_regressor(q, w)
                == inverse_dynamics(q, v, a, w) - passive(q, w)

        which is a computed-torque law's model torque with its passive force compensated at the
        reference velocity ``w`` (:func:`netpbc.controllers.base.passive_compensated`). Linear in
        ``theta`` exactly (not a linearization); ``Y`` does not depend on ``theta``.

        Raises:
            NotImplementedError: the model gives no linear parametrization (:func:`no_regressor`).
        """
        raise no_regressor(self, "regressor")

    def passive_outside_regressor(self, q: jax.Array, w: jax.Array) -> jax.Array:
        """The part of ``passive(q, w)`` that :meth:`regressor` does not contain, ``(n,)``
        (N m or N): all of it by default (the regressor has no passive term)."""
        return self.passive(q, w)

    def with_inertial_parameters(self, theta: jax.Array) -> "Model":
        """A model of the same structure whose :meth:`inertial_parameters` are ``theta``
        (``(p,)``, or ``(N, p)`` for per-agent values); ``theta`` may be traced. No physical
        consistency is checked (a negative mass gives a model with a negative mass).

        Raises:
            NotImplementedError: the model gives no linear parametrization (:func:`no_regressor`).
        """
        raise no_regressor(self, "with_inertial_parameters")

    def _check_theta(self, theta) -> jax.Array:
        """``theta`` as an array whose last axis has the length of :meth:`inertial_parameter_names`."""
        theta = jnp.asarray(theta)
        p = len(self.inertial_parameter_names())
        if theta.ndim not in (1, 2) or theta.shape[-1] != p:
            raise ValueError(
                f"{type(self).__name__}.with_inertial_parameters: theta has shape {tuple(theta.shape)}; expected "
                f"({p},) or (N, {p}): one entry per name in inertial_parameter_names() {self.inertial_parameter_names()}."
            )
        return theta

    # ------------------------------------------------------------------ agents
    def _param_fields(self) -> list[str]:
        import dataclasses

        out = []
        for f in dataclasses.fields(self):
            if f.metadata.get("static", False):
                continue
            if isinstance(getattr(self, f.name), (jax.Array, np.ndarray)):
                out.append(f.name)
        return out

    def num_agents_given(self) -> int | None:
        """The ``N`` implied by per-agent parameters, or None when every parameter is shared."""
        ns = set()
        for name in self._param_fields():
            x = getattr(self, name)
            if x.ndim == self.param_ndim.get(name, 0) + 1:
                ns.add(int(x.shape[0]))
        if len(ns) > 1:
            raise ValueError(f"{type(self).__name__}: per-agent parameters disagree on N: {sorted(ns)}.")
        return ns.pop() if ns else None

    def validate_agents(self, N: int) -> None:
        """Check every parameter is shared or has leading axis ``N``; refuse non-positive masses etc."""
        for name in self._param_fields():
            x = getattr(self, name)
            base = self.param_ndim.get(name, 0)
            label = self.arg_names.get(name, name)
            if x.ndim == base + 1 and x.shape[0] != N:
                raise ValueError(
                    f"{type(self).__name__}: {label} has shape {tuple(x.shape)}: its leading axis "
                    f"({x.shape[0]}) must equal the number of agents N = {N} (or pass one shared value)."
                )
            if x.ndim not in (base, base + 1):
                raise ValueError(
                    f"{type(self).__name__}: {label} has shape {tuple(x.shape)}; expected ndim {base} "
                    f"(shared) or {base + 1} with leading axis N = {N}."
                )

    def broadcast_agents(self, N: int) -> "Model":
        """This model with every parameter given a leading axis ``N`` (shared ones repeated)."""
        out = self
        for name in self._param_fields():
            x = getattr(self, name)
            base = self.param_ndim.get(name, 0)
            if x.ndim == base:
                out = eqx.tree_at(lambda m, name=name: getattr(m, name), out, jnp.broadcast_to(x, (N,) + x.shape))
        return out

    def agent_axes(self):
        """``vmap`` axes of :meth:`broadcast_agents`'s output: 0 for every leaf by default."""
        return 0

    def agent(self, i: int) -> "Model":
        """The one-agent model of agent ``i`` (per-agent parameters indexed at ``i``)."""
        out = self
        for name in self._param_fields():
            x = getattr(self, name)
            if x.ndim == self.param_ndim.get(name, 0) + 1:
                out = eqx.tree_at(lambda m, name=name: getattr(m, name), out, x[i])
        return out

    def __repr__(self) -> str:
        parts = []
        for name in self._param_fields():
            x = getattr(self, name)
            if is_concrete(x) and x.size == 1:
                parts.append(f"{name}={float(x):g}")
            else:
                parts.append(f"{name}=<{tuple(x.shape)}>")
        return f"{type(self).__name__}({', '.join(parts)})"


def no_regressor(model: Model, what: str) -> NotImplementedError:
    """The error of a model without a linear parametrization of its inverse dynamics."""
    return NotImplementedError(
        f"{type(model).__name__}.{what}: this model gives no regressor (no parametrization in which its "
        "inverse dynamics is declared linear). Use a library model (PointMass, Pendulum, TwoLinkArm), an MJCF or "
        "URDF model on backend='tree', from_lagrangian(..., linear_params=True) for energies linear in their params, "
        "or implement inertial_parameters, inertial_parameter_names, with_inertial_parameters and regressor in "
        f"{type(model).__name__}."
    )


#: the methods that make up an agent's dynamics (what ``is_linear`` is a claim about)
DYNAMICS = ("mass", "coriolis", "coriolis_times", "gravity", "passive", "bias", "inverse_dynamics",
            "forward_dynamics", "computed_torque_dynamics", "has_passive_forces", "plant_step")
#: each declaration and the methods it is a claim about
DECLARED_ABOUT = {"is_linear": DYNAMICS, "passive_linear_damper": ("passive", "has_passive_forces"),
                  "incremental_damping": ("passive", "has_passive_forces")}


def _owner(cls: type, name: str) -> type | None:
    """The class of ``cls``'s MRO whose body defines ``name`` (None when none does)."""
    return next((c for c in cls.__mro__ if name in c.__dict__), None)


@functools.lru_cache(maxsize=None)  # classes are static: a simulate call asks once per class
def declared(cls: type, flag: str) -> bool:
    """:meth:`Model.declares` for a class: ``flag`` is set (a true class attribute, or a hook
    method defined below :class:`Model`) by a class at or below every class that defines one of
    the methods in ``DECLARED_ABOUT[flag]``."""
    if flag not in DECLARED_ABOUT:
        raise ValueError(f"unknown declaration {flag!r}; known: {sorted(DECLARED_ABOUT)}.")
    holder = _owner(cls, flag)
    if holder is None or holder is Model:
        return False
    value = holder.__dict__[flag]
    if isinstance(value, bool) and not value:
        return False
    for name in DECLARED_ABOUT[flag]:
        owner = _owner(cls, name)
        if owner is not None and not issubclass(holder, owner):
            return False
    return True


_SCALAR_CHOLESKY_MAX = 12  # above: rank-one updates on arrays (the scalar graph grows as n^3)


def solve_spd(M: jax.Array, b: jax.Array) -> jax.Array:
    """Solve ``M x = b`` for a small symmetric positive definite ``M``: ``(n, n)``, ``(n,)``.

    Closed form for ``n <= 2``. Up to ``n = 12``: ``M = L L^T`` entry by entry (the
    ``n (n + 1) / 2`` entries of ``L`` and the two triangular solves as scalar expressions, about
    ``n^3 / 3`` multiply-adds): vmapped, every operation is one contiguous loop over the batch,
    several times faster than array updates whose rows are ``n`` long. Above: ``n`` rank-one
    Schur updates and two triangular solves as array operations. Never a batched LAPACK call
    (those serialise, and on a 2-core machine can deadlock, inside one large program). A
    non-positive pivot gives NaN (flagged by the rollout), never an exception.
    """
    n = M.shape[-1]
    if n == 1:
        return b / M[..., 0, :]
    if n == 2:
        a, c, d = M[0, 0], M[0, 1], M[1, 1]
        det = a * d - c * c
        return jnp.stack([d * b[0] - c * b[1], a * b[1] - c * b[0]]) / det
    if n <= _SCALAR_CHOLESKY_MAX:
        return _solve_spd_scalar(M, b)
    A = M
    cols, inv = [], []
    for j in range(n):
        below = (np.arange(n) >= j).astype(float)
        r = jax.lax.rsqrt(A[j, j])
        col = A[:, j] * r * below
        A = A - col[:, None] * col[None, :]
        cols.append(col)
        inv.append(r)
    y, res = [], b
    for j in range(n):
        yj = res[j] * inv[j]
        res = res - cols[j] * yj
        y.append(yj)
    x = jnp.zeros_like(b)
    for j in reversed(range(n)):
        xj = (y[j] - (cols[j] * x).sum(-1)) * inv[j]
        x = x + xj * np.eye(n)[j]
    return x


def _solve_spd_scalar(M: jax.Array, b: jax.Array) -> jax.Array:
    """:func:`solve_spd` with ``L`` (lower triangle of ``M = L L^T``) as scalar expressions;
    ``inv[j] = 1 / L_jj``."""
    n = len(M)
    L = [[None] * n for _ in range(n)]
    inv = [None] * n
    for j in range(n):
        s = M[j][j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        inv[j] = jax.lax.rsqrt(s)
        for i in range(j + 1, n):
            t = M[i][j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t * inv[j]
    y = [None] * n
    for i in range(n):  # L y = b
        t = b[i]
        for k in range(i):
            t = t - L[i][k] * y[k]
        y[i] = t * inv[i]
    x = [None] * n
    for i in reversed(range(n)):  # L^T x = y
        t = y[i]
        for k in range(i + 1, n):
            t = t - L[k][i] * x[k]
        x[i] = t * inv[i]
    return jnp.stack(x)


def lambda_max_upper(M: jax.Array) -> jax.Array:
    """``lambda_max(M)`` of a symmetric positive semi-definite ``M (n, n)``, without LAPACK:
    exact for ``n <= 2``; above, the rigorous upper bound ``tr(M) tr(A^16)^(1/16)``,
    ``A = M / tr(M)`` (``sum_i lambda_i^16 >= lambda_max^16``, and ``<= n lambda_max^16``, so
    at most ``n^(1/16)`` times ``lambda_max``), from four matrix squarings."""
    n = M.shape[-1]
    if n == 1:
        return M[0, 0]
    if n == 2:
        a, b, d = M[0, 0], 0.5 * (M[0, 1] + M[1, 0]), M[1, 1]
        return 0.5 * (a + d) + jnp.sqrt(0.25 * (a - d) ** 2 + b * b)
    tr = jnp.trace(M)
    A = 0.5 * (M + M.T) / tr
    for _ in range(4):
        A = (A[:, :, None] * A[None, :, :]).sum(1)  # A @ A as a broadcast sum (fuses on a CPU)
    return tr * jnp.trace(A) ** (1.0 / 16.0)
