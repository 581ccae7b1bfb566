"""The magnetic front-end: PDR keyframes posted as ``between`` factors, DTW matches posted as ``loop_closure``.

Per keyframe: post its odometry, read its pose and marginal covariance back (``ServiceLink.pose``), gate the
map with them and post the distinctive matches; the server's verifier decides each.

Anchoring: every run gets a prior at its first ``POSI`` reference point (``AnchorConfig.mode = "posi"``) with the
AHRS walking heading and loose sigmas, the start alignment the evaluation assumes anyway; loop closures, not
the prior, tie the rest of the run to the map.

Heading: the odometry turns with the AHRS; a keyframe that ends a straight stretch near one of the building's
corridor directions also gets a heading prior toward it (``ManhattanConfig``, :mod:`frontends.magnetic.manhattan`).
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import gtsam
import numpy as np

from frontends.base import FrontEnd, FrontEndReport, ServiceLink, key, pose_wire
from frontends.magnetic.config import MagneticConfig
from frontends.magnetic.groundtruth import LocalTangentPlane
from frontends.magnetic.manhattan import dominant_direction, keyframe_yaw_on_grid, straight_steps
from frontends.magnetic.matching import Match, QueryStats, SignatureMap, Track
from frontends.magnetic.pdr import Steps, dead_reckon, keyframe_steps, relative_motion, step_headings, wrap_angle
from frontends.magnetic.reader import SensorLog, read_log
from frontends.magnetic.signature import field_channels, resample_by_distance

log = logging.getLogger(__name__)


def planar_pose3(x: float, y: float, yaw: float) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Yaw(yaw), np.array([x, y, 0.0]))


def position_variance(T_world_body: gtsam.Pose3, cov_gtsam: np.ndarray) -> float:
    """Largest variance (m²) of the horizontal position, from a 6x6 body-frame GTSAM-order covariance."""
    R = T_world_body.rotation().matrix()
    cov_world = R @ np.asarray(cov_gtsam)[3:6, 3:6] @ R.T
    return float(np.linalg.eigvalsh(cov_world[:2, :2])[-1])


def closure_measurement(track: Track, match: Match) -> np.ndarray:
    """``T_mapkf_query`` as ``[x, y, θ]`` from the map walk's own dead reckoning: the query keyframe sits at map
    sample ``j``, heading along the map's walking direction there (reversed for a reverse match)."""
    sig = track.signature
    xy_k, theta_k = track.kf_pdr_xy[match.keyframe], track.kf_heading[match.keyframe]
    c, s = math.cos(theta_k), math.sin(theta_k)
    d = sig.xy[match.j] - xy_k
    yaw = float(wrap_angle(sig.heading[match.j] + (math.pi if match.reverse else 0.0) - theta_k))
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], yaw])


def closure_covariance(match: Match, config: MagneticConfig) -> np.ndarray:
    """3x3 (x, y, θ) covariance in the query keyframe's frame (x along its walking direction): along-track from
    the match's length mismatch and DTW score, cross-track the corridor width, both inflated by the score."""
    m = config.matcher
    inflate = 1.0 + match.rms_ut / m.max_rms_ut
    along = m.sigma_along_m * inflate + 0.25 * abs(match.length_ratio - 1.0) * m.query_m
    return np.diag([along**2, (m.sigma_cross_m * inflate) ** 2, (m.sigma_yaw_rad * inflate) ** 2])


