"""Stereo visual odometry: ORB in both images, rectified-row matching, triangulation, and PnP of each frame
against the local map (the last keyframe's triangulated points).

Internally poses live in the rectified left frame; :class:`StereoOdometry` reports them in the original left
camera frame (``T_left_rectified`` conjugation, covariance moved by its adjoint)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import gtsam
import numpy as np

from frontends.base import FrontEndError
from frontends.visual.camera import StereoRig
from frontends.visual.config import KeyframeConfig, MatchConfig, OrbConfig, StereoConfig
from frontends.visual.covariance import floor_covariance, transform_covariance
from frontends.visual.features import Features, OrbExtractor, match
from frontends.visual.keyframes import is_keyframe, median_parallax_px
from frontends.visual.odometry import FrameEstimate
from frontends.visual.pnp import absolute_pose

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StereoPoints:
    """Stereo-matched features of one frame: ``points`` (N, 3) in the rectified left frame (metres),
    ``uv_left``/``uv_right`` rectified pixels, ``descriptors`` of the left features, and the reprojection
    errors (pixels, left and right) of the triangulated points."""

    points: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    descriptors: np.ndarray
    reprojection_px: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def _row_candidates(v_left: np.ndarray, v_right: np.ndarray, max_dv: float) -> tuple[np.ndarray, np.ndarray]:
    """All (left, right) index pairs whose rectified rows differ by at most ``max_dv`` pixels."""
    order = np.argsort(v_right, kind="stable")
    rows = v_right[order]
    lo = np.searchsorted(rows, v_left - max_dv, side="left")
    hi = np.searchsorted(rows, v_left + max_dv, side="right")
    counts = hi - lo
    i = np.repeat(np.arange(len(v_left)), counts)
    offsets = np.arange(len(i)) - np.repeat(np.cumsum(counts) - counts, counts)
    return i, order[np.repeat(lo, counts) + offsets]


def best_two(query: np.ndarray, distance: np.ndarray, train: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per query index: its nearest ``train`` index and distance, and the second-nearest distance (inf if
    none), from candidate triples ``(query, distance, train)``."""
    order = np.lexsort((distance, query))
    q, d, t = query[order], distance[order], train[order]
    first = np.flatnonzero(np.r_[True, q[1:] != q[:-1]])
    has_second = np.r_[first[1:], len(q)] - first > 1
    second = np.where(has_second, d[np.minimum(first + 1, len(d) - 1)], np.inf)
    return q[first], t[first], d[first], second


def stereo_match(left: Features, right: Features, uv_left: np.ndarray, uv_right: np.ndarray,
                 focal_px: float, baseline_m: float, config: StereoConfig, matching: MatchConfig) -> np.ndarray:
    """(K, 2) indices of left/right features on the same rectified row (within ``max_row_error_px``), at a
    disparity of a depth below ``max_depth_m``, within one pyramid level, passing the Hamming and ratio tests.

    Candidates come from a row band (sorted rows), not a dense N x M mask: it is the costliest step otherwise."""
    if len(left) < 2 or len(right) < 2:
        return np.zeros((0, 2), dtype=int)
    i, j = _row_candidates(uv_left[:, 1], uv_right[:, 1], config.max_row_error_px)
    min_disparity = max(config.min_disparity_px, focal_px * baseline_m / config.max_depth_m)
    keep = (uv_left[i, 0] - uv_right[j, 0] >= min_disparity) & (np.abs(left.octave[i] - right.octave[j]) <= 1)
    i, j = i[keep], j[keep]
    if len(i) == 0:
        return np.zeros((0, 2), dtype=int)
    distance = np.bitwise_count(left.descriptors[i] ^ right.descriptors[j]).sum(axis=1, dtype=np.int32)
    q, t, d1, d2 = best_two(i, distance, j)
    ok = (d1 <= matching.max_hamming) & (d1 < matching.ratio * d2)
    pairs = np.column_stack([q[ok], t[ok]])
    # One right feature per left one: the closest claimant of each right index wins.
    order = np.lexsort((d1[ok], pairs[:, 1]))
    pairs = pairs[order]
    first = np.r_[True, pairs[1:, 1] != pairs[:-1, 1]]
    return pairs[first]


