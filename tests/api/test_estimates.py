"""Trajectories in all four formats, poses with covariance, the loop-closure log."""

from __future__ import annotations

import io

import numpy as np
import pytest

from backend.conventions import gtsam_to_ros
from backend.io.graphs import read_graph
from backend.io.trajectory import read_kitti, read_tum
from tests.api.helpers import between, make_settings, open_client, prior, square_loop

BASE = "/v1/sessions/default"


@pytest.fixture(scope="module")
def mapped():
    with open_client(make_settings(None)) as client:
        factors = square_loop("r", 6)
        # robot "s": some poses without stamps, a rotation in the odometry
        factors.append(prior("s/0", id="s-p0", pose={"t": [0.0, 5.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]}))
        turn = {"t": [1.0, 0.0, 0.0], "q_wxyz": [float(np.cos(0.1)), 0.0, 0.0, float(np.sin(0.1))]}
        factors += [between("s/0", "s/1", id="s-o1", measured=turn), between("s/1", "s/2", id="s-o2", to_stamp=9.0)]
        assert client.post(f"{BASE}/factors", json={"factors": factors}).status_code == 200
        yield client


def test_json(mapped):
    body = mapped.get(f"{BASE}/trajectory").json()
    assert body["session"] == "default" and body["version"] >= 1
    r = body["robots"]["r"]
    assert r["indices"] == list(range(6))
    assert np.allclose(np.asarray(r["t"])[:, 0], np.arange(6), atol=1e-6)
    assert np.allclose(np.linalg.norm(np.asarray(r["q_wxyz"]), axis=1), 1.0)
    assert r["stamps"] == [0.5 * i for i in range(6)]
    assert body["robots"]["s"]["stamps"] == [None, None, 9.0]
    only = mapped.get(f"{BASE}/trajectory", params={"robot": "s"}).json()
    assert list(only["robots"]) == ["s"]
    missing = mapped.get(f"{BASE}/trajectory", params={"robot": "zzz"})
    assert missing.status_code == 404 and missing.json()["error"]["field"] == "robot"


@pytest.mark.parametrize("robot", ["r", "s"])
def test_tum_and_kitti_match_json(mapped, robot):
    body = mapped.get(f"{BASE}/trajectory", params={"robot": robot}).json()["robots"][robot]
    t, q = np.asarray(body["t"]), np.asarray(body["q_wxyz"])
    tum = mapped.get(f"{BASE}/trajectory", params={"robot": robot, "format": "tum"})
    assert tum.status_code == 200 and tum.headers["content-type"].startswith("text/plain")
    traj = read_tum(io.StringIO(tum.text))
    expected_stamps = [s if s is not None else float(i)
                       for s, i in zip(body["stamps"], body["indices"], strict=True)]
    assert np.allclose(traj.stamps, expected_stamps)  # a pose without a stamp gets its index
    assert np.allclose(traj.positions_xyz, t, atol=1e-8)
    assert np.allclose(np.abs(np.sum(traj.orientations_quat_wxyz * q, axis=1)), 1.0, atol=1e-9)
    kitti = read_kitti(io.StringIO(mapped.get(f"{BASE}/trajectory", params={"robot": robot,
                                                                            "format": "kitti"}).text))
    assert np.allclose(kitti.positions_xyz, t, atol=1e-8)
    assert np.allclose(np.abs(np.sum(kitti.orientations_quat_wxyz * q, axis=1)), 1.0, atol=1e-9)


def test_tum_needs_a_robot_when_there_are_several(mapped):
    response = mapped.get(f"{BASE}/trajectory", params={"format": "tum"})
    assert response.status_code == 422 and response.json()["error"]["field"] == "robot"


def test_g2o(mapped):
    text = mapped.get(f"{BASE}/trajectory", params={"format": "g2o"}).text
    comments = [line.split() for line in text.splitlines() if line.startswith("# key")]
    ids = {key: int(vertex) for _, _, vertex, key in comments}
    assert list(ids) == [f"r/{i}" for i in range(6)] + [f"s/{i}" for i in range(3)]
    graph = read_graph(io.StringIO(text))
    assert len(graph.initial) == 9
    closures = [e for e in graph.edges if (e.i, e.j) == (ids["r/5"], ids["r/0"])]
    decision = mapped.get(f"{BASE}/loop-closures").json()["decisions"][0]["status"]
    assert len(closures) == (1 if decision == "accepted" else 0)
    assert (ids["s/0"], ids["s/1"]) in {(e.i, e.j) for e in graph.edges}
    odometry = next(e for e in graph.edges if (e.i, e.j) == (ids["r/0"], ids["r/1"]))
    sigmas = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05])
    assert np.allclose(odometry.information, np.diag(1 / sigmas**2))
    body = mapped.get(f"{BASE}/trajectory").json()
    assert np.allclose(graph.initial[ids["s/2"]].translation(), body["robots"]["s"]["t"][2], atol=1e-6)
    only_s = read_graph(io.StringIO(mapped.get(f"{BASE}/trajectory", params={"format": "g2o", "robot": "s"}).text))
    assert len(only_s.initial) == 3 and len(only_s.edges) == 2


def test_pose_with_covariance(mapped):
    response = mapped.get(f"{BASE}/poses/r/3")
    assert response.status_code == 200, response.text
    pose = response.json()
    assert pose["key"] == "r/3" and pose["stamp"] == 1.5
    cov = np.asarray(pose["covariance"])
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    ros = np.asarray(pose["covariance_ros"])
    assert np.allclose(ros, gtsam_to_ros(cov))
    assert np.allclose(ros[:3, :3], cov[3:, 3:]) and np.allclose(ros[3:, 3:], cov[:3, :3])
    assert mapped.get(f"{BASE}/poses/r/99").status_code == 404
    assert mapped.get(f"{BASE}/poses/nobody/0").status_code == 404
    assert mapped.get(f"{BASE}/poses/r/-1").status_code == 422


def test_loop_closure_log(mapped):
    log = mapped.get(f"{BASE}/loop-closures").json()
    assert log["next"] == 1
    (decision,) = log["decisions"]
    assert decision["id"] == "r-lc" and decision["from"] == "r/5" and decision["to"] == "r/0"
    assert decision["status"] in ("accepted", "rejected", "pending") and decision["reason"]
    assert decision["source"] == "test" and decision["score"] == 0.9
    assert mapped.get(f"{BASE}/loop-closures", params={"since": 1}).json() == {"next": 1, "decisions": []}
    assert mapped.get(f"{BASE}/loop-closures", params={"since": -1}).status_code == 422


def test_empty_session_formats(tmp_path):
    with open_client(make_settings(None)) as client:
        assert client.get(f"{BASE}/trajectory").json()["robots"] == {}
        for fmt in ("tum", "kitti", "g2o"):
            response = client.get(f"{BASE}/trajectory", params={"format": fmt})
            assert response.status_code == 200 and response.text == ""
