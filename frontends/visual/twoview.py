"""Two-view relative pose from matched points: a robust essential matrix (OpenCV USAC or pycolmap LO-RANSAC),
a Gauss-Newton refinement of the Sampson error, and its covariance.

Convention: ``T_1_2`` is camera 2's pose in camera 1's frame (what a ``between`` from view 1 to view 2
measures); a point ``X1`` in camera 1 is ``X2 = T_1_2⁻¹ X1`` in camera 2. The translation's norm is not
observable from two views: :func:`relative_pose` returns a unit translation and the covariance takes the norm's
uncertainty from the caller (a user-given scale, or a large sigma when it is unknown).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import gtsam
import numpy as np
import pycolmap

from frontends.base import FrontEndError
from frontends.visual.camera import PinholeCamera
from frontends.visual.config import Estimator
from frontends.visual.covariance import gauss_newton_covariance, numerical_jacobian, residual_variance
from frontends.visual.robust import robust_estimate


@dataclass(frozen=True)
class TwoView:
    """A two-view estimate: ``T_1_2`` with unit translation, ``inliers`` (bool mask over the input matches),
    ``sampson_px`` (residuals of the inliers, pixels), ``information`` (6x6 of the unit-scale pose, rank 5)."""

    T_1_2: gtsam.Pose3
    inliers: np.ndarray
    sampson_px: np.ndarray
    jacobian: np.ndarray
    sigma2_px: float

    def covariance(self, scale_m: float, scale_sigma_m: float) -> tuple[gtsam.Pose3, np.ndarray]:
        """The pose with translation norm ``scale_m`` and its 6x6 covariance (GTSAM order), the norm having
        1-sigma ``scale_sigma_m`` (metres) and the other five directions the Sampson Jacobian's."""
        T = gtsam.Pose3(self.T_1_2.rotation(), self.T_1_2.translation() * scale_m)
        # Scaling the translation scales the translation columns of J by 1/scale (same pixels, longer lever).
        J = self.jacobian.copy()
        J[:, 3:] /= scale_m
        direction = T.rotation().matrix().T @ self.T_1_2.translation()
        scale_row = np.concatenate([np.zeros(3), direction])
        return T, gauss_newton_covariance(J, self.sigma2_px, np.outer(scale_row, scale_row) / scale_sigma_m**2)