def triangulate(rig: StereoRig, uv_left: np.ndarray, uv_right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """DLT triangulation of rectified matches: points (N, 3) in the rectified left frame and their per-point
    reprojection error (N, 2): left and right, pixels."""
    _, _, P1, P2 = rig.rectify()
    X = cv2.triangulatePoints(P1, P2, uv_left.T.astype(np.float64), uv_right.T.astype(np.float64))
    points = (X[:3] / X[3]).T
    errors = []
    for P, uv in ((P1, uv_left), (P2, uv_right)):
        h = np.column_stack([points, np.ones(len(points))]) @ P.T
        errors.append(np.linalg.norm(h[:, :2] / h[:, 2:3] - uv, axis=1))
    return points, np.column_stack(errors)


@dataclass
class _Keyframe:
    index: int
    stereo: StereoPoints
    T_world_rect: gtsam.Pose3


class StereoOdometry:
    """Feed synchronised pairs in order with :meth:`process`; estimates are ``T_world_cam`` of the left camera
    with the first frame as the world."""

    def __init__(self, rig: StereoRig, orb: OrbConfig | None = None, matching: MatchConfig | None = None,
                 stereo: StereoConfig | None = None, keyframes: KeyframeConfig | None = None) -> None:
        self.rig = rig
        self.camera = rig.rectified_camera()
        self.baseline_m = rig.rectified_baseline_m()
        self.R1, self.R2, self.P1, self.P2 = rig.rectify()
        self.T_cam_rect = gtsam.Pose3(rig.T_left_rectified())
        self.config = stereo or StereoConfig()
        self.matching = matching or MatchConfig()
        self.keyframes = keyframes or KeyframeConfig()
        self.extract = OrbExtractor(orb)
        self.keyframe: _Keyframe | None = None
        self.last_features: Features | None = None

    def stereo_points(self, left_image: np.ndarray, right_image: np.ndarray) -> StereoPoints:
        left, right = self.extract(left_image), self.extract(right_image)
        self.last_features = left
        uv_l = self.rig.left.undistort(left.uv, self.R1, self.P1)
        uv_r = self.rig.right.undistort(right.uv, self.R2, self.P2)
        pairs = stereo_match(left, right, uv_l, uv_r, self.camera.fx, self.baseline_m, self.config, self.matching)
        ul, ur = uv_l[pairs[:, 0]], uv_r[pairs[:, 1]]
        points, errors = triangulate(self.rig, ul, ur)
        ok = (points[:, 2] > 0) & (points[:, 2] < self.config.max_depth_m)
        return StereoPoints(points[ok], ul[ok], ur[ok], left.descriptors[pairs[ok, 0]], errors[ok])

    def to_camera(self, T_rect: gtsam.Pose3) -> gtsam.Pose3:
        return self.T_cam_rect.compose(T_rect).compose(self.T_cam_rect.inverse())

    def process(self, index: int, stamp_s: float, left_image: np.ndarray, right_image: np.ndarray) -> FrameEstimate:
        current = self.stereo_points(left_image, right_image)
        stats = {"stereo_points": len(current),
                 "stereo_reprojection_px": float(np.median(current.reprojection_px)) if len(current) else None}
        if self.keyframe is None:
            if len(current) < self.config.min_inliers:
                raise FrontEndError(f"frame {index}: {len(current)} stereo points, fewer than "
                                    f"min_inliers={self.config.min_inliers} to start the map")
            self.keyframe = _Keyframe(index, current, gtsam.Pose3())
            return FrameEstimate(index, stamp_s, gtsam.Pose3(), keyframe=True, inliers=len(current), stats=stats)
        kf = self.keyframe
        pairs = match(kf.stereo.descriptors, current.descriptors, self.matching)
        c = self.config
        pose = absolute_pose(kf.stereo.points[pairs[:, 0]], current.uv_left[pairs[:, 1]], self.camera,
                             c.estimator, c.pnp_threshold_px, c.pnp_confidence, c.min_inliers)
        inlier_pairs = pairs[pose.inliers]
        parallax = median_parallax_px(kf.stereo.uv_left[inlier_pairs[:, 0]], current.uv_left[inlier_pairs[:, 1]])
        tracked = len(inlier_pairs) / max(len(kf.stereo), 1)
        T_world_rect = kf.T_world_rect.compose(pose.T_r_c)
        stats["pnp_reprojection_px"] = float(np.median(pose.reprojection_errors_px))
        estimate = FrameEstimate(index, stamp_s, self.to_camera(T_world_rect), keyframe=False,
                                 inliers=len(inlier_pairs), tracked_ratio=tracked, parallax_px=parallax,
                                 stats=stats)
        if is_keyframe(parallax, tracked, index - kf.index, self.keyframes):
            estimate.keyframe = True
            estimate.T_prev_this = self.to_camera(pose.T_r_c)
            estimate.covariance = floor_covariance(transform_covariance(pose.covariance, self.T_cam_rect))
            estimate.previous_keyframe = kf.index
            self.keyframe = _Keyframe(index, current, T_world_rect)
        return estimate
