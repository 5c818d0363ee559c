"""RK4 step-size limits from the closed loop's linearization.

Classical RK4 applied to ``x' = lambda x`` multiplies ``x`` by
``R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24`` with ``z = lambda dt``; it is stable when
``|R(z)| <= 1`` (on the negative real axis up to ``z = -2.785``, on the imaginary axis up to
``|z| = 2 sqrt 2``). :func:`max_stable_dt` linearizes one sample's closed loop (Jacobian by
``jax.jacfwd``) at the equilibrium ``(q_d(0), q_d'(0), zeta_d)`` and at the first initial
condition, and returns the largest ``dt`` that keeps every eigenvalue ``lambda dt`` inside the
region. The Jacobian ``(S, S)`` (``S = 2 N n (+ E n)``, 84 for a ring of six 7-joint arms) is
one JVP of the vector field with the ``S`` tangents on the batch axis (:func:`_jacobian`: the
compile of one batched field evaluation, no LAPACK inside XLA); its eigenvalues are computed on
the host with numpy (small dense eigenproblems inside big XLA programs can deadlock XLA's CPU
threads). For state sizes above ``max_dense`` the Jacobian is not formed: its spectral radius
is estimated by power iteration on JVPs and the real-axis limit is used.

**Closed form.** A law whose fastest rates do not depend on the state (an inertia-scaled damping
gain ``K = k M(q)``: the ``s`` block decays at ``k``, light links or not) gives the linearization's
eigenvalues at the equilibrium in closed form (:meth:`Controller.equilibrium_spectrum`: the mass
matrix at ``q_d(0)`` and the graph's ``A``, numpy). :func:`max_stable_dt` then uses them alone:
no Jacobian of the field is compiled (a ring of six 7-joint arms: well under a second cold,
against many seconds for the Jacobian), and the initial condition is not linearized (its
Coriolis terms, proportional to the velocity, are the rollout's to catch: ``simulate``'s guard).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .network import Network, State

RK4_REAL_LIMIT = 2.785293563405282  # |z| where R(z) = -1 on the negative real axis


def rk4_amplification(z: np.ndarray) -> np.ndarray:
    """``|R(z)|`` of classical RK4 for complex ``z = lambda dt``."""
    return np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)


def rk4_dt_limit(eigenvalues: np.ndarray, tol: float = 1e-9) -> float:
    """Largest ``dt`` with ``|R(lambda dt)| <= 1`` for every eigenvalue with ``Re(lambda) <= 0``.

    Eigenvalues with positive real part (an unstable continuous system: no step fixes it) and
    those that are numerically zero are ignored. Returns ``inf`` when no eigenvalue limits ``dt``.
    """
    lam = np.asarray(eigenvalues, dtype=complex).ravel()
    if lam.size == 0:
        return np.inf
    scale = np.abs(lam).max()
    lam = lam[(np.abs(lam) > 1e-9 * max(scale, 1e-300)) & (lam.real <= tol * scale)]
    if lam.size == 0:
        return np.inf
    r = np.abs(lam)
    s = np.linspace(0.0, 3.2, 6401)[1:]  # |z| grid; the region lies inside |z| < 3.2 in the left half-plane
    z = s[None, :] * (lam / r)[:, None]
    inside = rk4_amplification(z) <= 1 + 1e-12
    first_out = np.where(inside.all(1), s.size, np.argmin(inside, axis=1))
    smax = np.where(first_out == s.size, s[-1], s[np.maximum(first_out - 1, 0)])
    return float(np.min(smax / r))


def _flat_field(net: Network, x: State, t):
    """The closed loop of one sample as a function of its flattened state."""
    shapes = [leaf.shape for leaf in jax.tree_util.tree_leaves(x)]
    treedef = jax.tree_util.tree_structure(x)
    sizes = [int(np.prod(s)) for s in shapes]

    def unflatten(z):
        parts, i = [], 0
        for s, k in zip(shapes, sizes):
            parts.append(z[i : i + k].reshape(s))
            i += k
        return jax.tree_util.tree_unflatten(treedef, parts)

    def f(z):
        dx, _ = net.vector_field(t, unflatten(z))
        return jnp.concatenate([leaf.ravel() for leaf in jax.tree_util.tree_leaves(dx)])

    z0 = jnp.concatenate([leaf.ravel() for leaf in jax.tree_util.tree_leaves(x)])
    return f, z0


def _equilibrium(net: Network, x0: State) -> State:
    """The law's equilibrium (:meth:`Controller.equilibrium`) at ``t = 0``, one sample."""
    eq = net.controller.equilibrium(net, 0.0, x0.q.dtype)
    zeta = None if x0.zeta is None else (eq.zeta if eq.zeta is not None else jnp.zeros_like(x0.zeta[..., :1]))
    return State(eq.q, eq.v, zeta)


