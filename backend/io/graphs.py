"""Pose-graph files: g2o (SE2 / SE3:QUAT) and TORO/iSAM text (VERTEX2, EDGE2, VERTEX3, EDGE3).

Every graph is returned on SE(3): 2D graphs are lifted with z = roll = pitch = 0 and out-of-plane information
as tight as the measurement's tightest in-plane axis (see :func:`lift_planar_information`), so the whole
back-end works on one pose type. Information matrices are
returned in GTSAM's Pose3 tangent order ``[rx, ry, rz, tx, ty, tz]``. Files that carry no vertices are
initialised by chaining odometry from the lowest index (identity).
"""

from __future__ import annotations

import bz2
import gzip
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import gtsam
import numpy as np

from backend.errors import FormatError

# Where each planar axis (x, y, theta) lands in GTSAM's Pose3 tangent order [rx, ry, rz, tx, ty, tz].
_PLANAR_TO_POSE3 = np.array([3, 4, 2])
# g2o / TORO 3D order (x, y, z, rx, ry, rz) -> GTSAM order (rx, ry, rz, tx, ty, tz).
_G2O3D_TO_POSE3 = np.array([3, 4, 5, 0, 1, 2])


@dataclass(frozen=True)
class Edge:
    """A relative measurement ``T_i_j = T_world_i^-1 * T_world_j`` with its 6x6 information (GTSAM order)."""

    i: int
    j: int
    T_i_j: gtsam.Pose3
    information: np.ndarray


@dataclass
class PoseGraph:
    """A pose graph read from a file, lifted to SE(3).

    ``initial`` holds a value for every pose index (the file's vertices, else chained odometry);
    ``has_vertices`` says which of the two it was.
    """

    name: str
    planar: bool
    edges: list[Edge]
    initial: dict[int, gtsam.Pose3] = field(default_factory=dict)
    has_vertices: bool = False

    @property
    def indices(self) -> list[int]:
        return sorted(self.initial)

    def __len__(self) -> int:
        return len(self.initial)


def lift_planar_information(info_xyt: np.ndarray) -> np.ndarray:
    """Lift a 3x3 information in (x, y, theta) order to 6x6 in GTSAM Pose3 order.

    The out-of-plane axes (roll, pitch, z) get the largest eigenvalue of the planar information: as tight as
    the tightest in-plane direction. At a planar solution their residuals are exactly zero, so their weight
    only matters for conditioning; a fixed tiny sigma (1e-3) made Cholesky fail on w10000 (unit information)
    where the 2D problem itself is well conditioned.
    """
    out = np.zeros((6, 6))
    out[np.ix_(_PLANAR_TO_POSE3, _PLANAR_TO_POSE3)] = info_xyt
    tight = float(np.linalg.eigvalsh(0.5 * (info_xyt + info_xyt.T))[-1])
    for axis in (0, 1, 5):
        out[axis, axis] = tight
    return out


def planar_pose(x: float, y: float, theta: float) -> gtsam.Pose3:
    """``T_world_body`` on SE(3) for a planar pose (z = roll = pitch = 0), theta in radians."""
    return gtsam.Pose3(gtsam.Rot3.Rz(theta), np.array([x, y, 0.0]))


def _upper_triangular(values: list[float], n: int) -> np.ndarray:
    m = np.zeros((n, n))
    m[np.triu_indices(n)] = values
    return m + np.triu(m, 1).T


def _open_text(source: str | os.PathLike | TextIO) -> TextIO:
    if not isinstance(source, (str, os.PathLike)):
        return source
    path = Path(source)
    if path.suffix == ".bz2":
        return io.TextIOWrapper(bz2.open(path, "rb"))
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"))
    return open(path, encoding="utf-8")


def _floats(tokens: list[str], expected: int, tag: str, lineno: int) -> list[float]:
    if len(tokens) != expected:
        raise FormatError(f"{tag} lines must have {expected} numbers after the tag, line {lineno} has {len(tokens)}")
    try:
        values = [float(t) for t in tokens]
    except ValueError as exc:
        raise FormatError(f"line {lineno}: {tag} holds a value that is not a number ({exc})") from None
    if not all(math.isfinite(v) for v in values):
        raise FormatError(f"line {lineno}: {tag} holds a non-finite number")
    return values


def _quat_pose(x, y, z, qx, qy, qz, qw, lineno: int) -> gtsam.Pose3:
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if not 0.5 < norm < 1.5:
        raise FormatError(f"line {lineno}: quaternion norm {norm:.3g} is far from 1")
    rot = gtsam.Rot3.Quaternion(qw / norm, qx / norm, qy / norm, qz / norm)
    return gtsam.Pose3(rot, np.array([x, y, z]))


def _rpy_pose(x, y, z, roll, pitch, yaw) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Ypr(yaw, pitch, roll), np.array([x, y, z]))


