"""The wire conventions of ``shared/design/CONVENTIONS.md`` as code: poses, covariances, keys.

Poses are ``T_world_body`` as ``gtsam.Pose3``; covariances are 6x6 in GTSAM's Pose3 tangent order
``[rx, ry, rz, tx, ty, tz]`` (rotation first, body frame, right perturbation). ROS order is
``[x, y, z, roll, pitch, yaw]``. Everything here is pure: no GTSAM state, no I/O.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from backend.errors import InputError

#: A quaternion further than this from unit norm is rejected rather than normalised.
QUAT_NORM_TOLERANCE = 1e-6
#: Relative asymmetry allowed in a covariance / information matrix.
SYMMETRY_TOLERANCE = 1e-9

#: Permutation taking ROS order [x, y, z, roll, pitch, yaw] to GTSAM order [rx, ry, rz, tx, ty, tz].
ROS_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])
#: Where the planar axes (x, y, theta) sit in GTSAM Pose3 order.
PLANAR_TO_GTSAM = np.array([3, 4, 2])

ROBOT_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
# 13 digits: indices up to KeyCodec.MAX_INDEX (2^40 - 1 = 1,099,511,627,775); larger ones fail in the codec.
KEY_PATTERN = re.compile(r"^([A-Za-z0-9_.-]{1,64})/(0|[1-9][0-9]{0,12})$")


# ----------------------------------------------------------------------------------------------- keys
@dataclass(frozen=True, order=True)
class PoseKey:
    """A pose key ``"<robot>/<index>"``."""

    robot: str
    index: int

    @classmethod
    def parse(cls, text: str, field: str | None = None) -> PoseKey:
        match = KEY_PATTERN.fullmatch(text) if isinstance(text, str) else None
        if match is None:
            raise InputError(
                f"pose keys look like '<robot>/<index>' with robot matching [A-Za-z0-9_.-]{{1,64}} and a "
                f"non-negative integer index, got {text!r}",
                field=field,
            )
        return cls(match.group(1), int(match.group(2)))

    def __str__(self) -> str:
        return f"{self.robot}/{self.index}"


class KeyCodec:
    """Maps ``PoseKey`` to GTSAM symbol keys: ``x`` (pose), ``v`` (velocity), ``b`` (IMU bias).

    Each robot gets a slot in order of first appearance; the symbol index packs ``slot << 40 | index``, so
    keys stay GTSAM ``Symbol``s (readable in GTSAM's own printouts) for up to 65,536 robots and 2^40 poses each.
    """

    INDEX_BITS = 40
    MAX_INDEX = (1 << INDEX_BITS) - 1
    MAX_ROBOTS = 1 << 16

    def __init__(self) -> None:
        self._slots: dict[str, int] = {}
        self._robots: list[str] = []

    def slot(self, robot: str) -> int:
        slot = self._slots.get(robot)
        if slot is None:
            if len(self._robots) >= self.MAX_ROBOTS:
                raise InputError(f"a session holds at most {self.MAX_ROBOTS} robots")
            slot = len(self._robots)
            self._slots[robot] = slot
            self._robots.append(robot)
        return slot

    def _symbol(self, char: str, key: PoseKey) -> int:
        if key.index > self.MAX_INDEX:
            raise InputError(f"pose index {key.index} exceeds the maximum {self.MAX_INDEX}")
        return gtsam.symbol(char, (self.slot(key.robot) << self.INDEX_BITS) | key.index)

    def pose(self, key: PoseKey) -> int:
        return self._symbol("x", key)

    def velocity(self, key: PoseKey) -> int:
        return self._symbol("v", key)

    def bias(self, key: PoseKey) -> int:
        return self._symbol("b", key)

    def decode(self, gtsam_key: int) -> tuple[str, PoseKey]:
        """``(kind, PoseKey)`` for a GTSAM key this codec produced; ``kind`` is ``x``, ``v`` or ``b``."""
        symbol = gtsam.Symbol(gtsam_key)
        packed = symbol.index()
        robot = self._robots[packed >> self.INDEX_BITS]
        return chr(symbol.chr()), PoseKey(robot, packed & self.MAX_INDEX)


# ---------------------------------------------------------------------------------------------- poses
def pose_from_t_q(t_xyz: Sequence[float], q_wxyz: Sequence[float], field: str | None = None) -> gtsam.Pose3:
    """``T_world_body`` from a translation (m) and a unit quaternion ``[w, x, y, z]``."""
    t = _finite_vector(t_xyz, 3, f"{field}.t" if field else "t")
    q = _finite_vector(q_wxyz, 4, f"{field}.q_wxyz" if field else "q_wxyz")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
        raise InputError(
            f"q_wxyz must be a unit quaternion (norm within {QUAT_NORM_TOLERANCE:g} of 1), its norm is {norm:.9g}",
            field=f"{field}.q_wxyz" if field else "q_wxyz",
        )
    q = q / norm
    return gtsam.Pose3(gtsam.Rot3.Quaternion(q[0], q[1], q[2], q[3]), t)


def pose_from_checked(t_xyz: Sequence[float], q_wxyz: Sequence[float]) -> gtsam.Pose3:
    """As :func:`pose_from_t_q` for 3 + 4 numbers already known to be finite (the hot path of validation)."""
    w, x, y, z = q_wxyz
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
        raise InputError(
            f"q_wxyz must be a unit quaternion (norm within {QUAT_NORM_TOLERANCE:g} of 1), its norm is {norm:.9g}",
            field="q_wxyz",
        )
    return gtsam.Pose3(gtsam.Rot3.Quaternion(w / norm, x / norm, y / norm, z / norm), np.asarray(t_xyz, dtype=float))


def pose_from_planar(x: float, y: float, theta: float, field: str | None = None) -> gtsam.Pose3:
    """``T_world_body`` lifted from a planar pose: z = roll = pitch = 0, theta in radians."""
    values = _finite_vector((x, y, theta), 3, field or "pose")
    return gtsam.Pose3(gtsam.Rot3.Rz(values[2]), np.array([values[0], values[1], 0.0]))


def pose_to_t_q(pose: gtsam.Pose3) -> tuple[list[float], list[float]]:
    """``(t, q_wxyz)`` of a pose, quaternion with w >= 0."""
    q = pose.rotation().toQuaternion()
    quat = [q.w(), q.x(), q.y(), q.z()]
    if quat[0] < 0:
        quat = [-v for v in quat]
    return pose.translation().tolist(), quat


# ------------------------------------------------------------------------------------------ covariance
def check_spd(matrix: np.ndarray, what: str, field: str | None) -> np.ndarray:
    """Return ``matrix`` symmetrised after checking it is finite, symmetric and positive definite."""
    if not np.all(np.isfinite(matrix)):
        raise InputError(f"{what} holds a non-finite number", field=field)
    scale = max(float(np.max(np.abs(matrix))), np.finfo(float).tiny)
    asymmetry = float(np.max(np.abs(matrix - matrix.T))) / scale
    if asymmetry > SYMMETRY_TOLERANCE:
        raise InputError(
            f"{what} must be symmetric within {SYMMETRY_TOLERANCE:g} relative, asymmetry is {asymmetry:.3g}",
            field=field,
        )
    sym = 0.5 * (matrix + matrix.T)
    try:
        np.linalg.cholesky(sym)
    except np.linalg.LinAlgError:
        eig = float(np.linalg.eigvalsh(sym)[0])
        raise InputError(
            f"{what} must be positive definite, its smallest eigenvalue is {eig:.3g}", field=field
        ) from None
    return sym


def as_square(values: Sequence, n: int, what: str, field: str | None) -> np.ndarray:
    """An ``n x n`` array from nested rows or a flat row-major list of ``n*n`` numbers."""
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be {n}x{n} numbers (nested rows or {n * n} row-major)", field=field) from None
    if arr.shape == (n * n,):
        arr = arr.reshape(n, n)
    if arr.shape != (n, n):
        raise InputError(
            f"{what} must be {n}x{n} (nested rows or {n * n} row-major numbers), got shape {arr.shape}", field=field
        )
    return arr


def ros_to_gtsam(cov_ros: np.ndarray) -> np.ndarray:
    """Permute a 6x6 matrix from ROS order [x, y, z, roll, pitch, yaw] to GTSAM order [rx, ry, rz, tx, ty, tz]."""
    return cov_ros[np.ix_(ROS_TO_GTSAM, ROS_TO_GTSAM)]


def gtsam_to_ros(cov: np.ndarray) -> np.ndarray:
    """Inverse of :func:`ros_to_gtsam`."""
    inverse = np.argsort(ROS_TO_GTSAM)
    return cov[np.ix_(inverse, inverse)]


def lift_planar_covariance(cov_xyt: np.ndarray) -> np.ndarray:
    """A 3x3 covariance in (x, y, theta) order lifted to 6x6 GTSAM order.

    Roll, pitch and z get the smallest eigenvalue of the planar covariance: as certain as the most certain
    in-plane direction (the same rule as :func:`backend.io.graphs.lift_planar_information`).
    """
    out = np.zeros((6, 6))
    out[np.ix_(PLANAR_TO_GTSAM, PLANAR_TO_GTSAM)] = cov_xyt
    tight = float(np.linalg.eigvalsh(0.5 * (cov_xyt + cov_xyt.T))[0])
    for axis in (0, 1, 5):
        out[axis, axis] = tight
    return out


def _finite_vector(values: Sequence[float], n: int, field: str) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"expected {n} numbers", field=field) from None
    if arr.shape != (n,):
        raise InputError(f"expected {n} numbers, got shape {arr.shape}", field=field)
    if not np.all(np.isfinite(arr)):
        raise InputError("expected finite numbers", field=field)
    return arr
