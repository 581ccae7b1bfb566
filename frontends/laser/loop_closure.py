"""Loop closures: which old keyframes to try, the submap around one, and the match against it.

Candidates are old keyframes whose estimated position lies within the current pose's 3-sigma uncertainty
(from the service's marginal covariance) plus ``search_radius``. A candidate's submap is its neighbouring
keyframes' points in its frame, placed with the current estimate; the current scan is found in it by the
correlative branch-and-bound search over a window as wide as the uncertainty (so large drifts are recovered),
then refined by PL-ICP against the same points, whose Hessian gives the covariance.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from frontends.laser import se2
from frontends.laser.config import ICPConfig, LoopClosureConfig
from frontends.laser.correlative import LikelihoodGrid, search
from frontends.laser.odometry import Keyframe, voxel_downsample
from frontends.laser.registration import LineMap, match

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopClosure:
    """``T_old_new`` (m, m, rad) between keyframes ``old`` and ``new``, its 3x3 body-frame covariance, the
    correlative score (0..1) and the refined match's inlier fraction and point-to-line RMS (m)."""

    old: int
    new: int
    T_old_new: np.ndarray
    covariance: np.ndarray
    score: float
    inlier_fraction: float
    residual_rms: float


def uncertainty(cov_gtsam: np.ndarray) -> tuple[float, float]:
    """The 1-sigma position (largest axis, m) and heading (rad) of a 6x6 GTSAM-order pose covariance."""
    cov = np.asarray(cov_gtsam, dtype=float)
    sigma_xy = math.sqrt(max(float(np.linalg.eigvalsh(cov[3:5, 3:5])[-1]), 0.0))
    return sigma_xy, math.sqrt(max(float(cov[2, 2]), 0.0))


def candidates(new: int, estimates: dict[int, np.ndarray], sigma_xy: float, config: LoopClosureConfig
               ) -> list[int]:
    """Old keyframes near keyframe ``new``'s estimate, nearest first, at least a submap apart."""
    old = np.array([i for i in estimates if i <= new - config.min_separation], dtype=int)
    if old.size == 0 or new not in estimates:
        return []
    radius = min(config.search_radius + 3.0 * sigma_xy, config.max_search_radius)
    xy = np.array([estimates[i][:2] for i in old])
    distance = np.linalg.norm(xy - estimates[new][:2], axis=1)
    chosen: list[int] = []
    for k in np.argsort(distance):
        if distance[k] > radius or len(chosen) >= config.max_candidates:
            break
        if all(abs(int(old[k]) - c) > config.submap_keyframes for c in chosen):
            chosen.append(int(old[k]))
    return chosen


def submap_points(center: int, keyframes: list[Keyframe], estimates: dict[int, np.ndarray], last: int,
                  config: LoopClosureConfig) -> np.ndarray:
    """The points of keyframes ``center ± submap_keyframes`` (none after ``last``) in ``center``'s frame."""
    lo, hi = max(0, center - config.submap_keyframes), min(last, center + config.submap_keyframes)
    T_w_c = estimates[center]
    clouds = [se2.transform_points(se2.between(T_w_c, estimates[j]), keyframes[j].points)
              for j in range(lo, hi + 1) if j in estimates]
    points = np.vstack(clouds)
    # What lies beyond the search's reach only enlarges the grid.
    near = np.linalg.norm(points, axis=1) <= config.submap_radius
    return voxel_downsample(points[near], config.resolution / 2)


def try_closure(new: Keyframe, old: int, keyframes: list[Keyframe], estimates: dict[int, np.ndarray],
                sigmas: tuple[float, float], config: LoopClosureConfig, icp: ICPConfig) -> LoopClosure | None:
    """Match keyframe ``new`` against the submap of keyframe ``old``; None unless every check passes."""
    sigma_xy, sigma_theta = sigmas
    window_xy = float(np.clip(3.0 * sigma_xy, config.window_xy, config.max_window_xy))
    window_theta = float(np.clip(3.0 * sigma_theta, config.window_theta, config.max_window_theta))
    points = submap_points(old, keyframes, estimates, new.index - config.min_separation, config)
    if len(points) < 3 * icp.min_points:
        return None
    grid = LikelihoodGrid.build(points, config.resolution, config.hit_sigma, window_xy + 1.0, config.levels)
    guess = se2.between(estimates[old], estimates[new.index])
    # The search needs the scan's shape, not every beam: one point per two cells is enough.
    sparse = voxel_downsample(new.points, 2 * config.resolution)
    found = search(grid, sparse, guess, window_xy, window_theta, config.min_score)
    if found is None:
        return None
    refined = match(new.points, LineMap.build(points, icp.normal_neighbours, icp.max_normal_spread),
                    found.T_grid_scan, icp)
    moved = math.hypot(*(refined.T_target_source[:2] - found.T_grid_scan[:2]))
    log.debug("closure %d-%d: score %.3f, inliers %.2f, rms %.3f, refined by %.3f m", old, new.index,
              found.score, refined.inlier_fraction, refined.residual_rms, moved)
    if (refined.inlier_fraction < config.min_inlier_fraction or refined.residual_rms > config.max_residual_rms
            or moved > 4 * config.resolution):
        return None
    return LoopClosure(old, new.index, refined.T_target_source, refined.covariance, found.score,
                       refined.inlier_fraction, refined.residual_rms)


@dataclass(frozen=True)
class Hypothesis:
    """A closure not yet posted, with the rigid world-frame correction ``C`` (``x, y, θ``) it implies for the
    estimate around its new keyframe (``T_w_new`` becomes ``C · T_w_new``) and that keyframe's estimate."""

    closure: LoopClosure
    correction: np.ndarray
    T_w_new: np.ndarray


def hypothesis(closure: LoopClosure, estimates: dict[int, np.ndarray]) -> Hypothesis:
    implied = se2.compose(estimates[closure.old], closure.T_old_new)
    T_w_new = estimates[closure.new]
    return Hypothesis(closure, se2.compose(implied, se2.inverse(T_w_new)), T_w_new)


def confirm(found: list[Hypothesis], pending: list[Hypothesis], config: LoopClosureConfig) -> list[Hypothesis]:
    """The hypotheses that agree with another one (at least one of each pair newly ``found``, the two against
    different old keyframes: one submap matched twice is not a second opinion): their corrections move both
    new keyframes to within ``confirm_translation`` and ``confirm_rotation`` of each other. A drift is nearly
    rigid over a few metres, an alias along a corridor is not."""
    def agree(a: Hypothesis, b: Hypothesis) -> bool:
        if abs(float(se2.wrap(a.correction[2] - b.correction[2]))) > config.confirm_rotation:
            return False
        for T in (a.T_w_new, b.T_w_new):
            pa, pb = se2.compose(a.correction, T), se2.compose(b.correction, T)
            if math.hypot(pa[0] - pb[0], pa[1] - pb[1]) > config.confirm_translation:
                return False
        return True

    pool = pending + found
    chosen: list[Hypothesis] = []
    for i, a in enumerate(pool):
        for b in pool[i + 1:]:
            if (a in found or b in found) and a.closure.old != b.closure.old and agree(a, b):
                chosen += [h for h in (a, b) if h not in chosen]
    return chosen
