"""Cheap upper bounds on the relative covariance of two poses, from the paths of the factor graph.

The covariance that decides whether a loop closure ``a -> b`` fits is that of ``h = T_a⁻¹ T_b``, not the absolute
marginals. Any path of relative factors from ``a`` to ``b`` bounds it from above (a subgraph's posterior is less
certain than the whole graph's, in the Löwner order, to first order): composing the path's factors gives
``Σ_rel ≤ Ad(T_b⁻¹) · W · Ad(T_b⁻¹)ᵀ`` with ``W = Σ_e Ad(T_v) Σ_e Ad(T_v)ᵀ``, the sum of each factor's
covariance moved to the world frame at its ``to`` pose (``T_u⁻¹T_v = z·Exp(ξ)``: the world-frame perturbation
of ``v`` is ``Ad(T_v)ξ``, whichever way the path walks the factor). ``W`` is therefore a plain sum over the
path: O(path) numpy adds per query after one Dijkstra per source (``scipy.sparse.csgraph``).

The graph holds the odometry and the accepted closures; the path chosen is the one with the smallest sum of
``trace(Σ_e)``. Measured against iSAM2's exact joint marginal at the end of the plain stream (15 random pairs
with the newest pose): intel 1.03-1.8x in the tightest direction, 2-30x in the loosest; garage 1.9-3.4x / 6-40x;
0.04-0.09 ms a query against 3.5 ms (intel) and 10 ms (garage) for ``jointMarginalCovariance``. The world
frame of ``W`` is that of the estimate when a factor was added; ``refresh`` re-expresses every factor at the
current estimate (a loop correction rotates old parts of the map).
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra


def world_covariance(T_v: gtsam.Pose3, cov: np.ndarray) -> np.ndarray:
    Ad = T_v.AdjointMap()
    return Ad @ cov @ Ad.T


class PathCovariance:
    """Relative factors (odometry, accepted closures) as an undirected graph with world-frame covariances."""

    def __init__(self) -> None:
        self._node: dict[int, int] = {}
        self._keys: list[int] = []
        self._n_edges = 0
        self._u = np.zeros(1024, dtype=np.int32)
        self._v = np.zeros(1024, dtype=np.int32)
        self._w = np.zeros(1024)
        self._on = np.zeros(1024, dtype=bool)  # active and the first factor of its pair (the one Dijkstra sees)
        self._C = np.zeros((1024, 6, 6))  # world frame
        self._cov: list[np.ndarray] = []  # factor covariance, its own frame
        self._active: list[bool] = []
        self._pair: dict[tuple[int, int], int] = {}  # both orders -> the pair's first factor
        self.version = 0  # bumps when a path between existing poses can change (not for a new leaf)
        self._csr: tuple[int, int, csr_matrix] | None = None
        self._trees: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._trees_key: tuple[int, int] = (-1, -1)

    def _id(self, key: int) -> int:
        n = self._node.get(key)
        if n is None:
            n = self._node[key] = len(self._keys)
            self._keys.append(key)
        return n

    def __contains__(self, key: int) -> bool:
        return key in self._node

    def has_edge(self, key_u: int, key_v: int) -> bool:
        u, v = self._node.get(key_u), self._node.get(key_v)
        return u is not None and v is not None and (u, v) in self._pair

    def add(self, key_u: int, key_v: int, cov: np.ndarray, T_v: gtsam.Pose3) -> int:
        """Add the factor ``u -> v`` (covariance ``cov`` in its own frame, ``T_v`` the current estimate of v)."""
        leaf = key_u not in self._node or key_v not in self._node
        u, v = self._id(key_u), self._id(key_v)
        edge = self._n_edges
        if edge == len(self._u):
            grow = len(self._u)
            self._u = np.concatenate([self._u, np.zeros(grow, dtype=np.int32)])
            self._v = np.concatenate([self._v, np.zeros(grow, dtype=np.int32)])
            self._w = np.concatenate([self._w, np.zeros(grow)])
            self._on = np.concatenate([self._on, np.zeros(grow, dtype=bool)])
            self._C = np.concatenate([self._C, np.zeros((grow, 6, 6))])
        self._n_edges += 1
        self._u[edge], self._v[edge] = u, v
        self._w[edge] = float(np.trace(cov)) + 1e-12
        self._C[edge] = world_covariance(T_v, cov)
        self._cov.append(cov)
        self._active.append(True)
        if (u, v) not in self._pair:
            self._pair[(u, v)] = self._pair[(v, u)] = edge
            self._on[edge] = True
        if not leaf:
            self.version += 1
        return edge

    def set_active(self, edge: int, active: bool) -> None:
        if self._active[edge] == active:
            return
        self._active[edge] = active
        u, v = int(self._u[edge]), int(self._v[edge])
        first = self._pair[(u, v)]
        if first == edge or not self._active[first]:
            # the pair's representative: the first active factor of the pair, if any
            for other in [first] + [e for e in range(self._n_edges) if e != first and
                                    {int(self._u[e]), int(self._v[e])} == {u, v}]:
                if self._active[other]:
                    self._pair[(u, v)] = self._pair[(v, u)] = other
                    break
            rep = self._pair[(u, v)]
            self._on[[e for e in range(self._n_edges) if {int(self._u[e]), int(self._v[e])} == {u, v}]] = False
            self._on[rep] = self._active[rep]
        self.version += 1

    def refresh(self, estimate: Callable[[int], gtsam.Pose3]) -> None:
        """Re-express every factor's world covariance at the current estimate."""
        for edge in range(self._n_edges):
            self._C[edge] = world_covariance(estimate(self._keys[int(self._v[edge])]), self._cov[edge])

    def _graph(self) -> csr_matrix:
        n, m = len(self._keys), self._n_edges
        if self._csr is None or self._csr[:2] != (self.version, n):
            on = self._on[:m]
            self._csr = (self.version, n, csr_matrix((self._w[:m][on], (self._u[:m][on], self._v[:m][on])),
                                                     shape=(n, n)))
        return self._csr[2]

    def _tree(self, source: int) -> tuple[np.ndarray, np.ndarray]:
        if self._trees_key != (self.version, len(self._keys)):
            self._trees = {}
            self._trees_key = (self.version, len(self._keys))
        tree = self._trees.get(source)
        if tree is None:
            dist, pred = dijkstra(self._graph(), directed=False, indices=source, return_predecessors=True)
            tree = self._trees[source] = (dist, pred.tolist())
        return tree

    def world(self, key_a: int, key_b: int) -> np.ndarray | None:
        """``W`` of the lightest path from ``a`` to ``b`` (None if none)."""
        a, b = self._node.get(key_a), self._node.get(key_b)
        if a is None or b is None:
            return None
        dist, pred = self._tree(b)
        if not np.isfinite(dist[a]):
            return None
        pair = self._pair
        edges = []
        node = a
        while node != b:
            parent = pred[node]
            edges.append(pair[(node, parent)])
            node = parent
        if not edges:
            return np.zeros((6, 6))
        return self._C[edges].sum(axis=0)

    def relative(self, key_a: int, key_b: int, T_b: gtsam.Pose3) -> np.ndarray | None:
        """Upper bound on the covariance of ``T_a⁻¹T_b`` (right perturbation at b); None without a path."""
        W = self.world(key_a, key_b)
        if W is None:
            return None
        Ad = T_b.inverse().AdjointMap()
        return Ad @ W @ Ad.T
