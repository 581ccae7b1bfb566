"""Correlative scan matching with branch and bound (Hess et al., "Real-time loop closure in 2D LIDAR SLAM",
2016, as in Cartographer): the exhaustive best pose of a scan in a likelihood grid over a search window,
found without visiting most of it.

The grid holds ``exp(-d²/2σ²)`` for ``d`` the distance to the nearest submap point. Level ``h`` of a pyramid
holds, per cell, the maximum over the ``2^h × 2^h`` cells starting there, so the score of a scan placed with
the level-``h`` cell offset is an upper bound over the whole block of finer offsets it covers. Best-first
search then expands only blocks whose bound beats every other open node.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import cv2
import numpy as np

from frontends.base import FrontEndError


@dataclass
class LikelihoodGrid:
    """``levels[h][i, j]`` for the cell ``origin + (i, j) * resolution`` (m) of x, y."""

    origin: np.ndarray
    resolution: float
    levels: list[np.ndarray]

    @classmethod
    def build(cls, points: np.ndarray, resolution: float, sigma: float, margin: float, levels: int
              ) -> LikelihoodGrid:
        if len(points) == 0:
            raise FrontEndError("expected submap points to build a likelihood grid, got none")
        origin = points.min(axis=0) - margin
        shape = np.ceil((points.max(axis=0) + margin - origin) / resolution).astype(int) + 1
        cells = np.floor((points - origin) / resolution).astype(int)
        free = np.full(shape, 255, dtype=np.uint8)
        free[cells[:, 0], cells[:, 1]] = 0
        d = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * resolution
        base = np.exp(-0.5 * (d / sigma) ** 2).astype(np.float32)
        return cls(origin, resolution, _bordered(_pyramid(base, levels)))

    def score(self, level: int, cells: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Mean value at ``cells`` (``(N, 2)``, or ``(A, N, 2)`` for several rotations) shifted by each of
        ``offsets`` ``(M, 2)``: ``(M,)`` or ``(A, M)``. Cells off the grid score 0."""
        grid = self.levels[level]
        ij = cells[..., None, :, :] + offsets[:, None, :]
        # Levels carry a zero border, so clipping sends every outside cell to a zero.
        i = np.clip(ij[..., 0] + 1, 0, grid.shape[0] - 1)
        j = np.clip(ij[..., 1] + 1, 0, grid.shape[1] - 1)
        return grid[i, j].mean(axis=-1)


def _pyramid(base: np.ndarray, levels: int) -> list[np.ndarray]:
    """``out[h][i, j] = max(base[i:i+2^h, j:j+2^h])``, by doubling the window once per level."""
    out = [base]
    for h in range(1, levels):
        prev, step = out[-1], 2 ** (h - 1)
        padded = np.zeros((prev.shape[0] + step, prev.shape[1] + step), dtype=prev.dtype)
        padded[: prev.shape[0], : prev.shape[1]] = prev
        out.append(np.maximum.reduce([padded[:-step, :-step], padded[step:, :-step],
                                      padded[:-step, step:], padded[step:, step:]]))
    return out


def _bordered(levels: list[np.ndarray]) -> list[np.ndarray]:
    return [np.pad(level, 1) for level in levels]


@dataclass(frozen=True)
class CorrelativeMatch:
    """The best ``T_grid_scan`` (m, m, rad) and its score, the mean likelihood of the scan's points (0..1)."""

    T_grid_scan: np.ndarray
    score: float
    nodes: int


def search(grid: LikelihoodGrid, points: np.ndarray, T_guess: np.ndarray, window_xy: float,
           window_theta: float, min_score: float = 0.0, max_reach: float = 15.0) -> CorrelativeMatch | None:
    """The pose within ``±window_xy`` (m) and ``±window_theta`` (rad) of ``T_guess`` that maximises the score,
    or None if none reaches ``min_score``. Angles are stepped so the farthest point moves by about one cell."""
    if len(points) == 0:
        raise FrontEndError("expected scan points to match, got none")
    # Angles stepped so that a far point (90th percentile, at most max_reach) moves by about one cell.
    reach = min(float(np.quantile(np.linalg.norm(points, axis=1), 0.9)), max_reach)
    step_theta = min(math.acos(max(-1.0, 1.0 - grid.resolution**2 / (2 * max(reach, grid.resolution) ** 2))),
                     math.radians(2.0))
    n_theta = int(math.ceil(window_theta / step_theta))
    thetas = T_guess[2] + step_theta * np.arange(-n_theta, n_theta + 1)
    n_xy = int(math.ceil(window_xy / grid.resolution))
    top = len(grid.levels) - 1
    starts = np.arange(-n_xy, n_xy + 1, 2**top)
    coarse = np.array([(i, j) for i in starts for j in starts])
    c, s = np.cos(thetas), np.sin(thetas)
    rotated = np.stack((points[:, 0] * c[:, None] - points[:, 1] * s[:, None],
                        points[:, 0] * s[:, None] + points[:, 1] * c[:, None]), axis=-1)
    cells_by_angle = np.floor((rotated + T_guess[:2] - grid.origin) / grid.resolution).astype(np.int64)
    scores = grid.score(top, cells_by_angle, coarse)
    heap: list[tuple[float, int, int, int, int]] = [
        (-float(scores[a, m]), top, int(a), int(coarse[m, 0]), int(coarse[m, 1]))
        for a, m in zip(*np.nonzero(scores >= min_score), strict=True)]
    heapq.heapify(heap)
    nodes = len(heap)
    while heap:
        neg, level, a, i, j = heapq.heappop(heap)
        if level == 0:
            T = np.array([T_guess[0] + i * grid.resolution, T_guess[1] + j * grid.resolution, float(thetas[a])])
            return CorrelativeMatch(T, -neg, nodes)
        half = 2 ** (level - 1)
        children = np.array([(i, j), (i + half, j), (i, j + half), (i + half, j + half)])
        children = children[(np.abs(children) <= n_xy).all(axis=1)]
        if len(children) == 0:
            continue
        for (ci, cj), s in zip(children, grid.score(level - 1, cells_by_angle[a], children), strict=True):
            if s >= min_score:
                heapq.heappush(heap, (-float(s), level - 1, a, int(ci), int(cj)))
        nodes += len(children)
    return None
