"""PL-ICP and the correlative branch-and-bound search on scans ray-cast in a synthetic floor plan."""

from __future__ import annotations

import math

import numpy as np
import pytest

from frontends.base import FrontEndError
from frontends.laser import se2
from frontends.laser.config import ICPConfig
from frontends.laser.correlative import LikelihoodGrid, _pyramid, search
from frontends.laser.registration import LineMap, fit_normals, match, prior_information

# A 12 m x 8 m room with a pillar, a wall stub and a slanted cabinet: structure in every direction.
WALLS = np.array([
    [[0, 0], [12, 0]], [[12, 0], [12, 8]], [[12, 8], [0, 8]], [[0, 8], [0, 0]],
    [[5, 3], [6, 3]], [[6, 3], [6, 4]], [[6, 4], [5, 4]], [[5, 4], [5, 3]],
    [[8, 8], [8, 5.5]], [[1, 1.5], [2.5, 0.5]],
], dtype=float)


def raycast(T_world_laser: np.ndarray, n_beams: int = 180, noise: float = 0.0, rng=None,
            walls: np.ndarray = WALLS, max_range: float = 30.0) -> np.ndarray:
    """Ranges (m) of beams from -90° at 1° steps (CARMEN's FLASER layout); ``max_range`` where nothing is hit."""
    angles = T_world_laser[2] - math.pi / 2 + np.arange(n_beams) * math.pi / 180
    d = np.column_stack((np.cos(angles), np.sin(angles)))
    o = T_world_laser[:2]
    a, b = walls[:, 0], walls[:, 1]
    e = b - a
    denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    w = a[None] - o
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / denom
        u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / denom
    t = np.where((np.abs(denom) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1), t, np.inf)
    r = t.min(axis=1)
    if noise and rng is not None:
        r = r + rng.normal(0.0, noise, r.shape)
    return np.where(np.isfinite(r), r, max_range)


def scan_points(T_world_laser: np.ndarray, **kwargs) -> np.ndarray:
    r = raycast(T_world_laser, **kwargs)
    a = -math.pi / 2 + np.arange(r.size) * math.pi / 180
    ok = r < 29.0
    return np.column_stack((r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])))


def test_normals_are_perpendicular_to_walls() -> None:
    pts = np.column_stack((np.linspace(0, 2, 40), np.full(40, 1.0)))
    normals, spread = fit_normals(pts, 5)
    np.testing.assert_allclose(np.abs(normals[:, 1]), 1.0, atol=1e-9)
    assert spread.max() < 1e-9


def test_icp_recovers_random_motions() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        T_w_a = np.array([rng.uniform(2, 10), rng.uniform(1.5, 6.5), rng.uniform(-math.pi, math.pi)])
        T_a_b = np.array([*rng.uniform(-0.25, 0.25, 2), rng.uniform(-0.2, 0.2)])
        target = LineMap.build(scan_points(T_w_a, noise=0.005, rng=rng))
        source = scan_points(se2.compose(T_w_a, T_a_b), noise=0.005, rng=rng)
        m = match(source, target, np.zeros(3))
        assert m.converged
        assert np.hypot(*(m.T_target_source[:2] - T_a_b[:2])) < 0.01
        assert abs(se2.wrap(m.T_target_source[2] - T_a_b[2])) < math.radians(0.2)


def test_icp_covariance_matches_monte_carlo_scatter() -> None:
    """With range noise σ, the Hessian covariance (no floor) should predict the spread of repeated matches."""
    rng = np.random.default_rng(2)
    config = ICPConfig(min_sigma_translation=0.0, min_sigma_rotation=0.0, huber=1.0)
    T_w_a, T_a_b = np.array([4.0, 2.5, 0.3]), np.array([0.1, -0.05, 0.05])
    target = LineMap.build(scan_points(T_w_a))  # a noise-free target: only the source's noise matters
    estimates, covariances = [], []
    for _ in range(150):
        m = match(scan_points(se2.compose(T_w_a, T_a_b), noise=0.01, rng=rng), target, np.zeros(3), config)
        estimates.append(m.T_target_source)
        covariances.append(m.covariance)
    errors = np.array([se2.between(T_a_b, e) for e in estimates])  # body-frame errors, as the covariance
    empirical, predicted = np.cov(errors.T), np.mean(covariances, axis=0)
    ratio = np.diag(empirical) / np.diag(predicted)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


