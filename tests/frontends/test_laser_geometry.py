"""SE(2) helpers, the Freiburg relation metric and the CARMEN reader on in-memory logs."""

from __future__ import annotations

import bz2
import math

import numpy as np
import pytest

from frontends.base import FrontEndError
from frontends.laser import se2
from frontends.laser.carmen import LaserScan, Odometry, read_carmen, read_scans
from frontends.laser.relations import read_relations, relation_errors

rng = np.random.default_rng(7)


def random_pose(scale: float = 3.0) -> np.ndarray:
    return np.array([*rng.uniform(-scale, scale, 2), rng.uniform(-math.pi, math.pi)])


def test_compose_inverse_between_round_trip() -> None:
    for _ in range(50):
        a, b, c = random_pose(), random_pose(), random_pose()
        np.testing.assert_allclose(se2.compose(a, se2.inverse(a)), 0.0, atol=1e-12)
        np.testing.assert_allclose(se2.compose(a, se2.between(a, b)), b, atol=1e-12)
        ab_c = se2.compose(se2.compose(a, b), c)
        a_bc = se2.compose(a, se2.compose(b, c))
        np.testing.assert_allclose(se2.wrap(ab_c - a_bc), 0.0, atol=1e-12)
        p = rng.normal(size=(5, 2))
        np.testing.assert_allclose(se2.transform_points(se2.compose(a, b), p),
                                   se2.transform_points(a, se2.transform_points(b, p)), atol=1e-12)


def test_body_covariance_matches_numerical_perturbation() -> None:
    """Additive (world) perturbations mapped into T·Exp(ξ): compare with ξ = between(T, T + δ) numerically."""
    T = random_pose()
    cov_world = np.diag([0.04, 0.01, 0.002])
    cov_world[0, 1] = cov_world[1, 0] = 0.005
    deltas = rng.multivariate_normal(np.zeros(3), cov_world * 1e-6, size=20_000)
    xi = np.array([se2.between(T, T + d) for d in deltas]) * 1e3
    np.testing.assert_allclose(np.cov(xi.T), se2.global_to_body_covariance(cov_world, T[2]), rtol=0.05, atol=1e-4)


def test_relation_errors_zero_for_exact_and_known_offset(tmp_path) -> None:
    stamps = np.arange(10) * 0.5
    truth = {float(s): random_pose() for s in stamps}
    lines = []
    for s1, s2 in zip(stamps[:-1], stamps[1:], strict=True):
        x, y, th = se2.between(truth[s1], truth[s2])
        lines.append(f"{s1} {s2} {x} {y} 0 0 0 {th}")
    path = tmp_path / "r.relations"
    path.write_text("\n".join(lines))
    rel = read_relations(path)
    exact = relation_errors(rel, truth)
    assert exact.pairs == 9 and exact.missing == 0 and exact.trans_err_mean_m < 1e-9
    bumped = dict(truth)
    bumped[float(stamps[-1])] = se2.compose(truth[float(stamps[-1])], np.array([0.1, 0.0, math.radians(2.0)]))
    e = relation_errors(rel, bumped)
    assert e.trans_err_mean_m == pytest.approx(0.1 / 9) and e.rot_err_mean_deg == pytest.approx(2.0 / 9)
    del bumped[float(stamps[0])]
    assert relation_errors(rel, bumped).missing == 1


FLASER = "FLASER 4 1.0 2.0 3.0 81.9 0.5 0.25 1.5707963 0.4 0.2 1.5 10.25 host 0.1"
ODOM = "ODOM 0.4 0.2 1.5 0.3 0.01 0 10.2 host 0.05"
ROBOTLASER1 = ("ROBOTLASER1 0 -1.5707963 3.1415926 1.0471975 30.0 0.01 0 4 1.0 2.0 3.0 35.0 0 "
               "0.5 0.25 0.1 0.4 0.2 0.0 0.1 0.0 0.5 0.5 1.0 11.5 host 0.2")


def test_reader_flaser_odom_robotlaser(tmp_path) -> None:
    text = "\n".join(["# comment", "PARAM robot_frontlaser_offset 0.0 nohost 0", ODOM, FLASER, ROBOTLASER1])
    path = tmp_path / "log.clf.bz2"
    path.write_bytes(bz2.compress(text.encode()))
    messages = list(read_carmen(path))
    assert [type(m) for m in messages] == [Odometry, LaserScan, LaserScan]
    odom, flaser, robot = messages
    assert odom.stamp == 10.2 and odom.T_odom_robot == (0.4, 0.2, 1.5) and odom.tv == 0.3
    assert flaser.stamp == 10.25 and flaser.T_odom_laser == (0.5, 0.25, 1.5707963)
    assert flaser.angle_increment == pytest.approx(math.pi / 3)  # CARMEN's guess: 180 degrees over 4 beams
    assert flaser.points().shape == (3, 2)  # the 81.9 m reading is no return
    np.testing.assert_allclose(flaser.points()[0], [0.0, -1.0], atol=1e-7)  # beam 0 at -90 degrees
    assert robot.stamp == 11.5 and robot.angle_increment == pytest.approx(math.pi / 3)
    assert robot.T_odom_robot == (0.4, 0.2, 0.0) and robot.T_odom_laser == (0.5, 0.25, 0.1)
    np.testing.assert_allclose(robot.points()[1], [2.0 * math.cos(-math.pi / 6), 2.0 * math.sin(-math.pi / 6)],
                               atol=1e-6)
    assert robot.points().shape == (3, 2)  # 35 m is beyond its 30 m maximum
    assert len(read_scans(path)) == 2


def test_reader_errors_name_the_line(tmp_path) -> None:
    path = tmp_path / "bad.clf"
    path.write_text("FLASER 180 1.0 2.0\n")
    with pytest.raises(FrontEndError, match=r"bad.clf:1 \(FLASER\): expected at least"):
        list(read_carmen(path))
    path.write_text("ODOM 1 2 x 0 0 0 1.0 host 0\n")
    with pytest.raises(FrontEndError, match="expected numbers"):
        list(read_carmen(path))
    empty = tmp_path / "empty.clf"
    empty.write_text("# nothing\n")
    with pytest.raises(FrontEndError, match="found none"):
        read_scans(empty)
    with pytest.raises(FrontEndError, match="is not a file"):
        list(read_carmen(tmp_path / "missing.clf"))


def test_carmen_beam_geometry_guesses() -> None:
    from frontends.laser.carmen import guess_angle_increment

    assert guess_angle_increment(180) == pytest.approx(math.radians(1.0))
    assert guess_angle_increment(181) == pytest.approx(math.radians(1.0))
    assert guess_angle_increment(361) == pytest.approx(math.radians(0.5))
