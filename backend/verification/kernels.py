"""Compiled kernels of the verifier's hottest loops (numba), each one pass in machine code where Python made a
dozen GTSAM and numpy calls a step:

- :func:`pairs_d2`: PCM's pairwise test of many pairs of loop closures (16.5 µs a pair in GTSAM and numpy on
  manhattan random 10 %, 52,000 pairs);
- :func:`max_clique`: the branch and bound over a pool's pairwise consistency, node for node as it was written
  in Python (bit sets of 64-bit words instead of Python ints);
- :func:`anchor` and :func:`measured`: a lightest path's dead reckoning and world covariance once Dijkstra
  (scipy's, whose ties the decisions depend on) has searched it: the chains of odometry to the searched graph,
  the walk back along the shortest-path tree, the composition and the sum.

They agree with GTSAM's compositions, the numpy code they replaced and the Python search to rounding (tested),
and the verifier's decisions are those it made before on the benchmark rows checked (the same decision logs).
They compile on first use, or at :func:`warm_up`, which a verifier calls when it is built so that no stream
pays the compilation (about 15 s the first time; ``cache=True`` keeps the machine code on disk for the next
process, which then loads it in about 0.2 s).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: A cycle whose rotation is this close to a half turn (trace + 1 below it) is left to GTSAM's Logmap, which takes
#: another branch there (as :func:`~backend.verification.geometry.log_se3` does).
NEAR_PI = 1e-3


@njit(cache=True, inline="always")
def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    out = np.zeros((4, 4))
    for r in range(3):
        for c in range(3):
            out[r, c] = T[c, r]
        out[r, 3] = -(T[0, r] * T[0, 3] + T[1, r] * T[1, 3] + T[2, r] * T[2, 3])
    out[3, 3] = 1.0
    return out


@njit(cache=True, inline="always")
def _product(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B`` of two 4x4 rigid transforms (numba's ``@`` calls BLAS, whose fixed cost is a pair's whole test)."""
    out = np.zeros((4, 4))
    for r in range(3):
        for c in range(4):
            out[r, c] = A[r, 0] * B[0, c] + A[r, 1] * B[1, c] + A[r, 2] * B[2, c]
        out[r, 3] += A[r, 3]
    out[3, 3] = 1.0
    return out


@njit(cache=True, inline="always")
def _adjoint(T: np.ndarray) -> np.ndarray:
    """GTSAM's ``Pose3.AdjointMap`` (``[ω, v]`` order): ``[[R, 0], [t^R, R]]``."""
    Ad = np.zeros((6, 6))
    tx, ty, tz = T[0, 3], T[1, 3], T[2, 3]
    for r in range(3):
        for c in range(3):
            Ad[r, c] = T[r, c]
            Ad[3 + r, 3 + c] = T[r, c]
    for c in range(3):  # t^ @ R, t^ = [[0, -tz, ty], [tz, 0, -tx], [-ty, tx, 0]]
        Ad[3, c] = -tz * T[1, c] + ty * T[2, c]
        Ad[4, c] = tz * T[0, c] - tx * T[2, c]
        Ad[5, c] = -ty * T[0, c] + tx * T[1, c]
    return Ad


@njit(cache=True, inline="always")
def _log_se3(E: np.ndarray, out: np.ndarray) -> bool:
    """GTSAM's ``Pose3.Logmap`` of ``E`` into ``out`` (``[ω, v]``), as :func:`geometry.log_se3` computes it;
    False near a half turn (the caller asks GTSAM)."""
    tr = E[0, 0] + E[1, 1] + E[2, 2]
    if tr + 1.0 < NEAR_PI:
        return False
    tr_3 = tr - 3.0
    if tr_3 < -1e-6:
        theta = math.acos(min(max((tr - 1.0) / 2.0, -1.0), 1.0))
        magnitude = theta / (2.0 * math.sin(theta))
    else:
        magnitude = 0.5 - tr_3 / 12.0 + tr_3 * tr_3 / 60.0
    wx = magnitude * (E[2, 1] - E[1, 2])
    wy = magnitude * (E[0, 2] - E[2, 0])
    wz = magnitude * (E[1, 0] - E[0, 1])
    tx, ty, tz = E[0, 3], E[1, 3], E[2, 3]
    out[0], out[1], out[2] = wx, wy, wz
    angle = math.sqrt(wx * wx + wy * wy + wz * wz)
    if angle < 1e-10:
        out[3], out[4], out[5] = tx, ty, tz
        return True
    # J_l⁻¹(ω)·t = t - ½ω×t + c·ω×(ω×t)
    c = (1.0 - 0.5 * angle / math.tan(0.5 * angle)) / (angle * angle)
    ax, ay, az = wy * tz - wz * ty, wz * tx - wx * tz, wx * ty - wy * tx
    bx, by, bz = wy * az - wz * ay, wz * ax - wx * az, wx * ay - wy * ax
    out[3] = tx - 0.5 * ax + c * bx
    out[4] = ty - 0.5 * ay + c * by
    out[5] = tz - 0.5 * az + c * bz
    return True


