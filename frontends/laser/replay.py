"""Replaying a CARMEN log through a service: the front-end's run, a batch refinement, the map PNG and the
keyframe trajectory (what ``posegraphd replay LOG.clf`` and ``benchmarks/scan_matching.py`` share)."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from frontends.base import FrontEndReport, ServiceLink
from frontends.client import PosegraphClient
from frontends.laser import se2
from frontends.laser.config import LaserConfig
from frontends.laser.mapping import build_grid, write_map_png
from frontends.laser.pipeline import LaserFrontEnd, LaserRun

log = logging.getLogger(__name__)

CARMEN_SUFFIXES = (".clf", ".clf.bz2", ".clf.gz")


def is_carmen_log(name: str | Path) -> bool:
    return str(name).lower().endswith(CARMEN_SUFFIXES)


@dataclass
class LogReplay:
    report: FrontEndReport
    run: LaserRun
    map_png: Path | None
    refine_s: float


def replay_log(log_path: Path, client: PosegraphClient, session: str, robot: str = "r",
               config: LaserConfig | None = None, out: Path | None = None, refine: bool = True) -> LogReplay:
    """Run the laser front-end on ``log_path`` into ``session``, refine it in batch, fetch the optimised
    keyframes and, with ``out``, write ``map.png``, ``trajectory.tum`` (keyframes, stamped) and
    ``summary.json`` there."""
    client.create_session(session, exist_ok=True)
    link = ServiceLink(client, session)
    frontend = LaserFrontEnd(config)
    report = frontend.run(Path(log_path), link, robot)
    run = frontend.last_run
    start = time.perf_counter()
    if refine:
        client.refine(session)
        run.estimates = {i: se2.pose_of_pose3(T) for i, T in link.trajectory(robot).items()}
    refine_s = time.perf_counter() - start
    map_png = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        map_png = write_map(run, out / "map.png", frontend.config)
        _write_tum(run, out / "trajectory.tum")
        summary = {**asdict(report), "refine_s": refine_s, "map_png": str(map_png)}
        (out / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return LogReplay(report, run, map_png, refine_s)


def write_map(run: LaserRun, path: Path, config: LaserConfig) -> Path:
    grid = build_grid(run.odometry.keyframes, run.estimates, config.map)
    xy = np.array([run.estimates[i][:2] for i in sorted(run.estimates)])
    return write_map_png(path, grid, xy)


def _write_tum(run: LaserRun, path: Path) -> None:
    lines = []
    for kf in run.odometry.keyframes:
        if kf.index in run.estimates:
            x, y, th = run.estimates[kf.index]
            lines.append(f"{kf.stamp:.6f} {x:.6f} {y:.6f} 0 0 0 {np.sin(th / 2):.9f} {np.cos(th / 2):.9f}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
