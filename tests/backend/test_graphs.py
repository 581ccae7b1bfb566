"""Pose-graph readers and writer (``backend/io/graphs.py``), cross-checked against GTSAM's own loaders."""

from __future__ import annotations

import gzip
import io
from pathlib import Path

import gtsam
import numpy as np
import pytest

from backend.conventions import ROS_TO_GTSAM
from backend.errors import FormatError
from backend.io.graphs import Edge, format_g2o, read_graph, write_g2o

PLANAR = np.array([3, 4, 2])  # x, y, theta in GTSAM Pose3 order


def yaw_of(pose: gtsam.Pose3) -> float:
    return pose.rotation().yaw()


def planar_block(info6: np.ndarray) -> np.ndarray:
    """The (x, y, theta) information of a lifted planar edge."""
    return info6[np.ix_(PLANAR, PLANAR)]


def between_factors(graph: gtsam.NonlinearFactorGraph, cls) -> list:
    out = []
    for n in range(graph.size()):
        f = graph.at(n)
        if isinstance(f, cls):
            out.append(f)
    return out


def gtsam_example(name: str) -> Path:
    try:
        return Path(gtsam.findExampleDataFile(name))
    except RuntimeError:
        pytest.skip(f"the gtsam wheel does not ship {name}")


# --- 2D: TORO (EDGE2) against gtsam.load2D ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def w10000_head(tmp_path_factory) -> Path:
    """The first 200 EDGE2 lines of w10000.graph with the vertices they use (fast to load twice)."""
    lines = gtsam_example("w10000.graph").read_text().splitlines()
    edges = [ln for ln in lines if ln.startswith("EDGE2")][:200]
    used = {int(t) for ln in edges for t in ln.split()[1:3]}
    vertices = [ln for ln in lines if ln.startswith("VERTEX2") and int(ln.split()[1]) in used]
    path = tmp_path_factory.mktemp("graphs") / "w10000_head.graph"
    path.write_text("\n".join(vertices + edges) + "\n")
    return path


def test_toro_2d_matches_gtsam_load2d(w10000_head):
    ours = read_graph(w10000_head)
    graph, values = gtsam.load2D(str(w10000_head), noiseFormat=gtsam.NoiseFormat.NoiseFormatTORO)
    theirs = between_factors(graph, gtsam.BetweenFactorPose2)
    assert ours.planar and ours.has_vertices
    assert len(ours.edges) == len(theirs) == 200
    for e, f in zip(ours.edges, theirs, strict=True):
        assert [e.i, e.j] == list(f.keys())
        m = f.measured()
        t = e.T_i_j.translation()
        np.testing.assert_allclose([t[0], t[1], yaw_of(e.T_i_j)], [m.x(), m.y(), m.theta()], atol=1e-12)
        assert t[2] == 0.0 and abs(e.T_i_j.rotation().roll()) < 1e-15 and abs(e.T_i_j.rotation().pitch()) < 1e-15
        np.testing.assert_allclose(planar_block(e.information), f.noiseModel().information(), rtol=1e-12)
    assert values.size() == len(ours.initial)
    for k in values.keys():
        p = values.atPose2(k)
        q = ours.initial[k]
        np.testing.assert_allclose([q.x(), q.y(), yaw_of(q)], [p.x(), p.y(), p.theta()], atol=1e-12)


def test_toro_edge2_information_order_matches_gtsam(tmp_path):
    # TORO stores I11 I12 I22 I33 I13 I23; a non-diagonal matrix tells the orders apart.
    text = (
        "VERTEX2 0 0 0 0\nVERTEX2 1 1 0.5 0.1\n"
        "EDGE2 0 1 1 0.5 0.1 10 1 20 30 2 3\n"
    )
    path = tmp_path / "toro.graph"
    path.write_text(text)
    ours = read_graph(path).edges[0]
    expected = np.array([[10.0, 1.0, 2.0], [1.0, 20.0, 3.0], [2.0, 3.0, 30.0]])
    np.testing.assert_array_equal(planar_block(ours.information), expected)
    graph, _ = gtsam.load2D(str(path), noiseFormat=gtsam.NoiseFormat.NoiseFormatTORO)
    f = between_factors(graph, gtsam.BetweenFactorPose2)[0]
    np.testing.assert_allclose(f.noiseModel().information(), expected, rtol=1e-12)
    # The lifted information is SPD and keeps the in-plane block uncoupled from the out-of-plane axes.
    assert np.all(np.linalg.eigvalsh(ours.information) > 0)
    np.testing.assert_array_equal(ours.information[np.ix_([0, 1, 5], PLANAR)], 0.0)