@njit(cache=True, inline="always")
def _mahalanobis2(e: np.ndarray, S: np.ndarray) -> float:
    """``eᵀS⁻¹e`` by LU with partial pivoting (LAPACK's ``gesv``); infinite if ``S`` is singular or the result is
    not finite."""
    A = S.copy()
    x = e.copy()
    n = 6
    for k in range(n):
        p = k
        best = abs(A[k, k])
        for r in range(k + 1, n):
            if abs(A[r, k]) > best:
                best, p = abs(A[r, k]), r
        if best == 0.0:
            return np.inf
        if p != k:
            for c in range(n):
                A[k, c], A[p, c] = A[p, c], A[k, c]
            x[k], x[p] = x[p], x[k]
        for r in range(k + 1, n):
            f = A[r, k] / A[k, k]
            for c in range(k + 1, n):
                A[r, c] -= f * A[k, c]
            x[r] -= f * x[k]
    for k in range(n - 1, -1, -1):
        s = x[k]
        for c in range(k + 1, n):
            s -= A[k, c] * x[c]
        x[k] = s / A[k, k]
    d2 = 0.0
    for k in range(n):
        d2 += e[k] * x[k]
    return d2 if math.isfinite(d2) else np.inf


@njit(cache=True, inline="always")
def _sandwich_add(S: np.ndarray, Ad: np.ndarray, R: np.ndarray) -> None:
    """``S += Ad R Adᵀ``."""
    M = np.zeros((6, 6))
    for r in range(6):
        for c in range(6):
            s = 0.0
            for k in range(6):
                s += Ad[r, k] * R[k, c]
            M[r, c] = s
    for r in range(6):
        for c in range(6):
            s = 0.0
            for k in range(6):
                s += M[r, k] * Ad[c, k]
            S[r, c] += s


