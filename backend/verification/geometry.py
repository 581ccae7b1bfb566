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

import bisect
import math
from collections.abc import Collection

import gtsam
import numpy as np
from scipy.linalg import lapack
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from backend.verification import kernels


def _ranks(chains: list[int]) -> list[int]:
    """Each node's place along its chain, nodes listed in the order they were added."""
    seen: dict[int, int] = {}
    ranks = []
    for c in chains:
        seen[c] = seen.get(c, -1) + 1
        ranks.append(seen[c])
    return ranks


def world_covariance(T_v: gtsam.Pose3, cov: np.ndarray) -> np.ndarray:
    Ad = T_v.AdjointMap()
    return Ad @ cov @ Ad.T


def relative_covariance(W: np.ndarray, T_b: gtsam.Pose3) -> np.ndarray:
    """A path's world-frame ``W`` as the covariance of ``T_a⁻¹T_b`` (right perturbation at b)."""
    Ad = T_b.inverse().AdjointMap()
    return Ad @ W @ Ad.T


def mahalanobis2(e: np.ndarray, S: np.ndarray) -> np.ndarray:
    """``eᵢᵀSᵢ⁻¹eᵢ`` for stacks ``(N, 6)``, ``(N, 6, 6)``; infinite where ``Sᵢ`` is singular or the result is not
    finite (a degenerate estimate fails every test)."""
    try:
        d2 = np.einsum("ni,ni->n", e, np.linalg.solve(S, e[..., None])[..., 0])
    except np.linalg.LinAlgError:  # a singular system among them: one by one
        d2 = np.array([mahalanobis2_one(e[k], S[k]) for k in range(len(e))])
    return np.where(np.isfinite(d2), d2, np.inf)


def lapack_solve(A: np.ndarray, B: np.ndarray) -> np.ndarray | None:
    """``A⁻¹B`` (None if ``A`` is singular) by LAPACK's ``gesv``, the routine ``np.linalg.solve`` and ``inv``
    call, without their checks: the same floats, and 4-6 against 16-22 µs on a 6x6 system, where the checks are
    what the solve costs (a stream makes several per candidate)."""
    _, _, x, info = lapack.dgesv(A, B)
    return x if info == 0 else None


def mahalanobis2_one(e: np.ndarray, S: np.ndarray) -> float:
    """``eᵀS⁻¹e``; infinite when ``S`` is singular or the result is not finite."""
    x = lapack_solve(S, e)
    d2 = float("inf") if x is None else float(e @ x)
    return d2 if math.isfinite(d2) else float("inf")


def pose_arrays(values: gtsam.Values) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(keys, R_world_body (N, 3, 3), t_world_body (N, 3))`` of every Pose3 in ``values``, keys ascending (the
    order GTSAM's Values iterate in): two C++ calls instead of one ``atPose3`` per pose."""
    keys = np.array(list(gtsam.utilities.allPose3s(values).keys()), dtype=np.uint64)
    M = gtsam.utilities.extractPose3(values)
    return keys, M[:, :9].reshape(-1, 3, 3), M[:, 9:].copy()


def adjoints(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """GTSAM's ``Pose3.AdjointMap`` (``[ω, v]`` order: ``[[R, 0], [t^R, R]]``) of stacked poses."""
    Ad = np.zeros((len(R), 6, 6))
    Ad[:, :3, :3] = Ad[:, 3:, 3:] = R
    skew = np.zeros((len(R), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = t[:, 2], -t[:, 1], t[:, 0]
    Ad[:, 3:, :3] = skew @ R
    return Ad


def log_se3(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GTSAM's ``Pose3.Logmap`` (``[ω, v]``) of stacked poses, and which rows it does not cover: rotations near π
    (trace within 1e-3 of -1), where GTSAM takes another branch. Agrees with GTSAM to 1e-14 below 0.1 rad, 1e-11
    up to π (tested); worth it from a few dozen poses on (numpy's fixed cost is ~50 µs a call)."""
    tr = np.trace(R, axis1=1, axis2=2)
    tr_3 = tr - 3.0
    theta = np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))
    with np.errstate(invalid="ignore", divide="ignore"):  # both branches are evaluated
        magnitude = np.where(tr_3 < -1e-6, theta / (2.0 * np.sin(theta)), 0.5 - tr_3 / 12.0 + tr_3 * tr_3 / 60.0)
    w = magnitude[:, None] * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]],
                                      axis=1)
    angle = np.linalg.norm(w, axis=1)
    small = angle < 1e-10
    a = np.where(small, 1.0, angle)
    wt = np.cross(w, t)
    c = (1.0 - 0.5 * a / np.tan(0.5 * a)) / a**2  # J_l⁻¹(ω)·t = t - ½ω×t + c·ω×(ω×t)
    v = np.where(small[:, None], t, t - 0.5 * wt + c[:, None] * np.cross(w, wt))
    return np.concatenate([w, v], axis=1), tr + 1.0 < 1e-3


def between_errors(R_a: np.ndarray, t_a: np.ndarray, R_b: np.ndarray, t_b: np.ndarray, R_z: np.ndarray,
                   t_z: np.ndarray) -> np.ndarray:
    """``Log(z⁻¹ T_a⁻¹ T_b)`` of stacked poses (GTSAM's ``BetweenFactor`` error), GTSAM's own where
    :func:`log_se3` does not cover a row."""
    R_zt = np.swapaxes(R_z, 1, 2)
    R_ab = np.swapaxes(R_a, 1, 2) @ R_b
    t_ab = np.einsum("nji,nj->ni", R_a, t_b - t_a)
    R = R_zt @ R_ab
    t = np.einsum("nij,nj->ni", R_zt, t_ab - t_z)
    return log_poses(R, t)


def log_poses(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """GTSAM's ``Pose3.Logmap`` of stacked poses: :func:`log_se3`, and GTSAM's own where that does not cover a
    row."""
    e, uncovered = log_se3(R, t)
    for k in np.flatnonzero(uncovered):
        e[k] = gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(R[k]), t[k]))
    return e