class MagneticFrontEnd(FrontEnd):
    """PDR odometry plus magnetic-signature loop closures for GetSensorData logs.

    Several runs join one map when they share ``signature_map`` (one robot name per run, one front-end per run
    if their step-length calibrations differ)."""

    name = "magnetic"

    def __init__(self, config: MagneticConfig | None = None, signature_map: SignatureMap | None = None) -> None:
        self.config = config or MagneticConfig()
        self.map = signature_map or SignatureMap(self.config.matcher)

    def plane(self, sensor_log: SensorLog) -> LocalTangentPlane:
        a = self.config.anchor
        if a.origin_lat_deg is not None and a.origin_lon_deg is not None:
            return LocalTangentPlane(a.origin_lat_deg, a.origin_lon_deg)
        return LocalTangentPlane(float(sensor_log.posi[0, 1]), float(sensor_log.posi[0, 2]))

    def start_xy(self, sensor_log: SensorLog) -> np.ndarray:
        if self.config.anchor.mode == "origin" or len(sensor_log.posi) == 0:
            return np.zeros(2)
        return self.plane(sensor_log).to_local(sensor_log.posi[:1, 1], sensor_log.posi[:1, 2])[0]

    def run(self, source: Path, link: ServiceLink, robot: str) -> FrontEndReport:
        start = time.perf_counter()
        sensor_log = read_log(source)
        steps = dead_reckon(sensor_log, self.config.steps, self.config.heading)
        field = field_channels(sensor_log, self.config.signature.channels)
        signature = resample_by_distance(field, steps, sensor_log.start_s, sensor_log.end_s, self.config.signature)
        self.map.add_track(robot, signature)
        report = FrontEndReport(self.name, robot, measurements=len(steps))
        report.extra.update(keyframes=[], closures=[], match_ms=[], query_stats=[], steps=len(steps),
                            distance_m=float(steps.distance[-1]), device=sensor_log.device)
        self._straight, self._dominant = self._straight_stretches(sensor_log, steps)
        report.extra.update(heading_priors=0, dominant_deg=None if self._dominant is None
                            else math.degrees(self._dominant))
        self._anchor(sensor_log, steps, link, robot, report)
        last_steps = keyframe_steps(steps, self.config.keyframes)
        for index, last in enumerate(last_steps, start=1):
            first = last_steps[index - 2] + 1 if index > 1 else 0
            self._keyframe(steps, first, last, index, link, robot, report)
        link.flush()
        report.keyframes = len(last_steps) + 1
        report.wall_s = time.perf_counter() - start
        return report

    def _straight_stretches(self, sensor_log: SensorLog, steps: Steps) -> tuple[np.ndarray, float | None]:
        """Which steps end a straight stretch (judged on the gyro) and the grid direction (rad), or None when
        heading priors are off."""
        m = self.config.manhattan
        if not m.enabled:
            return np.zeros(len(steps), dtype=bool), None
        gyro = step_headings(sensor_log, steps.t, self.config.heading.model_copy(update={"source": "gyro"}),
                             sensor_log.start_s)
        straight = straight_steps(gyro, steps.t, m.window_steps, math.radians(m.straight_tol_deg), m.max_gap_s)
        if m.dominant_deg is not None:
            return straight, math.radians(m.dominant_deg)
        if not straight.any():
            log.warning("%s: no straight stretch to estimate the corridor grid from; no heading priors",
                        sensor_log.path)
            return straight, None
        return straight, dominant_direction(steps.heading[straight], steps.length[straight])

    def _heading_prior(self, steps: Steps, last: int, T: gtsam.Pose3, robot: str, index: int) -> dict | None:
        """A yaw prior on keyframe ``index`` (last step ``last``, estimated at ``T``) turning its straight
        stretch's walking direction onto the nearest grid direction, or None if it is not straight or near one.
        Translation is left to the other factors (sigmas of 1 km); roll, pitch and height stay planar."""
        m = self.config.manhattan
        if self._dominant is None or not self._straight[last]:
            return None
        target = keyframe_yaw_on_grid(float(T.rotation().yaw()), steps.heading[last - m.window_steps + 1:last + 1],
                                      self._dominant, math.radians(m.max_offset_deg))
        if target is None:
            return None
        xy = np.asarray(T.translation())[:2]
        sigma = math.radians(m.sigma_deg)
        return {"type": "prior", "key": key(robot, index),
                "pose": pose_wire(planar_pose3(xy[0], xy[1], target)),
                "sigmas": [0.01, 0.01, sigma, 1e3, 1e3, 0.01]}

    def _anchor(self, sensor_log: SensorLog, steps: Steps, link: ServiceLink, robot: str,
                report: FrontEndReport) -> None:
        a = self.config.anchor
        xy0, yaw0 = self.start_xy(sensor_log), float(steps.heading[0])
        link.post([{"type": "prior", "key": key(robot, 0), "pose": pose_wire(planar_pose3(xy0[0], xy0[1], yaw0)),
                    "sigmas": [0.01, 0.01, a.sigma_yaw_rad, a.sigma_xy_m, a.sigma_xy_m, 0.01],
                    "stamp": sensor_log.start_s}])
        self._start_stamp = sensor_log.start_s
        self._pdr_xy0 = xy0
        self.map.add_keyframe(robot, 0, 0.0, xy0, a.sigma_xy_m**2, np.zeros(2), yaw0, yaw0)
        report.extra["keyframes"].append({"index": 0, "stamp": sensor_log.start_s, "pdr_xy": xy0.tolist()})

    def _keyframe(self, steps: Steps, first: int, last: int, index: int, link: ServiceLink, robot: str,
                  report: FrontEndReport) -> None:
        cfg = self.config
        heading_from = float(steps.heading[first - 1]) if first > 0 else float(steps.heading[0])
        measured, cov = relative_motion(steps.length[first:last + 1], steps.heading[first:last + 1], heading_from,
                                        cfg.steps, cfg.heading)
        from_stamp = float(steps.t[first - 1]) if first > 0 else self._start_stamp
        link.add({"type": "between", "from": key(robot, index - 1), "to": key(robot, index),
                  "measured": {"x": float(measured[0]), "y": float(measured[1]), "theta": float(measured[2])},
                  "covariance": cov.tolist(), "from_stamp": from_stamp, "to_stamp": float(steps.t[last])})
        T, cov6 = link.pose(robot, index)
        xy, var = np.asarray(T.translation())[:2], position_variance(T, cov6)
        distance = float(steps.distance[last])
        pdr_xy = steps.positions(np.zeros(2))[last]
        yaw = float(T.rotation().yaw())
        prior = self._heading_prior(steps, last, T, robot, index)
        if prior is not None:
            link.add(prior)
            report.extra["heading_priors"] += 1
        if cfg.matcher.enabled:
            matches, stats = self.map.query(robot, distance, xy, var)
        else:
            matches, stats = [], QueryStats(ms=math.nan)
        self.map.add_keyframe(robot, index, distance, xy, var, pdr_xy, float(steps.heading[last]), yaw)
        report.extra["keyframes"].append({"index": index, "stamp": float(steps.t[last]),
                                          "pdr_xy": (self._pdr_xy0 + pdr_xy).tolist()})
        if math.isfinite(stats.ms):
            report.extra["match_ms"].append(stats.ms)
            report.extra["query_stats"].append([stats.gated_keyframes, stats.candidates, stats.dtw_calls,
                                                stats.gate_ms])
        matches = [m for m in matches if self._heading_agrees(m, yaw)]
        if matches:
            self._post_closures(matches, index, link, robot, report)

    def _heading_agrees(self, match: Match, yaw: float) -> bool:
        """The match's relative heading against the estimate's: walking headings are absolute (AHRS), so a
        match read in the wrong direction (a palindromic stretch about a turn) is off by about π."""
        track = self.map.tracks[match.robot]
        measured = closure_measurement(track, match)[2]
        predicted = wrap_angle(yaw - track.kf_yaw[match.keyframe])
        return abs(float(wrap_angle(measured - predicted))) <= self.config.matcher.max_heading_error_rad

    def _post_closures(self, matches: list[Match], index: int, link: ServiceLink, robot: str,
                       report: FrontEndReport) -> None:
        factors, meta = [], []
        for match in matches:
            track = self.map.tracks[match.robot]
            measured = closure_measurement(track, match)
            cov = closure_covariance(match, self.config)
            frm = key(match.robot, track.kf_index[match.keyframe])
            factors.append({"type": "loop_closure", "from": frm, "to": key(robot, index),
                            "measured": {"x": float(measured[0]), "y": float(measured[1]), "theta": float(measured[2])},
                            "covariance": cov.tolist(), "source": self.name, "score": float(match.rms_ut)})
            meta.append({"from": frm, "to": key(robot, index), "rms_ut": match.rms_ut, "ratio": match.ratio,
                         "reverse": match.reverse, "length_ratio": match.length_ratio})
        result = link.post(factors)
        for row, factor in zip(meta, [f for f in result["factors"] if f["type"] == "loop_closure"], strict=True):
            row["decision"] = factor.get("decision", factor["status"])
            report.loop_closures_posted += 1
            report.loop_closures_accepted += row["decision"] == "accepted"
            report.extra["closures"].append(row)
