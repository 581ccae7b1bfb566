"""The ``lidar3d`` plug-in: a folder of point clouds in, ``prior`` + ``between`` factors out.

Consecutive clouds (PLY files in name order) are registered with small_gicp (:func:`register_clouds`), each
from the previous relative pose (constant velocity), and posted as ``between`` factors carrying the
registration's own covariance. Cloud ``k`` is pose ``"<robot>/<k>"``; the first is anchored at ``anchor``.
"""

from __future__ import annotations

import time
from pathlib import Path

import gtsam
import numpy as np

from frontends.base import FrontEnd, FrontEndError, FrontEndReport, ServiceLink, covariance_wire, key, pose_wire
from frontends.laser.config import CloudRegistrationConfig
from frontends.laser.registration3d import read_cloud, register_clouds

#: Anchor sigmas (rad, rad, rad, m, m, m) of the first cloud's pose.
ANCHOR_SIGMAS = [1e-3] * 3 + [1e-3] * 3


def cloud_files(folder: Path) -> list[Path]:
    """The folder's ``*.ply`` files in name order (zero-padded names keep time order)."""
    if not folder.is_dir():
        raise FrontEndError(f"expected a folder of .ply point clouds, {folder} is not a folder")
    files = sorted(folder.glob("*.ply"))
    if len(files) < 2:
        raise FrontEndError(f"{folder}: expected at least two .ply clouds to register, found {len(files)}")
    return files


class CloudFrontEnd(FrontEnd):
    """3D lidar odometry by GICP between consecutive clouds."""

    name = "lidar3d"

    def __init__(self, config: CloudRegistrationConfig | None = None) -> None:
        self.config = config or CloudRegistrationConfig()

    def run(self, source: Path, link: ServiceLink, robot: str, anchor: gtsam.Pose3 | None = None
            ) -> FrontEndReport:
        start = time.perf_counter()
        files = cloud_files(Path(source))
        report = FrontEndReport(self.name, robot, measurements=len(files), keyframes=len(files))
        link.add({"type": "prior", "key": key(robot, 0), "pose": pose_wire(anchor or gtsam.Pose3()),
                  "sigmas": ANCHOR_SIGMAS, "id": f"lidar3d-{robot}-prior"})
        previous = read_cloud(files[0])
        guess = np.eye(4)
        register_s = 0.0
        for k, path in enumerate(files[1:], start=1):
            cloud = read_cloud(path)
            t0 = time.perf_counter()
            match = register_clouds(cloud, previous, guess, self.config)
            register_s += time.perf_counter() - t0
            if not match.converged:
                raise FrontEndError(f"{path.name}: registration to {files[k - 1].name} did not converge")
            link.add({"type": "between", "from": key(robot, k - 1), "to": key(robot, k),
                      "measured": pose_wire(gtsam.Pose3(match.T_target_source)),
                      "covariance": covariance_wire(match.covariance), "id": f"lidar3d-{robot}-odo-{k}"})
            previous, guess = cloud, match.T_target_source
        link.flush()
        report.wall_s = time.perf_counter() - start
        report.extra = {"register_s": register_s, "clouds": [p.name for p in files]}
        return report
