"""Trajectories as the wire formats: JSON, TUM, KITTI and g2o. Pure functions of what the session host sends.

A host's trajectory is ``{"version", "robots": {robot: (indices (N,), rows (N, 12), stamps (N,))}}`` where a
row is ``T_world_body`` as the rotation matrix row-major then the translation (metres), and a stamp is NaN
when the client sent none.
"""

from __future__ import annotations

from collections.abc import Iterable

import gtsam
import numpy as np
from pydantic import TypeAdapter

from backend.errors import InputError
from backend.factors.specs import PoseIn, PoseUncertainty
from backend.io.graphs import Edge, format_g2o
from backend.io.trajectory import Trajectory, format_kitti, format_tum, matrix_to_quat_wxyz

RobotArrays = tuple[np.ndarray, np.ndarray, np.ndarray]
_POSE = TypeAdapter(PoseIn)
_UNCERTAINTY_FIELDS = ("covariance", "covariance_ros", "sigmas", "information")


def _quaternions(rows: np.ndarray) -> np.ndarray:
    if len(rows) == 0:
        return np.zeros((0, 4))
    return matrix_to_quat_wxyz(np.asarray(rows[:, :9]).reshape(-1, 3, 3))


def trajectory_json(session: str, data: dict) -> dict:
    """The JSON body of ``GET .../trajectory``, columnar per robot (row n of every array is one pose):
    ``{"indices": (N,), "t": (N, 3) metres, "q_wxyz": (N, 4), "stamps": (N,) seconds or null}``.

    The arrays stay numpy arrays; :func:`api.responses.dumps` writes them natively (NaN stamps as null)."""
    robots = {}
    imu = data.get("imu", {})
    for robot, (indices, rows, stamps) in data["robots"].items():
        rows = np.asarray(rows, dtype=float).reshape(-1, 12)
        robots[robot] = {
            "indices": np.asarray(indices, dtype=np.int64),
            "t": np.ascontiguousarray(rows[:, 9:12]),
            "q_wxyz": _quaternions(rows),
            "stamps": np.asarray(stamps, dtype=float),
        }
        if robot in imu:  # (N, 3) m/s and (N, 6) [ax, ay, az, gx, gy, gz]; NaN rows become null
            velocities, biases = imu[robot]
            robots[robot]["velocity"] = _rows_or_null(velocities)
            robots[robot]["bias"] = _rows_or_null(biases)
    return {"session": session, "version": data["version"], "robots": robots}


def _rows_or_null(array: np.ndarray) -> list:
    array = np.asarray(array, dtype=float)
    return [None if np.isnan(row[0]) else row.tolist() for row in array]


def single_robot(data: dict, robot: str | None) -> tuple[str, RobotArrays] | None:
    """The one robot a TUM/KITTI file is about: ``robot`` if given, else the session's only robot."""
    robots = data["robots"]
    if robot is not None:
        return robot, robots[robot]
    if not robots:
        return None
    if len(robots) > 1:
        raise InputError(
            f"this session has {len(robots)} robots ({', '.join(sorted(robots)[:5])}...); TUM and KITTI "
            "files hold one trajectory, choose it with ?robot=", field="robot")
    name = next(iter(robots))
    return name, robots[name]


def _trajectory(arrays: RobotArrays) -> Trajectory:
    indices, rows, stamps = arrays
    rows = np.asarray(rows, dtype=float).reshape(-1, 12)
    stamps = np.asarray(stamps, dtype=float)
    # TUM rows need a time: a pose without a stamp gets its index (seconds), documented in the API.
    filled = np.where(np.isnan(stamps), np.asarray(indices, dtype=float), stamps)
    return Trajectory(filled, rows[:, 9:12], _quaternions(rows))


def trajectory_tum(arrays: RobotArrays | None) -> str:
    """TUM lines ``stamp tx ty tz qx qy qz qw``; poses without a stamp use their index as the stamp."""
    if arrays is None or len(arrays[0]) == 0:
        return ""
    return format_tum(_trajectory(arrays))


def trajectory_kitti(arrays: RobotArrays | None) -> str:
    """KITTI lines: row-major 3x4 ``[R|t]`` (metres), in index order; stamps are dropped."""
    if arrays is None or len(arrays[0]) == 0:
        return ""
    return format_kitti(_trajectory(arrays))


def _pose3(row: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(np.asarray(row[:9], dtype=float).reshape(3, 3)), np.asarray(row[9:12]))


def trajectory_g2o(data: dict, factor_dicts: Iterable[dict], robot: str | None = None) -> str:
    """g2o text: ``VERTEX_SE3:QUAT`` per pose, ``EDGE_SE3:QUAT`` per active between / accepted closure.

    Vertex ids are positions in the (robot, index)-sorted list of poses; a header of ``# key <id>
    <robot>/<index>`` comment lines maps them back. Information matrices are the factors' own (robust kernels,
    priors, position and IMU factors have no g2o counterpart and are left out). With ``robot``, only that
    robot's poses and the edges between them.
    """
    robots = data["robots"]
    names = sorted(robots) if robot is None else [robot]
    ids: dict[str, int] = {}
    poses: dict[int, gtsam.Pose3] = {}
    header = []
    for name in names:
        indices, rows, _ = robots[name]
        rows = np.asarray(rows).reshape(-1, 12)
        for i, row in zip(np.asarray(indices).tolist(), rows, strict=True):
            vertex = len(ids)
            key = f"{name}/{i}"
            ids[key] = vertex
            poses[vertex] = _pose3(row)
            header.append(f"# key {vertex} {key}")
    edges = []
    information: dict[str, np.ndarray] = {}  # streams repeat a few uncertainties thousands of times
    for factor in factor_dicts:
        if factor.get("type") not in ("between", "loop_closure"):
            continue
        i, j = ids.get(factor["from"]), ids.get(factor["to"])
        if i is None or j is None:
            continue  # another robot's (with ?robot=), or a pose newer than the trajectory read
        uncertainty = {k: factor[k] for k in _UNCERTAINTY_FIELDS if k in factor}
        memo = repr(uncertainty)
        info = information.get(memo)
        if info is None:  # the backend's own model decides what the uncertainty means (planar lift...)
            info = information[memo] = np.asarray(PoseUncertainty(**uncertainty).noise_model.information())
        edges.append(Edge(i, j, _POSE.validate_python(factor["measured"]).to_gtsam(), info))
    if not poses:
        return ""
    return "\n".join(header) + "\n" + format_g2o(poses, edges)
