"""What both odometries produce per frame, and how a scale reaches monocular odometry."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import gtsam
import numpy as np

from backend.io.trajectory import Trajectory


@dataclass
class FrameEstimate:
    """One frame's outcome. ``T_world_cam``: the frame's pose chained from the keyframes (in-process);
    ``keyframe``: whether it became one; for a keyframe after the first, ``T_prev_this`` (the relative pose
    from the previous keyframe) and ``covariance`` (6x6, GTSAM order, from the estimator's Jacobian)."""

    index: int
    stamp_s: float
    T_world_cam: gtsam.Pose3
    keyframe: bool
    T_prev_this: gtsam.Pose3 | None = None
    covariance: np.ndarray | None = None
    previous_keyframe: int | None = None
    inliers: int = 0
    tracked_ratio: float = 1.0
    parallax_px: float = 0.0
    stats: dict = field(default_factory=dict)


class ScaleSource(Protocol):
    """The metric length (metres) of the camera's motion from frame ``i`` to frame ``j`` and its 1-sigma."""

    def __call__(self, i: int, j: int) -> tuple[float, float]: ...


@dataclass(frozen=True)
class TrajectoryScale:
    """Scale from a reference trajectory (odometry or ground truth of the camera): ``|p_j - p_i|``, with a
    1-sigma of ``sigma_ratio`` times that length."""

    reference: Trajectory
    sigma_ratio: float = 0.02

    def __call__(self, i: int, j: int) -> tuple[float, float]:
        p = self.reference.positions_xyz
        length = float(np.linalg.norm(p[j] - p[i]))
        return length, max(self.sigma_ratio * length, 1e-4)


@dataclass(frozen=True)
class FreeScale:
    """No scale information: every keyframe step has length 1 and a sigma that says it is unobservable."""

    sigma_m: float = 1.0e3

    def __call__(self, i: int, j: int) -> tuple[float, float]:
        return 1.0, self.sigma_m
