"""``posegraphd replay GRAPH --server URL``: the replay stream sent through the HTTP API with the client."""

from __future__ import annotations

import time
from collections.abc import Callable

import gtsam
import numpy as np

from backend.io.graphs import PoseGraph
from backend.replay import ReplayReport, graph_error, graph_stream, score
from frontends.client import PosegraphClient


def trajectory_poses(columns: dict) -> dict[int, gtsam.Pose3]:
    """Poses by index from one robot of the JSON trajectory (columnar ``indices``, ``t``, ``q_wxyz``)."""
    poses = {}
    for index, t, q in zip(columns["indices"], columns["t"], columns["q_wxyz"], strict=True):
        poses[int(index)] = gtsam.Pose3(gtsam.Rot3.Quaternion(*q), np.asarray(t, dtype=float))
    return poses


def replay_over_http(graph: PoseGraph, server: str, token: str | None, session: str, robot: str = "r",
                     refine: bool = True, progress: Callable[[int], None] | None = None,
                     ground_truth: dict[int, gtsam.Pose3] | None = None
                     ) -> tuple[ReplayReport, dict[int, gtsam.Pose3]]:
    """Stream ``graph`` into ``session`` on ``server`` one pose per request, refine, fetch and score."""
    with PosegraphClient(server, token=token) as client:
        client.create_session(session, exist_ok=True)
        start = time.perf_counter()
        n_factors = 0
        for batch in graph_stream(graph, robot):
            client.post_factors(session, batch.factors)
            n_factors += len(batch.factors)
            if progress is not None:
                progress(1)
        stream_s = time.perf_counter() - start
        stream_poses = trajectory_poses(client.trajectory(session, robot=robot)["robots"][robot])
        start = time.perf_counter()
        if refine:
            client.refine(session)
        refine_s = time.perf_counter() - start
        poses = trajectory_poses(client.trajectory(session, robot=robot)["robots"][robot])
        info = client.session(session)
    stream_error = graph_error(graph, stream_poses)
    error, lm_error, ate_rmse = score(graph, poses, ground_truth)
    report = ReplayReport(graph.name, len(graph), n_factors, stream_s, refine_s, error, stream_error, lm_error,
                          error / lm_error, ate_rmse, f"http {server}", info.get("factorization"))
    return report, poses
