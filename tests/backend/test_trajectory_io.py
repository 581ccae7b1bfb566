"""Trajectory container, quaternion conversions and the TUM / KITTI readers and writers."""

from __future__ import annotations

import io

import numpy as np
import pytest

from backend.errors import FormatError, InputError
from backend.io.trajectory import (
    Trajectory,
    format_kitti,
    format_tum,
    matrix_to_quat_wxyz,
    quat_wxyz_to_matrix,
    read_kitti,
    read_tum,
    write_kitti,
    write_tum,
)
from backend.io.trajectory import _format_rows as format_rows


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def random_trajectory(rng: np.random.Generator, n: int = 200, stamps: bool = True) -> Trajectory:
    positions = rng.normal(scale=50.0, size=(n, 3))
    stamp_values = 1.3e9 + np.cumsum(rng.uniform(0.01, 0.1, n)) if stamps else None
    return Trajectory(stamp_values, positions, random_quats(rng, n))


def canonical(q: np.ndarray) -> np.ndarray:
    return np.where(q[:, :1] < 0, -q, q)


def assert_same_poses(a: Trajectory, b: Trajectory, atol: float = 1e-9) -> None:
    assert len(a) == len(b)
    np.testing.assert_allclose(a.positions_xyz, b.positions_xyz, rtol=0, atol=atol)
    np.testing.assert_allclose(
        canonical(a.orientations_quat_wxyz), canonical(b.orientations_quat_wxyz), rtol=0, atol=atol
    )


# --- rotations ----------------------------------------------------------------------------------------------


def test_quat_matrix_quat_is_identity_up_to_canonical_sign():
    rng = np.random.default_rng(1)
    q = random_quats(rng, 5000)
    q[::2] *= -1.0  # half with w < 0: the round trip must return the w >= 0 representative
    back = matrix_to_quat_wxyz(quat_wxyz_to_matrix(q))
    assert np.all(back[:, 0] >= 0.0)
    np.testing.assert_allclose(back, canonical(q), rtol=0, atol=1e-12)


def test_quat_to_matrix_is_a_rotation_and_matches_scipy():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(2)
    q = random_quats(rng, 1000)
    r = quat_wxyz_to_matrix(q)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    np.testing.assert_allclose(r, Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix(), atol=1e-12)


def test_quat_to_matrix_normalises_its_input():
    rng = np.random.default_rng(3)
    q = random_quats(rng, 10)
    np.testing.assert_allclose(quat_wxyz_to_matrix(3.7 * q), quat_wxyz_to_matrix(q), atol=1e-14)