def test_prior_holds_the_unobservable_direction() -> None:
    """In a corridor of two parallel walls the along-axis position is the prior's; across it, the scan's."""
    corridor = np.array([[[-50, -1], [50, -1]], [[-50, 1], [50, 1]]], dtype=float)
    T = np.array([0.0, 0.0, 0.0])
    target = LineMap.build(scan_points(T, walls=corridor))
    source = scan_points(np.array([0.3, 0.1, 0.0]), walls=corridor)
    guess = np.array([0.25, 0.0, 0.0])
    m = match(source, target, guess, ICPConfig(), prior_information(guess, np.array([0.05, 0.05, 0.01])))
    assert abs(m.T_target_source[1] - 0.1) < 0.005
    assert abs(m.T_target_source[0] - 0.25) < 0.01
    sx, sy = np.sqrt(np.diag(m.covariance))[:2]
    assert sx > 5 * sy  # the covariance says which way is unknown


def test_icp_refuses_too_few_points() -> None:
    with pytest.raises(FrontEndError, match="at least 20 source points"):
        match(np.zeros((3, 2)), LineMap.build(scan_points(np.array([4.0, 2.0, 0.0]))), np.zeros(3))


def test_pyramid_is_the_block_maximum() -> None:
    base = np.random.default_rng(3).random((13, 9)).astype(np.float32)
    levels = _pyramid(base, 4)
    for h, grid in enumerate(levels):
        s = 2**h
        for i, j in [(0, 0), (5, 3), (12, 8), (10, 1)]:
            assert grid[i, j] == base[i:i + s, j:j + s].max()


def test_branch_and_bound_equals_exhaustive_search_and_recovers_large_errors() -> None:
    T_w_map, T_map_scan = np.array([3.0, 2.0, 0.2]), np.array([1.6, -1.1, math.radians(24.0)])
    submap = scan_points(T_w_map)
    grid = LikelihoodGrid.build(submap, 0.05, 0.05, 3.0, 5)
    scan = scan_points(se2.compose(T_w_map, T_map_scan))
    found = search(grid, scan, np.zeros(3), 2.0, math.radians(30.0))
    assert np.hypot(*(found.T_grid_scan[:2] - T_map_scan[:2])) < 0.08
    assert abs(found.T_grid_scan[2] - T_map_scan[2]) < math.radians(1.0)
    # Exhaustive over the same lattice near the answer: nothing beats what branch and bound returned.
    theta = found.T_grid_scan[2]
    moved = se2.transform_points(np.array([0.0, 0.0, theta]), scan)
    cells = np.floor((moved - grid.origin) / grid.resolution).astype(int)
    offsets = np.array([(i, j) for i in range(-40, 41) for j in range(-40, 41)])
    assert grid.score(0, cells, offsets).max() <= found.score + 1e-6
    refined = match(scan, LineMap.build(submap), found.T_grid_scan)
    assert np.hypot(*(refined.T_target_source[:2] - T_map_scan[:2])) < 0.01
    assert search(grid, scan, np.zeros(3), 1.5, math.radians(20.0), min_score=0.999) is None


def _closure(old: int, new: int, T_w_old: np.ndarray, T_w_new_true: np.ndarray):
    from frontends.laser.loop_closure import LoopClosure

    return LoopClosure(old, new, se2.between(T_w_old, T_w_new_true), np.eye(3) * 1e-4, 0.8, 0.9, 0.01)


def test_closures_confirm_each_other_under_rigid_drift_but_not_aliases() -> None:
    from frontends.laser.config import LoopClosureConfig
    from frontends.laser.loop_closure import confirm, hypothesis

    config = LoopClosureConfig()
    truth = {i: np.array([0.25 * i, 0.0, 0.0]) for i in range(60)}
    drift = np.array([1.5, -0.8, math.radians(8.0)])  # the recent keyframes' estimate is off by a rigid motion
    estimates = {i: (se2.compose(se2.inverse(drift), T) if i >= 50 else T) for i, T in truth.items()}
    a = hypothesis(_closure(3, 50, truth[3], truth[50]), estimates)
    b = hypothesis(_closure(9, 55, truth[9], truth[55]), estimates)
    np.testing.assert_allclose(a.correction, drift, atol=1e-9)
    assert confirm([b], [a], config) == [a, b]
    # The same old keyframe twice is one submap matched twice: no confirmation.
    c = hypothesis(_closure(3, 55, truth[3], truth[55]), estimates)
    assert confirm([c], [a], config) == []
    # An alias one metre along the corridor disagrees with the true closure.
    alias = hypothesis(_closure(20, 56, truth[20], se2.compose(truth[56], np.array([1.0, 0.0, 0.0]))), estimates)
    assert confirm([alias], [a], config) == []
