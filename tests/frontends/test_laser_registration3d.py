"""3D registration with small_gicp: the shared lidar pair against its reference, and synthetic identities."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from frontends.base import FrontEndError
from frontends.laser.registration3d import read_cloud, register_clouds


def _errors(T_ref: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    E = np.linalg.inv(T_ref) @ T
    angle = math.degrees(math.acos(float(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1.0, 1.0))))
    return float(np.linalg.norm(E[:3, 3])), angle


def test_shared_lidar_pair_within_5cm_and_half_a_degree(shared_datasets) -> None:
    folder = shared_datasets / "lidar3d"
    source, target = read_cloud(folder / "source.ply"), read_cloud(folder / "target.ply")
    T_ref = np.loadtxt(folder / "T_target_source.txt")
    m = register_clouds(source, target)
    trans, rot = _errors(T_ref, m.T_target_source)
    assert m.converged and trans < 0.05 and rot < 0.5, (trans, rot)
    assert np.all(np.linalg.eigvalsh(m.covariance) > 0)


def _box_room(rng: np.random.Generator) -> np.ndarray:
    """Points on the floor, two walls and a box: every direction constrained."""
    n = 3000
    floor = np.column_stack((rng.uniform(0, 10, n), rng.uniform(0, 8, n), np.zeros(n)))
    wall_x = np.column_stack((np.zeros(n), rng.uniform(0, 8, n), rng.uniform(0, 3, n)))
    wall_y = np.column_stack((rng.uniform(0, 10, n), np.full(n, 8.0), rng.uniform(0, 3, n)))
    box = np.column_stack((np.full(n // 2, 6.0), rng.uniform(2, 4, n // 2), rng.uniform(0, 1.5, n // 2)))
    return np.vstack((floor, wall_x, wall_y, box))


def test_random_transforms_recovered_and_covariance_in_gtsam_order() -> None:
    rng = np.random.default_rng(4)
    target = _box_room(rng)
    for _ in range(3):
        T = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.05, 3)), rng.normal(0, 0.2, 3)).matrix()
        source = (target - T[:3, 3]) @ T[:3, :3]  # p_source = T⁻¹ p_target
        source = source + rng.normal(0, 0.005, source.shape)
        m = register_clouds(source, target)
        trans, rot = _errors(T, m.T_target_source)
        assert trans < 0.01 and rot < 0.1
    # A floor alone leaves x, y and yaw free: the covariance must say so in GTSAM order [rx, ry, rz, tx, ty, tz].
    floor = target[target[:, 2] == 0.0]
    bumpy = floor + np.column_stack((np.zeros((len(floor), 2)), 0.3 * np.sin(floor[:, 0]) * np.sin(floor[:, 1])))
    m = register_clouds(bumpy + rng.normal(0, 0.003, bumpy.shape), bumpy)
    sigmas = np.sqrt(np.diag(m.covariance))
    assert sigmas[5] < sigmas[3] and sigmas[5] < sigmas[4]  # z (height) is the best known translation
    assert sigmas[0] < sigmas[2] and sigmas[1] < sigmas[2]  # roll and pitch better than yaw


def test_bad_inputs_raise_front_end_errors(tmp_path) -> None:
    with pytest.raises(FrontEndError, match="at least 10 points"):
        register_clouds(np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(FrontEndError, match="4x4"):
        register_clouds(np.ones((20, 3)), np.ones((20, 3)), np.eye(3))
    with pytest.raises(FrontEndError, match="not a file"):
        read_cloud(tmp_path / "missing.ply")


def test_cloud_frontend_posts_the_registration_through_a_live_server(shared_datasets, tmp_path) -> None:
    from frontends.base import ServiceLink, load_frontend
    from frontends.client import PosegraphClient
    from posegraphd.launcher import running_server

    folder = shared_datasets / "lidar3d"
    clouds = tmp_path / "clouds"
    clouds.mkdir()
    (clouds / "000.ply").symlink_to(folder / "target.ply")
    (clouds / "001.ply").symlink_to(folder / "source.ply")
    T_ref = np.loadtxt(folder / "T_target_source.txt")
    frontend = load_frontend("lidar3d")()
    with running_server(tmp_path / "data", "--in-memory", "--idle-refine-s", "0") as server, \
            PosegraphClient(server.url) as client:
        client.create_session("clouds")
        link = ServiceLink(client, "clouds")
        report = frontend.run(clouds, link, "lidar")
        poses = link.trajectory("lidar")
        _, covariance = link.pose("lidar", 1)
    assert report.keyframes == 2 and sorted(poses) == [0, 1]
    trans, rot = _errors(T_ref, poses[0].between(poses[1]).matrix())
    assert trans < 0.05 and rot < 0.5, (trans, rot)
    assert np.all(np.linalg.eigvalsh(covariance) > 0)


def test_cloud_frontend_needs_two_clouds(tmp_path) -> None:
    from frontends.laser.clouds import cloud_files

    with pytest.raises(FrontEndError, match="at least two"):
        cloud_files(tmp_path)
