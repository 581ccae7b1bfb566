"""The visual front-end's stream: odometry per frame (mono or stereo), keyframes, and verified loop-closure
candidates between keyframes, all in the body frame (``T_body_cam`` conjugation, covariances by its adjoint)."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np

from frontends.base import FrontEndError
from frontends.visual.config import VisualConfig
from frontends.visual.covariance import floor_covariance, transform_covariance
from frontends.visual.features import Features, match
from frontends.visual.mono import MonocularOdometry
from frontends.visual.odometry import FrameEstimate, FreeScale, ScaleSource, TrajectoryScale
from frontends.visual.place import PlaceRecognizer
from frontends.visual.pnp import absolute_pose
from frontends.visual.sequence import VisualSequence
from frontends.visual.stereo import StereoOdometry, StereoPoints

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopCandidate:
    """A verified candidate: ``T_old_new`` (body frame) between keyframes ``old`` and ``new``, its 6x6
    covariance (GTSAM order), the inlier count (the score) and the voting fraction of the place index."""

    old: int
    new: int
    T_old_new: gtsam.Pose3
    covariance: np.ndarray
    inliers: int
    votes: float


@dataclass
class Step:
    """One processed frame: its odometry (body frame) and the loop candidates found at it (keyframes only)."""

    estimate: FrameEstimate
    T_world_body: gtsam.Pose3
    loops: list[LoopCandidate] = field(default_factory=list)
    process_s: float = 0.0  # wall time of process(), image decoding excluded
    cpu_s: float = 0.0  # CPU time of this thread in process(): the one-core cost on a shared machine


def _features_of(points: StereoPoints) -> Features:
    n = len(points)
    return Features(points.uv_left, points.descriptors, np.zeros(n, int), np.zeros(n))


class VisualPipeline:
    """Runs odometry and place recognition over a :class:`VisualSequence`; iterate :meth:`steps`."""

    def __init__(self, sequence: VisualSequence, config: VisualConfig | None = None,
                 scale: ScaleSource | None = None) -> None:
        self.sequence = sequence
        self.config = config or VisualConfig()
        c = self.config
        self.mode = ("stereo" if sequence.stereo else "mono") if c.mode == "auto" else c.mode
        if self.mode == "stereo" and sequence.rig is None:
            raise FrontEndError(f"{sequence.name}: stereo mode needs right images and a stereo calibration")
        self.X = sequence.T_body_cam
        if self.mode == "stereo":
            self.vo: MonocularOdometry | StereoOdometry = StereoOdometry(sequence.rig, c.orb, c.match, c.stereo,
                                                                         c.keyframes)
            self.recognizer = PlaceRecognizer(c.place, c.match, None)
        else:
            self.vo = MonocularOdometry(sequence.camera, scale or self._scale(), c.orb, c.match, c.mono,
                                        c.keyframes)
            self.recognizer = PlaceRecognizer(c.place, c.match, sequence.camera)
        self.keyframes: list[int] = []
        self.keyframe_pose: dict[int, gtsam.Pose3] = {}  # T_world_cam of each keyframe, in-process
        self.stereo_maps: dict[int, StereoPoints] = {}
        self.lost: list[int] = []  # frames the odometry could not place

    def _scale(self) -> ScaleSource:
        if self.config.scale == "free":
            return FreeScale(self.config.mono.free_scale_sigma_m)
        reference = self.sequence.camera_ground_truth()
        if reference is None:
            raise FrontEndError(f"{self.sequence.name}: scale='ground_truth' needs poses.txt (or a TUM ground "
                                "truth); use scale='free' for unscaled monocular odometry")
        return TrajectoryScale(reference, self.config.mono.scale_sigma_ratio)

    def to_body(self, T_cam: gtsam.Pose3) -> gtsam.Pose3:
        return self.X.compose(T_cam).compose(self.X.inverse())

    def steps(self) -> Iterator[Step]:
        """One :class:`Step` per frame that could be tracked. A frame the odometry cannot place (blur, a
        blank image) is skipped and recorded in ``lost``; the next is tried against the same keyframe. More
        than ``keyframes.max_gap_frames`` lost in a row raise FrontEndError."""
        in_a_row = 0
        for frame in self.sequence.frames:
            left = frame.left()
            right = frame.right() if self.mode == "stereo" else None
            start, cpu = time.perf_counter(), time.thread_time()
            try:
                step = self.process(frame.index, frame.stamp_s, left, right)
            except FrontEndError as exc:
                in_a_row += 1
                self.lost.append(frame.index)
                log.warning("frame %d not tracked (%s)", frame.index, exc)
                if in_a_row > self.config.keyframes.max_gap_frames:
                    raise FrontEndError(f"{self.sequence.name}: tracking lost for {in_a_row} frames in a row "
                                        f"(last: frame {frame.index}: {exc})") from exc
                continue
            in_a_row = 0
            step.process_s = time.perf_counter() - start
            step.cpu_s = time.thread_time() - cpu
            yield step

    def process(self, index: int, stamp_s: float, left: np.ndarray, right: np.ndarray | None = None) -> Step:
        """One frame through odometry and, if it becomes a keyframe, place recognition."""
        if self.mode == "stereo":
            estimate = self.vo.process(index, stamp_s, left, right)
        else:
            estimate = self.vo.process(index, stamp_s, left)
        if estimate.T_prev_this is not None:
            estimate.T_prev_this = self.to_body(estimate.T_prev_this)
            estimate.covariance = transform_covariance(estimate.covariance, self.X)
        step = Step(estimate, self.to_body(estimate.T_world_cam))
        if estimate.keyframe:
            step.loops = self._keyframe(index, estimate.T_world_cam)
        return step

    def _keyframe(self, index: int, T_world_cam: gtsam.Pose3) -> list[LoopCandidate]:
        if self.mode == "stereo":
            points = self.vo.keyframe.stereo
            self.stereo_maps[index] = points
            features = _features_of(points)
        else:
            features = self.vo.last_features
        n_recent = self.config.place.exclude_recent
        recent = set(self.keyframes[-n_recent:]) if n_recent else set()
        self.keyframe_pose[index] = T_world_cam
        loops = self._loops(index, features, recent) if self.config.loop_closures and self.keyframes else []
        self.recognizer.add(index, features)
        self.keyframes.append(index)
        return loops

    def _loops(self, index: int, features: Features, recent: set[int]) -> list[LoopCandidate]:
        if self.mode == "stereo":
            return self._stereo_loops(index, features, recent)
        out = []
        for v in self.recognizer.detect(features, recent):
            if v.two_view is None:
                continue
            # Two views fix rotation and direction only: the length comes from the odometry (camera centres),
            # its sigma says it is unknown.
            distance = np.linalg.norm(self.keyframe_pose[v.keyframe].between(self.keyframe_pose[index]).translation())
            try:
                T_cam, cov = v.two_view.covariance(max(distance, 0.1), self.config.mono.free_scale_sigma_m)
            except FrontEndError as exc:  # e.g. the same view twice: no parallax, no direction
                log.debug("keyframe %d: candidate %d skipped: %s", index, v.keyframe, exc)
                continue
            out.append(LoopCandidate(v.keyframe, index, self.to_body(T_cam),
                                     floor_covariance(transform_covariance(cov, self.X)), v.inliers, v.votes))
        return out

    def _stereo_loops(self, index: int, features: Features, recent: set[int]) -> list[LoopCandidate]:
        out = []
        place = self.config.place
        for cand in self.recognizer.index.query(features, recent):
            old = self.stereo_maps[cand.keyframe]
            pairs = match(old.descriptors, features.descriptors, self.recognizer.matching)
            if len(pairs) < place.min_inliers:
                continue
            try:
                pose = absolute_pose(old.points[pairs[:, 0]], features.uv[pairs[:, 1]], self.vo.camera,
                                     self.config.stereo.estimator, self.config.stereo.pnp_threshold_px,
                                     self.config.stereo.pnp_confidence, place.min_inliers)
            except (FrontEndError, cv2.error):
                continue
            inliers = int(pose.inliers.sum())
            if inliers / len(pairs) < place.min_inlier_ratio:
                continue
            cov = transform_covariance(pose.covariance, self.vo.T_cam_rect)
            T_cam = self.vo.to_camera(pose.T_r_c)
            out.append(LoopCandidate(cand.keyframe, index, self.to_body(T_cam),
                                     floor_covariance(transform_covariance(cov, self.X)), inliers, cand.votes))
        return out