# One evaluation per call: XLA's backend optimisation (LLVM) is most of the compile and buys
# nothing here (a 7-joint ring: about 3x less compile, the run stays a few 10 ms).
_ONE_SHOT = {"xla_backend_optimization_level": 0}


@functools.partial(jax.jit, compiler_options=_ONE_SHOT)
def _jacobian(net: Network, x: State, t):
    """The closed loop's Jacobian ``(S, S)`` at one sample ``x`` (batch size 1), column by column.

    The rollout's layout puts samples on the last axis, and the vector field acts on each
    sample alone, so the ``S`` tangent directions ride on that axis: one JVP of the field at a
    batch of ``S`` copies of ``x`` gives every column. The compiled program is one JVP of the
    field (the size of one RK4 stage of a batch of ``S``), not a ``vmap`` of it, and holds no
    linear algebra: the eigenvalues are computed on the host (numpy).
    """
    S = sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(x))
    xs = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, a.shape[:-1] + (S,)), x)
    eye = jnp.eye(S, dtype=x.q.dtype)
    tangents, i = [], 0
    for leaf in jax.tree_util.tree_leaves(x):
        k = int(np.prod(leaf.shape[:-1]))
        tangents.append(eye[i : i + k].reshape(leaf.shape[:-1] + (S,)))
        i += k
    tx = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(x), tangents)
    _, dy = jax.jvp(lambda y: net.vector_field(t, y)[0], (xs,), (tx,))
    return jnp.concatenate([leaf.reshape(-1, S) for leaf in jax.tree_util.tree_leaves(dy)], axis=0)


@functools.partial(jax.jit, static_argnames="iters", compiler_options=_ONE_SHOT)
def _power_iteration(net: Network, x: State, t, w, iters: int = 60):
    f, z0 = _flat_field(net, x, t)

    def body(carry, _):
        w, _ = carry
        jw = jax.jvp(f, (z0,), (w,))[1]
        nrm = jnp.linalg.norm(jw)
        return (jw / jnp.maximum(nrm, 1e-300), nrm), None

    (w, nrm), _ = jax.lax.scan(body, (w / jnp.linalg.norm(w), jnp.zeros((), z0.dtype)), None, length=iters)
    return nrm


def closed_loop_eigenvalues(net: Network, x: State, t: float = 0.0) -> np.ndarray:
    """Eigenvalues (1/s) of the closed loop's Jacobian at one sample's state ``x`` (batch size 1)."""
    J = np.asarray(_jacobian(net, x, jnp.asarray(t, x.q.dtype)), dtype=float)
    return np.linalg.eigvals(J)


def spectral_radius(net: Network, x: State, t: float = 0.0, seed: int = 0) -> float:
    """Power-iteration estimate of the Jacobian's spectral radius (1/s) at ``x`` (matrix-free)."""
    size = sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(x))
    w = jax.random.normal(jax.random.PRNGKey(seed), (size,), x.q.dtype)
    return float(_power_iteration(net, x, jnp.asarray(t, x.q.dtype), w))


def max_stable_dt(net: Network, x0: State, max_dense: int = 1024) -> tuple[float, float]:
    """Largest stable RK4 ``dt`` (s) for the linearized closed loop (see module docstring).

    Args:
        net: the network (concrete gains).
        x0: the initial state in rollout layout ``(N, n, B)``; its first sample is used.
        max_dense: largest state size for which the Jacobian is formed.

    Returns:
        ``(dt_max, rate)``: the step limit (s) and the fastest linearized rate ``max |lambda|`` (1/s).
    """
    lam = net.controller.equilibrium_spectrum(net)
    if lam is not None:  # closed form (module docstring)
        lam = np.asarray(lam)
        return float(rk4_dt_limit(lam)), float(np.abs(lam).max()) if lam.size else 0.0
    first = jax.tree_util.tree_map(lambda a: a[..., :1], x0)
    points = [_equilibrium(net, x0), first]
    size = sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(first))
    limits, rates = [], []
    for x in points:
        if size <= max_dense:
            lam = closed_loop_eigenvalues(net, x)
            limits.append(rk4_dt_limit(lam))
            rates.append(float(np.abs(lam).max()) if lam.size else 0.0)
        else:
            rho = spectral_radius(net, x)
            limits.append(RK4_REAL_LIMIT / rho if rho > 0 else np.inf)
            rates.append(rho)
    return float(min(limits)), float(max(rates))
