"""KITTI odometry layout: ``image_0/`` (or ``image_l/``, ``image_2/``) + optional right images, ``calib.txt``,
``poses.txt`` (one 3x4 ``T_world_cam`` per frame, row-major) and optional ``times.txt``.

``calib.txt`` rows are 3x4 projection matrices ``P = K [I | t]`` of rectified cameras, either labelled
(``P0: ...``) or bare, one per line; ``P0`` is the left grey camera, ``P1`` the right one
(``P1[0, 3] = -fx * baseline``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backend.errors import InputError
from backend.io.trajectory import Trajectory, read_kitti
from frontends.base import FrontEndError
from frontends.visual.camera import PinholeCamera
from frontends.visual.datasets.frames import Frame, load_grey

LEFT_FOLDERS = ("image_0", "image_l", "image_2")
RIGHT_FOLDERS = ("image_1", "image_r", "image_3")
KITTI_RATE_HZ = 10.0


def read_kitti_calib(text: str) -> list[np.ndarray]:
    """The 3x4 projection matrices of a ``calib.txt``, in file order (labels like ``P0:`` are optional)."""
    matrices = []
    for n, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if tokens and tokens[0].endswith(":"):
            if not tokens[0].startswith("P"):
                continue  # Tr:, R0_rect: ... are not projections
            tokens = tokens[1:]
        if not tokens:
            continue
        try:
            values = [float(t) for t in tokens]
        except ValueError as exc:
            raise FrontEndError(f"calib.txt:{n}: expected 12 numbers (a 3x4 projection), got {line!r}") from exc
        if len(values) != 12:
            raise FrontEndError(f"calib.txt:{n}: expected 12 numbers (a 3x4 projection), got {len(values)}")
        matrices.append(np.asarray(values).reshape(3, 4))
    if not matrices:
        raise FrontEndError("calib.txt holds no 3x4 projection matrix")
    return matrices


def camera_from_projection(P: np.ndarray, width: int, height: int) -> PinholeCamera:
    """The undistorted pinhole camera of a rectified projection ``P = K [I | t]``."""
    return PinholeCamera(float(P[0, 0]), float(P[1, 1]), float(P[0, 2]), float(P[1, 2]), width, height)


def read_kitti_poses(path: Path) -> Trajectory:
    """``poses.txt`` as a trajectory of ``T_world_cam`` (stamps None)."""
    try:
        return read_kitti(path)
    except (InputError, OSError) as exc:
        raise FrontEndError(f"{path}: expected KITTI poses (12 numbers per line): {exc}") from exc


def _first_folder(root: Path, names: tuple[str, ...]) -> Path | None:
    return next((root / n for n in names if (root / n).is_dir()), None)


@dataclass
class KittiSequence:
    """A KITTI-style sequence folder. ``camera`` is the left camera, ``baseline_m`` the stereo baseline (from
    ``P1``) when there are right images."""

    root: Path
    frames: list[Frame] = field(init=False)

    def __post_init__(self) -> None:
        root = Path(self.root)
        left_dir = _first_folder(root, LEFT_FOLDERS)
        if left_dir is None:
            raise FrontEndError(f"expected one of {', '.join(LEFT_FOLDERS)} under {root}")
        calib = root / "calib.txt"
        if not calib.is_file():
            raise FrontEndError(f"expected {calib} (3x4 projection matrices P0, P1, ...)")
        projections = read_kitti_calib(calib.read_text())
        lefts = sorted(p for p in left_dir.iterdir() if p.suffix.lower() in (".png", ".jpg"))
        if not lefts:
            raise FrontEndError(f"no .png/.jpg images in {left_dir}")
        height, width = load_grey(lefts[0]).shape
        self.camera = camera_from_projection(projections[0], width, height)
        self.baseline_m = (float(-projections[1][0, 3] / projections[1][0, 0]) if len(projections) > 1 else None)
        right_dir = _first_folder(root, RIGHT_FOLDERS)
        stamps = self._stamps(root, len(lefts))
        self.frames = [Frame(i, stamps[i], p, (right_dir / p.name) if right_dir else None)
                       for i, p in enumerate(lefts)]

    @staticmethod
    def _stamps(root: Path, n: int) -> np.ndarray:
        times = root / "times.txt"
        if times.is_file():
            stamps = np.loadtxt(times, ndmin=1)
            if len(stamps) < n:
                raise FrontEndError(f"{times} has {len(stamps)} stamps for {n} images")
            return stamps[:n]
        return np.arange(n) / KITTI_RATE_HZ

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self):
        return iter(self.frames)

    def ground_truth(self) -> Trajectory | None:
        """``poses.txt`` (``T_world_cam`` per frame), if present."""
        path = Path(self.root) / "poses.txt"
        return read_kitti_poses(path) if path.is_file() else None
