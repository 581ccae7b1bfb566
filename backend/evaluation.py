"""Trajectory accuracy metrics: absolute trajectory error (ATE) and relative pose error (RPE).

Pure numpy, no I/O. The definitions follow evo (``evo_ape ... -a`` / ``-as`` with the ``translation_part``
relation; ``evo_rpe`` with consecutive pairs) and the TUM RGB-D benchmark; the tests check the numbers against
evo.
Poses are ``T_world_body``; lengths are in metres, angles in degrees unless a name says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from backend.errors import InputError
from backend.io.trajectory import Trajectory, matrix_to_quat_wxyz, quat_wxyz_to_matrix

__all__ = [
    "Alignment",
    "AteResult",
    "ErrorStats",
    "RpeResult",
    "associate_by_stamp",
    "ate",
    "rpe",
    "umeyama_alignment",
]

AlignMode = Literal["se3", "sim3", "none"]
DeltaUnit = Literal["frames", "m"]
_ALIGN_MODES = ("se3", "sim3", "none")
_DELTA_UNITS = ("frames", "m")


# -----------------------------------------------------------------------------------------------------------
# Alignment
# -----------------------------------------------------------------------------------------------------------


def umeyama_alignment(x: np.ndarray, y: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity ``y ~ s R x + t`` between matched points (Umeyama, IEEE PAMI 1991).

    ``x``, ``y``: (m, N) points (m = 3 for positions, in metres). Returns ``R`` (m, m) with det +1, ``t`` (m,)
    and ``s`` (1.0 unless ``with_scale``). Same algorithm and SVD sign handling as evo's
    ``geometry.umeyama_alignment``. Raises InputError for mismatched shapes or degenerate (e.g. collinear)
    points.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or x.shape != y.shape:
        raise InputError(
            f"point sets must both be (m, N) arrays of the same shape, got {x.shape} and {y.shape}"
        )
    m, n = x.shape
    mean_x, mean_y = x.mean(axis=1), y.mean(axis=1)
    x_centred, y_centred = x - mean_x[:, None], y - mean_y[:, None]
    sigma_x = np.sum(x_centred**2) / n  # variance of x, eq. 36
    cov_xy = y_centred @ x_centred.T / n  # eq. 38
    u, d, vt = np.linalg.svd(cov_xy)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < m - 1:
        raise InputError("degenerate point configuration (collinear or too few points): cannot align")
    s_mat = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s_mat[m - 1, m - 1] = -1.0  # a rotation, not a reflection (eq. 43)
    rotation = u @ s_mat @ vt  # eq. 40
    scale = float(np.trace(np.diag(d) @ s_mat) / sigma_x) if with_scale else 1.0  # eq. 42
    translation = mean_y - scale * rotation @ mean_x  # eq. 41
    return rotation, translation, scale


@dataclass(frozen=True, eq=False)
class Alignment:
    """The similarity applied to an estimate: ``p -> scale * rotation @ p + translation`` (metres).

    Orientations are rotated by ``rotation``: ``T_world_body -> S @ T_world_body`` for the Sim(3) ``S``.
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float = 1.0

    @classmethod
    def identity(cls) -> Alignment:
        return cls(np.eye(3), np.zeros(3), 1.0)

    def then(self, other: Alignment) -> Alignment:
        """The alignment that applies ``self`` first, then ``other``."""
        return Alignment(
            other.rotation @ self.rotation,
            other.scale * other.rotation @ self.translation + other.translation,
            other.scale * self.scale,
        )

    def apply(self, traj: Trajectory) -> Trajectory:
        """``traj`` moved by this alignment (stamps kept)."""
        positions = self.scale * traj.positions_xyz @ self.rotation.T + self.translation
        q_align = matrix_to_quat_wxyz(self.rotation)
        return Trajectory(traj.stamps, positions, _quat_multiply(q_align, traj.orientations_quat_wxyz))


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of (..., 4) ``[w, x, y, z]`` quaternions (broadcasting)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _origin_alignment(estimate: Trajectory, reference: Trajectory) -> Alignment:
    """The rigid motion taking the estimate's first pose onto the reference's (evo's ``align_origin``)."""
    rot_est = quat_wxyz_to_matrix(estimate.orientations_quat_wxyz[0])
    rot_ref = quat_wxyz_to_matrix(reference.orientations_quat_wxyz[0])
    rotation = rot_ref @ rot_est.T
    translation = reference.positions_xyz[0] - rotation @ estimate.positions_xyz[0]
    return Alignment(rotation, translation, 1.0)


