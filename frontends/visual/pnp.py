"""Absolute pose from 3D-2D matches (OpenCV USAC + LM refinement, or pycolmap LO-RANSAC + refinement) and its
covariance from the reprojection Jacobian.

Convention: ``points`` are in a reference frame ``r`` (a keyframe's camera), observations are undistorted
pixels of camera ``c``; the result is ``T_r_c`` (camera c's pose in r), right-perturbed like GTSAM's
``GenericProjectionFactor`` pose.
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
class AbsolutePose:
    """``T_r_c``, the inlier mask, inlier reprojection residuals (pixels, (2K,)) and the 6x6 covariance."""

    T_r_c: gtsam.Pose3
    inliers: np.ndarray
    residuals_px: np.ndarray
    covariance: np.ndarray

    @property
    def reprojection_errors_px(self) -> np.ndarray:
        return np.linalg.norm(self.residuals_px.reshape(-1, 2), axis=1)


def reprojection_residuals(T_r_c: gtsam.Pose3, points_r: np.ndarray, uv: np.ndarray,
                           camera: PinholeCamera) -> np.ndarray:
    """Stacked ``[du, dv]`` (pixels) of ``points_r`` (N, 3) projected by an undistorted ``camera`` at ``T_r_c``
    minus the observations ``uv`` (N, 2)."""
    T_c_r = T_r_c.inverse().matrix()
    p = points_r @ T_c_r[:3, :3].T + T_c_r[:3, 3]
    z = p[:, 2]
    u = camera.fx * p[:, 0] / z + camera.cx
    v = camera.fy * p[:, 1] / z + camera.cy
    return np.column_stack([u - uv[:, 0], v - uv[:, 1]]).ravel()


def _pose_from_cam_from_ref(R_c_r: np.ndarray, t_c_r: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(np.asarray(R_c_r, dtype=float)), np.asarray(t_c_r, dtype=float).ravel()).inverse()


def _pnp_opencv(points: np.ndarray, uv: np.ndarray, camera: PinholeCamera, threshold_px: float,
                confidence: float) -> tuple[gtsam.Pose3, np.ndarray] | None:
    params = cv2.UsacParams()
    params.sampler = cv2.SAMPLING_UNIFORM
    params.score = cv2.SCORE_METHOD_MAGSAC
    params.loMethod = cv2.LOCAL_OPTIM_SIGMA
    params.loIterations = 10
    params.loSampleSize = 20
    params.maxIterations = 1000
    params.confidence = confidence
    params.threshold = threshold_px
    params.final_polisher = cv2.LSQ_POLISHER
    params.final_polisher_iterations = 3
    ok, _, rvec, tvec, inliers = cv2.solvePnPRansac(points, uv, camera.K, None, params=params)
    if not ok or inliers is None or len(inliers) < 4:
        return None
    mask = np.zeros(len(points), dtype=bool)
    mask[np.asarray(inliers).ravel()] = True
    rvec, tvec = cv2.solvePnPRefineLM(points[mask], uv[mask], camera.K, None, rvec, tvec)
    return _pose_from_cam_from_ref(cv2.Rodrigues(rvec)[0], tvec), mask


def _pnp_pycolmap(points: np.ndarray, uv: np.ndarray, camera: PinholeCamera, threshold_px: float,
                  confidence: float) -> tuple[gtsam.Pose3, np.ndarray] | None:
    cam = pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                          params=[camera.fx, camera.fy, camera.cx, camera.cy])
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = threshold_px
    options.ransac.confidence = confidence
    options.ransac.random_seed = 0  # reproducible, as OpenCV USAC is
    result = pycolmap.estimate_and_refine_absolute_pose(uv, points, cam, options)
    if result is None:
        return None
    m = result["cam_from_world"].matrix()
    return _pose_from_cam_from_ref(m[:, :3], m[:, 3]), np.asarray(result["inlier_mask"], dtype=bool).ravel()


def absolute_pose(points_r: np.ndarray, uv: np.ndarray, camera: PinholeCamera, estimator: Estimator = "opencv",
                  threshold_px: float = 2.0, confidence: float = 0.999, min_inliers: int = 20) -> AbsolutePose:
    """``T_r_c`` from points (N, 3, metres, frame r) seen at undistorted pixels ``uv`` (N, 2) of ``camera``."""
    points_r = np.ascontiguousarray(points_r, dtype=np.float64)
    uv = np.ascontiguousarray(uv, dtype=np.float64)
    if len(points_r) < max(min_inliers, 6):
        raise FrontEndError(f"PnP needs at least {max(min_inliers, 6)} 3D-2D matches, got {len(points_r)}")
    T, inliers = robust_estimate(estimator, {
        "opencv": lambda: _pnp_opencv(points_r, uv, camera, threshold_px, confidence),
        "pycolmap": lambda: _pnp_pycolmap(points_r, uv, camera, threshold_px, confidence)}, min_inliers, "PnP")
    X, obs = points_r[inliers], uv[inliers]
    r = reprojection_residuals(T, X, obs, camera)
    J = numerical_jacobian(lambda P: reprojection_residuals(P, X, obs, camera), T)
    return AbsolutePose(T, inliers, r, gauss_newton_covariance(J, residual_variance(r, 6)))