class _Entries:
    """Both directions of every factor (the undirected graph as a directed one: searched with ``directed=True``,
    scipy does not transpose it at every search, 185 against 112 µs a search on 1,200 poses), kept sorted by
    (row, column) so that the CSR matrix of any set of factors is a mask away. Building it from COO sorts all
    entries each time: 0.16 ms on intel. The path graph is built from it when many factors changed at once
    (:meth:`PathCovariance._graph`), and the graphs without some factors always are."""

    def __init__(self) -> None:
        self._keys = np.zeros(0, dtype=np.int64)  # row << 32 | column, ascending
        self._edges = np.zeros(0, dtype=np.int64)  # the factor of each entry
        self._new: list[tuple[int, int]] = []  # (key, factor) added since the last merge

    def add(self, u: int, v: int, edge: int) -> None:
        self._new += [(u << 32 | v, edge), (v << 32 | u, edge)]

    def csr(self, on: np.ndarray, w: np.ndarray, n: int) -> csr_matrix:
        """The ``n``-node graph of the factors ``on`` (at most one per pair of nodes) weighted ``w``: the same
        matrix as scipy's COO to CSR conversion (canonical: columns ascending within a row)."""
        return self.csr_edges(on, w, n)[0]

    def csr_edges(self, on: np.ndarray, w: np.ndarray, n: int) -> tuple[csr_matrix, np.ndarray]:
        """:meth:`csr`, and the factor of each of its entries (aligned with its ``indices``)."""
        if self._new:
            self._merge()
        mask = on[self._edges]
        keys, edges = self._keys[mask], self._edges[mask]
        indptr = np.searchsorted(keys >> 32, np.arange(n + 1)).astype(np.int32)
        return csr_matrix((w[edges], (keys & 0xFFFFFFFF).astype(np.int32), indptr), shape=(n, n)), edges

    def _merge(self) -> None:
        """The entries added since into the sorted ones where ``np.insert`` would place them (after equal keys), in
        one concatenation: a stream adds a few at a time, and ``np.insert`` measured 168 µs a call inside a stream."""
        new = sorted(self._new)
        self._new = []
        at = np.searchsorted(self._keys, [k for k, _ in new], side="right").tolist()
        bounds = [0, *at, len(self._keys)]
        keys, edges = [self._keys[:at[0]]], [self._edges[:at[0]]]
        for j, (key, edge) in enumerate(new):
            keys += [np.array([key], dtype=np.int64), self._keys[bounds[j + 1]:bounds[j + 2]]]
            edges += [np.array([edge], dtype=np.int64), self._edges[bounds[j + 1]:bounds[j + 2]]]
        self._keys, self._edges = np.concatenate(keys), np.concatenate(edges)


#: Factors that come or go between two updates of the path graph beyond which it is built afresh (2 entries each).
PATCH_LIMIT = 64


def _patch(graph: csr_matrix, changed: list[tuple[int, int, float | None]]) -> None:
    """Bring ``graph``, a CSR matrix with columns ascending within each row, up to date in place: each change
    ``(row, column, weight)`` inserts that entry where it sorts, or with weight None deletes it. A few changes in
    Python and one concatenation per array: numpy's fixed cost per call is what a patch pays (``np.insert`` alone
    measured 53 µs here, against 4 µs a slice)."""
    indptr, indices, data = graph.indptr, graph.indices, graph.data
    changed = sorted(changed, key=lambda c: (c[0], c[1], c[2] is not None))  # a pair's old entry out, then its new
    pieces_i, pieces_d, last = [], [], 0
    for r, c, weight in changed:
        lo, hi = int(indptr[r]), int(indptr[r + 1])
        at = lo + bisect.bisect_left(indices[lo:hi].tolist(), c)
        if at > last:
            pieces_i.append(indices[last:at])
            pieces_d.append(data[last:at])
            last = at
        if weight is None:  # the entry at ``at`` goes
            last = at + 1
        else:  # before the entry at ``at``, or where the pair's old one was (just deleted)
            pieces_i.append(np.array([c], dtype=indices.dtype))
            pieces_d.append(np.array([weight]))
    pieces_i.append(indices[last:])
    pieces_d.append(data[last:])
    graph.indices, graph.data = np.concatenate(pieces_i), np.concatenate(pieces_d)
    for r, _, weight in changed:  # in place: no one else holds it
        indptr[r + 1:] += -1 if weight is None else 1