def test_matrix_to_quat_near_180_degrees():
    # w ~ 0: Shepperd's method has to pick another component.
    axes = np.random.default_rng(4).normal(size=(100, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    q = np.column_stack([np.full(100, 1e-9), axes])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    back = matrix_to_quat_wxyz(quat_wxyz_to_matrix(q))
    np.testing.assert_allclose(back, q, atol=1e-12)


def test_zero_quaternion_is_rejected():
    with pytest.raises(InputError):
        quat_wxyz_to_matrix(np.zeros(4))
    with pytest.raises(InputError):
        Trajectory(None, np.zeros((1, 3)), np.zeros((1, 4)))


# --- the container ------------------------------------------------------------------------------------------


def test_from_matrices_and_back():
    rng = np.random.default_rng(5)
    traj = random_trajectory(rng)
    again = Trajectory.from_matrices(traj.matrices(), stamps=traj.stamps)
    assert_same_poses(traj, again, atol=1e-12)
    np.testing.assert_array_equal(again.stamps, traj.stamps)
    np.testing.assert_allclose(again.matrices(), traj.matrices(), atol=1e-12)


def test_trajectory_validates_and_freezes():
    traj = Trajectory([0.0, 1.0], np.zeros((2, 3)), [[2.0, 0, 0, 0], [0, 0, 0, -1.0]])
    assert len(traj) == 2
    np.testing.assert_array_equal(traj.orientations_quat_wxyz, [[1, 0, 0, 0], [0, 0, 0, -1]])  # sign kept
    assert not traj.positions_xyz.flags.writeable
    with pytest.raises(InputError):
        Trajectory(None, np.zeros((2, 3)), np.ones((3, 4)))
    with pytest.raises(InputError):
        Trajectory([0.0], np.zeros((2, 3)), np.ones((2, 4)))
    with pytest.raises(InputError):
        Trajectory(None, np.full((1, 3), np.nan), np.ones((1, 4)))


def test_from_matrices_rejects_non_rotations():
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, :3, :3] *= 2.0
    with pytest.raises(InputError, match=r"T_world_body\[1\]"):
        Trajectory.from_matrices(T)
    T = np.tile(np.eye(4), (1, 1, 1))
    T[0, :3, :3] = np.diag([1.0, 1.0, -1.0])  # a reflection
    with pytest.raises(InputError):
        Trajectory.from_matrices(T)


# --- round trips --------------------------------------------------------------------------------------------


def test_tum_round_trip_in_memory():
    traj = random_trajectory(np.random.default_rng(6))
    buffer = io.StringIO()
    write_tum(traj, buffer)
    again = read_tum(io.StringIO(buffer.getvalue()))
    assert_same_poses(traj, again)
    np.testing.assert_allclose(again.stamps, traj.stamps, rtol=0, atol=1e-9)
    # TUM keeps the quaternions' sign as given.
    np.testing.assert_allclose(again.orientations_quat_wxyz, traj.orientations_quat_wxyz, rtol=0, atol=1e-9)


def test_kitti_round_trip_through_a_file(tmp_path):
    traj = random_trajectory(np.random.default_rng(7), stamps=False)
    path = tmp_path / "poses.txt"
    write_kitti(traj, path)
    again = read_kitti(path)
    assert again.stamps is None
    assert_same_poses(traj, again)
    assert len(path.read_text().splitlines()[0].split()) == 12


def test_tum_round_trip_through_a_str_path(tmp_path):
    traj = random_trajectory(np.random.default_rng(8))
    path = str(tmp_path / "traj.tum")
    write_tum(traj, path)
    assert_same_poses(traj, read_tum(path))


def test_tum_needs_stamps():
    traj = random_trajectory(np.random.default_rng(9), n=3, stamps=False)
    with pytest.raises(InputError, match="stamps"):
        format_tum(traj)


def test_format_tum_layout():
    traj = Trajectory([1311868164.363181], [[1.0, -2.5, 0.0]], [[0.0, 0.0, 0.0, -1.0]])
    assert format_tum(traj) == (
        "1311868164.363181114 1.000000000 -2.500000000 0.000000000 "
        "0.000000000000 0.000000000000 -1.000000000000 0.000000000000\n"
    )
    assert (
        format_kitti(traj).split()
        == (
            "-1.000000000000 0.000000000000 0.000000000000 1.000000000 "
            "0.000000000000 -1.000000000000 0.000000000000 -2.500000000 "
            "0.000000000000 0.000000000000 1.000000000000 0.000000000"
        ).split()
    )


def test_empty_trajectory_round_trips():
    empty = Trajectory(np.empty(0), np.empty((0, 3)), np.empty((0, 4)))
    assert format_tum(empty) == ""
    assert len(read_tum(io.StringIO(""))) == 0
    assert len(read_kitti(io.StringIO("# nothing\n"))) == 0


# --- the vectorised number formatter ------------------------------------------------------------------------


def test_format_rows_matches_printf():
    rng = np.random.default_rng(10)
    values = rng.normal(size=(3000, 3)) * 10.0 ** rng.integers(-6, 10, size=(3000, 3))
    ours = format_rows(values, [9, 9, 12]).split()
    theirs = "".join(f"{a:.9f} {b:.9f} {c:.12f}\n" for a, b, c in values.tolist()).split()
    assert len(ours) == len(theirs)
    mismatches = [(a, b) for a, b in zip(ours, theirs, strict=True) if a != b]
    # Only "-0.000..." (printed without its sign) or an exact-tie last digit may differ.
    for a, b in mismatches:
        decimals = len(b.split(".")[1])
        assert b.lstrip("-") == a or abs(float(a) - float(b)) <= 1.01 * 10.0**-decimals
    assert len(mismatches) < 10


@pytest.mark.parametrize(
    ("value", "text"),
    [
        (0.0, "0.000000000"),
        (-0.0, "0.000000000"),
        (-1e-12, "0.000000000"),
        (-0.5, "-0.500000000"),
        (0.9999999999999, "1.000000000"),
        (-9999.9999999999, "-10000.000000000"),
        (123456789.25, "123456789.250000000"),
        (1e16, "10000000000000000.000000000"),  # beyond the fast path
    ],
)
def test_format_rows_edge_values(value, text):
    assert format_rows(np.array([[value, value]]), [9, 9]) == f"{text} {text}\n"


def test_format_rows_layout_of_rows_and_columns():
    values = np.array([[1.0, -2.0], [-3.0, 4.0]])
    assert format_rows(values, [9, 12]) == "1.000000000 -2.000000000000\n-3.000000000 4.000000000000\n"


# --- readers on in-memory text ------------------------------------------------------------------------------

TUM_TEXT = """\
# ground truth trajectory
# timestamp tx ty tz qx qy qz qw

1305031102.1758 1.3405 0.6266 1.6575 0.6574 0.6126 -0.2949 -0.3248
1305031102.1858 1.3303 0.6256 1.6464 0.6579 0.6161 -0.2932 -0.3189
"""


def test_read_tum_skips_comments_and_blank_lines():
    traj = read_tum(io.StringIO(TUM_TEXT))
    assert len(traj) == 2
    np.testing.assert_allclose(traj.stamps, [1305031102.1758, 1305031102.1858])
    np.testing.assert_allclose(traj.positions_xyz[1], [1.3303, 0.6256, 1.6464])
    q = np.array([-0.3248, 0.6574, 0.6126, -0.2949])  # w first
    np.testing.assert_allclose(traj.orientations_quat_wxyz[0], q / np.linalg.norm(q))


def test_read_tum_accepts_commas_and_a_bom():
    text = "\ufeff1.0,0,0,0,0,0,0,1\n2.0,1,0,0,0,0,0,1\n"
    traj = read_tum(io.StringIO(text))
    np.testing.assert_allclose(traj.positions_xyz[:, 0], [0.0, 1.0])


def test_read_tum_row_with_seven_entries():
    lines = TUM_TEXT.splitlines()
    lines += [f"1305031102.{i} 1 2 3 0 0 0 1" for i in range(6)]
    lines += ["1305031103.0 1 2 3 0 0 1"]  # line 12
    with pytest.raises(FormatError) as excinfo:
        read_tum(io.StringIO("\n".join(lines)))
    assert str(excinfo.value) == "TUM trajectory files must have 8 entries per row, line 12 has 7"


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("1 2 3 4 5 6 7 8 9", "8 entries per row, line 2 has 9"),
        ("1 2 3 x 5 6 7 8", "numbers only, line 2 has 'x'"),
        ("1 2 3 nan 0 0 0 1", "finite numbers only, line 2"),
        ("1 2 3 4 0 0 0 0", "non-zero quaternions, line 2"),
    ],
)
def test_read_tum_malformed(row, message):
    with pytest.raises(FormatError, match=message):
        read_tum(io.StringIO("0 0 0 0 0 0 0 1\n" + row + "\n"))