def test_g2o_se2_matches_gtsam_readg2o(shared_datasets):
    path = shared_datasets / "posegraph" / "intel.g2o"
    if not path.exists():
        pytest.skip(f"{path} not found")
    ours = read_graph(path)
    graph, values = gtsam.readG2o(str(path), False)
    theirs = between_factors(graph, gtsam.BetweenFactorPose2)
    assert len(ours.edges) == len(theirs)
    for e, f in list(zip(ours.edges, theirs, strict=True))[:300]:
        assert [e.i, e.j] == list(f.keys())
        m = f.measured()
        t = e.T_i_j.translation()
        np.testing.assert_allclose([t[0], t[1], yaw_of(e.T_i_j)], [m.x(), m.y(), m.theta()], atol=1e-12)
        # g2o order I11 I12 I13 I22 I23 I33; intel's matrices are full, so a mix-up shows.
        np.testing.assert_allclose(planar_block(e.information), f.noiseModel().information(), rtol=1e-9)
    assert values.size() == len(ours.initial)


# --- 3D: TORO (EDGE3) and g2o SE3 ---------------------------------------------------------------------------------


def test_toro_3d_matches_gtsam_load3d():
    path = gtsam_example("sphere2500.txt")
    ours = read_graph(path)
    graph, _ = gtsam.load3D(str(path))
    theirs = between_factors(graph, gtsam.BetweenFactorPose3)
    assert not ours.planar and not ours.has_vertices
    assert len(ours.edges) == len(theirs) == 4949
    for e, f in list(zip(ours.edges, theirs, strict=True))[:100]:
        assert [e.i, e.j] == list(f.keys())
        assert e.T_i_j.equals(f.measured(), 1e-12)
        # gtsam.load3D keeps an EDGE3 matrix in the file's [t, r] order; ours is permuted to GTSAM's [r, t].
        their_info = f.noiseModel().information()
        np.testing.assert_allclose(e.information, their_info[np.ix_(ROS_TO_GTSAM, ROS_TO_GTSAM)], rtol=1e-12)


def test_toro_3d_information_order_agrees_with_the_ground_truth():
    """sphere2500's measurement noise, measured against its ground truth, ranks the axes like our matrices."""
    ours = read_graph(gtsam_example("sphere2500.txt"))
    truth = read_graph(gtsam_example("sphere2500_groundtruth.txt"))
    gt = truth.initial
    residuals = np.array([gtsam.Pose3.Logmap(gt[e.i].between(gt[e.j]).between(e.T_i_j)) for e in ours.edges])
    empirical = residuals.var(axis=0)  # GTSAM order [rx, ry, rz, tx, ty, tz]
    predicted = np.diag(np.linalg.inv(ours.edges[0].information))
    # Yaw is the noisiest rotation axis and translation noisier than rotation: same ranking both ways.
    assert np.argmax(empirical[:3]) == np.argmax(predicted[:3]) == 2
    assert np.min(empirical[3:]) > np.max(empirical[:3])
    assert np.min(predicted[3:]) > np.max(predicted[:3])
    assert np.corrcoef(np.log(empirical), np.log(predicted))[0, 1] > 0.95


def test_g2o_se3_matches_gtsam_readg2o(shared_datasets):
    path = shared_datasets / "posegraph" / "parking-garage.g2o"
    if not path.exists():
        pytest.skip(f"{path} not found")
    ours = read_graph(path)
    graph, values = gtsam.readG2o(str(path), True)
    theirs = between_factors(graph, gtsam.BetweenFactorPose3)
    assert not ours.planar and ours.has_vertices
    assert len(ours.edges) == len(theirs)
    assert values.size() == len(ours.initial)
    for e, f in list(zip(ours.edges, theirs, strict=True))[:300]:
        assert [e.i, e.j] == list(f.keys())
        assert e.T_i_j.equals(f.measured(), 1e-9)
        np.testing.assert_allclose(e.information, f.noiseModel().information(), rtol=1e-9, atol=1e-9)
    for k in list(values.keys())[:300]:
        assert ours.initial[k].equals(values.atPose3(k), 1e-9)


