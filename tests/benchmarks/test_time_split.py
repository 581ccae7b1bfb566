"""benchmarks/time_split.py on a small synthetic graph (no shared datasets): the parts add up to the stream."""

from __future__ import annotations

from backend.session import Session
from tests.benchmarks.helpers import load_benchmark, square_g2o

bench = load_benchmark("time_split")


def test_the_parts_of_each_stream_add_up_to_its_time(tmp_path):
    graph_file = tmp_path / "square.g2o"
    square_g2o(graph_file)
    wrapped = ("_isam_update", "_reseed", "_resolve", "refine", "pose_estimate")
    originals = {name: getattr(Session, name) for name in wrapped}
    row = bench.run(str(graph_file), "random", 8, seed=1)
    assert {name: getattr(Session, name) for name in originals} == originals  # the class is restored
    for stream in ("plain", "verifying"):
        split = row[stream]
        parts = split["parts"]
        assert parts["batch updates"]["calls"] == row["batches"]  # one update a batch, one pose each: no settling
        assert parts["estimate reads"]["calls"] >= row["batches"]  # each batch answers with its latest pose
        inside = sum(p["s"] for p in parts.values())
        assert inside <= split["stream_s"] + 5e-3 and split["rest_s"] >= -5e-3
        assert split["refine_s"] > 0  # the solve at the end is timed apart, outside the stream
    assert row["plain"]["parts"]["review updates"]["calls"] == 0  # the default verifier never changes its mind
    assert row["verifying"]["parts"]["estimate reads"]["calls"] > row["plain"]["parts"]["estimate reads"]["calls"]
    assert "| the rest |" in bench.table(row)
