"""The 2D laser front-end: a CARMEN log in, ``between`` and ``loop_closure`` factors out, through the API.

Keyframe 0 is anchored by a ``prior``; every further keyframe is posted as a ``between`` from the previous one
with the PL-ICP covariance (planar 3x3 shorthand). Every ``search_every`` keyframes the estimate and the
current keyframe's marginal covariance are read back from the service to pick loop-closure candidates. A
match that passes the checks is held until a second one (from another candidate, or from a search a few
keyframes later) implies the same correction of the estimate: a lone match in a corridor can alias by a
metre, two independent ones rarely agree on the same wrong answer. Confirmed matches are posted as
``loop_closure`` factors with ``source`` ``"laser2d"`` and their score, and the verifier's decision is counted
from the reply.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from frontends.base import FrontEnd, FrontEndError, FrontEndReport, ServiceLink, covariance_wire, key
from frontends.laser import se2
from frontends.laser.carmen import read_scans
from frontends.laser.config import LaserConfig
from frontends.laser.loop_closure import (
    Hypothesis,
    LoopClosure,
    candidates,
    confirm,
    hypothesis,
    try_closure,
    uncertainty,
)
from frontends.laser.odometry import LaserOdometry, Step

log = logging.getLogger(__name__)


@dataclass
class LaserRun:
    """What one replay leaves behind: the odometry (keyframes with their points, every scan's place), the
    closures posted and their decisions, and the service's final keyframe estimate ``T_world_kf``."""

    odometry: LaserOdometry
    closures: list[tuple[LoopClosure, str]] = field(default_factory=list)
    pending: list[Hypothesis] = field(default_factory=list)
    estimates: dict[int, np.ndarray] = field(default_factory=dict)
    matcher_s: float = 0.0
    loop_s: float = 0.0

    def scan_poses(self) -> dict[float, np.ndarray]:
        """``T_world_scan`` ``(x, y, theta)`` of every scan by stamp, hung on its optimised keyframe."""
        return {s.stamp: se2.compose(self.estimates[s.keyframe], s.T_kf_scan)
                for s in self.odometry.scans if s.keyframe in self.estimates}


class LaserFrontEnd(FrontEnd):
    """PL-ICP laser odometry and correlative loop closures for CARMEN logs (``.clf``, ``.clf.bz2``)."""

    name = "laser2d"

    def __init__(self, config: LaserConfig | None = None) -> None:
        self.config = config or LaserConfig()
        self.last_run: LaserRun | None = None

    def run(self, source: Path, link: ServiceLink, robot: str) -> FrontEndReport:
        start = time.perf_counter()
        scans = read_scans(source, self.config.scan.lasers)
        link.max_batch = self.config.max_batch
        run = LaserRun(LaserOdometry(self.config))
        self.last_run = run
        report = FrontEndReport(self.name, robot, measurements=len(scans))
        for scan in scans:
            t0 = time.perf_counter()
            step = run.odometry.add(scan)
            run.matcher_s += time.perf_counter() - t0
            if step.keyframe is not None:
                self._post_keyframe(step, run, link, robot)
                if self._search_due(step.keyframe.index, run):
                    t0 = time.perf_counter()
                    self._close_loops(step, run, link, robot, report)
                    run.loop_s += time.perf_counter() - t0
        link.flush()
        run.estimates = {i: se2.pose_of_pose3(T) for i, T in link.trajectory(robot).items()}
        report.keyframes = len(run.odometry.keyframes)
        report.wall_s = time.perf_counter() - start
        report.extra = {"scans": len(scans), "matcher_s": run.matcher_s, "loop_search_s": run.loop_s,
                        "icp_failures": run.odometry.failures,
                        "log_duration_s": scans[-1].stamp - scans[0].stamp,
                        "config": self.config.model_dump(mode="json")}
        return report

    def _search_due(self, index: int, run: LaserRun) -> bool:
        loops = self.config.loops
        # Just after a closure the drift is small: searching again so soon would mostly repeat it.
        recent = bool(run.closures) and index - run.closures[-1][0].new < loops.cooldown
        return loops.enabled and index >= loops.min_separation and index % loops.search_every == 0 and not recent

    def _post_keyframe(self, step: Step, run: LaserRun, link: ServiceLink, robot: str) -> None:
        kf = step.keyframe
        if kf.index == 0:
            link.add({"type": "prior", "key": key(robot, 0), "pose": se2.planar_wire(kf.T_o_kf),
                      "sigmas": list(self.config.prior_sigmas), "stamp": kf.stamp})
            return
        previous = run.odometry.keyframes[kf.index - 1]
        link.add({"type": "between", "from": key(robot, previous.index), "to": key(robot, kf.index),
                  "measured": se2.planar_wire(se2.between(previous.T_o_kf, kf.T_o_kf)),
                  "covariance": covariance_wire(step.covariance),
                  "from_stamp": previous.stamp, "to_stamp": kf.stamp})

    def _close_loops(self, step: Step, run: LaserRun, link: ServiceLink, robot: str,
                     report: FrontEndReport) -> None:
        kf = step.keyframe
        estimates = {i: se2.pose_of_pose3(T) for i, T in link.trajectory(robot).items()}
        if kf.index not in estimates:
            raise FrontEndError(f"the service has no estimate of {key(robot, kf.index)} after posting it")
        _, cov = link.pose(robot, kf.index)
        sigmas = uncertainty(cov)
        loops = self.config.loops
        found = []
        for old in candidates(kf.index, estimates, sigmas[0], loops):
            closure = try_closure(kf, old, run.odometry.keyframes, estimates, sigmas, loops, self.config.loop_icp)
            if closure is not None:
                found.append(hypothesis(closure, estimates))
        pending = [h for h in run.pending if kf.index - h.closure.new <= loops.confirm_window]
        confirmed = confirm(found, pending, loops)
        for h in found:
            log.debug("closure hypothesis %d -> %d: score %.3f, correction %s", h.closure.old, h.closure.new,
                      h.closure.score, np.round(h.correction, 3))
        run.pending = [] if confirmed else pending + found
        for confirmed_one in confirmed:
            self._post_closure(confirmed_one.closure, run, link, robot, report)

    def _post_closure(self, closure: LoopClosure, run: LaserRun, link: ServiceLink, robot: str,
                      report: FrontEndReport) -> None:
        keyframes = run.odometry.keyframes
        result = link.post([{
            "type": "loop_closure", "from": key(robot, closure.old), "to": key(robot, closure.new),
            "measured": se2.planar_wire(closure.T_old_new), "covariance": covariance_wire(closure.covariance),
            "source": self.name, "score": closure.score,
            "from_stamp": keyframes[closure.old].stamp, "to_stamp": keyframes[closure.new].stamp}])
        decision = next((f.get("decision", f["status"]) for f in result["factors"]
                         if f["type"] == "loop_closure"), "unknown")
        run.closures.append((closure, decision))
        report.loop_closures_posted += 1
        report.loop_closures_accepted += decision == "accepted"
        log.info("loop closure %d -> %d: score %.3f, %s", closure.old, closure.new, closure.score, decision)
