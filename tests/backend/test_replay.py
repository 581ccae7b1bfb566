"""Replaying recorded pose graphs (``backend/replay.py``) through a session."""

from __future__ import annotations

import io

import gtsam
import numpy as np
import pytest

from backend import catalogue
from backend.conventions import PoseKey
from backend.factors.specs import BetweenFactor, LoopClosureFactor, PriorFactor
from backend.io.graphs import read_graph
from backend.replay import (
    ANCHOR_SIGMA,
    PLANAR_FREE_SIGMA,
    batch_lm,
    dataset_graph,
    graph_stream,
    parse_factors,
    planarity_prior,
    session_values,
)
from backend.session import Session

# Poses 0..4 on a line; 0->1, 1->2 odometry; 3 is created by the backwards edge 3->2 to its predecessor although
# the loop 3->0 comes first in the file; 4 has no edge to 3, so the first of its edges to an earlier pose (4->1,
# before 2->4 in the file) creates it.
TINY = """\
VERTEX_SE2 0 0 0 0
VERTEX_SE2 1 1 0 0
VERTEX_SE2 2 2 0 0
VERTEX_SE2 3 3 0 0
VERTEX_SE2 4 4 0 0.1
EDGE_SE2 0 1 1 0 0 100 0 0 100 0 400
EDGE_SE2 1 2 1 0 0 100 0 0 100 0 400
EDGE_SE2 3 0 -3 0 0 50 0 0 50 0 200
EDGE_SE2 3 2 -1 0 0 100 0 0 100 0 400
EDGE_SE2 4 1 -3 0 -0.1 50 0 0 50 0 200
EDGE_SE2 2 4 2 0 0.1 100 0 0 100 0 400
"""


def tiny_graph():
    return read_graph(io.StringIO(TINY), name="tiny")


def catalogue_graph(name: str):
    entry = catalogue.entry(name)
    if not entry.available():
        pytest.skip(f"catalogue dataset {name!r} is not on this machine")
    return catalogue.load_graph(name)


def test_graph_stream_one_batch_per_pose_prior_first():
    graph = tiny_graph()
    batches = list(graph_stream(graph, robot="t"))
    assert [b.index for b in batches] == [0, 1, 2, 3, 4]
    first = batches[0].factors
    assert [f["type"] for f in first] == ["prior"]
    assert first[0]["key"] == "t/0" and first[0]["sigmas"] == [ANCHOR_SIGMA] * 6 and first[0]["id"] == "prior"
    # A 2D graph: every created pose also gets a planarity prior, last in its batch.
    for b in batches[1:]:
        planar = b.factors[-1]
        assert planar["type"] == "prior" and planar["key"] == f"t/{b.index}" and planar["id"] == f"planar{b.index}"
        assert planar["sigmas"][2:5] == [PLANAR_FREE_SIGMA] * 3 and planar["sigmas"][0] == planar["sigmas"][5]
    kinds = [[(f["type"], f["from"], f["to"], f["id"]) for f in b.factors[:-1]] for b in batches[1:]]
    assert kinds == [
        [("between", "t/0", "t/1", "e0")],
        [("between", "t/1", "t/2", "e1")],
        [("between", "t/3", "t/2", "e3"), ("loop_closure", "t/3", "t/0", "e2")],  # the creator goes first
        [("between", "t/4", "t/1", "e4"), ("loop_closure", "t/2", "t/4", "e5")],
    ]
    # Each batch carries exactly the edges whose later endpoint is its pose.
    for b in batches:
        assert all(max(e.i, e.j) == b.index for e in b.edges)
    assert sum(len(b.edges) for b in batches) == len(graph.edges)
    # Measurements and information go out unchanged.
    lc = batches[3].factors[1]
    assert lc["information"] == graph.edges[2].information.tolist()
    specs = parse_factors(batches[3].factors)
    assert isinstance(specs[0], BetweenFactor) and isinstance(specs[1], LoopClosureFactor)
    assert specs[1].T_from_to.equals(graph.edges[2].T_i_j, 1e-12)
    assert isinstance(parse_factors(first)[0], PriorFactor)


