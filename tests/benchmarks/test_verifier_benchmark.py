"""benchmarks/verifier.py on a pose-graph file: the row's counts and its ``--decisions`` log agree (a small
synthetic graph written as g2o, no shared datasets)."""

from __future__ import annotations

import json

import numpy as np

from tests.benchmarks.helpers import load_benchmark, square_g2o

bench = load_benchmark("verifier")


def test_decision_log_agrees_with_the_row(tmp_path):
    graph_file, log_file = tmp_path / "square.g2o", tmp_path / "decisions.jsonl"
    square_g2o(graph_file)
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
    # the ratio of the unrounded times: within what rounding each time to the millisecond (and the ratio to three
    # decimals) allows (the plain stream on the square takes a few ms, where a fixed 5 % did not hold)
    a, b = row["stream_cpu_s"], row["stream_cpu_s_no_verifier"]
    assert (a - 5e-4) / (b + 5e-4) - 5e-4 <= row["cpu_ratio"] <= (a + 5e-4) / max(b - 5e-4, 1e-9) + 5e-4, row

    bench.run(str(graph_file), "random", 8, seed=1, decisions=log_file)  # a second row appends
    assert len(log_file.read_text().splitlines()) == 2 * len(log)


def test_the_row_lists_each_pair_of_streams_ratio(tmp_path):
    """With ``repeat`` pairs of streams, ``time_ratio`` is the ratio of the medians and ``time_ratios`` each pair's
    own ratio, in the order run."""
    graph_file = tmp_path / "square.g2o"
    square_g2o(graph_file)
    row = bench.run(str(graph_file), "random", 8, seed=1, repeat=3)
    assert len(row["time_ratios"]) == 3 and all(r > 0 for r in row["time_ratios"])
    assert min(row["time_ratios"]) <= row["time_ratio"] * 1.01 and row["time_ratio"] <= max(row["time_ratios"]) * 1.01


def test_the_row_lists_each_solve_from_dead_reckoning(tmp_path, monkeypatch):
    """``resolve_log``: a verifier that asks for a solve after its 12th review gets one, logged with its reason and
    batch; the square's estimate is its solution already, so the session does not keep it."""
    graph_file = tmp_path / "square.g2o"
    square_g2o(graph_file)
    asked = bench.ConsistencyVerifier.resolve_reason

    def resolve_reason(self):
        reason = asked(self)
        return "asked in the test" if reason is None and self._reviews == 12 else reason

    monkeypatch.setattr(bench.ConsistencyVerifier, "resolve_reason", resolve_reason)
    row = bench.run(str(graph_file), "random", 8, seed=1)
    assert row["resolves"] == len(row["resolve_log"]) == 1
    (solve,) = row["resolve_log"]
    assert solve["reason"] == "asked in the test" and solve["batch"] == 12
    assert solve["kept"] is False and solve["solved_error"] >= 0.5 * solve["error"]


def test_the_row_names_its_decisions_and_its_environment(tmp_path):
    """Two runs of one row have the same decision hash and another seed another; the row names the packages and
    the CPU its floats depend on."""
    graph_file = tmp_path / "square.g2o"
    square_g2o(graph_file)
    a, b, c = (bench.run(str(graph_file), "random", 8, seed=seed) for seed in (1, 1, 2))
    assert a["decision_hash"] == b["decision_hash"] != c["decision_hash"]
    assert len(a["decision_hash"]) == 12
    env = a["environment"]
    assert env["numpy"] == np.__version__ and env["gtsam"].startswith("4.") and env["cpu"] and env["blas"]