#: The first search from a source stops at this many times the graph's mean factor weight, and each further one
#: at 4x the last, until it reaches its target: the settled part of a bounded search is the full search's, so the
#: paths are the same. Measured on intel random 100 %: the median query lies within 1.4 % of the graph's nodes.
FIRST_RADIUS = 32.0


def _grown(graph: csr_matrix, source: int, target: int, trees: dict) -> tuple[np.ndarray, np.ndarray]:
    """Dijkstra from ``source`` bounded by a radius grown until ``target`` is settled; ``trees`` caches per source
    ``(dist, pred, radius)``."""
    cached = trees.get(source)
    if cached is not None and (np.isfinite(cached[0][target]) or cached[2] == np.inf):
        return cached[0], cached[1]
    total = float(graph.data.sum())  # no path is longer: a radius beyond it is no bound
    radius = FIRST_RADIUS * total / max(graph.nnz, 1) if cached is None else cached[2] * 4.0
    while True:
        radius = np.inf if radius >= total else radius
        dist, pred = dijkstra(graph, directed=True, indices=source, return_predecessors=True, limit=radius)
        if np.isfinite(dist[target]) or radius == np.inf:
            break
        radius *= 4.0
    trees[source] = (dist, pred, radius)  # walked a few steps at a time: cheaper than a list of every node
    return dist, pred


_NO_TREE = np.zeros(1, dtype=np.int32)  # the predecessors kernels.measured takes when no search is needed

#: Lightest paths kept at once (odometry alone leaves the graph as it was, so a stream of false candidates would
#: add one each).
WALKED_PATHS = 64

#: Sets of factors to avoid whose active factors are remembered at once (a review asks with a few).
HIDDEN_SETS = 16

#: Graphs without some factors kept for reuse (each holds its shortest-path trees, at most MASKED_TREES).
MASKED_GRAPHS = 4
MASKED_TREES = 64


class _Masked:
    """A graph without some factors: its CSR matrix, the factor each pair of poses is searched along, the
    shortest-path trees searched in it per source, and what it was built from (which factors, how many nodes)."""

    def __init__(self, graph: csr_matrix, pair: dict[tuple[int, int], int], trees: dict, on: np.ndarray,
                 nodes: int, edge_of: np.ndarray) -> None:
        self.graph, self.pair, self.trees, self.on, self.nodes = graph, pair, trees, on, nodes
        self.edge_of = edge_of  # the factor of each entry of ``graph``, as ``pair`` maps its ends

    def tree(self, source: int, target: int) -> tuple[np.ndarray, np.ndarray]:
        """Shortest-path tree from ``source`` in this graph, grown until it holds ``target`` (:func:`_grown`); the
        oldest searches go first past ``MASKED_TREES``."""
        found = _grown(self.graph, source, target, self.trees)
        while len(self.trees) > MASKED_TREES:
            del self.trees[next(iter(self.trees))]
        return found

    def keeps(self, on: np.ndarray, paths: PathCovariance) -> bool:
        """Whether a search of the factors ``on`` finds in this graph what it would find in a new one: the same
        factors, and any added since only extend chains by new poses (reached along them, never through them)."""
        m = len(self.on)
        if len(on) < m or not np.array_equal(on[:m], self.on):
            return False
        return all(paths._v[e] >= self.nodes and paths._parent_edge[paths._v[e]] == e
                   for e in (np.flatnonzero(on[m:]) + m).tolist())