# --- malformed input ----------------------------------------------------------------------------------------


GOOD_EDGE2 = "EDGE2 0 1 1 0 0 1 0 1 1 0 0"


@pytest.mark.parametrize("text,expected", [
    ("VERTEX2 0 0 0 0\nEDGE2 0 1 1 0 0 1 0 1 1 0\n", r"EDGE2 lines must have 11 numbers.*line 2 has 10"),
    ("EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1 7\n", r"EDGE_SE2 lines must have 11 numbers.*line 1 has 12"),
    ("VERTEX_SE2 0 1 2\n" + GOOD_EDGE2, r"VERTEX_SE2 lines must have 4 numbers.*line 1 has 3"),
    ("EDGE_SE3:QUAT 0 1 0 0 0 0 0 0 1 " + "1 " * 20 + "\n", r"EDGE_SE3:QUAT lines must have 30 numbers.*has 29"),
    ("EDGE3 0 1 0 0 0 0 0 0 " + "1 " * 22 + "\n", r"EDGE3 lines must have 29 numbers.*has 30"),
    ("VERTEX_SE3:QUAT 0 0 0 0 0 0 1\n", r"VERTEX_SE3:QUAT lines must have 8 numbers.*has 7"),
    ("VERTEX3 0 0 0 0 0 0\n", r"VERTEX3 lines must have 7 numbers.*has 6"),
    (GOOD_EDGE2 + "\nEDGE2 1 2 1 0 zero 1 0 1 1 0 0\n", r"line 2: EDGE2 holds a value that is not a number"),
    (GOOD_EDGE2 + "\nEDGE2 1 2 1 nan 0 1 0 1 1 0 0\n", r"line 2: EDGE2 holds a non-finite number"),
    ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 3\nEDGE_SE3:QUAT 0 1 0 0 0 0 0 0 1 " + "1 " * 21, r"line 1: quaternion norm"),
    ("# only a comment\nVERTEX2 0 0 0 0\n", r"no edges found \(expected EDGE_SE2, EDGE_SE3:QUAT, EDGE2 or EDGE3"),
    (GOOD_EDGE2 + "\nEDGE2 5 6 1 0 0 1 0 1 1 0 0\n", r"not connected"),
])
def test_malformed_text_raises_format_error_naming_the_expectation(text, expected):
    with pytest.raises(FormatError, match=expected):
        read_graph(io.StringIO(text))


def test_comments_blank_lines_and_unused_tags_are_ignored():
    text = "# header\n\nFIX 0\n" + GOOD_EDGE2 + "\n   \nLANDMARK 3 1 2\n"
    graph = read_graph(io.StringIO(text), name="tiny")
    assert graph.name == "tiny" and len(graph.edges) == 1 and graph.indices == [0, 1]


# --- edges-only files: initial values by chaining odometry --------------------------------------------------


def test_edges_only_2d_file_is_initialised_by_chaining():
    rng = np.random.default_rng(30)
    truth = [gtsam.Pose2()]
    for _ in range(6):
        truth.append(truth[-1].compose(gtsam.Pose2(*rng.uniform([0.5, -0.3, -0.6], [1.5, 0.3, 0.6]))))
    lines = []
    for i in range(6):
        a, b = (i, i + 1) if i != 3 else (i + 1, i)  # one edge stored backwards (later -> earlier)
        d = truth[a].between(truth[b])
        lines.append(f"EDGE2 {a} {b} {d.x():.15g} {d.y():.15g} {d.theta():.15g} 1 0 1 1 0 0")
    d = truth[6].between(truth[0])
    lines.append(f"EDGE2 6 0 {d.x() + 0.5:.15g} {d.y():.15g} {d.theta():.15g} 1 0 1 1 0 0")  # a bad loop
    graph = read_graph(io.StringIO("\n".join(lines)))
    assert not graph.has_vertices
    assert graph.indices == list(range(7))
    for i, p in enumerate(truth):
        q = graph.initial[i]
        np.testing.assert_allclose([q.x(), q.y(), yaw_of(q), q.z()], [p.x(), p.y(), p.theta(), 0.0], atol=1e-9)