def _alignment(estimate: Trajectory, reference: Trajectory, align: str, align_origin: bool) -> Alignment:
    """Umeyama alignment per ``align`` (on positions), then, if asked, origin alignment on top (as evo)."""
    if align not in _ALIGN_MODES:
        raise InputError(f"align must be one of {', '.join(_ALIGN_MODES)}, got {align!r}", field="align")
    _check_same_length(estimate, reference)
    alignment = Alignment.identity()
    if align != "none":
        alignment = Alignment(
            *umeyama_alignment(
                estimate.positions_xyz.T, reference.positions_xyz.T, with_scale=align == "sim3"
            )
        )
    if align_origin:
        alignment = alignment.then(_origin_alignment(alignment.apply(estimate), reference))
    return alignment


def _check_same_length(estimate: Trajectory, reference: Trajectory) -> None:
    if len(estimate) != len(reference):
        raise InputError(
            f"estimate and reference must have the same number of poses, got {len(estimate)} and "
            f"{len(reference)} (associate them by stamp first)"
        )
    if len(estimate) == 0:
        raise InputError("trajectories must not be empty")


# -----------------------------------------------------------------------------------------------------------
# Association
# -----------------------------------------------------------------------------------------------------------


def _take(traj: Trajectory, indices: np.ndarray) -> Trajectory:
    stamps = None if traj.stamps is None else traj.stamps[indices]
    return Trajectory(stamps, traj.positions_xyz[indices], traj.orientations_quat_wxyz[indices])


def associate_by_stamp(
    estimate: Trajectory, reference: Trajectory, max_diff: float = 0.01
) -> tuple[Trajectory, Trajectory]:
    """Pair poses by nearest stamp, ``|dt| <= max_diff`` seconds; returns ``(estimate, reference)`` matched.

    As evo's ``sync.associate_trajectories``: each pose of the trajectory with fewer poses takes the pose of
    the other with the nearest stamp (the earlier one on a tie), if within ``max_diff``; pairs follow the
    shorter trajectory's order. Pairs are unique: should two poses take the same partner, only the closer
    keeps it (evo would keep both; that needs stamps closer than ``2 * max_diff``). Raises InputError without
    stamps or without any match.
    """
    if estimate.stamps is None or reference.stamps is None:
        raise InputError("association by stamp needs stamps on both trajectories", field="stamps")
    if not max_diff >= 0.0:
        raise InputError(
            f"max_diff must be a non-negative number of seconds, got {max_diff}", field="max_diff"
        )
    est_shorter = len(estimate) <= len(reference)  # on a tie the estimate leads, as in evo_ape / evo_rpe
    short, long_ = (estimate, reference) if est_shorter else (reference, estimate)
    short_ids, long_ids = _nearest_stamps(short.stamps, long_.stamps, max_diff)
    if short_ids.size == 0:
        raise InputError(f"no stamps of the estimate and the reference are within {max_diff} s of each other")
    short_matched, long_matched = _take(short, short_ids), _take(long_, long_ids)
    return (short_matched, long_matched) if est_shorter else (long_matched, short_matched)


