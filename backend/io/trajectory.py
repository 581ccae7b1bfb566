"""Trajectories of ``T_world_body`` poses and their TUM / KITTI text formats.

A :class:`Trajectory` holds N poses as positions (metres) and unit quaternions (``w`` first), with optional
stamps (float seconds). The file formats follow the TUM RGB-D benchmark (``stamp tx ty tz qx qy qz qw``,
quaternion xyzw in the file) and the KITTI odometry benchmark (12 numbers per row: row-major 3x4 ``[R|t]``).

Writers print fixed-point numbers: stamps and translations to 9 decimals (nanoseconds, nanometres), rotation
entries and quaternion components to 12 decimals. The ``format_*`` variants are vectorised so that serving a
long trajectory over HTTP costs a few milliseconds.
"""

from __future__ import annotations

import io
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TextIO

import numpy as np

from backend.errors import FormatError, InputError

__all__ = [
    "Trajectory",
    "format_kitti",
    "format_tum",
    "matrix_to_quat_wxyz",
    "quat_wxyz_to_matrix",
    "read_kitti",
    "read_tum",
    "write_kitti",
    "write_tum",
]

PathOrStream = str | os.PathLike[str] | TextIO

_STAMP_DECIMALS = 9  # nanoseconds
_TRANSLATION_DECIMALS = 9  # nanometres
_ROTATION_DECIMALS = 12  # quaternion components and rotation-matrix entries
_ROTATION_TOL = 1e-3  # max |R^T R - I| entry accepted for a rotation read from a matrix
_BOTTOM_ROW_TOL = 1e-9


# -----------------------------------------------------------------------------------------------------------
# Rotations
# -----------------------------------------------------------------------------------------------------------


def quat_wxyz_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) ``[w, x, y, z]``; inputs are normalised first.

    Raises InputError for a zero or non-finite quaternion.
    """
    q = np.asarray(q_wxyz, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise InputError(f"quaternions must have shape (..., 4), got {q.shape}")
    out = np.empty(q.shape[:-1] + (9,))
    _write_rotation_entries(q, out)
    return out.reshape(q.shape[:-1] + (3, 3))


def _write_rotation_entries(q_wxyz: np.ndarray, out: np.ndarray) -> None:
    """Write the 9 row-major rotation-matrix entries of quaternions (..., 4) into ``out[..., 0:9]``."""
    norm_sq = np.einsum("...i,...i->...", q_wxyz, q_wxyz)
    if not np.all(np.isfinite(norm_sq)) or np.any(norm_sq < 1e-24):
        raise InputError("quaternions must be finite and non-zero")
    w, x, y, z = np.moveaxis(q_wxyz, -1, 0)
    s = 2.0 / norm_sq  # normalises on the fly
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    entries = (
        (1 - (yy + zz), xy - wz, xz + wy),
        (xy + wz, 1 - (xx + zz), yz - wx),
        (xz - wy, yz + wx, 1 - (xx + yy)),
    )
    for i, row in enumerate(entries):
        for j, value in enumerate(row):
            out[..., 3 * i + j] = value


def matrix_to_quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) ``[w, x, y, z]`` with ``w >= 0`` from rotation matrices (..., 3, 3).

    Shepperd's method: of the four expressions for q_i * q, the one with the largest |q_i| is the best
    conditioned. A slightly non-orthonormal matrix (as printed with few digits in files) gives a nearby
    rotation, with an error of the order of its defect.
    """
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise InputError(f"rotation matrices must have shape (..., 3, 3), got {r.shape}")
    m00, m01, m02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    m10, m11, m12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    m20, m21, m22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    # Row i of this symmetric matrix is 4 q_i q, in the order (w, x, y, z).
    outer = np.stack(
        [
            np.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], axis=-1),
            np.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], axis=-1),
            np.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], axis=-1),
            np.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], axis=-1),
        ],
        axis=-2,
    )
    best = np.argmax(np.diagonal(outer, axis1=-2, axis2=-1), axis=-1)
    q = np.take_along_axis(outer, best[..., None, None], axis=-2)[..., 0, :]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return _canonical_sign(q)