def _joined(ea: list[int], between: list[tuple[int, int]] | None, eb: list[int], u: np.ndarray, v: np.ndarray
            ) -> list[tuple[int, int]] | None:
    """Steps up a's chain from child to parent, then ``between``, then down b's from parent to child."""
    if between is None:
        return None
    down = eb[::-1]  # one gather each way, not a numpy scalar a step
    return [*zip(ea, v[ea].tolist(), strict=True), *between, *zip(down, u[down].tolist(), strict=True)]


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
        # Chains: a node created by a factor from the tail of a chain extends it. Prefix sums of W along a chain
        # give the chain's path bound between two of its nodes in O(1) (_P per node, _chain/_parent_edge).
        self._P = np.zeros((1024, 6, 6))
        self._chain: list[int] = []
        self._rank: list[int] = []  # a node's place along its chain
        self._parent_edge: list[int] = []
        self._pe = np.full(1024, -1, dtype=np.int64)  # _parent_edge as an array, for the compiled path walk
        self._tails: list[int] = []
        self._H: list[gtsam.Pose3] = []  # dead reckoning along its chain from the chain's first node
        self._cov = np.zeros((1024, 6, 6))  # factor covariance, its own frame
        self._z: list[gtsam.Pose3] = []  # factor measurement, T_u⁻¹ T_v
        self._Z = np.zeros((1024, 4, 4))  # the same, as matrices (stacked: the odometry's strain)
        self._active: list[bool] = []
        self._factors: list[gtsam.BetweenFactorPose3 | None] = []  # GTSAM factors, built by least_squares
        self._pair: dict[tuple[int, int], int] = {}  # both orders -> the pair's representative (first active)
        self._pair_edges: dict[tuple[int, int], list[int]] = {}  # (min, max) node -> all its factors
        self._shared: set[int] = set()  # factors whose pair of poses holds another factor
        self._entries = _Entries()
        self.version = 0  # bumps when a path between existing poses can change (not for a new leaf)
        self._csr: tuple[int, int, csr_matrix] | None = None  # (version, nodes built, graph)
        self._held: set[int] = set()  # the factors it holds
        self._touched: list[int] = []  # factors added or switched since it was brought up to date
        self._trees: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._trees_key: tuple[int, int] = (-1, -1)
        # lightest paths found at (version, nodes built), by their ends: a closure's gate, calibration and conflict
        # test walk the same path
        self._walked: tuple[tuple[int, int], dict[tuple[int, int], list[tuple[int, int]]]] = ((-1, -1), {})
        # Graphs without some factors (a group check alternates between hidden sets: all groups, each group's
        # own), most recent first; and which of them each hidden set maps to at the current (version, factors).
        self._masked: list[_Masked] = []
        self._masked_for: tuple[tuple[int, int], dict[tuple[int, ...], _Masked]] = ((-1, -1), {})
        # the active factors of a set a search avoids, by the set, at (version, factors)
        self._hidden_memo: tuple[tuple[int, int], dict[tuple[int, ...], tuple[int, ...]]] = ((-1, -1), {})

    def __getstate__(self) -> dict:
        return {**self.__dict__, **self._caches()}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update({**state, **self._caches()})
        if "_rank" not in state:  # saved before it was kept: a chain's nodes were added in its order
            self._rank = _ranks(self._chain)
        if "_shared" not in state:  # saved before it was kept
            self._shared = {e for edges in self._pair_edges.values() if len(edges) > 1 for e in edges}
        if "_pe" not in state:  # saved before it was kept
            self._pe = np.array(self._parent_edge + [-1] * max(1024 - len(self._parent_edge), 0), dtype=np.int64)

    @staticmethod
    def _caches() -> dict:
        """Caches rebuilt on demand (not saved, and reset in a state saved by an older version)."""
        return {"_factors": [], "_walked": ((-1, -1), {}), "_csr": None, "_held": set(), "_touched": [],
                "_hidden_memo": ((-1, -1), {}), "_masked": [], "_masked_for": ((-1, -1), {})}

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

    def add(self, key_u: int, key_v: int, cov: np.ndarray, T_v: gtsam.Pose3, z: gtsam.Pose3) -> int:
        """Add the factor ``u -> v`` measuring ``z`` (covariance ``cov`` in its own frame, ``T_v`` the current
        estimate of v)."""
        if key_u not in self._node and key_v in self._node:
            # Odometry stated from a new pose to a known one (w10000's g2o: r/1 -> r/0) is kept as the same factor
            # read forwards (its whitened error is the same), so that it extends the known pose's chain: stored as
            # given, every pose began a chain of its own and the chains' bounds and strain saw no odometry.
            Ad = z.AdjointMap()
            return self.add(key_v, key_u, Ad @ cov @ Ad.T, T_v.compose(z.inverse()), z.inverse())
        leaf = key_u not in self._node or key_v not in self._node
        extends = key_u in self._node and key_v not in self._node
        u, v = self._id(key_u), self._id(key_v)
        if len(self._chain) < len(self._keys):
            self._grow_nodes(u, v, extends)
        edge = self._n_edges
        if edge == len(self._u):
            grow = len(self._u)
            self._u = np.concatenate([self._u, np.zeros(grow, dtype=np.int32)])
            self._v = np.concatenate([self._v, np.zeros(grow, dtype=np.int32)])
            self._w = np.concatenate([self._w, np.zeros(grow)])
            self._on = np.concatenate([self._on, np.zeros(grow, dtype=bool)])
            self._C = np.concatenate([self._C, np.zeros((grow, 6, 6))])
            self._cov = np.concatenate([self._cov, np.zeros((grow, 6, 6))])
            self._Z = np.concatenate([self._Z, np.zeros((grow, 4, 4))])
        self._n_edges += 1
        self._u[edge], self._v[edge] = u, v
        self._w[edge] = float(cov.trace()) + 1e-12
        self._C[edge] = world_covariance(T_v, cov)
        if extends and self._chain[v] == self._chain[u] and self._parent_edge[v] == -1:
            self._parent_edge[v] = edge
            self._pe[v] = edge
            self._P[v] = self._P[u] + self._C[edge]
            self._H[v] = self._H[u].compose(z)
        self._cov[edge] = cov
        self._z.append(z)
        self._Z[edge] = z.matrix()
        self._active.append(True)
        pair_edges = self._pair_edges.setdefault((min(u, v), max(u, v)), [])
        pair_edges.append(edge)
        if len(pair_edges) > 1:
            self._shared.update(pair_edges)
        self._entries.add(u, v, edge)
        if (u, v) not in self._pair:
            self._pair[(u, v)] = self._pair[(v, u)] = edge
            self._on[edge] = True
            self._touched.append(edge)
        if not leaf:
            self.version += 1
        return edge

    def _grow_nodes(self, u: int, v: int, extends: bool) -> None:
        while len(self._chain) < len(self._keys):
            n = len(self._chain)
            if n == len(self._P):
                self._P = np.concatenate([self._P, np.zeros_like(self._P)])
            if n == len(self._pe):
                self._pe = np.concatenate([self._pe, np.full(len(self._pe), -1, dtype=np.int64)])
            if n == v and extends and self._tails[self._chain[u]] == u:
                chain = self._chain[u]
                self._tails[chain] = v
                self._rank.append(self._rank[u] + 1)
            else:  # a new chain (its first node, or a node reached from the middle of a chain)
                chain = len(self._tails)
                self._tails.append(n)
                self._rank.append(0)
            self._chain.append(chain)
            self._parent_edge.append(-1)
            self._H.append(gtsam.Pose3())
            self._P[n] = 0.0

    def chain_world(self, key_a: int, key_b: int) -> np.ndarray | None:
        """``W`` along the chain of odometry joining ``a`` and ``b`` (None unless one chain holds both): an upper
        bound like the lightest path's, in O(1), looser or not (neither dominates the other)."""
        a, b = self._node.get(key_a), self._node.get(key_b)
        if a is None or b is None or self._chain[a] != self._chain[b]:
            return None
        return self._P[max(a, b)] - self._P[min(a, b)]

    def chain_apart(self, key_a: int, key_b: int) -> int | None:
        """How many poses apart ``a`` and ``b`` lie along the chain of odometry that holds both (None if none)."""
        a, b = self._node.get(key_a), self._node.get(key_b)
        if a is None or b is None or self._chain[a] != self._chain[b]:
            return None
        return abs(self._rank[a] - self._rank[b])

    def chain_measured(self, key_a: int, key_b: int) -> tuple[gtsam.Pose3, np.ndarray] | None:
        """:meth:`measured` along the chain of odometry joining ``a`` and ``b`` (None unless one chain holds
        both), in O(1): the test of a closure against odometry alone."""
        W = self.chain_world(key_a, key_b)
        if W is None:
            return None
        return self._H[self._node[key_a]].between(self._H[self._node[key_b]]), W

    def chain_factors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The factors that extend a chain (a stream's odometry): ``(key_u, key_v, Z_u_v, covariance)``, stacked,
        with ``Z_u_v`` the measured ``T_u⁻¹T_v`` as 4x4 matrices."""
        parent = np.array(self._parent_edge, dtype=np.int64)
        edges = parent[parent >= 0]
        keys = np.array(self._keys, dtype=np.uint64)
        return keys[self._u[edges]], keys[self._v[edges]], self._Z[edges], self._cov[edges]

    def least_squares(self, values: gtsam.Values, without: Collection[int] = (), max_iterations: int = 50
                      ) -> tuple[float, gtsam.Values] | None:
        """The minimum of the factors' error but ``without`` (GTSAM's ½Σ whitened², Gaussian noise of their
        stated covariances, uncalibrated) and where it lies, by Levenberg-Marquardt from ``values`` with the first
        pose held there. None if GTSAM's solve fails (factors left that do not fix every pose may make it)."""
        skip = set(without)
        graph = gtsam.NonlinearFactorGraph()
        keys = self._keys
        for edge in range(self._n_edges):
            if self._active[edge] and edge not in skip:
                graph.add(self._factor(edge))
        init = gtsam.Values()
        for key in keys:
            init.insert(int(key), values.atPose3(int(key)))
        graph.add(gtsam.PriorFactorPose3(int(keys[0]), init.atPose3(int(keys[0])),
                                         gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize()
        except RuntimeError:
            return None
        return graph.error(result), result

    def _factor(self, edge: int) -> gtsam.BetweenFactorPose3:
        """Factor ``edge`` as a GTSAM factor with Gaussian noise (built once)."""
        while len(self._factors) <= edge:
            self._factors.append(None)
        if self._factors[edge] is None:
            keys = self._keys
            self._factors[edge] = gtsam.BetweenFactorPose3(
                int(keys[self._u[edge]]), int(keys[self._v[edge]]), self._z[edge],
                gtsam.noiseModel.Gaussian.Covariance(self._cov[edge]))
        return self._factors[edge]

    def set_active(self, edge: int, active: bool) -> None:
        if self._active[edge] == active:
            return
        self._active[edge] = active
        u, v = int(self._u[edge]), int(self._v[edge])
        edges = self._pair_edges[(min(u, v), max(u, v))]
        rep = next((e for e in edges if self._active[e]), edges[0])
        self._pair[(u, v)] = self._pair[(v, u)] = rep
        self._on[edges] = False
        self._on[rep] = self._active[rep]
        self._touched += edges
        self.version += 1

    def refresh(self, keys: np.ndarray, R: np.ndarray, t: np.ndarray) -> None:
        """Re-express every factor's world covariance at the estimate given stacked (:func:`pose_arrays`: keys
        ascending, ``R_world_body``, ``t_world_body``), and the chains' prefix sums with them."""
        m = self._n_edges
        if not m:
            return
        rows = np.searchsorted(keys, np.array(self._keys, dtype=np.uint64)[self._v[:m]])
        Ad = adjoints(R[rows], t[rows])
        self._C[:m] = Ad @ self._cov[:m] @ np.swapaxes(Ad, 1, 2)
        chain = np.array(self._chain)
        parent = np.array(self._parent_edge)
        order = np.argsort(chain, kind="stable")  # by chain, each in node order: a chain's first node starts it
        starts = np.flatnonzero(np.r_[True, chain[order][1:] != chain[order][:-1]])
        for first, end in zip(starts, np.r_[starts[1:], len(order)], strict=True):
            nodes = order[first + 1:end]  # every node but its chain's first has its parent edge
            if len(nodes):
                self._P[nodes] = np.cumsum(self._C[parent[nodes]], axis=0)

    def _graph(self, nodes: int | None = None) -> csr_matrix:
        """The graph Dijkstra searches, brought up to date when a path between existing nodes may change
        (``version``) or when ``nodes`` asks for more nodes than it holds. Nodes added since (a batch's new poses)
        are reached along their chains (:meth:`_anchor`), so a stream of odometry does not touch it. It holds rows
        for a power of two of nodes, those not built yet empty (isolated nodes change no search), so that the
        factors come and gone since are patched in place (:func:`_patch`) rather than a new matrix built: a stream
        updates it at every accepted closure. Measured on intel's clean stream: 0.13 ms a patch against 0.34 ms a
        build, of which scipy's constructor and the merge of the sorted entries took 0.27."""
        if self._csr is None or self._csr[0] != self.version or (nodes is not None and nodes > self._csr[1]):
            n = len(self._keys)
            graph = None if self._csr is None or n > self._csr[2].shape[0] else self._csr[2]
            changed = [e for e in dict.fromkeys(self._touched) if self._on[e] != (e in self._held)]  # once each
            if graph is not None and len(changed) <= PATCH_LIMIT:
                _patch(graph, [(r, c, float(self._w[e]) if self._on[e] else None) for e in changed
                               for r, c in ((int(self._u[e]), int(self._v[e])), (int(self._v[e]), int(self._u[e])))])
                self._held.symmetric_difference_update(changed)
            else:
                on = self._on[:self._n_edges]
                graph = self._entries.csr(on, self._w, max(1024, 1 << (n - 1).bit_length()))
                self._held = set(np.flatnonzero(on).tolist())
            self._touched = []
            self._csr = (self.version, n, graph)
        return self._csr[2]

    def _built(self) -> int:
        self._graph()
        return self._csr[1]

    def _tree(self, source: int, target: int) -> tuple[np.ndarray, np.ndarray]:
        """Shortest-path tree from ``source``, grown until it holds ``target`` (or all it can reach)."""
        graph = self._graph(source + 1)
        key = (self.version, self._csr[1])
        if self._trees_key != key:
            self._trees = {}
            self._trees_key = key
        return _grown(graph, source, target, self._trees)

    def _anchor(self, node: int, built: int) -> tuple[int, list[int]] | None:
        """The nearest node the graph holds on ``node``'s chain and the chain's factors up to it (None if the
        chain starts after the graph was built)."""
        edges = []
        while node >= built:
            edge = self._parent_edge[node]
            if edge < 0:
                return None
            edges.append(edge)
            node = int(self._u[edge])
        return node, edges

    def _edges(self, a: int, b: int) -> list[int] | None:
        """The factors of the lightest path between nodes ``a`` and ``b`` (None if none)."""
        steps = self._steps(a, b)
        return None if steps is None else [e for e, _ in steps]

    def _steps(self, a: int, b: int) -> list[tuple[int, int]] | None:
        """``(edge, node)`` steps of the lightest path from node ``a`` to node ``b``, as :meth:`_path` walks it."""
        built = self._built()
        if self._walked[0] != (self.version, built) or len(self._walked[1]) >= WALKED_PATHS:
            self._walked = ((self.version, built), {})
        walked = self._walked[1].get((a, b))
        if walked is not None:
            return walked
        ends = self._ends(a, b, built)
        if ends is None:
            self._graph(max(a, b) + 1)  # a node off every chain: search the whole graph
            return self._path(a, b)
        qa, ea, qb, eb, met = ends
        steps = _joined(ea, [] if met else self._path(qa, qb), eb, self._u, self._v)
        if steps is not None:
            self._walked[1][(a, b)] = steps
        return steps

    def _ends(self, a: int, b: int, built: int) -> tuple[int, list[int], int, list[int], bool] | None:
        """Where nodes ``a`` and ``b`` meet a graph of the first ``built`` nodes: ``(qa, edges a->qa, qb, edges
        b->qb, met)``, ``met`` when the two chains' fresh ends meet on their chain without a search; None when one
        of them is off every chain."""
        ends = self._anchor(a, built), self._anchor(b, built)
        if ends[0] is None or ends[1] is None:
            return None
        (qa, ea), (qb, eb) = ends
        if qa == qb and (ea or eb):  # one chain: the fresh ends meet on it (or at its anchor)
            common = set(ea) & set(eb)
            return qa, [e for e in ea if e not in common], qb, [e for e in eb if e not in common], True
        return qa, ea, qb, eb, False

    def _path(self, a: int, b: int, tree: tuple[np.ndarray, np.ndarray] | None = None,
              pair: dict[tuple[int, int], int] | None = None) -> list[tuple[int, int]] | None:
        """``(edge, node)`` steps of the lightest path from node ``a`` to node ``b``."""
        dist, pred = tree or self._tree(b, a)
        if not np.isfinite(dist[a]):
            return None
        pair = pair or self._pair
        steps = []
        node = a
        while node != b:
            parent = int(pred[node])
            steps.append((pair[(node, parent)], node))
            node = parent
        return steps

    def path_edges(self, key_a: int, key_b: int, without: Collection[int] = ()) -> list[int]:
        """The factors of the lightest path from ``a`` to ``b`` that avoids the factors ``without`` (empty if
        none)."""
        steps = self._avoiding(key_a, key_b, without)
        return [e for e, _ in steps] if steps else []

    def _avoiding(self, key_a: int, key_b: int, without: Collection[int]) -> list[tuple[int, int]] | None:
        """:meth:`_steps` from ``a`` to ``b`` avoiding the factors ``without`` (None if no path)."""
        a, b = self._node.get(key_a), self._node.get(key_b)
        if a is None or b is None:
            return None
        hidden = self._hidden(without)
        # without hidden factors, the graph's own lightest path, on its cached searches
        return self._masked_steps(a, b, hidden) if hidden else self._steps(a, b)

    def _hidden(self, without: Collection[int]) -> tuple[int, ...]:
        """The active factors of ``without``, sorted. Remembered until a factor comes or goes: a review asks with
        the same provisional groups' factors again and again (w10000: 87,567 asks over 3,000 poses, of a few
        thousand factors each, 3.9 of 148 s profiled in this filter)."""
        key = tuple(without)
        at = (self.version, self._n_edges)  # set_active bumps the version
        if self._hidden_memo[0] != at or len(self._hidden_memo[1]) >= HIDDEN_SETS:
            self._hidden_memo = (at, {})
        memo = self._hidden_memo[1]
        hidden = memo.get(key)
        if hidden is None:
            hidden = memo[key] = tuple(sorted(e for e in key if self._active[e]))
        return hidden

    def _masked_steps(self, a: int, b: int, hidden: tuple[int, ...], fresh: bool = False
                      ) -> list[tuple[int, int]] | None:
        """:meth:`_steps` in the graph without the factors ``hidden`` (a graph built afresh if ``fresh``)."""
        masked = self._masked_graph(hidden, fresh)
        ends = self._ends(a, b, masked.nodes)
        if ends is None:  # a node off every chain, added since the graph was built
            masked = self._masked_graph(hidden, fresh=True)
            ends = self._ends(a, b, masked.nodes)
        qa, ea, qb, eb, met = ends
        between = [] if met else self._path(qa, qb, masked.tree(qb, qa), masked.pair)
        return _joined(ea, between, eb, self._u, self._v)

    def _masked_graph(self, hidden: tuple[int, ...], fresh: bool = False) -> _Masked:
        """The graph without the factors ``hidden``. One built before is reused while the factors it keeps are
        the same: after a group's new member joined, its group check hides it and sees the graph it saw (measured
        on manhattan random 100 %: 88 % of group checks), and the nodes added since are reached along their
        chains, as in :meth:`_steps`."""
        key = (self.version, self._n_edges)
        if self._masked_for[0] != key:
            self._masked_for = (key, {})
        known = self._masked_for[1]
        if hidden in known and not fresh:
            return known[hidden]
        on, pair = self._mask(hidden)
        masked = None if fresh else next((g for g in self._masked if g.keeps(on, self)), None)
        if masked is None:
            graph, edge_of = self._entries.csr_edges(on, self._w, len(self._keys))
            # Without overrides the live pair map serves: any graph whose factors match the current ones sees the
            # same factor between each pair of poses (a copy costs ms on w10000's 100,000 pairs).
            masked = _Masked(graph, {**self._pair, **pair} if pair else self._pair, {}, on, len(self._keys), edge_of)
        self._masked = [masked] + [g for g in self._masked if g is not masked][:MASKED_GRAPHS - 1]
        known[hidden] = masked
        return masked

    def _mask(self, hidden: tuple[int, ...]) -> tuple[np.ndarray, dict[tuple[int, int], int]]:
        """The factors a search without ``hidden`` sees, and the pairs of poses whose factor it sees changed (to
        another factor between the same poses)."""
        on = self._on[:self._n_edges].copy()
        pair: dict[tuple[int, int], int] = {}
        seen = np.asarray(hidden, dtype=np.int64)
        seen = seen[on[seen]]  # the hidden factors a search would see: their pairs' representatives
        on[seen] = False
        if not self._shared:
            return on, pair
        hide = set(hidden)
        # only a factor that shares its pair of poses can hand the search another one (w10000: thousands of
        # hidden factors a group check, a Python step each cost 10 of its 122 s profiled over 3,000 poses)
        for e in self._shared.intersection(seen.tolist()):
            u, v = int(self._u[e]), int(self._v[e])
            other = next((o for o in self._pair_edges[(min(u, v), max(u, v))]
                          if self._active[o] and o not in hide), None)
            if other is not None:
                on[other] = True
                pair[(u, v)] = pair[(v, u)] = other
        return on, pair

    def world(self, key_a: int, key_b: int) -> np.ndarray | None:
        """``W`` of the lightest path from ``a`` to ``b`` (None if none)."""
        a, b = self._node.get(key_a), self._node.get(key_b)
        if a is None or b is None:
            return None
        edges = self._edges(a, b)
        if edges is None:
            return None
        if not edges:
            return np.zeros((6, 6))
        return self._C[edges].sum(axis=0)

    def measured(self, key_a: int, key_b: int, without: Collection[int] = ()
                 ) -> tuple[gtsam.Pose3, np.ndarray] | None:
        """``(h, W)`` along the lightest path from ``a`` to ``b`` that avoids the factors ``without``: ``h`` the
        composition of the path's measurements (dead reckoning of ``T_a⁻¹T_b``, independent of the estimate, so
        a closure is tested against the evidence that does not include it), ``W`` as in :meth:`world`."""
        a, b = self._node.get(key_a), self._node.get(key_b)
        if a is None or b is None:
            return None
        hidden = self._hidden(without)
        if hidden:  # the walk, the composition and the sum compiled (kernels.measured)
            return self._masked_measured(a, b, hidden, self._masked_graph(hidden))[0]
        steps = self._steps(a, b)
        if steps is None:
            return None
        h = gtsam.Pose3()
        if not steps:
            return h, np.zeros((6, 6))
        edges = [e for e, _ in steps]
        z = self._z
        for (e, node), u in zip(steps, self._u[edges].tolist(), strict=True):
            h = h.compose(z[e] if u == node else z[e].inverse())
        return h, self._C[edges].sum(axis=0)

    def measured_many(self, ends: list[tuple[int, int]], without: Collection[int] = ()
                      ) -> list[tuple[gtsam.Pose3, np.ndarray] | None]:
        """:meth:`measured` of each pair of poses in ``ends``, the factors ``without`` looked up once (a group's
        members are measured without the same factors)."""
        hidden = self._hidden(without)
        if not hidden:
            return [self.measured(a, b, without) for a, b in ends]
        nodes = [(self._node.get(a), self._node.get(b)) for a, b in ends]
        masked = self._masked_graph(hidden)
        out = []
        for a, b in nodes:
            found = None
            if a is not None and b is not None:
                found, masked = self._masked_measured(a, b, hidden, masked)
            out.append(found)
        return out

    def _masked_measured(self, a: int, b: int, hidden: tuple[int, ...], masked: _Masked
                         ) -> tuple[tuple[gtsam.Pose3, np.ndarray] | None, _Masked]:
        """:meth:`measured` in ``masked``, the graph without the factors ``hidden``, as :meth:`_masked_steps`
        walks it, and the graph it walked (built afresh when a node lies off every chain of ``masked``)."""
        pe, u = self._pe, self._u
        qa, qb = kernels.anchor(a, masked.nodes, pe, u), kernels.anchor(b, masked.nodes, pe, u)
        if qa < 0 or qb < 0:  # a node off every chain, added since the graph was built
            masked = self._masked_graph(hidden, fresh=True)
            qa, qb = kernels.anchor(a, masked.nodes, pe, u), kernels.anchor(b, masked.nodes, pe, u)
        pred = masked.tree(qb, qa)[1] if qa != qb else _NO_TREE
        graph = masked.graph
        found, h, W = kernels.measured(a, b, qa, qb, pred, graph.indptr, graph.indices, masked.edge_of, pe, u,
                                       self._Z, self._C)
        return ((gtsam.Pose3(h), W) if found else None), masked

    def relative(self, key_a: int, key_b: int, T_b: gtsam.Pose3) -> np.ndarray | None:
        """Upper bound on the covariance of ``T_a⁻¹T_b`` (right perturbation at b); None without a path."""
        W = self.world(key_a, key_b)
        return None if W is None else relative_covariance(W, T_b)
