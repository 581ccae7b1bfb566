"""3D point-cloud registration with small_gicp (GICP by default), returning ``T_target_source`` and a 6x6
covariance in GTSAM order ``[rx, ry, rz, tx, ty, tz]``.

small_gicp linearises ``T · Exp(δ)`` with ``δ = [ω, v]`` (rotation first, right perturbation), the same
tangent GTSAM's ``Pose3`` uses, so its Gauss-Newton Hessian ``H`` is the information of the estimate in the
wire's order. GICP whitens each residual by the fused point covariances, whose scale is a regularisation
choice, so ``H⁻¹`` is scaled by the residual variance ``2·error / (3·inliers - 6)`` (``error`` is small_gicp's
``½ Σ eᵀ Ω e``), as for the 2D matcher.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import small_gicp

from frontends.base import FrontEndError
from frontends.laser.config import CloudRegistrationConfig


@dataclass(frozen=True)
class CloudMatch:
    """``T_target_source`` (4x4, m), its 6x6 covariance (rad², m², GTSAM order) and small_gicp's figures."""

    T_target_source: np.ndarray
    covariance: np.ndarray
    converged: bool
    iterations: int
    inliers: int
    error: float


def read_cloud(path: Path | str) -> np.ndarray:
    """The ``(N, 3)`` points (m) of a PLY file (small_gicp's reader; extra properties are dropped)."""
    path = Path(path)
    if not path.is_file():
        raise FrontEndError(f"expected a PLY point cloud, {path} is not a file")
    points = np.asarray(small_gicp.read_ply(str(path)).points(), dtype=float)
    if points.ndim != 2 or len(points) == 0:
        raise FrontEndError(f"{path}: expected a PLY file with x, y, z vertices, read none")
    return points[:, :3]


def register_clouds(source: np.ndarray, target: np.ndarray, T_guess: np.ndarray | None = None,
                    config: CloudRegistrationConfig | None = None) -> CloudMatch:
    """Align ``source`` ``(N, 3)`` to ``target`` ``(M, 3)`` from ``T_guess`` (``T_target_source``, 4x4)."""
    config = config or CloudRegistrationConfig()
    source, target = (np.ascontiguousarray(np.asarray(c, dtype=float)[:, :3]) for c in (source, target))
    if len(source) < 10 or len(target) < 10:
        raise FrontEndError(f"expected at least 10 points in each cloud, got {len(source)} and {len(target)}")
    T0 = np.eye(4) if T_guess is None else np.asarray(T_guess, dtype=float)
    if T0.shape != (4, 4):
        raise FrontEndError(f"expected a 4x4 initial T_target_source, got shape {T0.shape}")
    result = small_gicp.align(
        target, source, T0, registration_type=config.registration_type,
        voxel_resolution=config.voxel_resolution, downsampling_resolution=config.downsampling_resolution,
        max_correspondence_distance=config.max_correspondence_distance, num_threads=config.num_threads,
        max_iterations=config.max_iterations, rotation_epsilon=config.rotation_epsilon,
        translation_epsilon=config.translation_epsilon)
    inliers = int(result.num_inliers)
    if inliers < 6:
        raise FrontEndError(f"registration found {inliers} correspondences, expected overlapping clouds")
    H = np.asarray(result.H, dtype=float)
    sigma2 = 2.0 * float(result.error) / max(3 * inliers - 6, 1)
    try:
        covariance = sigma2 * np.linalg.inv(H)
    except np.linalg.LinAlgError as exc:
        raise FrontEndError("registration is degenerate (singular Hessian): expected clouds with structure "
                            "in every direction") from exc
    return CloudMatch(np.asarray(result.T_target_source, dtype=float), 0.5 * (covariance + covariance.T),
                      bool(result.converged), int(result.iterations), inliers, float(result.error))
