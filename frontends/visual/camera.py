"""Camera models: pinhole with radial-tangential distortion, and a rectified stereo pair.

Pixels are ``(u, v)`` with the origin at the centre of the top-left pixel (OpenCV's convention); ``K`` holds
``fx, fy, cx, cy`` in pixels; distortion coefficients are OpenCV's ``[k1, k2, p1, p2(, k3)]``. Camera frames are
OpenCV's: x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from frontends.base import FrontEndError

UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera: intrinsics ``fx, fy, cx, cy`` (pixels), ``distortion`` (OpenCV radial-tangential)
    and image ``width`` x ``height`` (pixels)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0 and self.width > 0 and self.height > 0):
            raise FrontEndError(f"camera needs positive focal lengths and size, got fx={self.fx} fy={self.fy} "
                                f"size={self.width}x{self.height}")
        if len(self.distortion) not in (0, 4, 5, 8):
            raise FrontEndError(f"expected 0, 4, 5 or 8 distortion coefficients, got {len(self.distortion)}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        return np.asarray(self.distortion if self.distortion else np.zeros(4), dtype=np.float64)

    @property
    def focal(self) -> float:
        """The geometric mean focal length (pixels): turns a pixel threshold into a normalised one."""
        return float(np.sqrt(self.fx * self.fy))

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) points in the camera frame (metres, z > 0) to (N, 2) distorted pixels."""
        points = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        uv, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def undistort(self, uv: np.ndarray, R: np.ndarray | None = None, P: np.ndarray | None = None) -> np.ndarray:
        """(N, 2) distorted pixels to undistorted pixels of ``P`` (default: this camera's own ``K``), rotated by
        the rectifying ``R`` first if given."""
        pts = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if len(pts) == 0:
            return np.zeros((0, 2))
        # OpenCV's default 5 fixed-point iterations leave pixel-level errors in EuRoC's corners.
        out = cv2.undistortPoints(pts, self.K, self.dist, R=np.eye(3) if R is None else R,
                                  P=self.K if P is None else P, criteria=UNDISTORT_CRITERIA)
        return out.reshape(-1, 2)

    def normalised(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) distorted pixels to normalised image coordinates ``(x/z, y/z)``."""
        return self.undistort(uv, P=np.eye(3))

    def undistorted(self) -> PinholeCamera:
        """The same intrinsics without distortion (what :meth:`undistort` maps pixels onto)."""
        return PinholeCamera(self.fx, self.fy, self.cx, self.cy, self.width, self.height)


@dataclass(frozen=True)
class StereoRig:
    """Two cameras and ``T_left_right`` (4x4, metres): the right camera's pose in the left camera's frame.

    :meth:`rectify` gives the row-aligned pair OpenCV's ``stereoRectify`` computes (zero skew, common focal
    length); features are rectified point-wise, which is cheaper than remapping whole images."""

    left: PinholeCamera
    right: PinholeCamera
    T_left_right: np.ndarray
    _rect: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T_left_right[:3, 3]))

    def rectify(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(R1, R2, P1, P2)`` of ``cv2.stereoRectify`` (``alpha = 0``): rotations taking each camera's rays
        into the common rectified frame and the 3x4 projections of that frame (``P2[0, 3] = -f * baseline``)."""
        if not self._rect:
            T_right_left = np.linalg.inv(self.T_left_right)
            R1, R2, P1, P2, *_ = cv2.stereoRectify(
                self.left.K, self.left.dist, self.right.K, self.right.dist, (self.left.width, self.left.height),
                T_right_left[:3, :3].copy(), T_right_left[:3, 3].reshape(3, 1).copy(),
                flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
            self._rect.update(R1=R1, R2=R2, P1=P1, P2=P2)
        r = self._rect
        return r["R1"], r["R2"], r["P1"], r["P2"]

    def rectified_camera(self) -> PinholeCamera:
        """The undistorted pinhole camera of the rectified left image (same for the right, shifted by the
        baseline)."""
        _, _, P1, _ = self.rectify()
        return PinholeCamera(P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2], self.left.width, self.left.height)

    def T_left_rectified(self) -> np.ndarray:
        """The rectified left frame in the original left camera frame (4x4): rotation ``R1^T``."""
        R1, _, _, _ = self.rectify()
        T = np.eye(4)
        T[:3, :3] = R1.T
        return T

    def rectified_baseline_m(self) -> float:
        _, _, _, P2 = self.rectify()
        return float(-P2[0, 3] / P2[0, 0])
