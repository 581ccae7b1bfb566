"""Heuristic drift elimination (Borenstein et al. 2009, "HDE"; Abdulrahim et al. 2010): corridors run along a
few dominant directions, 90° apart; while the walker goes straight and the walking heading is near one of them,
the heading is pulled there.

Here the pull is a heading prior on the keyframe, posted to the service beside the odometry, so the graph weighs
it against the PDR and the loop closures. Why: the AHRS heading is bent the same way on every walk of a corridor
(steel and wiring), so closures make the walks agree but cannot remove what they share; the building's
geometry can.

Straightness is judged on the gyro (locally accurate, immune to the field), the heading compared with the grid
on the AHRS-based estimate. Headings are radians counter-clockwise from East.
"""

from __future__ import annotations

import math

import numpy as np

from frontends.base import FrontEndError
from frontends.magnetic.pdr import wrap_angle

QUARTER_TURN = 0.5 * math.pi


def dominant_direction(headings_rad: np.ndarray, weights: np.ndarray | None = None) -> float:
    """The grid direction in ``[0, π/2)`` (rad) of ``headings_rad``: the circular mean of 4θ (a heading and the
    three at 90° to it count the same), weighted by ``weights`` (e.g. metres walked at each heading)."""
    h = np.asarray(headings_rad, dtype=float)
    w = np.ones_like(h) if weights is None else np.asarray(weights, dtype=float)
    z = np.sum(w * np.exp(4j * h))
    if len(h) == 0 or abs(z) < 1e-9 * max(float(np.sum(w)), 1e-12):
        raise FrontEndError(f"no dominant direction in {len(h)} headings (they cancel out mod 90°)")
    return float(np.mod(np.angle(z) / 4.0, QUARTER_TURN))


def straight_steps(gyro_heading_rad: np.ndarray, t_s: np.ndarray, window_steps: int, tol_rad: float,
                   max_gap_s: float) -> np.ndarray:
    """Mask of the steps that end a straight stretch: over this step and the ``window_steps − 1`` before it, the
    gyro heading spans less than ``tol_rad`` and no two steps are more than ``max_gap_s`` apart (a pause may
    hide a turn on the spot). Causal: only past steps decide."""
    h = np.unwrap(np.asarray(gyro_heading_rad, dtype=float))
    n = len(h)
    mask = np.zeros(n, dtype=bool)
    if n < window_steps or window_steps < 2:
        return mask
    windows = np.lib.stride_tricks.sliding_window_view(h, window_steps)
    gaps = np.lib.stride_tricks.sliding_window_view(np.diff(t_s), window_steps - 1)
    mask[window_steps - 1:] = (np.ptp(windows, axis=1) < tol_rad) & (gaps.max(axis=1) <= max_gap_s)
    return mask


def grid_heading(heading_rad: float, dominant_rad: float, max_offset_rad: float) -> float | None:
    """The grid direction (``dominant_rad + k·π/2``) nearest to ``heading_rad`` if it is within
    ``max_offset_rad``, else None (a diagonal corridor or a heading too bent to tell)."""
    offset = float(np.mod(heading_rad - dominant_rad + 0.5 * QUARTER_TURN, QUARTER_TURN) - 0.5 * QUARTER_TURN)
    if abs(offset) > max_offset_rad:
        return None
    return float(wrap_angle(heading_rad - offset))


def keyframe_yaw_on_grid(yaw_rad: float, stretch_headings_rad: np.ndarray, dominant_rad: float,
                         max_offset_rad: float) -> float | None:
    """The yaw (rad) a keyframe estimated at ``yaw_rad`` should have so that its straight stretch runs along the
    grid, or None if the stretch is not near a grid direction. ``stretch_headings_rad``: the dead-reckoned
    walking headings of the stretch's steps, the keyframe's own (its body x axis) last; only their offsets from
    it are used, so the stretch's direction is taken in the estimate's frame."""
    h = np.asarray(stretch_headings_rad, dtype=float)
    walking = yaw_rad + float(np.angle(np.mean(np.exp(1j * (h - h[-1])))))
    target = grid_heading(walking, dominant_rad, max_offset_rad)
    return None if target is None else float(wrap_angle(yaw_rad + wrap_angle(target - walking)))