def _canonical_sign(q_wxyz: np.ndarray) -> np.ndarray:
    """Flip quaternions so that ``w >= 0`` (q and -q are the same rotation)."""
    return np.where(q_wxyz[..., :1] < 0.0, -q_wxyz, q_wxyz)


def _rotation_defect(rotation: np.ndarray) -> np.ndarray:
    """Per matrix: max |R^T R - I| entry, or inf when det(R) <= 0. Shape (...,)."""
    gram = np.swapaxes(rotation, -1, -2) @ rotation
    defect = np.abs(gram - np.eye(3)).max(axis=(-2, -1))
    return np.where(np.linalg.det(rotation) > 0.0, defect, np.inf)


# -----------------------------------------------------------------------------------------------------------
# Trajectory
# -----------------------------------------------------------------------------------------------------------


def _frozen_array(value: object, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)  # a copy, so freezing it never touches the caller's array
    if arr.ndim != len(shape) or any(w is not None and g != w for g, w in zip(arr.shape, shape, strict=True)):
        wanted = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise InputError(f"{name} must have shape {wanted}, got {arr.shape}", field=name)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite", field=name)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class Trajectory:
    """N poses ``T_world_body``.

    ``stamps``: (N,) seconds, or None (KITTI files carry none); ``positions_xyz``: (N, 3) metres;
    ``orientations_quat_wxyz``: (N, 4) quaternions, ``w`` first, normalised on construction (sign kept).
    Arrays are copied and made read-only.
    """

    stamps: np.ndarray | None
    positions_xyz: np.ndarray
    orientations_quat_wxyz: np.ndarray

    def __post_init__(self) -> None:
        positions = _frozen_array(self.positions_xyz, (None, 3), "positions_xyz")
        quats = np.array(_frozen_array(self.orientations_quat_wxyz, (None, 4), "orientations_quat_wxyz"))
        if len(quats) != len(positions):
            raise InputError(
                f"orientations_quat_wxyz has {len(quats)} rows but positions_xyz has {len(positions)}",
                field="orientations_quat_wxyz",
            )
        norms = np.linalg.norm(quats, axis=1, keepdims=True)
        if np.any(norms < 1e-12):
            raise InputError("orientations_quat_wxyz must be non-zero", field="orientations_quat_wxyz")
        quats /= norms
        quats.flags.writeable = False
        object.__setattr__(self, "positions_xyz", positions)
        object.__setattr__(self, "orientations_quat_wxyz", quats)
        if self.stamps is not None:
            stamps = _frozen_array(self.stamps, (len(positions),), "stamps")
            object.__setattr__(self, "stamps", stamps)

    @classmethod
    def from_matrices(cls, T_world_body: np.ndarray, stamps: np.ndarray | None = None) -> Trajectory:
        """Build from (N, 4, 4) homogeneous matrices (translation in metres).

        Raises InputError unless the bottom rows are ``[0, 0, 0, 1]`` and the rotation blocks are proper
        rotations within 1e-3 (a slightly non-orthonormal block is replaced by a rotation next to it).
        """
        T = np.asarray(T_world_body, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise InputError(f"T_world_body must have shape (N, 4, 4), got {T.shape}", field="T_world_body")
        if not np.all(np.isfinite(T)):
            raise InputError("T_world_body must be finite", field="T_world_body")
        if np.any(np.abs(T[:, 3, :] - [0.0, 0.0, 0.0, 1.0]) > _BOTTOM_ROW_TOL):
            raise InputError("T_world_body bottom rows must be [0, 0, 0, 1]", field="T_world_body")
        bad = np.flatnonzero(_rotation_defect(T[:, :3, :3]) > _ROTATION_TOL)
        if bad.size:
            raise InputError(
                f"T_world_body[{bad[0]}] does not hold a proper rotation (tolerance {_ROTATION_TOL})",
                field=f"T_world_body[{bad[0]}]",
            )
        return cls(stamps, T[:, :3, 3], matrix_to_quat_wxyz(T[:, :3, :3]))

    def matrices(self) -> np.ndarray:
        """The poses as (N, 4, 4) homogeneous ``T_world_body`` matrices (translation in metres)."""
        T = np.zeros((len(self), 4, 4))
        T[:, :3, :3] = quat_wxyz_to_matrix(self.orientations_quat_wxyz)
        T[:, :3, 3] = self.positions_xyz
        T[:, 3, 3] = 1.0
        return T

    def __len__(self) -> int:
        return int(self.positions_xyz.shape[0])


# -----------------------------------------------------------------------------------------------------------
# Reading
# -----------------------------------------------------------------------------------------------------------


def _read_text(source: PathOrStream) -> str:
    if isinstance(source, (str, os.PathLike)):
        try:
            with open(source, encoding="utf-8-sig") as f:
                return f.read()
        except OSError as e:
            raise InputError(f"cannot read trajectory file {os.fspath(source)!r}: {e.strerror}") from e
    if hasattr(source, "read"):
        text = source.read()
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        return text.removeprefix("\ufeff")
    raise InputError(f"expected a path or a text stream, got {type(source).__name__}")


def _data_lines(text: str) -> list[tuple[int, list[str]]]:
    """(1-based line number, fields) of each data line: ``#`` starts a comment, blanks or commas separate."""
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split("#", 1)[0].replace(",", " ").split()
        if fields:
            rows.append((number, fields))
    return rows


def _parse_rows(text: str, n_cols: int, fmt: str) -> np.ndarray:
    """Parse rows of ``n_cols`` finite numbers into an (N, n_cols) array; FormatError names a bad line.

    numpy's C parser reads well-formed text; anything it rejects is re-read line by line to explain why.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data"
            values = np.loadtxt(io.StringIO(text), dtype=np.float64, comments="#", ndmin=2)
    except ValueError:
        values = None
    if values is not None and values.size == 0:
        return np.empty((0, n_cols))
    if values is not None and values.shape[1] == n_cols and np.all(np.isfinite(values)):
        return values
    rows = _data_lines(text)
    for number, fields in rows:
        if len(fields) != n_cols:
            raise FormatError(
                f"{fmt} trajectory files must have {n_cols} entries per row, line {number} has {len(fields)}"
            )
        for field in fields:
            try:
                value = float(field)
            except ValueError:
                raise FormatError(
                    f"{fmt} trajectory files hold numbers only, line {number} has {field!r}"
                ) from None
            if not np.isfinite(value):
                raise FormatError(
                    f"{fmt} trajectory files hold finite numbers only, line {number} has {field!r}"
                )
    return np.array([fields for _, fields in rows], dtype=np.float64).reshape(-1, n_cols)


def _line_number(text: str, row: int) -> int:
    """The 1-based line number of data row ``row`` (for error messages)."""
    return _data_lines(text)[row][0]


def read_tum(source: PathOrStream) -> Trajectory:
    """Read a TUM RGB-D trajectory (``stamp tx ty tz qx qy qz qw`` per row; seconds, metres; ``#`` comments).

    Raises FormatError for rows without 8 numbers or with a zero quaternion, InputError if unreadable.
    """
    text = _read_text(source)
    values = _parse_rows(text, 8, "TUM")
    quat_xyzw = values[:, 4:8]
    zero = np.flatnonzero(np.linalg.norm(quat_xyzw, axis=1) < 1e-12)
    if zero.size:
        number = _line_number(text, zero[0])
        raise FormatError(f"TUM trajectory files need non-zero quaternions, line {number} has a zero one")
    return Trajectory(values[:, 0], values[:, 1:4], quat_xyzw[:, [3, 0, 1, 2]])


def read_kitti(source: PathOrStream) -> Trajectory:
    """Read a KITTI odometry trajectory (12 numbers a row: row-major 3x4 ``[R|t]``, metres). Stamps are None.

    Raises FormatError for rows without 12 numbers or whose rotation block is not a rotation within 1e-3.
    """
    text = _read_text(source)
    rt = _parse_rows(text, 12, "KITTI").reshape(-1, 3, 4)
    bad = np.flatnonzero(_rotation_defect(rt[:, :, :3]) > _ROTATION_TOL)
    if bad.size:
        number = _line_number(text, bad[0])
        raise FormatError(f"KITTI trajectory rows must hold a rotation matrix [R|t], line {number} does not")
    return Trajectory(None, rt[:, :, 3], matrix_to_quat_wxyz(rt[:, :, :3]))


# -----------------------------------------------------------------------------------------------------------
# Writing
# -----------------------------------------------------------------------------------------------------------

def _format_rows(values: np.ndarray, decimals: Sequence[int]) -> str:
    """Format an (N, M) float array as space-separated fixed-point rows, column j with ``decimals[j]`` digits.

    Plain printf (about 15 ms for 10,000 TUM rows here). Values that print as zero are set to exactly 0.0
    first, so files never read "-0.000..."; every other value is printed as given."""
    half_ulp = 0.5 * 10.0 ** -np.asarray(decimals, dtype=float)
    cleaned = np.where(np.abs(values) < half_ulp, 0.0, values)
    row = " ".join(f"%.{d}f" for d in decimals) + "\n"
    return "".join(row % tuple(r) for r in cleaned.tolist())


def format_tum(traj: Trajectory) -> str:
    """The trajectory in TUM layout (``stamp tx ty tz qx qy qz qw`` lines). InputError if it has no stamps."""
    if traj.stamps is None:
        raise InputError("TUM output needs stamps, and this trajectory has none", field="stamps")
    q = traj.orientations_quat_wxyz
    values = np.column_stack([traj.stamps, traj.positions_xyz, q[:, 1:4], q[:, :1]])
    decimals = [_STAMP_DECIMALS] + [_TRANSLATION_DECIMALS] * 3 + [_ROTATION_DECIMALS] * 4
    return _format_rows(values, decimals)


def format_kitti(traj: Trajectory) -> str:
    """The trajectory in KITTI layout (row-major 3x4 ``[R|t]`` per line, metres); stamps are dropped."""
    rt = np.empty((len(traj), 3, 4))
    rt[:, :, :3] = quat_wxyz_to_matrix(traj.orientations_quat_wxyz)
    rt[:, :, 3] = traj.positions_xyz
    decimals = ([_ROTATION_DECIMALS] * 3 + [_TRANSLATION_DECIMALS]) * 3
    return _format_rows(rt.reshape(-1, 12), decimals)


def _write_text(text: str, destination: PathOrStream) -> None:
    if isinstance(destination, (str, os.PathLike)):
        try:
            with open(destination, "w", encoding="utf-8", newline="\n") as f:
                f.write(text)
        except OSError as e:
            raise InputError(f"cannot write trajectory file {os.fspath(destination)!r}: {e.strerror}") from e
    elif hasattr(destination, "write"):
        destination.write(text)
    else:
        raise InputError(f"expected a path or a text stream, got {type(destination).__name__}")


def write_tum(traj: Trajectory, destination: PathOrStream) -> None:
    """Write ``traj`` in TUM layout to a path or text stream (see :func:`format_tum`)."""
    _write_text(format_tum(traj), destination)


def write_kitti(traj: Trajectory, destination: PathOrStream) -> None:
    """Write ``traj`` in KITTI layout to a path or text stream (see :func:`format_kitti`)."""
    _write_text(format_kitti(traj), destination)
