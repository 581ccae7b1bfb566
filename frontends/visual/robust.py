"""Choosing between OpenCV's and pycolmap's robust estimators, and refusing results with too few inliers."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import gtsam
import numpy as np

from frontends.base import FrontEndError
from frontends.visual.config import Estimator

Found = tuple[gtsam.Pose3, np.ndarray] | None


def robust_estimate(estimator: Estimator, solvers: dict[str, Callable[[], Found]], min_inliers: int,
                    what: str) -> tuple[gtsam.Pose3, np.ndarray]:
    """Run ``solvers[estimator]`` and return its ``(pose, inlier mask)``; FrontEndError when the name is unknown
    or fewer than ``min_inliers`` survive (``what`` names the model in the message)."""
    if estimator not in solvers:
        raise FrontEndError(f"unknown estimator {estimator!r}; expected one of {', '.join(map(repr, solvers))}")
    try:
        found = solvers[estimator]()
    except (cv2.error, RuntimeError, ValueError) as exc:  # degenerate samples make both libraries throw
        raise FrontEndError(f"{what} ({estimator}) failed: {exc}") from exc
    got = 0 if found is None else int(found[1].sum())
    if found is None or got < min_inliers:
        raise FrontEndError(f"{what} has {got} inliers, fewer than min_inliers={min_inliers}")
    return found
