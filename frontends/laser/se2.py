"""SE(2) as ``(x, y, theta)`` arrays (m, rad): composition, inverse, relative poses, points, the wire form.

``T_a_b`` maps points of frame ``b`` into frame ``a``: ``p_a = R(theta) p_b + t``. Covariances of a pose are in
its right-perturbation tangent ``T · Exp([vx, vy, omega])`` (the body frame), GTSAM's convention.
"""

from __future__ import annotations

import math

import numpy as np


def wrap(angle: float | np.ndarray) -> float | np.ndarray:
    """An angle (rad) in [-pi, pi)."""
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def rotation(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def compose(T_a_b: np.ndarray, T_b_c: np.ndarray) -> np.ndarray:
    """``T_a_c = T_a_b · T_b_c``."""
    x, y, th = T_a_b
    c, s = math.cos(th), math.sin(th)
    return np.array([x + c * T_b_c[0] - s * T_b_c[1], y + s * T_b_c[0] + c * T_b_c[1], float(wrap(th + T_b_c[2]))])


def inverse(T_a_b: np.ndarray) -> np.ndarray:
    """``T_b_a``."""
    x, y, th = T_a_b
    c, s = math.cos(th), math.sin(th)
    return np.array([-c * x - s * y, s * x - c * y, float(wrap(-th))])


def between(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """``T_a_b = T_w_a⁻¹ · T_w_b``."""
    return compose(inverse(T_w_a), T_w_b)


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """``(N, 2)`` points of frame ``b`` expressed in frame ``a``."""
    R = rotation(float(T_a_b[2]))
    return points_b @ R.T + np.asarray(T_a_b[:2])


def pose_of_pose3(T) -> np.ndarray:
    """The planar part ``(x, y, yaw)`` of a ``gtsam.Pose3``."""
    t = T.translation()
    return np.array([t[0], t[1], T.rotation().yaw()])


def planar_wire(T_a_b: np.ndarray) -> dict[str, float]:
    """The wire's planar pose ``{"x", "y", "theta"}``."""
    return {"x": float(T_a_b[0]), "y": float(T_a_b[1]), "theta": float(T_a_b[2])}


def global_to_body_covariance(cov_xyt: np.ndarray, theta: float) -> np.ndarray:
    """A covariance of ``(x, y, theta)`` perturbed additively (the world frame) as one of the body-frame
    tangent: ``T + (dt, dθ) = T · Exp(Rᵀ dt, dθ)`` to first order."""
    A = np.eye(3)
    A[:2, :2] = rotation(theta).T
    return A @ cov_xyt @ A.T
