"""An occupancy grid of the optimised map: every keyframe's rays traced from its pose, log-odds summed,
written as a PNG (white free, black occupied, grey unknown) with the trajectory drawn in red."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from frontends.base import FrontEndError
from frontends.laser import se2
from frontends.laser.config import MapConfig
from frontends.laser.odometry import Keyframe

LOG_ODDS_HIT = 0.85
LOG_ODDS_MISS = -0.4


@dataclass
class OccupancyGrid:
    """Log-odds per cell; cell ``(row, col)`` covers ``origin + (col, rows - 1 - row) * resolution`` (m)."""

    log_odds: np.ndarray
    origin: np.ndarray
    resolution: float

    def cells(self, xy: np.ndarray) -> np.ndarray:
        """``(N, 2)`` points (m) as ``(row, col)`` indices (y up in the image)."""
        col = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row = self.log_odds.shape[0] - 1 - np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return np.column_stack((row, col))

    def image(self) -> np.ndarray:
        """A BGR image: free white, occupied black, unknown grey."""
        p = 1.0 - 1.0 / (1.0 + np.exp(self.log_odds))
        gray = np.where(self.log_odds == 0, 0.5, 1.0 - p)
        return cv2.cvtColor((gray * 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def build_grid(keyframes: list[Keyframe], T_world_kf: dict[int, np.ndarray], config: MapConfig | None = None
               ) -> OccupancyGrid:
    """Trace each keyframe's beams from its optimised pose: cells along a beam are free, its end occupied."""
    config = config or MapConfig()
    used = [kf for kf in keyframes if kf.index in T_world_kf and len(kf.points)]
    if not used:
        raise FrontEndError("expected keyframes with optimised poses to draw a map, got none")
    ends = [se2.transform_points(T_world_kf[kf.index], kf.points) for kf in used]
    every = np.vstack(ends + [np.array([T_world_kf[kf.index][:2] for kf in used])])
    origin = every.min(axis=0) - config.margin
    shape = np.ceil((every.max(axis=0) + config.margin - origin) / config.resolution).astype(int) + 1
    if shape[0] * shape[1] > config.max_cells:
        raise FrontEndError(f"the map would have {shape[0] * shape[1]} cells, more than max_cells="
                            f"{config.max_cells}: expected a coarser resolution")
    grid = OccupancyGrid(np.zeros((shape[1], shape[0]), dtype=np.float32), origin, config.resolution)
    for kf, end in zip(used, ends, strict=True):
        _trace(grid, T_world_kf[kf.index][:2], end)
    return grid


def _trace(grid: OccupancyGrid, start: np.ndarray, ends: np.ndarray) -> None:
    lengths = np.linalg.norm(ends - start, axis=1)
    steps = np.maximum(np.ceil(lengths / grid.resolution).astype(int), 1)
    # Samples along every beam short of its end, one per cell length.
    beam = np.repeat(np.arange(len(ends)), steps)
    fraction = (np.arange(beam.size) - np.repeat(np.cumsum(steps) - steps, steps)) / np.repeat(steps, steps)
    free = start + (ends[beam] - start) * fraction[:, None]
    h, w = grid.log_odds.shape
    flat = grid.log_odds.reshape(-1)
    for points, value in ((free, LOG_ODDS_MISS), (ends, LOG_ODDS_HIT)):
        rc = grid.cells(points)
        ok = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
        # Each cell counts once per scan however many beams cross it.
        flat[np.unique(rc[ok, 0] * w + rc[ok, 1])] += value
    np.clip(grid.log_odds, -10.0, 10.0, out=grid.log_odds)


def write_map_png(path: Path | str, grid: OccupancyGrid, trajectory_xy: np.ndarray | None = None) -> Path:
    """Save the grid as a PNG with the trajectory (``(N, 2)`` in metres) drawn on it; returns the path."""
    image = grid.image()
    if trajectory_xy is not None and len(trajectory_xy) > 1:
        rc = grid.cells(np.asarray(trajectory_xy, dtype=float))
        thickness = max(1, int(math.ceil(0.05 / grid.resolution)))
        cv2.polylines(image, [rc[:, ::-1].astype(np.int32).reshape(-1, 1, 2)], False, (0, 0, 220), thickness)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise FrontEndError(f"could not write the map PNG to {path} (expected a writable .png path)")
    return path
