"""benchmarks/verifier.py on a pose-graph file: the row's counts and its ``--decisions`` log agree (a small
synthetic graph written as g2o, no shared datasets)."""

from __future__ import annotations

import json
from pathlib import Path

import gtsam
import numpy as np
import pytest

from backend.io.graphs import Edge, write_g2o
from tests.benchmarks.helpers import load_benchmark

SIGMAS = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05])  # rad, m
LAP = 20  # poses per lap of the square

load_benchmark("outliers")
load_benchmark("report")
bench = load_benchmark("verifier")


def _square_g2o(path: Path, laps: int = 3, seed: int = 0) -> None:
    """Laps of a 5 m square (one pose a metre, noisy odometry) with a closure from every other pose of a lap to
    the pose a lap before."""
    rng = np.random.default_rng(seed)
    poses = [gtsam.Pose3()]
    for k in range(1, laps * LAP):
        turn = gtsam.Rot3.Rz(np.pi / 2 if k % 5 == 0 else 0.0)
        poses.append(poses[-1].compose(gtsam.Pose3(turn, np.array([1.0, 0.0, 0.0]))))
    info = np.diag(1 / SIGMAS**2)

    def edge(i: int, j: int) -> Edge:
        return Edge(i, j, poses[i].between(poses[j]).compose(gtsam.Pose3.Expmap(rng.normal(size=6) * SIGMAS)), info)

    edges = [edge(k - 1, k) for k in range(1, len(poses))]
    edges += [edge(k - LAP, k) for k in range(LAP, len(poses), 2)]
    write_g2o(dict(enumerate(poses)), edges, path)


def test_decision_log_agrees_with_the_row(tmp_path):
    graph_file, log_file = tmp_path / "square.g2o", tmp_path / "decisions.jsonl"
    _square_g2o(graph_file)
    row = bench.run(str(graph_file), "random", 8, seed=1, decisions=log_file)
    log = [json.loads(line) for line in log_file.read_text().splitlines()]
    assert row["true_closures"] == 20 and row["false_closures"] == 8
    assert {e["dataset"] for e in log} == {str(graph_file)} and {e["policy"] for e in log} == {"random"}
    last = {e["id"]: e for e in log}  # each closure's latest decision
    assert sum(e["label"] == "false" for e in last.values()) == 8  # every false closure was judged
    assert sum(e["label"] == "true" for e in last.values()) == 20
    for e in last.values():
        assert e["final"] == e["status"], e  # the log's last word is the closure's status at the end
        assert e["reason"]
    for label, key in (("true", "accepted_true"), ("false", "accepted_false")):
        assert sum(e["label"] == label and e["final"] == "accepted" for e in last.values()) == row[key]
    assert row["accepted_true"] > 0  # not vacuous: the verifier accepted the square's closures
    # the process's CPU time of each stream: about its wall time on one thread (a threaded GTSAM build may use more)
    for kind in ("stream_cpu_s", "stream_cpu_s_no_verifier"):
        assert 0 < row[kind] <= 4 * row[kind.replace("_cpu", "")] + 0.05, row
    # the ratio of the unrounded times (rounded to the millisecond in the row)
    assert row["cpu_ratio"] == pytest.approx(row["stream_cpu_s"] / row["stream_cpu_s_no_verifier"], rel=0.05)

    bench.run(str(graph_file), "random", 8, seed=1, decisions=log_file)  # a second row appends
    assert len(log_file.read_text().splitlines()) == 2 * len(log)
