"""Reader for GetSensorData logs (LOPSI, CAR-CSIC; the IPIN competition format).

Each line is ``TYPE;AppTimestamp(s);...``; the header (``%`` lines) documents every type. We read:

- ``ACCE;AppTs;SensorTs;ax;ay;az;acc`` (m/s², device frame), ``GYRO`` (rad/s), ``MAGN`` (µT; the header writes
  ``Mag_X;;Mag_Y`` but the data has no empty field, so empty fields are dropped),
- ``AHRS;AppTs;SensorTs;pitch;roll;yaw (deg);q2;q3;q4;acc``: Android's rotation vector, the vector part of the
  unit quaternion rotating device coordinates into the East-North-Up world frame (``w = sqrt(1 - |q|²)``),
- ``POSI;Ts;counter;lat;lon;floor;building``: reference points, stamped on the app clock.

Sensor timestamps have their own origin; they are moved onto the app clock (the one ``POSI`` uses) by the
lowest percentile of ``app - sensor`` per sensor, because the app stamps a sample when it is delivered, which is
never before it was measured.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from frontends.base import FrontEndError

log = logging.getLogger(__name__)

# numeric fields read after the type (a trailing accuracy field is ignored)
_FIELDS = {"ACCE": 5, "GYRO": 5, "MAGN": 5, "AHRS": 8, "POSI": 6}
_CLOCK_PERCENTILE = 1.0


@dataclass(frozen=True)
class SensorLog:
    """One log on the app clock (seconds).

    ``acce``, ``gyro``, ``magn``: ``(N, 4)`` rows ``[t, x, y, z]`` in the device frame (m/s², rad/s, µT).
    ``ahrs_quat_wxyz``: ``(N, 5)`` rows ``[t, w, x, y, z]`` rotating device coordinates into ENU.
    ``posi``: ``(M, 3)`` rows ``[t, lat_deg, lon_deg]``; ``floor`` and ``building`` per point.
    """

    path: Path
    device: str
    acce: np.ndarray
    gyro: np.ndarray
    magn: np.ndarray
    ahrs_quat_wxyz: np.ndarray
    posi: np.ndarray
    floor: np.ndarray
    building: np.ndarray

    @property
    def start_s(self) -> float:
        return float(self.posi[0, 0]) if len(self.posi) else float(self.acce[0, 0])

    @property
    def end_s(self) -> float:
        return float(self.posi[-1, 0]) if len(self.posi) else float(self.acce[-1, 0])


def parse_rows(lines: list[str] | object, path: Path | str = "<text>") -> dict[str, np.ndarray]:
    """The numeric rows of each type we read, as float arrays (``TYPE`` dropped, empty fields dropped)."""
    rows: dict[str, list[list[float]]] = {name: [] for name in _FIELDS}
    for number, line in enumerate(lines, start=1):
        kind = line[:4]
        if kind not in rows:
            continue
        fields = [f for f in line.rstrip("\r\n").split(";")[1:] if f.strip() != ""]
        width = _FIELDS[kind]
        if len(fields) < width:
            raise FrontEndError(f"{path}:{number}: a {kind} line needs {width} numeric fields after the type, "
                                f"got {len(fields)}: {line.strip()!r}")
        try:
            rows[kind].append([float(f) for f in fields[:width]])
        except ValueError as exc:
            raise FrontEndError(f"{path}:{number}: {kind} fields must be numbers ({exc}): {line.strip()!r}") from exc
    return {kind: np.asarray(r, dtype=float).reshape(-1, _FIELDS[kind]) for kind, r in rows.items()}


def _on_app_clock(rows: np.ndarray, kind: str, path: Path | str) -> np.ndarray:
    """``[t_app, values...]``: sensor timestamps shifted onto the app clock, sorted and strictly increasing."""
    if len(rows) < 2:
        raise FrontEndError(f"{path}: expected {kind} samples, found {len(rows)}")
    offset = np.percentile(rows[:, 0] - rows[:, 1], _CLOCK_PERCENTILE)
    t = rows[:, 1] + offset
    order = np.argsort(t, kind="stable")
    out = np.column_stack([t[order], rows[order, 2:]])
    keep = np.concatenate([[True], np.diff(out[:, 0]) > 0])
    return out[keep]


def _device(header: list[str]) -> str:
    for line in header:
        if line.startswith("% Model:"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def read_log(path: Path | str, text: str | None = None) -> SensorLog:
    """Read one GetSensorData log (or ``text`` as if it were its contents)."""
    path = Path(path)
    if text is None:
        try:
            text = path.read_text(encoding="utf-8", errors="replace")
        except OSError as exc:
            raise FrontEndError(f"cannot read GetSensorData log {path}: {exc}") from exc
    lines = text.splitlines()
    rows = parse_rows(lines, path)
    ahrs = _on_app_clock(rows["AHRS"], "AHRS", path)
    xyz = ahrs[:, 4:7]
    norm2 = np.sum(xyz**2, axis=1)
    if np.any(norm2 > 1.0 + 1e-3):
        raise FrontEndError(f"{path}: AHRS quaternion vector parts must have norm <= 1 (Android rotation vector)")
    quat = np.column_stack([ahrs[:, 0], np.sqrt(np.clip(1.0 - norm2, 0.0, 1.0)), xyz])
    posi = rows["POSI"]
    return SensorLog(
        path=path, device=_device([ln for ln in lines[:40] if ln.startswith("%")]),
        acce=_on_app_clock(rows["ACCE"], "ACCE", path)[:, :4], gyro=_on_app_clock(rows["GYRO"], "GYRO", path)[:, :4],
        magn=_on_app_clock(rows["MAGN"], "MAGN", path)[:, :4], ahrs_quat_wxyz=quat,
        posi=posi[:, [0, 2, 3]], floor=posi[:, 4].astype(int), building=posi[:, 5].astype(int))