def _parse_line(tag: str, rest: list[str], lineno: int, graph: PoseGraph) -> None:
    if tag in ("VERTEX_SE2", "VERTEX2"):
        v = _floats(rest, 4, tag, lineno)
        graph.initial[int(v[0])] = planar_pose(*v[1:])
        graph.planar = True
    elif tag in ("EDGE_SE2", "EDGE2"):
        v = _floats(rest, 11, tag, lineno)
        if tag == "EDGE2":  # TORO order: I11 I12 I22 I33 I13 I23
            i11, i12, i22, i33, i13, i23 = v[5:]
        else:  # g2o order: I11 I12 I13 I22 I23 I33
            i11, i12, i13, i22, i23, i33 = v[5:]
        info = np.array([[i11, i12, i13], [i12, i22, i23], [i13, i23, i33]])
        graph.edges.append(Edge(int(v[0]), int(v[1]), planar_pose(*v[2:5]), lift_planar_information(info)))
        graph.planar = True
    elif tag == "VERTEX_SE3:QUAT":
        v = _floats(rest, 8, tag, lineno)
        graph.initial[int(v[0])] = _quat_pose(*v[1:], lineno=lineno)
    elif tag == "VERTEX3":
        v = _floats(rest, 7, tag, lineno)
        graph.initial[int(v[0])] = _rpy_pose(*v[1:])
    elif tag in ("EDGE_SE3:QUAT", "EDGE3"):
        n_pose = 7 if tag == "EDGE_SE3:QUAT" else 6
        v = _floats(rest, 2 + n_pose + 21, tag, lineno)
        pose_values = v[2 : 2 + n_pose]
        if tag == "EDGE_SE3:QUAT":
            measured = _quat_pose(*pose_values, lineno=lineno)
        else:
            measured = _rpy_pose(*pose_values)
        info_file = _upper_triangular(v[2 + n_pose :], 6)
        info = info_file[np.ix_(_G2O3D_TO_POSE3, _G2O3D_TO_POSE3)]
        graph.edges.append(Edge(int(v[0]), int(v[1]), measured, info))
    # Other tags (EQUIV, FIX, landmarks, parameters) carry nothing the pose graph uses.


def read_graph(source: str | os.PathLike | TextIO, name: str | None = None) -> PoseGraph:
    """Read a g2o or TORO/iSAM pose-graph file (plain, ``.bz2`` or ``.gz``) into a :class:`PoseGraph`."""
    label = name or (Path(source).stem if isinstance(source, (str, os.PathLike)) else "graph")
    graph = PoseGraph(name=label, planar=False, edges=[])
    stream = _open_text(source)
    try:
        for lineno, line in enumerate(stream, start=1):
            tokens = line.split()
            if tokens and not tokens[0].startswith("#"):
                _parse_line(tokens[0], tokens[1:], lineno, graph)
    finally:
        if stream is not source:
            stream.close()
    if not graph.edges:
        raise FormatError(f"{label}: no edges found (expected EDGE_SE2, EDGE_SE3:QUAT, EDGE2 or EDGE3 lines)")
    graph.has_vertices = bool(graph.initial)
    _complete_initial_values(graph)
    return graph


def _complete_initial_values(graph: PoseGraph) -> None:
    """Give every pose an initial value, chaining odometry (i-1 -> i first, any known neighbour otherwise)."""
    neighbours: dict[int, list[tuple[int, gtsam.Pose3]]] = {}
    for e in graph.edges:
        # Store T_known_new for both directions so either endpoint can initialise the other.
        neighbours.setdefault(e.j, []).append((e.i, e.T_i_j))
        neighbours.setdefault(e.i, []).append((e.j, e.T_i_j.inverse()))
    indices = sorted(neighbours)
    if not graph.initial:
        graph.initial[indices[0]] = gtsam.Pose3()
    pending = [k for k in indices if k not in graph.initial]
    while pending:
        progressed = []
        for k in pending:
            known = [(abs(k - n), n, T) for n, T in neighbours[k] if n in graph.initial]
            if known:
                _, n, T_n_k = min(known, key=lambda item: item[0])
                graph.initial[k] = graph.initial[n].compose(T_n_k)
                progressed.append(k)
        if not progressed:
            raise FormatError(f"{graph.name}: poses {pending[:5]}... are not connected to the rest of the graph")
        done = set(progressed)
        pending = [k for k in pending if k not in done]


def write_g2o(
    poses: dict[int, gtsam.Pose3], edges: list[Edge], destination: str | os.PathLike | TextIO
) -> None:
    """Write ``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT`` lines (information upper-triangular, g2o order)."""
    text = format_g2o(poses, edges)
    if isinstance(destination, (str, os.PathLike)):
        Path(destination).write_text(text, encoding="utf-8")
    else:
        destination.write(text)


def _quat_pose_tokens(pose: gtsam.Pose3) -> str:
    t = pose.translation()
    q = pose.rotation().toQuaternion()
    return f"{t[0]:.9g} {t[1]:.9g} {t[2]:.9g} {q.x():.9g} {q.y():.9g} {q.z():.9g} {q.w():.9g}"


def format_g2o(poses: dict[int, gtsam.Pose3], edges: list[Edge]) -> str:
    """The g2o text for ``poses`` and ``edges`` (see :func:`write_g2o`)."""
    inverse = np.argsort(_G2O3D_TO_POSE3)
    lines = [f"VERTEX_SE3:QUAT {k} {_quat_pose_tokens(p)}" for k, p in sorted(poses.items())]
    for e in edges:
        info_g2o = e.information[np.ix_(inverse, inverse)]
        upper = " ".join(f"{v:.9g}" for v in info_g2o[np.triu_indices(6)])
        lines.append(f"EDGE_SE3:QUAT {e.i} {e.j} {_quat_pose_tokens(e.T_i_j)} {upper}")
    return "\n".join(lines) + "\n"
