"""Camera models and readers: EuRoC sensor.yaml, KITTI calib.txt, distortion and stereo rectification."""

from __future__ import annotations

import textwrap

import gtsam
import numpy as np
import pytest

from frontends.base import FrontEndError
from frontends.visual.camera import PinholeCamera, StereoRig
from frontends.visual.datasets import read_euroc_camera, read_kitti_calib
from frontends.visual.datasets.kitti import KittiSequence
from frontends.visual.stereo import triangulate

EUROC_YAML = textwrap.dedent("""\
    %YAML:1.0
    sensor_type: camera
    T_BS:
      cols: 4
      rows: 4
      data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
             0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
            -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
             0.0, 0.0, 0.0, 1.0]
    rate_hz: 20
    resolution: [752, 480]
    camera_model: pinhole
    intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
    distortion_model: radial-tangential
    distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
    """)

EUROC_CAMERA = PinholeCamera(458.654, 457.296, 367.215, 248.375, 752, 480,
                             (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05))


def test_euroc_sensor_yaml_is_read(tmp_path) -> None:
    path = tmp_path / "sensor.yaml"
    path.write_text(EUROC_YAML)
    camera, T_body_cam = read_euroc_camera(path)
    assert camera == EUROC_CAMERA
    assert T_body_cam.shape == (4, 4) and T_body_cam[0, 3] == pytest.approx(-0.0216401454975)
    assert np.allclose(T_body_cam[:3, :3] @ T_body_cam[:3, :3].T, np.eye(3), atol=1e-6)


def test_euroc_sensor_yaml_names_what_is_missing(tmp_path) -> None:
    path = tmp_path / "sensor.yaml"
    path.write_text(EUROC_YAML.replace("intrinsics", "intrinsix"))
    with pytest.raises(FrontEndError, match="intrinsics"):
        read_euroc_camera(path)
    path.write_text(EUROC_YAML.replace("camera_model: pinhole", "camera_model: omni"))
    with pytest.raises(FrontEndError, match="pinhole"):
        read_euroc_camera(path)


def test_kitti_calib_labelled_and_bare() -> None:
    row0 = "7.07e+02 0 6.01e+02 0 0 7.07e+02 1.83e+02 0 0 0 1 0"
    row1 = "7.07e+02 0 6.01e+02 -3.798e+02 0 7.07e+02 1.83e+02 0 0 0 1 0"
    bare = read_kitti_calib(f"{row0}\n{row1}")
    labelled = read_kitti_calib(f"P0: {row0}\nP1: {row1}\nTr: {row0}\n")
    assert len(bare) == len(labelled) == 2
    for a, b in zip(bare, labelled, strict=True):
        assert np.array_equal(a, b)
    assert -bare[1][0, 3] / bare[1][0, 0] == pytest.approx(0.5372, abs=1e-3)
    with pytest.raises(FrontEndError, match="12 numbers"):
        read_kitti_calib("1 2 3")


def test_undistort_inverts_projection() -> None:
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1.5, 1.5, 200), rng.uniform(-1.0, 1.0, 200), rng.uniform(2, 6, 200)])
    uv = EUROC_CAMERA.project(points)
    assert np.allclose(EUROC_CAMERA.normalised(uv), points[:, :2] / points[:, 2:], atol=1e-6)
    undistorted = EUROC_CAMERA.undistorted().project(points)
    assert np.allclose(EUROC_CAMERA.undistort(uv), undistorted, atol=1e-4)


def test_stereo_rectification_aligns_rows_and_recovers_depth() -> None:
    rng = np.random.default_rng(1)
    right = PinholeCamera(457.587, 456.134, 379.999, 255.238, 752, 480, (-0.2837, 0.0745, -1e-4, -3.6e-5))
    T_left_right = gtsam.Pose3(gtsam.Rot3.Expmap([0.002, -0.01, 0.004]), np.array([0.11, 0.001, -0.002]))
    rig = StereoRig(EUROC_CAMERA, right, T_left_right.matrix())
    points_left = np.column_stack([rng.uniform(-1, 1, 100), rng.uniform(-0.6, 0.6, 100), rng.uniform(1.5, 8, 100)])
    points_right = points_left @ T_left_right.inverse().rotation().matrix().T + T_left_right.inverse().translation()
    R1, R2, P1, P2 = rig.rectify()
    uv_l = EUROC_CAMERA.undistort(EUROC_CAMERA.project(points_left), R1, P1)
    uv_r = right.undistort(right.project(points_right), R2, P2)
    assert np.max(np.abs(uv_l[:, 1] - uv_r[:, 1])) < 1e-3
    assert rig.rectified_baseline_m() == pytest.approx(rig.baseline_m, rel=1e-9)
    points_rect, errors = triangulate(rig, uv_l, uv_r)
    back = points_rect @ rig.T_left_rectified()[:3, :3].T
    assert np.allclose(back, points_left, atol=1e-4 * points_left[:, 2:].max())
    assert errors.max() < 1e-3


def test_kitti_folder_reader(shared_datasets) -> None:
    sequence = KittiSequence(shared_datasets / "visual" / "kitti_snippets" / "sequence_2")
    assert len(sequence) == 51 and sequence.frames[0].right_path is None
    assert sequence.camera.fx == pytest.approx(718.856) and sequence.baseline_m == pytest.approx(0.5372, abs=1e-3)
    truth = sequence.ground_truth()
    assert truth is not None and len(truth.positions_xyz) == 51
