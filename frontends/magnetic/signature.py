"""Magnetic signatures: the field in the gravity-aligned frame, resampled by distance walked.

|B|, the horizontal norm and the vertical component (µT) do not depend on the walking direction or on how the
phone is yawed, so a corridor walked either way gives the same sequence (reversed)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from frontends.base import FrontEndError
from frontends.magnetic.config import SignatureConfig
from frontends.magnetic.pdr import Steps, rotations_world_device
from frontends.magnetic.reader import SensorLog


def field_channels(log: SensorLog, channels: str) -> np.ndarray:
    """``(N, 1 + C)`` rows ``[t, |B|, (|B_h|, B_v)]`` in µT at the magnetometer samples."""
    t = log.magn[:, 0]
    B_world = rotations_world_device(log, t).apply(log.magn[:, 1:4])
    magnitude = np.linalg.norm(B_world, axis=1)
    if channels == "magnitude":
        return np.column_stack([t, magnitude])
    return np.column_stack([t, magnitude, np.linalg.norm(B_world[:, :2], axis=1), B_world[:, 2]])


def distance_at(steps: Steps, t_start: float, t: np.ndarray) -> np.ndarray:
    """Distance walked (m) at times ``t``: linear in time within each step, constant while standing."""
    return np.interp(t, np.concatenate([[t_start], steps.t]), np.concatenate([[0.0], steps.distance]))


@dataclass(frozen=True)
class Signature:
    """``values[k]`` (C channels, µT) is the field at distance ``k·spacing_m`` walked; ``xy`` and ``heading`` are
    the dead-reckoned position (m, the walk's own frame) and walking heading (rad) there."""

    spacing_m: float
    values: np.ndarray
    xy: np.ndarray
    heading: np.ndarray

    def __len__(self) -> int:
        return len(self.values)

    def index(self, distance_m: float | np.ndarray) -> np.ndarray:
        return np.rint(np.asarray(distance_m) / self.spacing_m).astype(int)


def resample_by_distance(field: np.ndarray, steps: Steps, t_start: float, t_end: float,
                         config: SignatureConfig) -> Signature:
    """Average the field samples of ``[t_start, t_end]`` into bins of ``spacing_m`` walked (standing still
    falls into one bin); empty bins (fast steps) are interpolated."""
    inside = (field[:, 0] >= t_start) & (field[:, 0] <= t_end)
    s = distance_at(steps, t_start, field[inside, 0])
    total = float(steps.distance[-1])
    n = int(np.floor(total / config.spacing_m)) + 1
    if n < 2:
        raise FrontEndError(f"a signature needs at least {2 * config.spacing_m} m walked, got {total:.2f} m")
    bins = np.clip(np.rint(s / config.spacing_m).astype(int), 0, n - 1)
    counts = np.bincount(bins, minlength=n)
    grid = np.arange(n) * config.spacing_m
    values = np.empty((n, field.shape[1] - 1))
    filled = counts > 0
    for c in range(values.shape[1]):
        sums = np.bincount(bins, weights=field[inside, 1 + c], minlength=n)
        values[:, c] = np.interp(grid, grid[filled], sums[filled] / counts[filled])
    xy_steps = steps.positions(np.zeros(2))
    d = np.concatenate([[0.0], steps.distance])
    xy = np.column_stack([np.interp(grid, d, np.concatenate([[0.0], xy_steps[:, 0]])),
                          np.interp(grid, d, np.concatenate([[0.0], xy_steps[:, 1]]))])
    step_of = np.clip(np.searchsorted(steps.distance, grid), 0, len(steps) - 1)
    return Signature(config.spacing_m, values, xy, steps.heading[step_of])
