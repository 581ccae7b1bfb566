"""Odometry and place recognition on the shared recordings (a few frames each, to stay fast)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from frontends.visual.config import OrbConfig, VisualConfig
from frontends.visual.datasets import ImageFolder
from frontends.visual.features import OrbExtractor
from frontends.visual.pipeline import VisualPipeline
from frontends.visual.place import PlaceRecognizer
from frontends.visual.sequence import open_sequence


def _relative_errors_deg(P: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rot, direction = [], []
    for i in range(len(P) - 1):
        E, R = np.linalg.inv(P[i]) @ P[i + 1], np.linalg.inv(G[i]) @ G[i + 1]
        dR = E[:3, :3].T @ R[:3, :3]
        rot.append(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
        a, b = E[:3, 3], R[:3, 3]
        direction.append(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))
    return np.array(rot), np.array(direction)


def test_monocular_odometry_on_kitti(shared_datasets) -> None:
    sequence = open_sequence(shared_datasets / "visual" / "kitti_snippets" / "sequence_2")
    sequence = dataclasses.replace(sequence, frames=sequence.frames[:7])
    steps = list(VisualPipeline(sequence, VisualConfig(loop_closures=False)).steps())
    P = np.stack([s.T_world_body.matrix() for s in steps])
    rot, direction = _relative_errors_deg(P, sequence.ground_truth.matrices()[:7])
    assert np.median(rot) < 0.2 and np.median(direction) < 3.0
    covariances = [s.estimate.covariance for s in steps if s.estimate.covariance is not None]
    assert len(covariances) >= 3
    for cov in covariances:
        assert np.all(np.linalg.eigvalsh(cov) > 0)
    # From the estimator, not a constant: rotation sigmas differ between frames.
    rotation_sigmas = np.array([np.sqrt(np.diag(c)[:3]) for c in covariances])
    assert np.ptp(rotation_sigmas, axis=0).max() > 0.05 * rotation_sigmas.mean()
    # The scale came from poses.txt with a 2 % sigma: the step length is the ground truth's.
    step = steps[1].estimate
    truth = sequence.ground_truth.positions_xyz
    assert np.linalg.norm(step.T_prev_this.translation()) == pytest.approx(np.linalg.norm(truth[1] - truth[0]))


def test_free_scale_is_marked_unobservable(shared_datasets) -> None:
    sequence = open_sequence(shared_datasets / "visual" / "kitti_snippets" / "sequence_1")
    sequence = dataclasses.replace(sequence, frames=sequence.frames[:2])
    steps = list(VisualPipeline(sequence, VisualConfig(loop_closures=False, scale="free")).steps())
    e = steps[1].estimate
    direction = e.T_prev_this.rotation().matrix().T @ e.T_prev_this.translation()
    assert np.linalg.norm(direction) == pytest.approx(1.0)
    assert direction @ e.covariance[3:, 3:] @ direction > 1e5  # sigma 1 km along the unknown scale


def test_stereo_odometry_on_euroc(shared_datasets) -> None:
    sequence = open_sequence(shared_datasets / "euroc_v101")
    sequence = dataclasses.replace(sequence, frames=sequence.frames[:12])
    config = VisualConfig(loop_closures=False, orb=OrbConfig(n_features=800, n_levels=4))
    steps = list(VisualPipeline(sequence, config).steps())
    P = np.stack([s.T_world_body.matrix() for s in steps])
    G = sequence.ground_truth.matrices()[:12]
    G = np.linalg.inv(G[0]) @ G
    assert np.linalg.norm(P[-1, :3, 3] - G[-1, :3, 3]) < 0.01
    # Triangulated depth agrees with the baseline: points reproject into both images within a pixel.
    assert np.median([s.estimate.stats["stereo_reprojection_px"] for s in steps]) < 0.5
    assert np.median([s.estimate.stats["pnp_reprojection_px"] for s in steps[1:]]) < 0.5
    assert sequence.rig.baseline_m == pytest.approx(0.110, abs=1e-3)


def test_place_recognition_finds_the_labelled_revisit(shared_datasets) -> None:
    root = shared_datasets / "visual" / "rtabmap_samples"
    truth = cv2.imread(str(root / "samples_GT.bmp"), cv2.IMREAD_GRAYSCALE) > 0
    frames = ImageFolder(root, "*.jpg").frames
    extract = OrbExtractor()
    recognizer = PlaceRecognizer()
    for frame in frames[:12]:
        recognizer.add(frame.index, extract(frame.left()))
    query = frames[41]
    found = recognizer.detect(extract(query.left()))
    assert found, "no verified candidate for image 42, which revisits images 1-4"
    assert truth[query.index, found[0].keyframe]
    assert found[0].inliers >= recognizer.config.min_inliers


def test_an_untrackable_frame_is_skipped(shared_datasets, tmp_path) -> None:
    kitti = shared_datasets / "visual" / "kitti_snippets" / "sequence_2"
    root = tmp_path / "blank"
    (root / "image_l").mkdir(parents=True)
    poses = (kitti / "poses.txt").read_text().splitlines()
    sources = (0, 1, None, 2, 3)  # a black frame between 1 and 2
    for i, src in enumerate(sources):
        target = root / "image_l" / f"{i:06d}.png"
        if src is None:
            cv2.imwrite(str(target), np.zeros((370, 1226), np.uint8))
        else:
            target.symlink_to(kitti / "image_l" / f"{src:06d}.png")
    (root / "poses.txt").write_text("\n".join(poses[1 if s is None else s] for s in sources) + "\n")
    (root / "calib.txt").symlink_to(kitti / "calib.txt")
    pipeline = VisualPipeline(open_sequence(root), VisualConfig(loop_closures=False))
    steps = list(pipeline.steps())
    assert [s.estimate.index for s in steps] == [0, 1, 3, 4] and pipeline.lost == [2]
    truth = pipeline.sequence.ground_truth.matrices()[[0, 1, 3, 4]]
    rot, direction = _relative_errors_deg(np.stack([s.T_world_body.matrix() for s in steps]), truth)
    assert rot.max() < 0.3 and direction.max() < 5.0
