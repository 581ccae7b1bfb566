"""Covariances of estimated poses from the Jacobians of their residuals at the solution.

A pose ``T`` is perturbed on the right, ``T · Exp(xi)`` with ``xi = [rx, ry, rz, tx, ty, tz]`` (GTSAM's Pose3
tangent, body frame), so the result is directly the covariance a ``between`` factor carries on the wire.
With residuals ``r`` (pixels) of ``m`` observations and ``J = dr/dxi`` (m, 6), the Gauss-Newton covariance is
``sigma² (JᵀJ)⁻¹`` with ``sigma² = rᵀr / (m - dof)``, the residual variance at the solution.
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np

from frontends.base import FrontEndError

Residuals = Callable[[gtsam.Pose3], np.ndarray]


def numerical_jacobian(residuals: Residuals, T: gtsam.Pose3, step: float = 1e-6) -> np.ndarray:
    """``d residuals(T · Exp(xi)) / d xi`` at ``xi = 0`` by central differences, (m, 6)."""
    columns = []
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = step
        plus = residuals(T.compose(gtsam.Pose3.Expmap(xi)))
        minus = residuals(T.compose(gtsam.Pose3.Expmap(-xi)))
        columns.append((plus - minus) / (2.0 * step))
    return np.stack(columns, axis=1)


def residual_variance(r: np.ndarray, dof: int) -> float:
    """``rᵀr / (m - dof)``: the unbiased variance of the residuals (their unit squared)."""
    m = r.size
    if m <= dof:
        raise FrontEndError(f"need more than {dof} residuals to estimate their variance, got {m}")
    return float(r @ r) / (m - dof)


def gauss_newton_covariance(J: np.ndarray, sigma2: float, extra_information: np.ndarray | None = None) -> np.ndarray:
    """``(JᵀJ / sigma² + extra_information)⁻¹`` (6x6), symmetrised.

    ``extra_information`` supplies what the residuals cannot see (e.g. a monocular scale); raises
    FrontEndError when the two together leave a direction of the pose unconstrained."""
    information = J.T @ J / sigma2
    needed = 6
    if extra_information is not None:
        information = information + extra_information
        needed -= np.linalg.matrix_rank(extra_information)
    singular = np.linalg.svd(J, compute_uv=False)
    if np.count_nonzero(singular > 1e-9 * max(singular[0], 1e-300)) < needed or not np.all(np.isfinite(information)):
        raise FrontEndError("the residuals do not constrain every direction of the pose (singular JᵀJ)")
    cov = np.linalg.inv(information)
    return 0.5 * (cov + cov.T)


def floor_covariance(cov: np.ndarray, min_sigma_rad: float = 1e-5, min_sigma_m: float = 1e-5) -> np.ndarray:
    """``cov`` plus a small diagonal floor (1e-5 rad / 1e-5 m sigmas by default): keeps the matrix well
    conditioned for the server when hundreds of inliers make the Jacobian covariance tiny. It does not model
    calibration error, so Jacobian covariances remain optimistic (see ``benchmarks/visual.py``)."""
    floor = np.diag([min_sigma_rad**2] * 3 + [min_sigma_m**2] * 3)
    return cov + floor


def transform_covariance(cov: np.ndarray, T_a_b: gtsam.Pose3) -> np.ndarray:
    """The covariance of ``T_a_b · X · T_a_b⁻¹`` given that of ``X`` (both right-perturbed): ``Ad cov Adᵀ``.

    Used to move a camera-frame relative pose into the body frame (``T_body_cam``)."""
    Ad = T_a_b.AdjointMap()
    out = Ad @ cov @ Ad.T
    return 0.5 * (out + out.T)
