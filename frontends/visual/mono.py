"""Monocular visual odometry: ORB matches to the last keyframe, a robust essential matrix, scale from a
:class:`~frontends.visual.odometry.ScaleSource` (metric) or left free (marked unobservable in the covariance)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np

from frontends.base import FrontEndError
from frontends.visual.camera import PinholeCamera
from frontends.visual.config import KeyframeConfig, MatchConfig, MonoConfig, OrbConfig
from frontends.visual.covariance import floor_covariance
from frontends.visual.features import Features, OrbExtractor, match
from frontends.visual.keyframes import is_keyframe, median_parallax_px
from frontends.visual.odometry import FrameEstimate, FreeScale, ScaleSource
from frontends.visual.twoview import relative_pose

log = logging.getLogger(__name__)


@dataclass
class _Keyframe:
    index: int
    features: Features
    normalised: np.ndarray
    T_world_cam: gtsam.Pose3


class MonocularOdometry:
    """Feed frames in order with :meth:`process`; each returns a :class:`FrameEstimate` in the camera frame.

    ``scale`` gives the metric length between two frame indices (e.g. from wheel odometry or ground truth);
    without it every keyframe step has unit length and a sigma of ``free_scale_sigma_m``."""

    def __init__(self, camera: PinholeCamera, scale: ScaleSource | None = None, orb: OrbConfig | None = None,
                 matching: MatchConfig | None = None, mono: MonoConfig | None = None,
                 keyframes: KeyframeConfig | None = None) -> None:
        self.camera = camera
        self.config = mono or MonoConfig()
        self.scale = scale or FreeScale(self.config.free_scale_sigma_m)
        self.extract = OrbExtractor(orb)
        self.matching = matching or MatchConfig()
        self.keyframes = keyframes or KeyframeConfig()
        self.keyframe: _Keyframe | None = None
        self.last_features: Features | None = None
        self.velocity: gtsam.Pose3 | None = None  # last keyframe step per frame, unit translation

    def _predict(self, frames: int) -> gtsam.Pose3 | None:
        """Constant-velocity motion over ``frames`` frames (unit-scale), if there is a previous step."""
        if self.velocity is None:
            return None
        return gtsam.Pose3.Expmap(gtsam.Pose3.Logmap(self.velocity) * frames)

    def process(self, index: int, stamp_s: float, image: np.ndarray) -> FrameEstimate:
        features = self.extract(image)
        self.last_features = features
        normalised = self.camera.normalised(features.uv)
        if self.keyframe is None:
            self.keyframe = _Keyframe(index, features, normalised, gtsam.Pose3())
            return FrameEstimate(index, stamp_s, gtsam.Pose3(), keyframe=True, inliers=len(features))
        kf = self.keyframe
        pairs = match(kf.features.descriptors, features.descriptors, self.matching)
        c = self.config
        view = relative_pose(kf.normalised[pairs[:, 0]], normalised[pairs[:, 1]], self.camera, c.estimator,
                             c.threshold_px, c.confidence, c.min_inliers, c.refine, self._predict(index - kf.index))
        inlier_pairs = pairs[view.inliers]
        parallax = median_parallax_px(kf.features.uv[inlier_pairs[:, 0]], features.uv[inlier_pairs[:, 1]])
        tracked = len(inlier_pairs) / max(len(kf.features), 1)
        length_m, sigma_m = self.scale(kf.index, index)
        if not length_m > 0:
            raise FrontEndError(f"scale source gave length {length_m} m for frames {kf.index}->{index}; "
                                "expected a positive length")
        T_kf_cam, cov = view.covariance(length_m, sigma_m)
        T_world_cam = kf.T_world_cam.compose(T_kf_cam)
        estimate = FrameEstimate(index, stamp_s, T_world_cam, keyframe=False, inliers=len(inlier_pairs),
                                 tracked_ratio=tracked, parallax_px=parallax,
                                 stats={"sampson_rms_px": float(np.sqrt(view.sigma2_px))})
        if is_keyframe(parallax, tracked, index - kf.index, self.keyframes):
            estimate.keyframe = True
            estimate.T_prev_this = T_kf_cam
            estimate.covariance = floor_covariance(cov)
            estimate.previous_keyframe = kf.index
            self.velocity = gtsam.Pose3.Expmap(gtsam.Pose3.Logmap(view.T_1_2) / (index - kf.index))
            self.keyframe = _Keyframe(index, features, normalised, T_world_cam)
        return estimate