KITTI_TEXT = """\
1.000000e+00 9.043680e-12 2.326809e-11 5.551115e-17 9.043683e-12 1.000000e+00 2.392370e-10 3.330669e-16 2.326810e-11 2.392370e-10 9.999999e-01 -4.440892e-16
9.999978e-01 5.272628e-04 -2.066935e-03 -4.690294e-02 -5.296506e-04 9.999992e-01 -1.154865e-03 -2.839928e-02 2.066324e-03 1.155958e-03 9.999971e-01 8.586941e-01
"""  # noqa: E501  (the first two rows of KITTI 00's ground truth)


def test_read_kitti():
    traj = read_kitti(io.StringIO(KITTI_TEXT))
    assert traj.stamps is None
    np.testing.assert_allclose(traj.positions_xyz[1], [-4.690294e-02, -2.839928e-02, 8.586941e-01])
    r = quat_wxyz_to_matrix(traj.orientations_quat_wxyz[1])
    rows = np.array(KITTI_TEXT.splitlines()[1].split(), dtype=float).reshape(3, 4)
    np.testing.assert_allclose(r, rows[:, :3], atol=1e-6)


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("1 0 0 0 0 1 0 0 0 0 1", "12 entries per row, line 3 has 11"),
        ("2 0 0 0 0 1 0 0 0 0 1 0", "rotation matrix \\[R\\|t\\], line 3"),
        ("1 0 0 0 0 1 0 0 0 0 -1 0", "rotation matrix"),
    ],
)
def test_read_kitti_malformed(row, message):
    with pytest.raises(FormatError, match=message):
        read_kitti(io.StringIO(KITTI_TEXT + row + "\n"))


def test_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        read_tum(tmp_path / "absent.txt")