def _nearest_stamps(
    stamps_short: np.ndarray, stamps_long: np.ndarray, max_diff: float
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (short, long): for each short stamp the nearest long one within ``max_diff``, unique."""
    if stamps_long.size == 0:
        return np.empty(0, dtype=np.intp), np.empty(0, dtype=np.intp)
    order = np.argsort(stamps_long, kind="stable")
    sorted_long = stamps_long[order]
    upper = np.searchsorted(sorted_long, stamps_short, side="right")
    lower = upper - 1
    diff_upper = np.where(
        upper < sorted_long.size, sorted_long[np.minimum(upper, sorted_long.size - 1)], np.inf
    )
    diff_upper = diff_upper - stamps_short
    diff_lower = np.where(lower >= 0, stamps_short - sorted_long[np.maximum(lower, 0)], np.inf)
    take_upper = diff_upper < diff_lower
    best = np.where(take_upper, upper, lower)
    diff = np.where(take_upper, diff_upper, diff_lower)
    short_ids = np.flatnonzero(diff <= max_diff)
    long_ids = order[best[short_ids]]
    # Unique partners: among short poses sharing a partner keep the closest (the first on ties).
    by_closeness = np.lexsort((short_ids, diff[short_ids]))
    _, first = np.unique(long_ids[by_closeness], return_index=True)
    keep = np.sort(by_closeness[first])
    return short_ids[keep], long_ids[keep]


# -----------------------------------------------------------------------------------------------------------
# Statistics and results
# -----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ErrorStats:
    """Summary of non-negative errors, in their unit. ``std`` is the population standard deviation."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float

    @classmethod
    def of(cls, errors: np.ndarray) -> ErrorStats:
        squared = errors**2
        return cls(
            rmse=float(np.sqrt(np.mean(squared))),
            mean=float(np.mean(errors)),
            median=float(np.median(errors)),
            std=float(np.std(errors)),
            min=float(np.min(errors)),
            max=float(np.max(errors)),
            sse=float(np.sum(squared)),
        )


@dataclass(frozen=True, eq=False)
class AteResult:
    """Absolute trajectory error: per pose, the distance between aligned estimated and reference positions.

    Statistics and ``errors`` (N,) are in metres; ``alignment`` is what was applied to the estimate.
    """

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    alignment: Alignment
    errors: np.ndarray

    @property
    def stats(self) -> ErrorStats:
        return ErrorStats(self.rmse, self.mean, self.median, self.std, self.min, self.max, self.sse)


@dataclass(frozen=True, eq=False)
class RpeResult:
    """Relative pose error over index pairs ``pairs`` (K, 2) of the estimate.

    ``translation`` / ``translation_errors`` (K,) in metres, ``rotation_deg`` / ``rotation_errors_deg``
    (K,) in degrees; ``alignment`` is what was applied to the estimate before pairing.
    """

    translation: ErrorStats
    rotation_deg: ErrorStats
    translation_errors: np.ndarray
    rotation_errors_deg: np.ndarray
    pairs: np.ndarray
    alignment: Alignment


# -----------------------------------------------------------------------------------------------------------
# Metrics
# -----------------------------------------------------------------------------------------------------------


def ate(
    estimate: Trajectory, reference: Trajectory, align: AlignMode = "se3", align_origin: bool = False
) -> AteResult:
    """Absolute trajectory error (translation part) of ``estimate`` against ``reference``, in metres.

    ``align``: ``"se3"`` (rigid Umeyama on positions, ``evo_ape -a``), ``"sim3"`` (with scale, ``-as``) or
    ``"none"``; ``align_origin`` then also moves the first estimated pose onto the first reference pose
    (``--align_origin``). Poses are compared index by index: use :func:`associate_by_stamp` first if needed.
    Raises InputError for trajectories of different lengths or a degenerate alignment.
    """
    alignment = _alignment(estimate, reference, align, align_origin)
    aligned = alignment.scale * estimate.positions_xyz @ alignment.rotation.T + alignment.translation
    errors = np.linalg.norm(aligned - reference.positions_xyz, axis=1)
    stats = ErrorStats.of(errors)
    return AteResult(**vars(stats), alignment=alignment, errors=errors)


def rpe(
    estimate: Trajectory,
    reference: Trajectory,
    delta: float = 1,
    delta_unit: DeltaUnit = "frames",
    align: AlignMode = "none",
    align_origin: bool = False,
) -> RpeResult:
    """Relative pose error over consecutive pairs ``(i, j)`` of the estimate, as ``evo_rpe``.

    With P the (aligned) estimate and Q the reference, ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``; the translation
    error is ``|trans(E)|`` in metres, the rotation error the angle of ``rot(E)`` in degrees. Pairs are
    ``delta`` frames apart (``delta_unit="frames"``) or start a new pair once the estimate has travelled
    ``delta`` metres (``"m"``). Alignment (as in :func:`ate`) only matters with scale (``"sim3"``) or for
    ``"m"``.
    """
    alignment = _alignment(estimate, reference, align, align_origin)
    aligned = alignment.apply(estimate)
    pairs = _pairs(aligned, delta, delta_unit)
    t_err, r_err = _relative_errors(aligned.matrices(), reference.matrices(), pairs)
    return RpeResult(ErrorStats.of(t_err), ErrorStats.of(r_err), t_err, r_err, pairs, alignment)


def _pairs(traj: Trajectory, delta: float, delta_unit: str) -> np.ndarray:
    """Consecutive index pairs (K, 2): every ``delta`` frames, or whenever ``delta`` metres were travelled."""
    if delta_unit not in _DELTA_UNITS:
        raise InputError(
            f"delta_unit must be one of {', '.join(_DELTA_UNITS)}, got {delta_unit!r}", field="delta_unit"
        )
    if delta_unit == "frames":
        if not float(delta).is_integer() or delta < 1:
            raise InputError(f"delta must be a positive whole number of frames, got {delta}", field="delta")
        ids = np.arange(0, len(traj), int(delta))
    else:
        if not delta > 0.0:
            raise InputError(f"delta must be a positive distance in metres, got {delta}", field="delta")
        ids = _ids_every_distance(traj.positions_xyz, float(delta))
    if ids.size < 2:
        raise InputError(f"no pose pairs {delta} {delta_unit} apart in a trajectory of {len(traj)} poses")
    return np.column_stack([ids[:-1], ids[1:]])


def _ids_every_distance(positions: np.ndarray, delta_m: float) -> np.ndarray:
    """Indices where the path length since the previous index first reaches ``delta_m`` (from index 0)."""
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1).tolist()
    ids, travelled = [0], 0.0
    for i, step in enumerate(steps, start=1):  # sequential on purpose: the sum restarts at every index
        travelled += step
        if travelled >= delta_m:
            ids.append(i)
            travelled = 0.0
    return np.asarray(ids)


