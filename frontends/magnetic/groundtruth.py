"""Ground truth from ``POSI`` reference points: latitude/longitude to local East-North metres, time-interpolated."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from frontends.base import FrontEndError

_WGS84_A = 6378137.0  # semi-major axis, m
_WGS84_E2 = 6.69437999014e-3  # first eccentricity squared


@dataclass(frozen=True)
class LocalTangentPlane:
    """East-North metres about ``(lat0_deg, lon0_deg)`` on the WGS84 ellipsoid (radii of curvature at the origin;
    the error is below 1 mm over the few hundred metres of a building)."""

    lat0_deg: float
    lon0_deg: float

    def _radii(self) -> tuple[float, float]:
        s = np.sin(np.radians(self.lat0_deg))
        w = np.sqrt(1.0 - _WGS84_E2 * s * s)
        meridian = _WGS84_A * (1.0 - _WGS84_E2) / w**3
        normal = _WGS84_A / w
        return meridian, normal

    def to_local(self, lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
        """``(N, 2)`` East, North in metres."""
        meridian, normal = self._radii()
        east = np.radians(np.asarray(lon_deg) - self.lon0_deg) * normal * np.cos(np.radians(self.lat0_deg))
        north = np.radians(np.asarray(lat_deg) - self.lat0_deg) * meridian
        return np.column_stack([east, north])

    def to_geodetic(self, east_north: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`to_local`: ``(lat_deg, lon_deg)``."""
        meridian, normal = self._radii()
        en = np.atleast_2d(east_north)
        lat = self.lat0_deg + np.degrees(en[:, 1] / meridian)
        lon = self.lon0_deg + np.degrees(en[:, 0] / (normal * np.cos(np.radians(self.lat0_deg))))
        return lat, lon


@dataclass(frozen=True)
class GroundTruth:
    """Reference points ``xy`` (m, ENU) at times ``t`` (s, app clock), linearly interpolated between them."""

    t: np.ndarray
    xy: np.ndarray

    @classmethod
    def from_posi(cls, posi: np.ndarray, plane: LocalTangentPlane) -> GroundTruth:
        """From ``(M, 3)`` rows ``[t, lat_deg, lon_deg]``."""
        if len(posi) < 2 or np.any(np.diff(posi[:, 0]) < 0):
            raise FrontEndError(f"ground truth needs >= 2 POSI points in time order, got {len(posi)}")
        return cls(posi[:, 0].copy(), plane.to_local(posi[:, 1], posi[:, 2]))

    def at(self, t: np.ndarray | float) -> np.ndarray:
        """``(N, 2)`` positions at ``t``, clamped to the first/last point outside the reference interval."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return np.column_stack([np.interp(t, self.t, self.xy[:, 0]), np.interp(t, self.t, self.xy[:, 1])])
