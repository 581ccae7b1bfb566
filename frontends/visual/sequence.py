"""Open a recording for the visual front-end: which layout it is, its camera(s), the body-camera extrinsic and
ground truth per frame when the layout carries it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from backend.errors import InputError
from backend.io.trajectory import Trajectory, read_tum
from frontends.base import FrontEndError
from frontends.visual.camera import PinholeCamera, StereoRig
from frontends.visual.datasets import EurocStereo, Frame, KittiSequence

GROUND_TRUTH_MAX_DT_S = 0.005


@dataclass
class VisualSequence:
    """Frames in time order; ``camera`` (the left/only camera as features are detected, with distortion);
    ``rig`` when stereo; ``T_body_cam`` (the left camera in the body frame); ``ground_truth``: per-frame
    ``T_world_body`` (the same length as ``frames``) or None."""

    name: str
    frames: list[Frame]
    camera: PinholeCamera
    rig: StereoRig | None
    T_body_cam: gtsam.Pose3
    ground_truth: Trajectory | None

    @property
    def stereo(self) -> bool:
        return self.rig is not None

    def camera_ground_truth(self) -> Trajectory | None:
        """Ground truth of the left camera, ``T_world_body · T_body_cam`` per frame."""
        if self.ground_truth is None:
            return None
        T = self.ground_truth.matrices() @ self.T_body_cam.matrix()
        return Trajectory.from_matrices(T, self.ground_truth.stamps)


def _euroc(root: Path) -> VisualSequence:
    data = EurocStereo(root)
    truth = None
    gt_file = data.ground_truth_file()
    if gt_file is not None:
        try:
            reference = read_tum(gt_file)
        except InputError as exc:
            raise FrontEndError(f"{gt_file}: expected a TUM trajectory: {exc}") from exc
        stamps = np.array([f.stamp_s for f in data.frames])
        nearest = np.clip(np.searchsorted(reference.stamps, stamps), 1, len(reference.stamps) - 1)
        nearest = np.where(np.abs(reference.stamps[nearest - 1] - stamps) < np.abs(reference.stamps[nearest]
                                                                                  - stamps), nearest - 1, nearest)
        if np.all(np.abs(reference.stamps[nearest] - stamps) <= GROUND_TRUTH_MAX_DT_S):
            truth = Trajectory(stamps, reference.positions_xyz[nearest], reference.orientations_quat_wxyz[nearest])
    return VisualSequence(Path(root).name, data.frames, data.rig.left, data.rig, gtsam.Pose3(data.T_body_left),
                          truth)


def _kitti(root: Path) -> VisualSequence:
    data = KittiSequence(root)
    rig = None
    if data.frames[0].right_path is not None and data.baseline_m:
        T_left_right = np.eye(4)
        T_left_right[0, 3] = data.baseline_m
        rig = StereoRig(data.camera, data.camera, T_left_right)
    truth = data.ground_truth()
    if truth is not None and len(truth.positions_xyz) < len(data.frames):
        raise FrontEndError(f"{root}/poses.txt has {len(truth.positions_xyz)} poses for {len(data.frames)} images")
    if truth is not None:
        n = len(data.frames)
        stamps = np.array([f.stamp_s for f in data.frames])
        truth = Trajectory(stamps, truth.positions_xyz[:n], truth.orientations_quat_wxyz[:n])
    return VisualSequence(Path(root).name, data.frames, data.camera, rig, gtsam.Pose3(), truth)


def open_sequence(source: Path) -> VisualSequence:
    """An EuRoC folder (``mav0/cam0``, ``mav0/cam1``) or a KITTI-style one (``calib.txt`` + ``image_*/``)."""
    root = Path(source)
    if (root / "mav0").is_dir() or (root / "cam0" / "sensor.yaml").is_file():
        return _euroc(root)
    if (root / "calib.txt").is_file():
        return _kitti(root)
    raise FrontEndError(f"{root}: expected an EuRoC folder (mav0/cam0, mav0/cam1) or a KITTI-style folder "
                        "(calib.txt and image_0/ or image_l/)")
