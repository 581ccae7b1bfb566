"""2D point-to-line ICP (the metric of Censi's PL-ICP / the Canonical Scan Matcher), vectorised with a k-d tree.

:class:`LineMap` is a target (a scan or a local map) with a line normal per point, fitted to its neighbours;
:func:`match` aligns source points to it by Gauss-Newton on the point-to-line residuals ``n·(R p + t - q)``,
with a shrinking correspondence gate, Huber weights and trimming. The covariance is the inverse of the
Gauss-Newton Hessian scaled by the residual variance (the Cramér-Rao bound of the matched correspondences).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from frontends.base import FrontEndError
from frontends.laser import se2
from frontends.laser.config import ICPConfig

log = logging.getLogger(__name__)


@dataclass
class LineMap:
    """Target points ``(N, 2)`` (m) with unit line normals, only where a line fits the neighbours."""

    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree

    @classmethod
    def build(cls, points: np.ndarray, neighbours: int = 5, max_spread: float = 0.2) -> LineMap:
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 2 or len(points) < neighbours + 1:
            raise FrontEndError(f"expected at least {neighbours + 1} target points of shape (N, 2), "
                                f"got {points.shape}")
        normals, spread = fit_normals(points, neighbours)
        keep = spread <= max_spread
        return cls(points[keep], normals[keep], cKDTree(points[keep]))


def fit_normals(points: np.ndarray, neighbours: int) -> tuple[np.ndarray, np.ndarray]:
    """Per point, the normal of the line through its ``neighbours`` nearest points and the spread (smallest
    over largest eigenvalue of their scatter, 0 for a perfect line)."""
    _, idx = cKDTree(points).query(points, k=neighbours + 1)
    nb = points[idx]
    d = nb - nb.mean(axis=1, keepdims=True)
    sxx, syy, sxy = (d[..., 0] ** 2).sum(1), (d[..., 1] ** 2).sum(1), (d[..., 0] * d[..., 1]).sum(1)
    # Closed-form 2x2 eigen-decomposition: the major axis angle, the normal is perpendicular to it.
    phi = 0.5 * np.arctan2(2 * sxy, sxx - syy)
    normals = np.column_stack((-np.sin(phi), np.cos(phi)))
    half_trace, root = 0.5 * (sxx + syy), np.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2)
    spread = (half_trace - root) / np.maximum(half_trace + root, 1e-12)
    return normals, spread


@dataclass
class Match:
    """``T_target_source`` ``(x, y, theta)``, its 3x3 covariance in the body-frame tangent (m², rad²), the
    fraction of source points with an accepted correspondence and their point-to-line RMS (m)."""

    T_target_source: np.ndarray
    covariance: np.ndarray
    inlier_fraction: float
    residual_rms: float
    iterations: int
    converged: bool


def _weights(r: np.ndarray, huber: float, trim_fraction: float) -> np.ndarray:
    a = np.abs(r)
    w = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-12))
    if trim_fraction > 0 and a.size > 10:
        w[a > np.quantile(a, 1.0 - trim_fraction)] = 0.0
    return w


def _linearise(x: np.ndarray, source: np.ndarray, target: LineMap, gate: float):
    moved = se2.transform_points(x, source)
    dist, idx = target.tree.query(moved, distance_upper_bound=gate)
    ok = np.isfinite(dist)
    n = target.normals[idx[ok]]
    q = target.points[idx[ok]]
    p = moved[ok]
    r = np.einsum("ij,ij->i", n, p - q)
    rel = p - x[:2]
    J = np.column_stack((n, n[:, 1] * rel[:, 0] - n[:, 0] * rel[:, 1]))
    return r, J, int(ok.sum())


def prior_information(T_guess: np.ndarray, sigmas_body: np.ndarray) -> np.ndarray:
    """The information (in this module's additive ``(x, y, theta)`` parameters) of a guess whose error has
    ``sigmas_body`` (m, m, rad) in its own body frame, e.g. the wheel odometry's."""
    A = np.eye(3)
    A[:2, :2] = se2.rotation(float(T_guess[2])).T
    return A.T @ np.diag(1.0 / np.asarray(sigmas_body, dtype=float) ** 2) @ A


def match(source: np.ndarray, target: LineMap, T_guess: np.ndarray, config: ICPConfig | None = None,
          prior: np.ndarray | None = None) -> Match:
    """Align ``source`` points ``(N, 2)`` to ``target`` from ``T_guess`` (``T_target_source``).

    ``prior`` (3x3 information, see :func:`prior_information`) keeps the guess where the scan cannot
    decide, as along a featureless corridor; the point-to-line residuals are weighed with ``range_sigma``."""
    config = config or ICPConfig()
    if len(source) < config.min_points:
        raise FrontEndError(f"expected at least {config.min_points} source points, got {len(source)}")
    guess = np.array(T_guess, dtype=float)
    x = guess.copy()
    Lambda = np.zeros((3, 3)) if prior is None else np.asarray(prior, dtype=float) * config.range_sigma**2
    converged = False
    gate = config.max_correspondence
    history: list[np.ndarray] = []
    iterations = 0
    for iterations in range(1, config.max_iterations + 1):
        r, J, _ = _linearise(x, source, target, gate)
        if r.size < config.min_points:
            break
        w = _weights(r, config.huber, config.trim_fraction)
        offset = x - guess
        offset[2] = float(se2.wrap(offset[2]))
        try:
            dx = -np.linalg.solve(J.T @ (J * w[:, None]) + Lambda, J.T @ (w * r) + Lambda @ offset)
        except np.linalg.LinAlgError:
            break
        history.append(x.copy())
        x = x + dx
        x[2] = float(se2.wrap(x[2]))
        if gate <= config.min_correspondence and _settled(x, history, config):
            converged = True
            break
        # Tighten the gate as the estimate settles: far correspondences help only while far from the optimum.
        gate = max(config.min_correspondence, 0.7 * gate) if iterations >= 3 else gate
    return _finish(x, source, target, gate, config, iterations, converged, prior)


def _settled(x: np.ndarray, history: list[np.ndarray], config: ICPConfig) -> bool:
    """A step below the thresholds, or a 2-cycle (nearest neighbours flipping back and forth): then the
    midpoint of the cycle is the answer, as good as the correspondences allow."""
    def small(d: np.ndarray) -> bool:
        return math.hypot(d[0], d[1]) < config.converged_translation and abs(d[2]) < config.converged_rotation

    if small(x - history[-1]):
        return True
    if len(history) >= 2 and small(x - history[-2]):
        x[:] = 0.5 * (x + history[-1])
        return True
    return False


def _finish(x: np.ndarray, source: np.ndarray, target: LineMap, gate: float, config: ICPConfig,
            iterations: int, converged: bool, prior: np.ndarray | None) -> Match:
    r, J, matched = _linearise(x, source, target, gate)
    if r.size < config.min_points:
        return Match(x, np.diag([1e2, 1e2, 1e1]), r.size / len(source), math.inf, iterations, False)
    w = _weights(r, config.huber, config.trim_fraction)
    inliers = w > 0
    H = J.T @ (J * w[:, None])
    dof = max(float(inliers.sum()) - 3.0, 1.0)
    sigma2 = float((w * r**2).sum()) / dof
    try:
        information = H / sigma2 + (0.0 if prior is None else prior)
        cov_global = np.linalg.inv(information)
    except np.linalg.LinAlgError:
        cov_global = np.diag([1e2, 1e2, 1e1])
    cov = se2.global_to_body_covariance(cov_global, float(x[2]))
    cov = cov + np.diag([config.min_sigma_translation**2] * 2 + [config.min_sigma_rotation**2])
    rms = float(np.sqrt(np.mean(r[inliers] ** 2))) if inliers.any() else math.inf
    return Match(x, 0.5 * (cov + cov.T), float(inliers.sum()) / len(source), rms, iterations, converged)
