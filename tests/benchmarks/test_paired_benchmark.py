"""benchmarks/paired.py on a small synthetic graph: both arms stream the same labelled stream, each with its own
configuration, and the figures are the rounds' own ratios."""

from __future__ import annotations

import json
import statistics

from tests.benchmarks.helpers import load_benchmark, square_g2o

paired = load_benchmark("paired")


def test_each_arm_runs_its_own_configuration_and_the_figure_is_the_median_of_the_rounds(tmp_path):
    graph_file, out = tmp_path / "square.g2o", tmp_path / "paired.json"
    square_g2o(graph_file)
    a, b = {}, {"relinearize_skip": 1, "verifier_config": {"gate_probability": 0.5}}
    session = paired._session(str(graph_file), b)
    assert session.config.relinearize_skip == 1 and session.verifier.config.gate_probability == 0.5
    assert paired.main(["--dataset", str(graph_file), "--outliers", "8", "--a", json.dumps(a), "--b", json.dumps(b),
                        "--rounds", "2", "--json", str(out)]) == 0
    row = json.loads(out.read_text())
    assert row["false_closures"] == 8 and len(row["rounds"]) == 2
    for k, r in enumerate(row["rounds"]):
        assert row["b_over_a"][k] == round(r["b"]["stream_s"] / r["a"]["stream_s"], 3)
        assert r["a"] == {**row["rounds"][0]["a"], "stream_s": r["a"]["stream_s"],
                          "stream_cpu_s": r["a"]["stream_cpu_s"]}  # the same decisions every round
    assert row["median_b_over_a"] == statistics.median(row["b_over_a"])
    first = row["rounds"][0]
    assert first["a"]["accepted_true"] > 0  # not vacuous: A accepted the square's closures
    # B gates at the median of χ²(6): it accepts fewer true closures than A, so the arms ran different verifiers
    assert first["b"]["accepted_true"] < first["a"]["accepted_true"]


def test_interleaved_arms_decide_as_they_do_alone(tmp_path):
    """``--interleave``: the two sessions take each batch in turn, and each decides as it does streamed alone (a
    session's state is its own); every arm's time is its own applies'."""
    graph_file = tmp_path / "square.g2o"
    square_g2o(graph_file)
    a, b = {}, {"verifier_config": {"gate_probability": 0.5}}
    alone = paired.run(str(graph_file), "random", 8, 1, a, b, rounds=1)
    mixed = paired.run(str(graph_file), "random", 8, 1, a, b, rounds=1, interleave=True)
    assert mixed["interleaved"] and not alone["interleaved"]
    for arm in ("a", "b"):
        counts = {k: v for k, v in mixed["rounds"][0][arm].items() if k.startswith("accepted")}
        assert counts == {k: v for k, v in alone["rounds"][0][arm].items() if k.startswith("accepted")}
        assert mixed["rounds"][0][arm]["stream_s"] > 0
    assert mixed["rounds"][0]["b"]["accepted_true"] < mixed["rounds"][0]["a"]["accepted_true"]