def test_edges_only_3d_file_starts_at_the_lowest_index_with_identity():
    rng = np.random.default_rng(31)
    indices = [5, 6, 7, 8, 9]
    truth = {5: gtsam.Pose3()}
    lines = []
    for a, b in zip(indices, indices[1:], strict=False):
        step = gtsam.Pose3.Expmap(rng.normal(scale=[0.3, 0.3, 0.3, 1.0, 1.0, 1.0]))
        truth[b] = truth[a].compose(step)
        ypr = step.rotation().ypr()
        t = step.translation()
        info = " ".join(["1"] * 21)
        lines.append(f"EDGE3 {a} {b} {t[0]:.17g} {t[1]:.17g} {t[2]:.17g} {ypr[2]:.17g} {ypr[1]:.17g} "
                     f"{ypr[0]:.17g} {info}")
    graph = read_graph(io.StringIO("\n".join(lines)))
    assert graph.indices == indices
    assert graph.initial[5].equals(gtsam.Pose3(), 0.0)
    for k in indices:
        assert graph.initial[k].equals(truth[k], 1e-9)


def test_vertices_given_for_some_poses_only():
    text = "VERTEX2 0 10 0 0\n" + GOOD_EDGE2 + "\nEDGE2 1 2 0 1 0 1 0 1 1 0 0\n"
    graph = read_graph(io.StringIO(text))
    assert graph.has_vertices
    np.testing.assert_allclose(graph.initial[2].translation(), [11.0, 1.0, 0.0], atol=1e-12)


# --- writing ------------------------------------------------------------------------------------------------


def _random_graph(seed: int, n: int = 30) -> tuple[dict[int, gtsam.Pose3], list[Edge]]:
    rng = np.random.default_rng(seed)
    poses = {i: gtsam.Pose3.Expmap(rng.normal(scale=[1, 1, 1, 20, 20, 20])) for i in range(n)}
    edges = []
    for i in range(n - 1):
        for j in (i + 1, int(rng.integers(0, n))):
            if j == i:
                continue
            a = rng.normal(size=(6, 6))
            info = a @ a.T + np.diag(rng.uniform(1.0, 100.0, 6))
            edges.append(Edge(i, j, poses[i].between(poses[j]), info))
    return poses, edges


def _assert_graph_equal(graph, poses, edges, tol=1e-7):
    assert graph.has_vertices and not graph.planar
    assert graph.indices == sorted(poses)
    for k, p in poses.items():
        assert graph.initial[k].equals(p, tol)
    assert len(graph.edges) == len(edges)
    for e, f in zip(graph.edges, edges, strict=True):
        assert (e.i, e.j) == (f.i, f.j)
        assert e.T_i_j.equals(f.T_i_j, tol)
        np.testing.assert_allclose(e.information, f.information, rtol=1e-8, atol=1e-8)


def test_format_g2o_read_graph_round_trip():
    poses, edges = _random_graph(32)
    text = format_g2o(poses, edges)
    assert text.count("VERTEX_SE3:QUAT") == len(poses) and text.count("EDGE_SE3:QUAT") == len(edges)
    _assert_graph_equal(read_graph(io.StringIO(text)), poses, edges)


def test_write_g2o_is_read_by_gtsam_identically(tmp_path):
    poses, edges = _random_graph(33, n=12)
    path = tmp_path / "out.g2o"
    write_g2o(poses, edges, path)
    _assert_graph_equal(read_graph(path), poses, edges)
    graph, values = gtsam.readG2o(str(path), True)
    theirs = between_factors(graph, gtsam.BetweenFactorPose3)
    for e, f in zip(edges, theirs, strict=True):
        assert e.T_i_j.equals(f.measured(), 1e-7)
        np.testing.assert_allclose(f.noiseModel().information(), e.information, rtol=1e-7, atol=1e-7)
    for k, p in poses.items():
        assert values.atPose3(k).equals(p, 1e-7)


def test_compressed_files_are_read(tmp_path):
    poses, edges = _random_graph(34, n=5)
    path = tmp_path / "g.g2o.gz"
    with gzip.open(path, "wt") as f:
        f.write(format_g2o(poses, edges))
    graph = read_graph(path)
    assert graph.name == "g.g2o"
    _assert_graph_equal(graph, poses, edges)