def _relative_errors(P: np.ndarray, Q: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (deg) of ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` for (N, 4, 4) poses."""
    i, j = pairs[:, 0], pairs[:, 1]
    rel_p = _relative(P[i], P[j])
    rel_q = _relative(Q[i], Q[j])
    err = _relative(rel_q, rel_p)
    rot = err[:, :3, :3]
    # The angle from 2 sin(theta) = |vee(R - R^T)| and 2 cos(theta) = trace(R) - 1: accurate at any angle.
    sin2 = np.stack(
        [rot[:, 2, 1] - rot[:, 1, 2], rot[:, 0, 2] - rot[:, 2, 0], rot[:, 1, 0] - rot[:, 0, 1]], axis=1
    )
    cos2 = np.trace(rot, axis1=1, axis2=2) - 1.0
    angle = np.degrees(np.arctan2(np.linalg.norm(sin2, axis=1), cos2))
    return np.linalg.norm(err[:, :3, 3], axis=1), angle


def _relative(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A^-1 B`` for batches of rigid (K, 4, 4) transforms."""
    rot_a_t = np.swapaxes(A[:, :3, :3], 1, 2)
    out = np.zeros_like(B)
    out[:, :3, :3] = rot_a_t @ B[:, :3, :3]
    out[:, :3, 3] = np.einsum("kij,kj->ki", rot_a_t, B[:, :3, 3] - A[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out
