"""The laser front-end end to end: a synthetic CARMEN log (two laps of a room, drifting wheel odometry)
replayed through a live server, by the plug-in and by ``posegraphd replay``."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from frontends.base import FrontEnd, ServiceLink, load_frontend
from frontends.client import PosegraphClient
from frontends.laser import LaserFrontEnd, se2
from frontends.laser.carmen import read_scans
from frontends.laser.config import LaserConfig, LoopClosureConfig
from frontends.laser.replay import replay_log
from posegraphd.cli import app
from posegraphd.launcher import running_server
from tests.frontends.test_laser_matching import raycast

CORNERS = [(3.0, 2.0), (10.0, 2.0), (10.0, 5.0), (3.0, 5.0)]


def true_path(laps: int, step: float = 0.08) -> list[np.ndarray]:
    """Poses (x, y, θ) driving the rectangle ``laps`` times, turning on the spot at the corners."""
    poses: list[np.ndarray] = []
    heading = 0.0
    for lap in range(laps):
        for k in range(4):
            a, b = np.array(CORNERS[k]), np.array(CORNERS[(k + 1) % 4])
            target = math.atan2(b[1] - a[1], b[0] - a[0])
            turn = float(se2.wrap(target - heading))
            for f in np.linspace(0, 1, 6)[1:] if (lap or k) else []:
                poses.append(np.array([*a, heading + f * turn]))
            heading = target
            n = int(np.linalg.norm(b - a) / step)
            poses += [np.array([*(a + (b - a) * i / n), heading]) for i in range(n)]
    return poses


def write_log(path, poses: list[np.ndarray], seed: int = 5) -> None:
    """FLASER lines with noisy ranges and a wheel odometry that drifts (3 % scale, 1°/m heading)."""
    rng = np.random.default_rng(seed)
    odom = poses[0].copy()
    lines = []
    for i, T in enumerate(poses):
        if i:
            step = se2.between(poses[i - 1], T)
            d = math.hypot(step[0], step[1])
            noisy = np.array([step[0] * 1.03, step[1], step[2] + math.radians(1.0) * d])
            noisy = noisy + rng.normal(0, [0.003, 0.003, 0.002])
            odom = se2.compose(odom, noisy)
        ranges = raycast(T, noise=0.01, rng=rng)
        o = " ".join(f"{v:.6f}" for v in odom)
        lines.append(f"FLASER 180 {' '.join(f'{r:.3f}' for r in ranges)} {o} {o} {100 + 0.2 * i:.3f} sim 0")
    path.write_text("\n".join(lines) + "\n")


def in_first_frame(poses: list[np.ndarray]) -> list[np.ndarray]:
    return [se2.between(poses[0], T) for T in poses]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with running_server(tmp_path_factory.mktemp("srv"), "--in-memory", "--idle-refine-s", "0") as s:
        yield s


CONFIG = LaserConfig(loops=LoopClosureConfig(min_separation=30, window_xy=1.0))


def test_entry_point_loads_the_plug_in() -> None:
    cls = load_frontend("laser2d")
    assert cls is LaserFrontEnd and issubclass(cls, FrontEnd) and cls.name == "laser2d"


def test_two_laps_close_loops_and_match_the_truth(server, tmp_path) -> None:
    truth = true_path(2)
    log = tmp_path / "room.clf"
    write_log(log, truth)
    with PosegraphClient(server.url) as client:
        result = replay_log(log, client, "room", "r", CONFIG, out=tmp_path / "out")
        decisions = client.loop_closures("room")["decisions"]
    report, run = result.report, result.run
    assert report.measurements == len(truth) and report.keyframes > 100
    assert report.loop_closures_posted >= 2 and report.loop_closures_accepted == report.loop_closures_posted
    assert {d.get("source", "laser2d") for d in decisions} <= {"laser2d"} and len(decisions) >= 2
    # Every scan's pose (keyframe estimate ∘ its match) against the truth, in the first scan's frame.
    truth_first = in_first_frame(truth)
    estimate = run.scan_poses()
    stamps = sorted(estimate)
    errors = [math.hypot(*(estimate[s][:2] - truth_first[i][:2])) for i, s in enumerate(stamps)]
    heading = [abs(float(se2.wrap(estimate[s][2] - truth_first[i][2]))) for i, s in enumerate(stamps)]
    assert max(errors) < 0.05 and max(heading) < math.radians(1.0), (max(errors), max(heading))
    # The wheel odometry alone is far off by the end: the matcher, not the log, made the estimate.
    scans = read_scans(log)
    odometry_end = se2.between(np.array(scans[0].T_odom_laser), np.array(scans[-1].T_odom_laser))
    assert math.hypot(*(odometry_end[:2] - truth_first[-1][:2])) > 0.5
    assert run.odometry.failures == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["keyframes"] == report.keyframes
    image = cv2.imread(str(tmp_path / "out" / "map.png"))
    assert image is not None and image.shape[0] > 8 / 0.05 and image.shape[1] > 12 / 0.05
    # Walls are dark, the driven corridor light.
    assert (image[..., 0] < 60).sum() > 500 and (image[..., 0] > 200).sum() > 10_000


def test_cli_replays_a_laser_log(server, tmp_path) -> None:
    log = tmp_path / "lap.clf"
    write_log(log, true_path(1)[:120])
    out = tmp_path / "replay"
    result = CliRunner().invoke(app, ["replay", str(log), "--server", server.url, "--out", str(out),
                                      "--session", "cli-lap"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["frontend"] == "laser2d" and summary["keyframes"] > 10
    assert (out / "map.png").is_file() and (out / "trajectory.tum").is_file()
    rows = np.loadtxt(out / "trajectory.tum")
    assert rows.shape == (summary["keyframes"], 8)


def test_link_carries_the_between_covariances(server, tmp_path) -> None:
    """The posted odometry uses the matcher's covariance: the marginal of the last pose grows with it."""
    log = tmp_path / "short.clf"
    write_log(log, true_path(1)[:60])
    with PosegraphClient(server.url) as client:
        client.create_session("short", exist_ok=True)
        link = ServiceLink(client, "short")
        report = LaserFrontEnd(CONFIG).run(log, link, "r")
        _, cov_last = link.pose("r", report.keyframes - 1)
        _, cov_first = link.pose("r", 1)
    assert cov_last[3, 3] > cov_first[3, 3] > 0