@njit(cache=True)
def pairs_d2(T: np.ndarray, Z: np.ndarray, R: np.ndarray, ends: np.ndarray, i: np.ndarray, j: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """PCM's d² of the cycles ``z_i · T̂(b_i→b_j) · z_j⁻¹ · T̂(a_j→a_i)`` of pairs ``(i[k], j[k])`` of closures, with
    both measurements' covariances moved to the cycle's right end. ``T`` (P, 4, 4) the estimate's poses, ``Z``
    (C, 4, 4) and ``R`` (C, 6, 6) each closure's measurement and covariance, ``ends`` (C, 2) the rows of ``T`` of
    each closure's two poses. Returns ``(d2, near_pi)``: pairs whose cycle is near a half turn get no d² here."""
    n = len(i)
    d2 = np.empty(n)
    near_pi = np.zeros(n, dtype=np.bool_)
    e = np.empty(6)
    for k in range(n):
        ci, cj = i[k], j[k]
        T_a_i, T_b_i = T[ends[ci, 0]], T[ends[ci, 1]]
        T_a_j, T_b_j = T[ends[cj, 0]], T[ends[cj, 1]]
        A = _product(_rigid_inverse(T_a_j), T_a_i)
        tail = _product(_product(_product(_rigid_inverse(T_b_i), T_b_j), _rigid_inverse(Z[cj])), A)
        if not _log_se3(_product(Z[ci], tail), e):
            near_pi[k] = True
            d2[k] = np.nan
            continue
        S = np.zeros((6, 6))
        _sandwich_add(S, _adjoint(_rigid_inverse(tail)), R[ci])
        _sandwich_add(S, _adjoint(_product(_rigid_inverse(A), Z[cj])), R[cj])
        d2[k] = _mahalanobis2(e, S)
    return d2, near_pi


@njit(cache=True)
def anchor(node: int, built: int, parent_edge: np.ndarray, u: np.ndarray) -> int:
    """The nearest node below ``built`` up ``node``'s chain of odometry (-1 if the chain starts at or after
    ``built``): :meth:`PathCovariance._anchor`."""
    while node >= built:
        edge = parent_edge[node]
        if edge < 0:
            return -1
        node = u[edge]
    return node


@njit(cache=True, inline="always")
def _up(node: int, stop: int, parent_edge: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The factors up a chain from ``node`` to ``stop``, in order."""
    count, n = 0, node
    while n != stop:
        count += 1
        n = u[parent_edge[n]]
    edges = np.empty(count, dtype=np.int64)
    n = node
    for k in range(count):
        edges[k] = parent_edge[n]
        n = u[edges[k]]
    return edges


@njit(cache=True, inline="always")
def _csr_edge(indptr: np.ndarray, indices: np.ndarray, edge_of: np.ndarray, row: int, column: int) -> int:
    lo, hi = indptr[row], indptr[row + 1]
    while lo < hi:  # columns ascend within a row
        mid = (lo + hi) // 2
        if indices[mid] < column:
            lo = mid + 1
        else:
            hi = mid
    return edge_of[lo]


@njit(cache=True, inline="always")
def _step(h: np.ndarray, W: np.ndarray, edge: int, forward: bool, Z: np.ndarray, C: np.ndarray) -> np.ndarray:
    for r in range(6):
        for c in range(6):
            W[r, c] += C[edge, r, c]
    return _product(h, Z[edge] if forward else _rigid_inverse(Z[edge]))


@njit(cache=True)
def measured(a: int, b: int, qa: int, qb: int, pred: np.ndarray, indptr: np.ndarray, indices: np.ndarray,
             edge_of: np.ndarray, parent_edge: np.ndarray, u: np.ndarray, Z: np.ndarray, C: np.ndarray
             ) -> tuple[bool, np.ndarray, np.ndarray]:
    """:meth:`PathCovariance.measured` from node ``a`` to node ``b`` once their chains' anchors ``qa`` and ``qb``
    in a graph (CSR ``indptr``/``indices``, the factor of each entry ``edge_of``) are known: up a's chain to
    ``qa``, the lightest path to ``qb`` (``pred``, the shortest-path tree from ``qb``; unused when ``qa == qb``),
    down b's chain. Returns ``(found, h, W)`` with ``h`` the composed measurements (4x4) and ``W`` the sum of the
    factors' world covariances."""
    h = np.eye(4)
    W = np.zeros((6, 6))
    ea = _up(a, qa, parent_edge, u)
    eb = _up(b, qb, parent_edge, u)
    na, nb = len(ea), len(eb)
    if qa == qb:  # one chain (or both at one anchor): the fresh ends meet on it; their common part cancels
        while na and nb and ea[na - 1] == eb[nb - 1]:
            na -= 1
            nb -= 1
    elif pred[qa] < 0:
        return False, h, W
    for k in range(na):  # up a's chain, child to parent
        h = _step(h, W, ea[k], False, Z, C)
    if qa != qb:
        node = qa
        while node != qb:
            parent = pred[node]
            edge = _csr_edge(indptr, indices, edge_of, node, parent)
            h = _step(h, W, edge, u[edge] == node, Z, C)
            node = parent
    for k in range(nb - 1, -1, -1):  # down b's chain, parent to child
        h = _step(h, W, eb[k], True, Z, C)
    return True, h, W


_M1, _M2, _M4 = np.uint64(0x5555555555555555), np.uint64(0x3333333333333333), np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)
_ONE, _ZERO = np.uint64(1), np.uint64(0)


@njit(cache=True, inline="always")
def _popcount64(x: np.uint64) -> int:
    x = x - ((x >> _ONE) & _M1)
    x = (x & _M2) + ((x >> np.uint64(2)) & _M2)
    x = (x + (x >> np.uint64(4))) & _M4
    return int((x * _H01) >> np.uint64(56))


@njit(cache=True, inline="always")
def _count(bits: np.ndarray) -> int:
    total = 0
    for w in range(len(bits)):
        total += _popcount64(bits[w])
    return total


@njit(cache=True, inline="always")
def _lowest(bits: np.ndarray) -> int:
    """Position of the lowest set bit (-1 if none)."""
    for w in range(len(bits)):
        x = bits[w]
        if x != _ZERO:
            return w * 64 + _popcount64((x & (~x + _ONE)) - _ONE)
    return -1


@njit(cache=True, inline="always")
def _highest(bits: np.ndarray) -> int:
    """Position of the highest set bit (-1 if none)."""
    for w in range(len(bits) - 1, -1, -1):
        x = bits[w]
        if x != _ZERO:
            r = 0
            for shift in (32, 16, 8, 4, 2, 1):
                if x >> np.uint64(shift) != _ZERO:
                    x >>= np.uint64(shift)
                    r += shift
            return w * 64 + r
    return -1


@njit(cache=True, inline="always")
def _flip(bits: np.ndarray, v: int) -> None:
    bits[v // 64] ^= _ONE << np.uint64(v % 64)


@njit(cache=True, inline="always")
def _peel(left: np.ndarray, adj: np.ndarray) -> int:
    """One colour class of a greedy colouring of the positions set in ``left``, taken from the highest position
    down and removed from ``left`` in place; returns the class's highest position. Peeled one after the other,
    the classes' highest positions descend, so the options from a position on hold a clique of at most as many
    vertices as there are classes whose highest position is at or above it (Tomita's colouring bound)."""
    top = _highest(left)
    q = left.copy()
    while True:
        v = _highest(q)
        if v < 0:
            return top
        for w in range(len(q)):
            q[w] &= ~adj[v, w]
        _flip(q, v)
        _flip(left, v)


def bit_rows(rows: list[int], n: int) -> np.ndarray:
    """Bit sets held as Python ints (bit ``q`` of ``rows[p]``) as the ``(n, words)`` 64-bit words
    :func:`max_clique` takes."""
    words = max(1, (n + 63) // 64)
    return np.array([[(row >> (64 * w)) & 0xFFFFFFFFFFFFFFFF for w in range(words)] for row in rows],
                    dtype=np.uint64).reshape(n, words)


@njit(cache=True)
def max_clique(adj: np.ndarray, n: int, budget: int) -> tuple[np.ndarray, int]:
    """The first largest clique of the graph on positions ``0..n-1`` whose rows of ``adj`` (n, words) are bit sets
    of neighbours: ``(positions, nodes visited)``. The branch and bound of ``ConsistencyVerifier._max_clique``,
    node for node (the same order, bounds and cut at ``budget`` nodes), with an explicit stack of its frames."""
    words = adj.shape[1]
    options = np.zeros((n + 1, words), dtype=np.uint64)  # per depth: what may still extend the clique
    left = np.empty((n + 1, words), dtype=np.uint64)  # per depth: the options not yet peeled into colour classes
    tops = np.empty((n + 1, n + 1), dtype=np.int64)  # per depth: highest position of each class peeled
    peeled = np.zeros(n + 1, dtype=np.int64)
    remaining = np.zeros(n + 1, dtype=np.int64)
    clique = np.empty(n + 1, dtype=np.int64)
    best = np.empty(n + 1, dtype=np.int64)
    greedy = np.empty(words, dtype=np.uint64)
    for v in range(n):
        _flip(options[0], v)
    nodes, best_len, depth, enter = 0, 0, 0, True
    while depth >= 0:
        if enter:  # a new node of the search: the clique is clique[:depth]
            enter = False
            nodes += 1
            if nodes > budget:  # out of budget: the first branch cut is completed greedily, in pool order
                end = depth
                if nodes == budget + 1:
                    greedy[:] = options[depth]
                    while True:
                        v = _lowest(greedy)
                        if v < 0:
                            break
                        clique[end] = v
                        end += 1
                        for w in range(words):
                            greedy[w] &= adj[v, w]
                if end > best_len:
                    best[:end] = clique[:end]
                    best_len = end
                depth -= 1
                continue
            remaining[depth] = _count(options[depth])
            if depth + remaining[depth] <= best_len:
                depth -= 1
                continue
            if remaining[depth] == 0:
                best[:depth] = clique[:depth]
                best_len = depth
                depth -= 1
                continue
            left[depth] = options[depth]
            peeled[depth] = 0
        if remaining[depth] == 0:  # every option of this node tried
            depth -= 1
            continue
        need = max(best_len - depth, 0)  # a branch must add more than this
        while peeled[depth] <= need and _count(left[depth]):
            tops[depth, peeled[depth]] = _peel(left[depth], adj)
            peeled[depth] += 1
        v = _lowest(options[depth])
        if remaining[depth] <= need or peeled[depth] <= need or tops[depth, need] < v:
            depth -= 1
            continue
        _flip(options[depth], v)  # what follows v
        remaining[depth] -= 1
        for w in range(words):
            options[depth + 1, w] = options[depth, w] & adj[v, w]
        clique[depth] = v
        depth += 1
        enter = True
    return best[:best_len].copy(), nodes

def warm_up() -> None:
    """Compile the kernels now (from the disk cache when there is one), not in the first stream that needs them.
    The arguments have the types and layouts the verifier passes: another would compile again."""
    eye = np.eye(4)[None]
    pairs_d2(np.repeat(eye, 2, axis=0), eye.copy(), np.eye(6)[None], np.array([[0, 1]], dtype=np.int64),
             np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64))
    parent_edge, u = np.array([-1, 0], dtype=np.int64), np.array([0], dtype=np.int32)
    anchor(1, 1, parent_edge, u)
    indptr, indices = np.array([0, 1, 2], dtype=np.int32), np.array([1, 0], dtype=np.int32)
    measured(1, 0, 0, 0, np.array([-9999, 0], dtype=np.int32), indptr, indices, np.zeros(2, dtype=np.int64),
             parent_edge, u, eye.copy(), np.zeros((1, 6, 6)))
    max_clique(np.zeros((1, 1), dtype=np.uint64), 1, 10)
