"""EuRoC MAV layout: ``mav0/cam0``, ``mav0/cam1`` with ``sensor.yaml`` and ``data.csv`` (``timestamp_ns,file``).

``sensor.yaml`` holds ``T_BS`` (the camera's pose in the body/IMU frame, 4x4 row-major), ``resolution``,
``intrinsics`` ``[fu, fv, cu, cv]`` and ``distortion_coefficients`` ``[k1, k2, p1, p2]`` (radial-tangential).
Ground truth, when given, is a TUM file of body poses (``t tx ty tz qx qy qz qw``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from frontends.base import FrontEndError
from frontends.visual.camera import PinholeCamera, StereoRig
from frontends.visual.datasets.frames import Frame


def read_euroc_camera(sensor_yaml: Path) -> tuple[PinholeCamera, np.ndarray]:
    """The camera of an EuRoC ``sensor.yaml`` and its ``T_body_cam`` (4x4, metres)."""
    try:
        text = Path(sensor_yaml).read_text()
    except OSError as exc:
        raise FrontEndError(f"cannot read EuRoC camera file {sensor_yaml}: {exc}") from exc
    # OpenCV-style "%YAML:1.0" directives are not YAML 1.1.
    body = "\n".join(line for line in text.splitlines() if not line.startswith("%"))
    try:
        doc = yaml.safe_load(body)
        if doc.get("camera_model", "pinhole") != "pinhole":
            raise FrontEndError(f"{sensor_yaml}: camera_model {doc['camera_model']!r}, expected 'pinhole'")
        if doc.get("distortion_model", "radial-tangential") not in ("radial-tangential", "radtan"):
            raise FrontEndError(f"{sensor_yaml}: distortion_model {doc['distortion_model']!r}, expected "
                                "'radial-tangential'")
        fu, fv, cu, cv = (float(x) for x in doc["intrinsics"])
        width, height = (int(x) for x in doc["resolution"])
        dist = tuple(float(x) for x in doc.get("distortion_coefficients", ()))
        T_body_cam = np.asarray(doc["T_BS"]["data"], dtype=float).reshape(4, 4)
    except FrontEndError:
        raise
    except (yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise FrontEndError(f"{sensor_yaml}: expected EuRoC sensor.yaml with intrinsics [fu, fv, cu, cv], "
                            f"resolution [w, h], distortion_coefficients and T_BS.data (16 numbers): {exc}"
                            ) from exc
    return PinholeCamera(fu, fv, cu, cv, width, height, dist), T_body_cam


def _read_data_csv(cam_dir: Path) -> list[tuple[int, Path]]:
    rows = []
    csv = cam_dir / "data.csv"
    if not csv.is_file():
        raise FrontEndError(f"expected {csv} (timestamp_ns,filename per line)")
    for n, line in enumerate(csv.read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 2 or not parts[0].isdigit():
            raise FrontEndError(f"{csv}:{n}: expected 'timestamp_ns,filename', got {line!r}")
        rows.append((int(parts[0]), cam_dir / "data" / parts[1]))
    return rows


@dataclass
class EurocStereo:
    """A stereo EuRoC recording rooted at ``root`` (the folder holding ``mav0``, or ``mav0`` itself)."""

    root: Path

    def __post_init__(self) -> None:
        root = Path(self.root)
        self.mav0 = root if (root / "cam0").is_dir() else root / "mav0"
        if not (self.mav0 / "cam0").is_dir() or not (self.mav0 / "cam1").is_dir():
            raise FrontEndError(f"expected an EuRoC folder with mav0/cam0 and mav0/cam1 under {root}")
        left, self.T_body_left = read_euroc_camera(self.mav0 / "cam0" / "sensor.yaml")
        right, self.T_body_right = read_euroc_camera(self.mav0 / "cam1" / "sensor.yaml")
        self.rig = StereoRig(left, right, np.linalg.inv(self.T_body_left) @ self.T_body_right)
        lefts = _read_data_csv(self.mav0 / "cam0")
        rights = dict(_read_data_csv(self.mav0 / "cam1"))
        self.frames = [Frame(i, ns * 1e-9, path, rights[ns]) for i, (ns, path) in enumerate(lefts) if ns in rights]
        if not self.frames:
            raise FrontEndError(f"no stereo pairs with matching time stamps in {self.mav0}")

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self):
        return iter(self.frames)

    def ground_truth_file(self) -> Path | None:
        """A TUM ground-truth file beside ``mav0`` (``*groundtruth*.txt``), if there is one."""
        found = sorted(self.mav0.parent.glob("*groundtruth*.txt"))
        return found[0] if found else None
