"""Streaming a recorded pose graph: the factor stream, the reference batch solution, the scores.

The stream is in wire format (the dicts a client POSTs), one batch per pose in index order: the batch that adds
pose ``k`` carries every edge whose later endpoint is ``k``. The edge joining ``k`` to ``k-1`` (else the first edge
to an earlier pose) is the ``between`` that creates ``k`` and comes first; every other edge is a
``loop_closure`` candidate. Poses of a 2D graph also get a planarity prior (see :func:`planarity_prior`).
The same stream feeds an in-process :class:`~backend.session.Session` and the HTTP client, so both replay
identically.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import gtsam
import numpy as np

from backend.conventions import PoseKey, pose_to_t_q
from backend.io.graphs import Edge, PoseGraph
from backend.validation import parse_factors

#: Standard deviation (rad, m) of the prior that anchors the first pose of a replayed graph.
ANCHOR_SIGMA = 1e-4



def wire_pose(pose: gtsam.Pose3) -> dict:
    t, q = pose_to_t_q(pose)
    return {"t": t, "q_wxyz": q}


def key_of(robot: str, index: int) -> str:
    return f"{robot}/{index}"


@dataclass(frozen=True)
class StreamBatch:
    """The factors that add one pose; ``edges`` are the graph edges they carry (for scoring)."""

    index: int
    factors: list[dict]
    edges: list[Edge]


def graph_stream(graph: PoseGraph, robot: str = "r", with_ids: bool = True) -> Iterator[StreamBatch]:
    """The time-ordered factor stream of ``graph`` (see module docstring)."""
    by_later: dict[int, list[tuple[int, Edge]]] = {}
    for n, edge in enumerate(graph.edges):
        by_later.setdefault(max(edge.i, edge.j), []).append((n, edge))
    indices = graph.indices
    first = indices[0]
    for k in indices:
        factors: list[dict] = []
        if k == first:
            factors.append({
                "type": "prior", "key": key_of(robot, k), "pose": wire_pose(graph.initial[k]),
                "sigmas": [ANCHOR_SIGMA] * 6, **({"id": "prior"} if with_ids else {}),
            })
        edges = by_later.get(k, [])
        creator = _creator(k, edges)
        # The edge that creates pose k goes first: the batch's other factors may need the pose to exist.
        edges.sort(key=lambda item: item[0] != creator)
        for n, edge in edges:
            kind = "between" if n == creator else "loop_closure"
            factor = {
                "type": kind, "from": key_of(robot, edge.i), "to": key_of(robot, edge.j),
                "measured": wire_pose(edge.T_i_j), "information": edge.information.tolist(),
            }
            if with_ids:
                factor["id"] = f"e{n}"
            factors.append(factor)
        if graph.planar and creator is not None:
            factors.append(planarity_prior(key_of(robot, k), edges[0][1], f"planar{k}" if with_ids else None))
        yield StreamBatch(k, factors, [e for _, e in edges])


#: In-plane sigmas of a planarity prior: "infinite", so it says nothing about x, y and heading.
PLANAR_FREE_SIGMA = 1e6


def planarity_prior(key: str, creator: Edge, factor_id: str | None) -> dict:
    """A prior on roll, pitch and z only, for a pose of a 2D graph lifted to SE(3).

    Relative factors alone leave the out-of-plane block of a lifted 2D graph nearly singular at scale (measured on
    w10000 at pose 4110: a tz direction with eigenvalue 7e-10 against a largest diagonal of 1e8, which makes
    iSAM2's Cholesky throw where Pose2 streams on). A planar robot knows its roll, pitch and z are zero, and this
    prior says so: at any planar solution its residual is exactly zero, so the graph's own error is unchanged.
    Its out-of-plane sigma is the creating edge's (as tight as that edge's tightest in-plane direction).
    """
    sigma = float(1.0 / np.sqrt(creator.information[0, 0]))
    factor = {"type": "prior", "key": key, "pose": {"t": [0.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]},
              "sigmas": [sigma, sigma, PLANAR_FREE_SIGMA, PLANAR_FREE_SIGMA, PLANAR_FREE_SIGMA, sigma]}
    if factor_id is not None:
        factor["id"] = factor_id
    return factor


def _creator(k: int, edges: list[tuple[int, Edge]]) -> int | None:
    """Which edge creates pose ``k``: the one to ``k-1`` if any, else the first one to an earlier pose."""
    fallback = None
    for n, edge in edges:
        other = edge.i if edge.j == k else edge.j
        if other == k - 1:
            return n
        if fallback is None and other < k:
            fallback = n
    return fallback


def dataset_graph(graph: PoseGraph, key: Callable[[int], int]) -> gtsam.NonlinearFactorGraph:
    """The graph's own Gaussian factors (no robust kernels) plus the replay's anchor prior, on ``key(i)``."""
    factors = gtsam.NonlinearFactorGraph()
    first = graph.indices[0]
    factors.add(gtsam.PriorFactorPose3(key(first), graph.initial[first],
                                       gtsam.noiseModel.Isotropic.Sigma(6, ANCHOR_SIGMA)))
    cache: dict[bytes, gtsam.noiseModel.Base] = {}
    for e in graph.edges:
        raw = e.information.tobytes()
        noise = cache.get(raw)
        if noise is None:
            noise = cache[raw] = gtsam.noiseModel.Gaussian.Information(e.information)
        factors.add(gtsam.BetweenFactorPose3(key(e.i), key(e.j), e.T_i_j, noise))
    return factors


def initial_values(graph: PoseGraph, key: Callable[[int], int]) -> gtsam.Values:
    values = gtsam.Values()
    for i, pose in graph.initial.items():
        values.insert(key(i), pose)
    return values


@dataclass(frozen=True)
class BatchSolution:
    values: gtsam.Values
    error: float
    seconds: float
    iterations: int


def batch_lm(graph: PoseGraph, key: Callable[[int], int] = lambda i: gtsam.symbol("x", i)) -> BatchSolution:
    """Levenberg-Marquardt on the dataset graph from the file's initial values (or chained odometry)."""
    import time

    factors = dataset_graph(graph, key)
    start = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(factors, initial_values(graph, key),
                                                  gtsam.LevenbergMarquardtParams())
    values = optimizer.optimize()
    return BatchSolution(values, factors.error(values), time.perf_counter() - start, optimizer.iterations())


