"""Two-view and PnP estimators on synthetic scenes; their covariances against GTSAM and their own definitions."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from frontends.base import FrontEndError
from frontends.visual.camera import PinholeCamera
from frontends.visual.covariance import gauss_newton_covariance, numerical_jacobian, transform_covariance
from frontends.visual.pnp import absolute_pose, reprojection_residuals
from frontends.visual.twoview import relative_pose, sampson_residuals

CAMERA = PinholeCamera(700.0, 700.0, 600.0, 180.0, 1241, 376)


def _scene(rng: np.random.Generator, n: int = 300) -> np.ndarray:
    return np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-2, 2, n), rng.uniform(5, 40, n)])


def _project(T_world_cam: gtsam.Pose3, points: np.ndarray) -> np.ndarray:
    T = T_world_cam.inverse().matrix()
    p = points @ T[:3, :3].T + T[:3, 3]
    return p[:, :2] / p[:, 2:]


@pytest.mark.parametrize("estimator", ["opencv", "pycolmap"])
def test_relative_pose_recovers_motion_despite_outliers(estimator: str) -> None:
    rng = np.random.default_rng(2)
    points = _scene(rng)
    T_1_2 = gtsam.Pose3(gtsam.Rot3.Expmap([0.01, 0.03, -0.005]), np.array([0.1, -0.02, 1.0]))
    x1 = _project(gtsam.Pose3(), points) + rng.normal(0, 0.5 / CAMERA.fx, (len(points), 2))
    x2 = _project(T_1_2, points) + rng.normal(0, 0.5 / CAMERA.fx, (len(points), 2))
    x2[:40] = rng.uniform(-0.8, 0.8, (40, 2))  # gross outliers
    view = relative_pose(x1, x2, CAMERA, estimator, threshold_px=1.5)
    rot_err = np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(view.T_1_2.rotation().between(T_1_2.rotation()))))
    t_true = T_1_2.translation() / np.linalg.norm(T_1_2.translation())
    dir_err = np.degrees(np.arccos(np.clip(view.T_1_2.translation() @ t_true, -1, 1)))
    assert rot_err < 0.1 and dir_err < 2.0
    # The error is what the Jacobian covariance predicts (within 4 sigma, unit scale, body frame).
    _, cov = view.covariance(1.0, 1.0)
    offset = gtsam.Pose3.Logmap(view.T_1_2.between(gtsam.Pose3(T_1_2.rotation(), t_true)))
    assert offset @ np.linalg.solve(cov, offset) < 4.0**2 * 6
    assert view.inliers[:40].sum() <= 5 and view.inliers[40:].mean() > 0.9  # an outlier may lie on its line
    assert np.sqrt(view.sigma2_px) < 1.0  # residual scale of 0.5 px noise


def test_sampson_residuals_vanish_for_exact_matches() -> None:
    rng = np.random.default_rng(3)
    points = _scene(rng, 50)
    T_1_2 = gtsam.Pose3(gtsam.Rot3.Expmap([0.02, -0.01, 0.03]), np.array([0.3, 0.1, 0.9]))
    r = sampson_residuals(T_1_2, _project(gtsam.Pose3(), points), _project(T_1_2, points))
    assert np.max(np.abs(r)) < 1e-12


def test_monocular_covariance_marks_the_scale() -> None:
    rng = np.random.default_rng(4)
    points = _scene(rng)
    T_1_2 = gtsam.Pose3(gtsam.Rot3.Expmap([0.0, 0.02, 0.0]), np.array([0.0, 0.0, 1.0]))
    x1 = _project(gtsam.Pose3(), points) + rng.normal(0, 0.5 / CAMERA.fx, (len(points), 2))
    x2 = _project(T_1_2, points) + rng.normal(0, 0.5 / CAMERA.fx, (len(points), 2))
    view = relative_pose(x1, x2, CAMERA, "opencv")
    _, known = view.covariance(2.0, 0.04)
    _, free = view.covariance(2.0, 1e3)
    # Body-frame direction of the translation: that is where the scale's variance lives.
    direction = view.T_1_2.rotation().matrix().T @ view.T_1_2.translation()
    along_known = direction @ known[3:, 3:] @ direction
    along_free = direction @ free[3:, 3:] @ direction
    assert along_known == pytest.approx(0.04**2, rel=0.05)
    assert along_free == pytest.approx(1e6, rel=0.05)
    assert np.allclose(known[:3, :3], free[:3, :3], rtol=1e-3)  # rotation does not depend on the scale
    assert np.all(np.linalg.eigvalsh(known) > 0)


@pytest.mark.parametrize("estimator", ["opencv", "pycolmap"])
def test_pnp_recovers_pose(estimator: str) -> None:
    rng = np.random.default_rng(5)
    points = _scene(rng)
    T_r_c = gtsam.Pose3(gtsam.Rot3.Expmap([0.02, -0.04, 0.01]), np.array([0.2, 0.05, 0.8]))
    uv = _project(T_r_c, points) * CAMERA.fx + [CAMERA.cx, CAMERA.cy] + rng.normal(0, 0.5, (len(points), 2))
    uv[:30] += rng.uniform(20, 80, (30, 2))
    pose = absolute_pose(points, uv, CAMERA, estimator, threshold_px=2.0)
    assert pose.T_r_c.equals(T_r_c, 5e-3)
    assert pose.inliers[:30].sum() == 0


def test_pnp_covariance_matches_gtsam_marginals() -> None:
    rng = np.random.default_rng(6)
    points = _scene(rng, 60)
    T_r_c = gtsam.Pose3(gtsam.Rot3.Expmap([0.05, -0.02, 0.03]), np.array([0.3, -0.1, 1.2]))
    uv = _project(T_r_c, points) * CAMERA.fx + [CAMERA.cx, CAMERA.cy]
    sigma = 0.7
    J = numerical_jacobian(lambda P: reprojection_residuals(P, points, uv, CAMERA), T_r_c)
    ours = gauss_newton_covariance(J, sigma**2)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    K = gtsam.Cal3_S2(CAMERA.fx, CAMERA.fy, 0.0, CAMERA.cx, CAMERA.cy)
    pixel_noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma)
    point_noise = gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)
    x = gtsam.symbol("x", 0)
    values.insert(x, T_r_c)
    for j, (p, m) in enumerate(zip(points, uv, strict=True)):
        lj = gtsam.symbol("l", j)
        graph.add(gtsam.GenericProjectionFactorCal3_S2(m, pixel_noise, x, lj, K))
        graph.add(gtsam.PriorFactorPoint3(lj, p, point_noise))
        values.insert(lj, p)
    theirs = gtsam.Marginals(graph, values).marginalCovariance(x)
    assert np.allclose(ours, theirs, rtol=1e-4, atol=1e-12)


def test_transform_covariance_is_the_adjoint_of_conjugation() -> None:
    rng = np.random.default_rng(7)
    X = gtsam.Pose3.Expmap(rng.normal(size=6))
    T = gtsam.Pose3.Expmap(rng.normal(size=6))
    xi = 1e-6 * rng.normal(size=6)
    conj = X.compose(T.compose(gtsam.Pose3.Expmap(xi))).compose(X.inverse())
    base = X.compose(T).compose(X.inverse())
    assert np.allclose(gtsam.Pose3.Logmap(base.between(conj)), X.AdjointMap() @ xi, atol=1e-12)
    cov = np.diag(rng.uniform(0.1, 1.0, 6))
    moved = transform_covariance(cov, X)
    assert np.allclose(moved, X.AdjointMap() @ cov @ X.AdjointMap().T)


def test_motion_model_guess_breaks_ties_but_not_the_sign() -> None:
    rng = np.random.default_rng(8)
    points = _scene(rng)
    backwards = gtsam.Pose3(gtsam.Rot3.Expmap([0.0, 0.01, 0.0]), np.array([0.05, 0.0, -1.0]))
    x1 = _project(gtsam.Pose3(), points) + rng.normal(0, 0.3 / CAMERA.fx, (len(points), 2))
    x2 = _project(backwards, points) + rng.normal(0, 0.3 / CAMERA.fx, (len(points), 2))
    forward_guess = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 1.0]))  # constant velocity says forward
    view = relative_pose(x1, x2, CAMERA, "opencv", guess=forward_guess)
    t_true = backwards.translation() / np.linalg.norm(backwards.translation())
    assert view.T_1_2.translation() @ t_true > 0.999
    # A sideways guess far from the data loses to the robust estimate.
    sideways = gtsam.Pose3(gtsam.Rot3.Expmap([0.0, 0.3, 0.0]), np.array([1.0, 0.0, 0.0]))
    assert relative_pose(x1, x2, CAMERA, "opencv", guess=sideways).T_1_2.translation() @ t_true > 0.999


@pytest.mark.parametrize("estimator", ["opencv", "pycolmap"])
def test_degenerate_input_raises_front_end_error(estimator: str) -> None:
    still = np.zeros((40, 2))  # no parallax, no structure
    with pytest.raises(FrontEndError, match="inliers|failed"):
        relative_pose(still, still, CAMERA, estimator)
    with pytest.raises(FrontEndError, match="unknown estimator"):
        relative_pose(still, still, CAMERA, "ransac-by-hand")  # type: ignore[arg-type]
