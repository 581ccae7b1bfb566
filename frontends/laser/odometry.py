"""Laser odometry: every scan matched against a local map of the last keyframes, from the wheel odometry's
guess; keyframes chosen by travelled distance and rotation.

Poses here are in the odometry's own frame ``o`` (the first scan's laser frame is its origin); the service's
optimised keyframes replace them for the map. Every scan remembers its keyframe and ``T_keyframe_scan``, so a
pose for any scan stamp follows from the optimised keyframe it hangs on.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from frontends.laser import se2
from frontends.laser.carmen import LaserScan
from frontends.laser.config import LaserConfig
from frontends.laser.registration import LineMap, Match, match, prior_information

log = logging.getLogger(__name__)


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the first) per ``voxel``-sized square cell (m)."""
    if len(points) == 0:
        return points
    cells = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return points[np.sort(first)]


@dataclass
class Keyframe:
    """A keyframe: its scan's points in the laser frame, stamp and odometry-frame pose ``T_o_kf``."""

    index: int
    stamp: float
    points: np.ndarray
    T_o_kf: np.ndarray


@dataclass
class ScanPose:
    """Where one scan sits relative to the keyframe it was registered after (``T_kf_scan``)."""

    stamp: float
    keyframe: int
    T_kf_scan: np.ndarray


@dataclass
class Step:
    """The outcome of one scan: its match and, when it became a keyframe, the keyframe and the covariance of
    ``T_previous_new`` (body-frame tangent, m² and rad²)."""

    match: Match | None
    keyframe: Keyframe | None = None
    covariance: np.ndarray | None = None


@dataclass
class LaserOdometry:
    config: LaserConfig = field(default_factory=LaserConfig)
    keyframes: list[Keyframe] = field(default_factory=list)
    scans: list[ScanPose] = field(default_factory=list)
    failures: int = 0
    _target: LineMap | None = None
    _T_o_last: np.ndarray | None = None
    _odom_last: np.ndarray | None = None

    def points_of(self, scan: LaserScan) -> np.ndarray:
        c = self.config.scan
        return scan.points(c.min_range, c.max_range)

    def add(self, scan: LaserScan) -> Step:
        points = self.points_of(scan)
        odom = np.asarray(scan.T_odom_laser, dtype=float)
        if not self.keyframes:
            self._odom_last = odom
            return self._new_keyframe(scan.stamp, points, np.zeros(3), None, np.diag([1e-6, 1e-6, 1e-8]))
        guess = se2.compose(self._T_o_last, se2.between(self._odom_last, odom))
        result: Match | None = None
        T_o_scan = guess
        if len(points) >= self.config.icp.min_points:
            result = match(points, self._target, guess, self.config.icp, self._odometry_prior(guess, odom))
            if result.inlier_fraction >= 0.3 and np.isfinite(result.residual_rms):
                T_o_scan = result.T_target_source
            else:
                self.failures += 1
                log.debug("scan at %.3f s: ICP failed (inliers %.2f), keeping the wheel odometry",
                          scan.stamp, result.inlier_fraction)
                result = None
        self._T_o_last, self._odom_last = T_o_scan, odom
        last = self.keyframes[-1]
        T_kf_scan = se2.between(last.T_o_kf, T_o_scan)
        kc = self.config.keyframes
        if math.hypot(T_kf_scan[0], T_kf_scan[1]) >= kc.distance or abs(T_kf_scan[2]) >= kc.rotation:
            covariance = result.covariance if result is not None else self._odometry_covariance(T_kf_scan)
            return self._new_keyframe(scan.stamp, points, T_o_scan, result, covariance)
        self.scans.append(ScanPose(scan.stamp, last.index, T_kf_scan))
        return Step(result)

    def _odometry_prior(self, guess: np.ndarray, odom: np.ndarray) -> np.ndarray | None:
        kc = self.config.keyframes
        if not kc.use_odometry_prior:
            return None
        step = se2.between(self._odom_last, odom)
        d = math.hypot(step[0], step[1])
        sigmas = np.asarray(kc.odometry_sigmas) + d * np.asarray(kc.odometry_sigmas_per_metre)
        return prior_information(guess, sigmas)

    def _odometry_covariance(self, T_kf_scan: np.ndarray) -> np.ndarray:
        """When ICP failed the wheels are all there is: a loose covariance growing with the motion."""
        d = math.hypot(T_kf_scan[0], T_kf_scan[1])
        return np.diag([(0.1 * d + 0.02) ** 2] * 2 + [(0.05 * abs(T_kf_scan[2]) + math.radians(2.0)) ** 2])

    def _new_keyframe(self, stamp: float, points: np.ndarray, T_o_kf: np.ndarray, result: Match | None,
                      covariance: np.ndarray) -> Step:
        kf = Keyframe(len(self.keyframes), stamp, points, T_o_kf)
        self.keyframes.append(kf)
        self.scans.append(ScanPose(stamp, kf.index, np.zeros(3)))
        self._T_o_last = T_o_kf
        self._target = self._local_map()
        return Step(result, kf, covariance)

    def _local_map(self) -> LineMap:
        kc, ic = self.config.keyframes, self.config.icp
        recent = self.keyframes[-kc.local_map_keyframes:]
        cloud = np.vstack([se2.transform_points(kf.T_o_kf, kf.points) for kf in recent])
        return LineMap.build(voxel_downsample(cloud, kc.local_map_voxel), ic.normal_neighbours, ic.max_normal_spread)