def session_values(session, graph: PoseGraph, robot: str) -> gtsam.Values:
    """The session's estimate of ``graph``'s poses, keyed like :func:`dataset_graph` with ``session.codec``."""
    estimate = session.estimate()
    values = gtsam.Values()
    for i in graph.indices:
        gkey = session.codec.pose(PoseKey(robot, i))
        values.insert(gkey, estimate.atPose3(gkey))
    return values


@dataclass
class ReplayReport:
    """What ``posegraphd replay`` writes as its JSON summary. Errors are the dataset graph's own (Gaussian)."""

    dataset: str
    poses: int
    factors: int
    stream_s: float
    refine_s: float
    final_error: float
    stream_error: float
    batch_lm_error: float
    error_ratio: float
    ate_rmse_m: float | None = None
    through: str = "in-process"
    factorization: str | None = None


def graph_error(graph: PoseGraph, poses: dict[int, gtsam.Pose3]) -> float:
    """The dataset graph's own (Gaussian) error at estimated ``poses`` (by graph index)."""
    key = lambda i: gtsam.symbol("x", i)  # noqa: E731
    values = gtsam.Values()
    for i, pose in poses.items():
        values.insert(key(i), pose)
    return dataset_graph(graph, key).error(values)


def score(graph: PoseGraph, poses: dict[int, gtsam.Pose3], ground_truth: dict[int, gtsam.Pose3] | None
          ) -> tuple[float, float, float | None]:
    """``(error, batch_lm_error, ate_rmse_m)`` of estimated ``poses`` (by graph index) on ``graph``."""
    from backend.evaluation import ate
    from backend.io.trajectory import Trajectory

    error = graph_error(graph, poses)
    lm_error = batch_lm(graph).error
    ate_rmse = None
    if ground_truth:
        common = [i for i in sorted(poses) if i in ground_truth]
        est = Trajectory.from_matrices(np.array([poses[i].matrix() for i in common]))
        ref = Trajectory.from_matrices(np.array([ground_truth[i].matrix() for i in common]))
        ate_rmse = ate(est, ref, align="se3").rmse
    return error, lm_error, ate_rmse


def replay_in_process(graph: PoseGraph, session, robot: str = "r", refine: bool = True,
                      progress: Callable[[int], None] | None = None,
                      ground_truth: dict[int, gtsam.Pose3] | None = None) -> ReplayReport:
    """Stream ``graph`` into ``session`` one pose at a time, refine, and score the result."""
    import time

    start = time.perf_counter()
    n_factors = 0
    for batch in graph_stream(graph, robot):
        session.apply(parse_factors(batch.factors))
        n_factors += len(batch.factors)
        if progress is not None:
            progress(1)
    stream_s = time.perf_counter() - start
    key = lambda i: session.codec.pose(PoseKey(robot, i))  # noqa: E731
    stream_error = dataset_graph(graph, key).error(session.estimate())
    start = time.perf_counter()
    if refine:
        session.refine()
    refine_s = time.perf_counter() - start
    estimate = session.estimate()
    poses = {i: estimate.atPose3(key(i)) for i in graph.indices}
    error, lm_error, ate_rmse = score(graph, poses, ground_truth)
    return ReplayReport(graph.name, len(graph), n_factors, stream_s, refine_s, error, stream_error, lm_error,
                        error / lm_error, ate_rmse, "in-process", session.factorization)