def test_planarity_prior_is_silent_on_planar_poses_and_pins_the_out_of_plane_ones():
    graph = tiny_graph()
    spec = parse_factors([planarity_prior("t/1", graph.edges[0], None)])[0]
    factor = gtsam.PriorFactorPose3(gtsam.symbol("x", 1), spec.T_world_body, spec.noise_model)
    rng = np.random.default_rng(3)
    for _ in range(20):
        x, y, theta = rng.uniform(-100, 100), rng.uniform(-100, 100), rng.uniform(-np.pi, np.pi)
        values = gtsam.Values()
        values.insert(gtsam.symbol("x", 1), gtsam.Pose3(gtsam.Rot3.Rz(theta), np.array([x, y, 0.0])))
        assert factor.error(values) < 1e-7  # planar: nothing to say
        tilted = gtsam.Values()
        tilted.insert(gtsam.symbol("x", 1), gtsam.Pose3(gtsam.Rot3.Ypr(theta, 0.05, 0.0), np.array([x, y, 0.5])))
        assert factor.error(tilted) > 1e-4 * factor.error(values) + 1e-3  # out of plane: penalised


def test_graph_stream_without_ids():
    batches = list(graph_stream(tiny_graph(), with_ids=False))
    assert all("id" not in f for b in batches for f in b.factors)
    assert batches[1].factors[0]["from"] == "r/0"


def test_tiny_stream_through_a_session_reaches_the_batch_solution():
    graph = tiny_graph()
    s = Session()
    for b in graph_stream(graph):
        result = s.apply(parse_factors(b.factors))
        assert all(r.status in ("applied", "accepted") for r in result.factors)
    # anchor + every edge + one planarity prior per created pose (4)
    assert s.num_poses == 5 and s.num_factors == 1 + len(graph.edges) + 4
    assert [d.id for d in s.decisions] == ["e2", "e5"]
    s.refine()
    key = lambda i: s.codec.pose(PoseKey("r", i))  # noqa: E731
    ours = dataset_graph(graph, key).error(session_values(s, graph, "r"))
    reference = batch_lm(graph)
    assert ours == pytest.approx(reference.error, rel=1e-3, abs=1e-9)
    for i in graph.indices:
        ref = reference.values.atPose3(gtsam.symbol("x", i))
        assert s.pose(PoseKey("r", i)).equals(ref, 1e-3)  # the session has Cauchy on its loops


def test_dataset_graph_anchors_the_first_pose_and_keeps_every_edge():
    graph = tiny_graph()
    factors = dataset_graph(graph, lambda i: gtsam.symbol("x", i))
    assert factors.size() == 1 + len(graph.edges)
    anchor = factors.at(0)
    assert isinstance(anchor, gtsam.PriorFactorPose3)
    np.testing.assert_allclose(np.sqrt(np.diag(anchor.noiseModel().covariance())), ANCHOR_SIGMA, rtol=1e-12)
    for n, e in enumerate(graph.edges, start=1):
        f = factors.at(n)
        assert list(f.keys()) == [gtsam.symbol("x", e.i), gtsam.symbol("x", e.j)]
        np.testing.assert_allclose(f.noiseModel().information(), e.information, rtol=1e-9)


def test_intel_stream_and_refine_match_batch_lm():
    graph = catalogue_graph("intel")
    s = Session()
    for b in graph_stream(graph):
        s.apply(parse_factors(b.factors))
    assert s.num_poses == len(graph)
    result = s.refine()
    assert result.final_error <= result.initial_error
    key = lambda i: s.codec.pose(PoseKey("r", i))  # noqa: E731
    ours = dataset_graph(graph, key).error(session_values(s, graph, "r"))
    reference = batch_lm(graph).error
    assert abs(ours - reference) <= 0.01 * reference, (ours, reference)


def test_manhattan_streams_through_the_indeterminate_system():
    """Raw Cholesky iSAM2 throws on manhattan (pose 1261 here); the session streams through on Cholesky (the
    planarity priors of the replay stream, and LM re-seeds if it still throws). First 1500 poses only (speed)."""
    graph = catalogue_graph("manhattan")
    s = Session()
    factorizations = set()
    for b in graph_stream(graph):
        if b.index >= 1500:
            break
        s.apply(parse_factors(b.factors))
        factorizations.add(s.factorization)
    assert s.num_poses == 1500
    assert s.latest_pose("r")[0] == PoseKey("r", 1499)
    assert all(r.active for r in s.records)  # nothing was lost on the way
    assert factorizations == {"CHOLESKY"}
