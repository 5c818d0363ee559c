"""The communication graph: ``N`` agents and ``E`` oriented edges.

Edge ``k`` is the ordered pair ``(tail[k], head[k])``. The incidence matrix ``B`` (``N x E``)
has ``B[tail, k] = -1`` and ``B[head, k] = +1`` (paper Section 2.1), so
``(B^T x)_k = x_head - x_tail``. Inside a rollout ``B`` is never formed: ``B^T x`` is a gather
and subtract over edges, ``B y`` a ``segment_sum`` over edges (``O(E)`` work and memory).

``num_agents`` is static (it fixes array shapes); ``tail`` and ``head`` are traced integer
arrays, so two graphs with the same ``N`` and ``E`` share one compiled rollout.
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ._checks import as_float, check_positive, is_concrete


class Graph(eqx.Module):
    """An oriented graph on agents ``0 .. N-1``.

    Args:
        num_agents: ``N >= 1``.
        edges: sequence of ``(tail, head)`` integer pairs, length ``E`` (may be empty).
        weights: optional positive edge weights, scalar or ``(E,)``; default ones. They are
            the default ``Delta`` of :meth:`laplacian`; the laws take their own gains.

    Attributes:
        num_agents: ``N`` (static).
        tail: ``(E,)`` int32 array of the edges' tails.
        head: ``(E,)`` int32 array of the edges' heads.
        weights: ``(E,)`` float edge weights.

    Raises:
        ValueError: for self-loops, repeated edges (in either orientation), indices out of
            range, non-integer endpoints, or non-positive weights.
    """

    num_agents: int = eqx.field(static=True)
    tail: jax.Array
    head: jax.Array
    weights: jax.Array

    def __init__(self, num_agents: int, edges: Iterable[Sequence[int]] = (), weights: Any = None):
        if isinstance(num_agents, bool) or not isinstance(num_agents, (int, np.integer)) or num_agents < 1:
            raise ValueError(f"num_agents must be a positive integer, got {num_agents!r}.")
        N = int(num_agents)
        e = np.asarray(list(edges) if not isinstance(edges, np.ndarray) else edges)
        if e.size == 0:
            e = np.zeros((0, 2), dtype=np.int64)
        if e.ndim != 2 or e.shape[1] != 2:
            raise ValueError(f"edges must be a list of (tail, head) pairs, got an array of shape {e.shape}.")
        if not np.issubdtype(e.dtype, np.integer):
            if not np.all(np.equal(np.mod(e, 1), 0)):
                raise ValueError(f"edges must hold integer agent indices, got {e.tolist()}.")
            e = e.astype(np.int64)
        bad = np.flatnonzero((e < 0).any(1) | (e >= N).any(1))
        if bad.size:
            k = int(bad[0])
            raise ValueError(
                f"edges[{k}] = {tuple(e[k].tolist())} has an agent index out of range for "
                f"num_agents = {N}; indices must be in 0..{N - 1}."
            )
        loops = np.flatnonzero(e[:, 0] == e[:, 1])
        if loops.size:
            k = int(loops[0])
            raise ValueError(f"edges[{k}] = {tuple(e[k].tolist())} is a self-loop; remove it.")
        key = np.sort(e, axis=1)
        flat = np.sort(key[:, 0].astype(np.int64) * N + key[:, 1])  # one integer per unordered pair (fast at N = 1e7)
        same = np.flatnonzero(flat[1:] == flat[:-1])
        if same.size:
            dup = np.array(divmod(int(flat[same[0]]), N))
            where = np.flatnonzero((key == dup).all(1)).tolist()
            raise ValueError(
                f"edges {where} join the same agents {tuple(dup.tolist())} (orientation only fixes "
                "signs); keep one edge per pair of agents."
            )
        E = e.shape[0]
        if weights is None:
            w = jnp.asarray(np.ones((E,)), dtype=jnp.result_type(float))
        else:
            w = as_float(weights, "weights")
            if w.shape not in ((), (E,)):
                raise ValueError(f"weights has shape {w.shape}; expected a scalar or (E,) = ({E},).")
            check_positive(w, "weights", why="edge weights of a Laplacian")
            w = jnp.asarray(np.broadcast_to(np.asarray(w), (E,))) if is_concrete(w) else jnp.broadcast_to(w, (E,))
        self.num_agents = N
        self.tail = jnp.asarray(e[:, 0], dtype=jnp.int32)
        self.head = jnp.asarray(e[:, 1], dtype=jnp.int32)
        self.weights = w

    # ------------------------------------------------------------------ constructors
    @classmethod
    def ring(cls, n: int) -> "Graph":
        """The cycle ``0 -> 1 -> ... -> n-1 -> 0`` (``n >= 3``; ``n = 2`` gives one edge)."""
        if n < 2:
            raise ValueError(f"Graph.ring needs n >= 2 agents, got {n}.")
        if n == 2:
            return cls(2, [(0, 1)])
        i = np.arange(n)
        return cls(n, np.stack([i, (i + 1) % n], axis=1))

    @classmethod
    def path(cls, n: int) -> "Graph":
        """The path ``0 - 1 - ... - n-1``."""
        i = np.arange(n - 1)
        return cls(n, np.stack([i, i + 1], axis=1))

    @classmethod
    def star(cls, n: int) -> "Graph":
        """Agent 0 joined to every other agent."""
        i = np.arange(1, n)
        return cls(n, np.stack([np.zeros_like(i), i], axis=1))

    @classmethod
    def complete(cls, n: int) -> "Graph":
        """Every pair ``i < j`` joined once."""
        return cls(n, [(i, j) for i in range(n) for j in range(i + 1, n)])

    @classmethod
    def random_connected(cls, n: int, p: float = 0.3, seed: int = 0) -> "Graph":
        """A connected random graph: a random spanning tree plus each other pair with probability ``p``.

        Args:
            n: number of agents.
            p: extra-edge probability in ``[0, 1]``.
            seed: integer seed (same seed, same graph).
        """
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must be in [0, 1], got {p}.")
        rng = np.random.default_rng(seed)
        order = rng.permutation(n)
        edges = set()
        for i in range(1, n):
            j = order[rng.integers(0, i)]
            a, b = int(order[i]), int(j)
            edges.add((min(a, b), max(a, b)))
        for i in range(n):
            for j in range(i + 1, n):
                if (i, j) not in edges and rng.random() < p:
                    edges.add((i, j))
        return cls(n, sorted(edges))

    @classmethod
    def from_networkx(cls, G: Any, weight: str | None = "weight") -> "Graph":
        """Build from a ``networkx.Graph`` or ``DiGraph``.

        Nodes are relabelled ``0..N-1`` in ``G.nodes`` order; a ``DiGraph`` edge ``(u, v)`` keeps
        its orientation. Edge attribute ``weight`` (if every edge has it) becomes ``weights``.
        """
        nodes = list(G.nodes)
        index = {u: i for i, u in enumerate(nodes)}
        edges = [(index[u], index[v]) for u, v in G.edges()]
        data = [d for _, _, d in G.edges(data=True)]
        w = None
        if weight is not None and data and all(weight in d for d in data):
            w = [float(d[weight]) for d in data]
        return cls(len(nodes), edges, weights=w)

    # ------------------------------------------------------------------ properties
    @property
    def num_edges(self) -> int:
        """``E``, the number of edges."""
        return int(self.tail.shape[0])

    @property
    def edges(self) -> np.ndarray:
        """``(E, 2)`` integer array of ``(tail, head)`` pairs (concrete graphs only)."""
        return np.stack([np.asarray(self.tail), np.asarray(self.head)], axis=1)

    def degree(self) -> np.ndarray:
        """``(N,)`` number of edges at each agent (concrete graphs only)."""
        return np.bincount(np.concatenate([np.asarray(self.tail), np.asarray(self.head)]), minlength=self.num_agents)

    def incidence(self) -> jax.Array:
        """The dense incidence matrix ``B``, ``(N, E)``: ``B[tail,k] = -1``, ``B[head,k] = +1``.

        For analysis and tests only; rollouts use :meth:`apply_B` / :meth:`apply_BT`.
        """
        k = np.arange(self.num_edges)
        if is_concrete((self.tail, self.head)):  # numpy: no compile per graph shape
            B = np.zeros((self.num_agents, self.num_edges))
            B[np.asarray(self.tail), k] = -1.0
            B[np.asarray(self.head), k] = 1.0
            return jnp.asarray(B, dtype=jnp.result_type(float))
        B = jnp.zeros((self.num_agents, self.num_edges), dtype=jnp.result_type(float))
        return B.at[self.tail, k].set(-1.0).at[self.head, k].set(1.0)

    def laplacian(self, Delta: Any = None) -> jax.Array:
        """The weighted Laplacian ``L_Delta = B diag(Delta) B^T``, ``(N, N)``.

        Args:
            Delta: edge weights, scalar or ``(E,)``; default :attr:`weights`.
        """
        w = self.weights if Delta is None else jnp.broadcast_to(as_float(Delta, "Delta"), (self.num_edges,))
        if Delta is not None:
            check_positive(w, "Delta")
        B = self.incidence()
        return (B * w) @ B.T

    def components(self) -> list[list[int]]:
        """The connected components (orientation ignored), each a sorted list of agents."""
        N = self.num_agents
        t, h = np.asarray(self.tail), np.asarray(self.head)
        adj = sp.coo_matrix((np.ones(t.size), (t, h)), shape=(N, N))
        ncomp, labels = connected_components(adj, directed=False)
        return [sorted(np.flatnonzero(labels == c).tolist()) for c in range(ncomp)]

    def is_connected(self) -> bool:
        """True when every agent can reach every other, ignoring orientation."""
        N, t, h = self.num_agents, np.asarray(self.tail), np.asarray(self.head)
        return connected_components(sp.coo_matrix((np.ones(t.size), (t, h)), shape=(N, N)), directed=False)[0] == 1

    # ------------------------------------------------------------------ operators (jit-safe)
    def apply_BT(self, x: jax.Array) -> jax.Array:
        """``B^T x``: ``x`` of shape ``(N, ...)`` to ``(E, ...)``, ``(B^T x)_k = x[head_k] - x[tail_k]``."""
        return x[self.head] - x[self.tail]

    def apply_B(self, y: jax.Array) -> jax.Array:
        """``B y``: ``y`` of shape ``(E, ...)`` to ``(N, ...)`` by two segment sums."""
        N = self.num_agents
        return jax.ops.segment_sum(y, self.head, num_segments=N) - jax.ops.segment_sum(y, self.tail, num_segments=N)

    def laplacian_apply(self, x: jax.Array, Delta: jax.Array) -> jax.Array:
        """``L_Delta x = B (Delta * B^T x)``; ``Delta`` broadcasts against ``(E, ...)``."""
        return self.apply_B(Delta * self.apply_BT(x))

    def __repr__(self) -> str:  # concise in notebooks
        if is_concrete(self.tail):
            return f"Graph(num_agents={self.num_agents}, num_edges={self.num_edges})"
        return f"Graph(num_agents={self.num_agents}, num_edges={self.num_edges}, traced)"
