"""The ``visual`` plug-in: a recording in, ``prior`` + ``between`` (keyframe odometry) and ``loop_closure``
factors out through a :class:`~frontends.base.ServiceLink`."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import gtsam

from frontends.base import FrontEnd, FrontEndReport, ServiceLink, covariance_wire, key, pose_wire
from frontends.visual.config import VisualConfig
from frontends.visual.pipeline import LoopCandidate, Step, VisualPipeline
from frontends.visual.sequence import open_sequence

log = logging.getLogger(__name__)


def prior_factor(robot: str, index: int, stamp_s: float, T_world_body: gtsam.Pose3, sigma: float) -> dict:
    return {"type": "prior", "key": key(robot, index), "pose": pose_wire(T_world_body), "sigmas": [sigma] * 6,
            "stamp": float(stamp_s), "id": f"visual-{robot}-prior-{index}"}


def between_factor(robot: str, step: Step, stamps: dict[int, float]) -> dict:
    e = step.estimate
    return {"type": "between", "from": key(robot, e.previous_keyframe), "to": key(robot, e.index),
            "measured": pose_wire(e.T_prev_this), "covariance": covariance_wire(e.covariance),
            "from_stamp": float(stamps[e.previous_keyframe]), "to_stamp": float(e.stamp_s),
            "id": f"visual-{robot}-odo-{e.previous_keyframe}-{e.index}"}


def loop_factor(robot: str, loop: LoopCandidate, source: str) -> dict:
    return {"type": "loop_closure", "from": key(robot, loop.old), "to": key(robot, loop.new),
            "measured": pose_wire(loop.T_old_new), "covariance": covariance_wire(loop.covariance),
            "source": source, "score": float(loop.inliers),
            "id": f"visual-{robot}-loop-{loop.old}-{loop.new}"}


class VisualFrontEnd(FrontEnd):
    """ORB visual odometry (monocular or stereo) and place recognition over an EuRoC or KITTI-style folder.

    Keyframes become poses ``"<robot>/<frame index>"``; the first is anchored by a prior at ``anchor`` (default
    identity), each later one by a ``between`` from the previous keyframe with the estimator's covariance.
    Verified place-recognition candidates are posted at once as ``loop_closure`` (``source="visual"``,
    ``score`` = inlier count) and the server's decision is counted."""

    name = "visual"

    def __init__(self, config: VisualConfig | None = None) -> None:
        self.config = config or VisualConfig()

    def run(self, source: Path, link: ServiceLink, robot: str, anchor: gtsam.Pose3 | None = None
            ) -> FrontEndReport:
        start = time.perf_counter()
        sequence = open_sequence(Path(source))
        pipeline = VisualPipeline(sequence, self.config)
        report = FrontEndReport(self.name, robot)
        stamps: dict[int, float] = {}
        process_s = 0.0
        anchor_pose = anchor or gtsam.Pose3()
        for step in pipeline.steps():
            report.measurements += 1
            process_s += step.process_s
            e = step.estimate
            if not e.keyframe:
                continue
            stamps[e.index] = e.stamp_s
            report.keyframes += 1
            if e.previous_keyframe is None:
                link.add(prior_factor(robot, e.index, e.stamp_s, anchor_pose.compose(step.T_world_body),
                                      self.config.prior_sigma))
            else:
                link.add(between_factor(robot, step, stamps))
            self._post_loops(link, robot, step, report)
        link.flush()
        report.wall_s = time.perf_counter() - start
        report.extra = {"mode": pipeline.mode, "sequence": sequence.name, "frames": len(sequence.frames),
                        "lost_frames": list(pipeline.lost),
                        "process_fps": report.measurements / process_s if process_s > 0 else None}
        return report

    def _post_loops(self, link: ServiceLink, robot: str, step: Step, report: FrontEndReport) -> None:
        if not step.loops:
            return
        result = link.post([loop_factor(robot, loop, self.name) for loop in step.loops])
        decisions: list[Any] = [f.get("decision", f.get("status")) for f in result["factors"]
                                if f.get("type") == "loop_closure"]
        report.loop_closures_posted += len(decisions)
        report.loop_closures_accepted += sum(d == "accepted" for d in decisions)
        log.debug("keyframe %d: %d loop candidates, decisions %s", step.estimate.index, len(step.loops),
                  decisions)


__all__ = ["VisualFrontEnd", "between_factor", "loop_factor", "prior_factor"]