def sampson_residuals(T_1_2: gtsam.Pose3, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Sampson distances (normalised image units) of matches ``x1``, ``x2`` (N, 2) under ``T_1_2``."""
    T_2_1 = T_1_2.inverse()
    R, t = T_2_1.rotation().matrix(), T_2_1.translation()
    norm = np.linalg.norm(t)
    t = t / norm if norm > 0 else t
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    h1 = np.column_stack([x1, np.ones(len(x1))])
    h2 = np.column_stack([x2, np.ones(len(x2))])
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = np.sum(h2 * Ex1, axis=1)
    den = np.sqrt(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2)
    return num / np.maximum(den, 1e-15)


def _pose_from_R_t(R_2_1: np.ndarray, t_2_1: np.ndarray) -> gtsam.Pose3:
    t = np.asarray(t_2_1, dtype=float).ravel()
    T_2_1 = gtsam.Pose3(gtsam.Rot3(np.asarray(R_2_1, dtype=float)), t / max(np.linalg.norm(t), 1e-15))
    return T_2_1.inverse()


def _essential_opencv(x1: np.ndarray, x2: np.ndarray, threshold: float, confidence: float
                      ) -> tuple[gtsam.Pose3, np.ndarray] | None:
    E, mask = cv2.findEssentialMat(x1, x2, np.eye(3), method=cv2.USAC_MAGSAC, prob=confidence,
                                   threshold=threshold)
    if E is None or E.shape != (3, 3):
        return None
    # recoverPose only picks the decomposition: its own mask also drops distant points (cheirality is
    # ambiguous near infinity), and those are the ones that fix the rotation best.
    _, R, t, _ = cv2.recoverPose(E, x1, x2, np.eye(3), mask=mask.copy())
    return _pose_from_R_t(R, t), mask.ravel() > 0


def _essential_pycolmap(x1: np.ndarray, x2: np.ndarray, camera: PinholeCamera, threshold_px: float,
                        confidence: float) -> tuple[gtsam.Pose3, np.ndarray] | None:
    cam = pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                          params=[camera.fx, camera.fy, camera.cx, camera.cy])
    uv1 = x1 * [camera.fx, camera.fy] + [camera.cx, camera.cy]
    uv2 = x2 * [camera.fx, camera.fy] + [camera.cx, camera.cy]
    options = pycolmap.RANSACOptions(max_error=threshold_px, confidence=confidence, min_num_trials=100,
                                     random_seed=0)  # reproducible, as OpenCV USAC is
    result = pycolmap.estimate_essential_matrix(uv1, uv2, cam, cam, options)
    if result is None:
        return None
    m = result["cam2_from_cam1"].matrix()
    return _pose_from_R_t(m[:, :3], m[:, 3]), np.asarray(result["inlier_mask"], dtype=bool).ravel()


def refine_sampson(T_1_2: gtsam.Pose3, x1: np.ndarray, x2: np.ndarray, iterations: int = 5) -> gtsam.Pose3:
    """Gauss-Newton on the Sampson error over rotation and translation direction (the norm is held)."""
    T = T_1_2
    for _ in range(iterations):
        r = sampson_residuals(T, x1, x2)
        J = numerical_jacobian(lambda P: sampson_residuals(P, x1, x2), T)
        direction = T.rotation().matrix().T @ T.translation()
        scale_row = np.concatenate([np.zeros(3), direction])
        H = J.T @ J + np.outer(scale_row, scale_row) * (np.trace(J.T @ J) + 1.0)
        step = -np.linalg.solve(H, J.T @ r)
        T_new = T.compose(gtsam.Pose3.Expmap(step))
        T_new = gtsam.Pose3(T_new.rotation(), T_new.translation() / np.linalg.norm(T_new.translation()))
        if np.sum(sampson_residuals(T_new, x1, x2) ** 2) >= np.sum(r**2):
            break
        T = T_new
        if np.linalg.norm(step) < 1e-10:
            break
    return T


GUESS_AGREES_DEG = 10.0


def msac_cost(T_1_2: gtsam.Pose3, x1: np.ndarray, x2: np.ndarray, threshold: float) -> float:
    """Truncated squared Sampson error over every match (normalised units): how RANSAC scores a model."""
    r = sampson_residuals(T_1_2, x1, x2)
    return float(np.sum(np.minimum(r * r, threshold * threshold)))


def in_front(T_1_2: gtsam.Pose3, x1: np.ndarray, x2: np.ndarray) -> int:
    """How many matches triangulate in front of both cameras (cheirality): the sign Sampson cannot see."""
    T_2_1 = T_1_2.inverse().matrix()
    X = cv2.triangulatePoints(np.eye(3, 4), T_2_1[:3], x1.T.astype(np.float64), x2.T.astype(np.float64))
    X = X[:3] / X[3]
    z2 = (T_2_1[:3, :3] @ X + T_2_1[:3, 3:])[2]
    return int(np.count_nonzero((X[2] > 0) & (z2 > 0)))


def _with_cheirality(T_1_2: gtsam.Pose3, x1: np.ndarray, x2: np.ndarray) -> gtsam.Pose3:
    """``T_1_2`` or the same rotation with the opposite translation, whichever puts more points in front."""
    flipped = gtsam.Pose3(T_1_2.rotation(), -T_1_2.translation())
    return flipped if in_front(flipped, x1, x2) > in_front(T_1_2, x1, x2) else T_1_2


def _best_hypothesis(T: gtsam.Pose3, guess: gtsam.Pose3, x1: np.ndarray, x2: np.ndarray, threshold: float
                     ) -> gtsam.Pose3:
    """The robust estimate or the refined motion-model ``guess``, whichever scores better on all matches.

    In forward driving a sideways translation with a compensating rotation can explain the matches almost as
    well (KITTI sequence_2 frame 5: 54 degrees off with a normal residual); the motion model breaks the tie."""
    norm = np.linalg.norm(guess.translation())
    if norm <= 0:
        return T
    refined = gtsam.Pose3(guess.rotation(), guess.translation() / norm)
    if abs(T.translation() @ refined.translation()) > np.cos(np.radians(GUESS_AGREES_DEG)):
        return T  # the two agree up to the sign, which cheirality has already decided
    for _ in range(4):  # re-select inliers as the guess converges (its rotation may be a turn behind)
        inliers = np.abs(sampson_residuals(refined, x1, x2)) < 3.0 * threshold
        if inliers.sum() < 8:
            return T
        refined = refine_sampson(refined, x1[inliers], x2[inliers])
    refined = _with_cheirality(refined, x1[inliers], x2[inliers])
    return refined if msac_cost(refined, x1, x2, threshold) < msac_cost(T, x1, x2, threshold) else T


def relative_pose(x1: np.ndarray, x2: np.ndarray, camera: PinholeCamera, estimator: Estimator = "opencv",
                  threshold_px: float = 1.0, confidence: float = 0.999, min_inliers: int = 30,
                  refine: bool = True, guess: gtsam.Pose3 | None = None) -> TwoView:
    """``T_1_2`` (unit translation) from matches in normalised coordinates ``x1``, ``x2`` (N, 2) of a camera
    with focal ``camera.focal``; ``guess`` (e.g. a constant-velocity prediction) competes with the robust
    estimate on the MSAC score. Raises FrontEndError when fewer than ``min_inliers`` survive."""
    if len(x1) < max(min_inliers, 5):
        raise FrontEndError(f"two-view geometry needs at least {max(min_inliers, 5)} matches, got {len(x1)}")
    threshold = threshold_px / camera.focal
    T, inliers = robust_estimate(estimator, {
        "opencv": lambda: _essential_opencv(x1, x2, threshold, confidence),
        "pycolmap": lambda: _essential_pycolmap(x1, x2, camera, threshold_px, confidence)},
        min_inliers, "essential matrix")
    if refine:
        T = refine_sampson(T, x1[inliers], x2[inliers])
    if guess is not None:
        chosen = _best_hypothesis(T, guess, x1, x2, threshold)
        if chosen is not T:
            T = chosen
            inliers = np.abs(sampson_residuals(T, x1, x2)) < threshold
            if inliers.sum() < min_inliers:
                raise FrontEndError(f"motion-model pose has {int(inliers.sum())} inliers, fewer than "
                                    f"min_inliers={min_inliers}")
    y1, y2 = x1[inliers], x2[inliers]
    f = camera.focal
    r = f * sampson_residuals(T, y1, y2)
    J = f * numerical_jacobian(lambda P: sampson_residuals(P, y1, y2), T)
    return TwoView(T, inliers, r, J, residual_variance(r, 5))
