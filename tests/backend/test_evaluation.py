"""ATE / RPE / Umeyama on synthetic data, and cross-checked against evo on the shared trajectories."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from backend.errors import InputError
from backend.evaluation import (
    Alignment,
    associate_by_stamp,
    ate,
    rpe,
    umeyama_alignment,
)
from backend.io.trajectory import Trajectory, quat_wxyz_to_matrix, read_kitti, read_tum


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return quat_wxyz_to_matrix(q / np.linalg.norm(q))


def random_walk(rng: np.random.Generator, n: int = 300) -> Trajectory:
    """A smooth-ish trajectory with stamps 0.1 s apart."""
    positions = np.cumsum(rng.normal(scale=0.5, size=(n, 3)), axis=0)
    q = np.cumsum(rng.normal(scale=0.05, size=(n, 4)), axis=0) + [1.0, 0.0, 0.0, 0.0]
    return Trajectory(np.arange(n) * 0.1, positions, q)


# --- Umeyama ------------------------------------------------------------------------------------------------


def test_umeyama_recovers_a_known_sim3():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 100))
    rotation, translation, scale = random_rotation(rng), rng.normal(size=3), 2.7
    y = scale * rotation @ x + translation[:, None]
    r, t, s = umeyama_alignment(x, y, with_scale=True)
    np.testing.assert_allclose(r, rotation, atol=1e-12)
    np.testing.assert_allclose(t, translation, atol=1e-12)
    assert s == pytest.approx(scale, abs=1e-12)


def test_umeyama_se3_mode_keeps_unit_scale():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 50))
    rotation, translation = random_rotation(rng), rng.normal(size=3)
    r, t, s = umeyama_alignment(x, rotation @ x + translation[:, None], with_scale=False)
    assert s == 1.0
    np.testing.assert_allclose(r, rotation, atol=1e-12)
    np.testing.assert_allclose(t, translation, atol=1e-12)


def test_umeyama_returns_a_rotation_for_mirrored_points():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(3, 40))
    r, _, _ = umeyama_alignment(x, np.diag([1.0, 1.0, -1.0]) @ x, with_scale=False)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_umeyama_rejects_degenerate_and_mismatched_input():
    with pytest.raises(InputError, match="degenerate"):
        umeyama_alignment(np.zeros((3, 10)), np.zeros((3, 10)), with_scale=True)
    with pytest.raises(InputError):
        umeyama_alignment(np.zeros((3, 10)), np.zeros((3, 9)), with_scale=False)


def test_umeyama_matches_evo_on_noisy_points():
    geometry = pytest.importorskip("evo.core.geometry")
    rng = np.random.default_rng(3)
    x = rng.normal(size=(3, 200))
    y = 0.8 * random_rotation(rng) @ x + rng.normal(size=(3, 1)) + rng.normal(scale=0.1, size=(3, 200))
    for with_scale in (False, True):
        ours = umeyama_alignment(x, y, with_scale)
        theirs = geometry.umeyama_alignment(x, y, with_scale)
        for a, b in zip(ours, theirs, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-12)


# --- ATE ----------------------------------------------------------------------------------------------------


def sim3_copy(traj: Trajectory, rotation: np.ndarray, translation: np.ndarray, scale: float) -> Trajectory:
    return Alignment(rotation, translation, scale).apply(traj)


def test_ate_is_zero_after_the_right_alignment():
    rng = np.random.default_rng(4)
    ref = random_walk(rng)
    rotation, translation = random_rotation(rng), rng.normal(size=3)
    moved = sim3_copy(ref, rotation, translation, 1.0)
    assert ate(moved, ref, align="se3").rmse < 1e-9
    scaled = sim3_copy(ref, rotation, translation, 0.5)
    assert ate(scaled, ref, align="sim3").rmse < 1e-9
    result = ate(scaled, ref, align="sim3")
    assert result.alignment.scale == pytest.approx(2.0)
    assert ate(scaled, ref, align="se3").rmse > 0.1


def test_ate_without_alignment_is_the_plain_distance():
    rng = np.random.default_rng(5)
    ref = random_walk(rng, n=20)
    shifted = Trajectory(ref.stamps, ref.positions_xyz + [3.0, 4.0, 0.0], ref.orientations_quat_wxyz)
    result = ate(shifted, ref, align="none")
    np.testing.assert_allclose(result.errors, 5.0)
    assert (result.rmse, result.mean, result.median, result.std, result.min, result.max) == pytest.approx(
        (5.0, 5.0, 5.0, 0.0, 5.0, 5.0)
    )
    assert result.sse == pytest.approx(20 * 25.0)


def test_ate_align_origin_matches_the_first_pose():
    rng = np.random.default_rng(6)
    ref = random_walk(rng, n=50)
    est = sim3_copy(random_walk(rng, n=50), random_rotation(rng), rng.normal(size=3), 1.0)
    result = ate(est, ref, align="none", align_origin=True)
    assert result.errors[0] == pytest.approx(0.0, abs=1e-12)
    aligned = result.alignment.apply(est)
    np.testing.assert_allclose(aligned.matrices()[0], ref.matrices()[0], atol=1e-12)


def test_ate_checks_its_arguments():
    rng = np.random.default_rng(7)
    a, b = random_walk(rng, n=10), random_walk(rng, n=11)
    with pytest.raises(InputError, match="same number of poses"):
        ate(a, b)
    with pytest.raises(InputError, match="align"):
        ate(a, a, align="se2")  # type: ignore[arg-type]


# --- RPE ----------------------------------------------------------------------------------------------------


def test_rpe_is_invariant_to_a_rigid_motion_of_the_estimate():
    rng = np.random.default_rng(8)
    ref = random_walk(rng)
    moved = sim3_copy(ref, random_rotation(rng), rng.normal(size=3), 1.0)
    result = rpe(moved, ref, delta=3)
    assert result.translation.max < 1e-9
    assert result.rotation_deg.max < 1e-6
    np.testing.assert_array_equal(result.pairs[:2], [[0, 3], [3, 6]])


def test_rpe_sees_a_known_drift():
    rng = np.random.default_rng(9)
    ref = random_walk(rng, n=100)
    # Every step of the estimate is 10 % longer: each relative translation error is 0.1 * step length.
    steps = np.diff(ref.positions_xyz, axis=0)
    positions = np.vstack([ref.positions_xyz[:1], ref.positions_xyz[0] + np.cumsum(1.1 * steps, axis=0)])
    est = Trajectory(ref.stamps, positions, ref.orientations_quat_wxyz)
    result = rpe(est, ref, delta=1)
    np.testing.assert_allclose(result.translation_errors, 0.1 * np.linalg.norm(steps, axis=1), rtol=1e-9)
    assert result.rotation_deg.max < 1e-6


def test_rpe_rotation_angle_in_degrees():
    n = 5
    angles = np.radians([0.0, 10.0, 20.0, 30.0, 40.0])
    q_ref = np.column_stack([np.cos(angles / 2), np.zeros(n), np.zeros(n), np.sin(angles / 2)])
    ref = Trajectory(None, np.zeros((n, 3)), q_ref)
    est = Trajectory(None, np.zeros((n, 3)), np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)))
    np.testing.assert_allclose(rpe(est, ref).rotation_errors_deg, 10.0, atol=1e-9)


def test_rpe_pairs_by_distance():
    positions = np.column_stack([np.arange(11) * 0.4, np.zeros(11), np.zeros(11)])
    traj = Trajectory(None, positions, np.tile([1.0, 0, 0, 0], (11, 1)))
    result = rpe(traj, traj, delta=1.0, delta_unit="m")
    np.testing.assert_array_equal(result.pairs, [[0, 3], [3, 6], [6, 9]])


def test_rpe_checks_its_arguments():
    traj = random_walk(np.random.default_rng(10), n=5)
    with pytest.raises(InputError, match="delta"):
        rpe(traj, traj, delta=1.5)
    with pytest.raises(InputError, match="delta_unit"):
        rpe(traj, traj, delta_unit="s")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="no pose pairs"):
        rpe(traj, traj, delta=10)


# --- association --------------------------------------------------------------------------------------------


def test_associate_by_stamp_pairs_nearest_within_max_diff():
    positions = np.zeros((6, 3))
    quats = np.tile([1.0, 0, 0, 0], (6, 1))
    ref = Trajectory([0.0, 1.0, 2.0, 3.0, 4.0, 5.0], positions, quats)
    est = Trajectory([0.995, 1.02, 2.003, 4.0, 9.0], positions[:5], quats[:5])
    est_m, ref_m = associate_by_stamp(est, ref, max_diff=0.01)
    np.testing.assert_array_equal(est_m.stamps, [0.995, 2.003, 4.0])
    np.testing.assert_array_equal(ref_m.stamps, [1.0, 2.0, 4.0])


def test_associate_by_stamp_keeps_partners_unique():
    quats = np.tile([1.0, 0, 0, 0], (3, 1))
    ref = Trajectory([0.0, 1.0, 2.0], np.zeros((3, 3)), quats)
    est = Trajectory([0.998, 1.001], np.zeros((2, 3)), quats[:2])
    est_m, ref_m = associate_by_stamp(est, ref, max_diff=0.01)
    np.testing.assert_array_equal(est_m.stamps, [1.001])
    np.testing.assert_array_equal(ref_m.stamps, [1.0])


def test_associate_by_stamp_needs_stamps_and_a_match():
    traj = random_walk(np.random.default_rng(11), n=5)
    no_stamps = Trajectory(None, traj.positions_xyz, traj.orientations_quat_wxyz)
    with pytest.raises(InputError, match="stamps"):
        associate_by_stamp(no_stamps, traj)
    later = Trajectory(traj.stamps + 100.0, traj.positions_xyz, traj.orientations_quat_wxyz)
    with pytest.raises(InputError, match="no stamps"):
        associate_by_stamp(later, traj)


# --- cross-checks against evo on real trajectories ----------------------------------------------------------


@pytest.fixture(scope="module")
def evo_modules():
    pytest.importorskip("evo")
    from evo.core import metrics, sync
    from evo.tools import file_interface

    return metrics, sync, file_interface


def trajectory_file(shared_datasets, name):
    path = shared_datasets / "trajectories" / name
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return path


def evo_ape(metrics, traj_est, traj_ref, correct_scale, align_origin=False):
    traj_est = copy.deepcopy(traj_est)
    traj_est.align(traj_ref, correct_scale=correct_scale)
    if align_origin:
        traj_est.align_origin(traj_ref)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    return ape.get_all_statistics()


def assert_stats_equal(ours, theirs, tol):
    for name in ("rmse", "mean", "median", "std", "min", "max"):
        assert getattr(ours, name) == pytest.approx(theirs[name], abs=tol), name
    assert ours.sse == pytest.approx(theirs["sse"], rel=1e-9)


@pytest.fixture(scope="module")
def kitti_pair(shared_datasets, evo_modules):
    _, _, file_interface = evo_modules
    est_path = trajectory_file(shared_datasets, "KITTI_00_ORB.txt")
    ref_path = trajectory_file(shared_datasets, "KITTI_00_gt.txt")
    ours = read_kitti(est_path), read_kitti(ref_path)
    theirs = file_interface.read_kitti_poses_file(est_path), file_interface.read_kitti_poses_file(ref_path)
    return ours, theirs


@pytest.fixture(scope="module")
def tum_pair(shared_datasets, evo_modules):
    _, sync, file_interface = evo_modules
    est_path = trajectory_file(shared_datasets, "fr2_desk_ORB.txt")
    ref_path = trajectory_file(shared_datasets, "fr2_desk_groundtruth.txt")
    est, ref = associate_by_stamp(read_tum(est_path), read_tum(ref_path), max_diff=0.01)
    evo_ref, evo_est = sync.associate_trajectories(
        file_interface.read_tum_trajectory_file(ref_path),
        file_interface.read_tum_trajectory_file(est_path),
        max_diff=0.01,
    )
    return (est, ref), (evo_est, evo_ref)


@pytest.mark.parametrize(("align", "correct_scale"), [("se3", False), ("sim3", True)])
def test_kitti_ate_matches_evo(kitti_pair, evo_modules, align, correct_scale):
    metrics, _, _ = evo_modules
    (est, ref), (evo_est, evo_ref) = kitti_pair
    ours = ate(est, ref, align=align)
    theirs = evo_ape(metrics, evo_est, evo_ref, correct_scale)
    assert_stats_equal(ours, theirs, tol=1e-6)


def test_tum_association_matches_evo(tum_pair):
    (est, ref), (evo_est, evo_ref) = tum_pair
    np.testing.assert_array_equal(est.stamps, evo_est.timestamps)
    np.testing.assert_array_equal(ref.stamps, evo_ref.timestamps)


@pytest.mark.parametrize(
    ("align", "correct_scale", "origin"), [("se3", False, False), ("sim3", True, False), ("se3", False, True)]
)
def test_tum_ate_matches_evo(tum_pair, evo_modules, align, correct_scale, origin):
    metrics, _, _ = evo_modules
    (est, ref), (evo_est, evo_ref) = tum_pair
    ours = ate(est, ref, align=align, align_origin=origin)
    assert_stats_equal(ours, evo_ape(metrics, evo_est, evo_ref, correct_scale, origin), tol=1e-6)


@pytest.mark.parametrize(("delta", "unit"), [(1, "frames"), (0.5, "m")])
def test_tum_rpe_matches_evo(tum_pair, evo_modules, delta, unit):
    metrics, _, _ = evo_modules
    (est, ref), (evo_est, evo_ref) = tum_pair
    ours = rpe(est, ref, delta=delta, delta_unit=unit)
    evo_unit = metrics.Unit.frames if unit == "frames" else metrics.Unit.meters
    for relation, stats, tol in [
        (metrics.PoseRelation.translation_part, ours.translation, 1e-9),
        (metrics.PoseRelation.rotation_angle_deg, ours.rotation_deg, 1e-7),
    ]:
        metric = metrics.RPE(relation, delta=delta, delta_unit=evo_unit, all_pairs=False)
        metric.process_data((evo_ref, evo_est))
        assert ours.pairs[:, 1].tolist() == metric.delta_ids
        assert_stats_equal(stats, metric.get_all_statistics(), tol=tol)
