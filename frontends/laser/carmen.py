"""Reading CARMEN logs (``.clf``, ``.clf.bz2``): laser scans with their poses, wheel odometry, timestamps.

Supported messages (everything else, ``PARAM`` and comments included, is skipped):

- ``FLASER`` / ``RLASER`` ``n r_1..r_n x y theta odom_x odom_y odom_theta ipc_timestamp host logger_timestamp``
  (the old front/rear laser format; the field of view and angular increment are CARMEN's own guesses from the
  number of beams, ``carmen_laser_guess_*``: 180/181 beams are 1° apart from -90°);
- ``ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode n r_1..r_n m e_1..e_m
  laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv forward_safety side_safety turn_axis
  ipc_timestamp host logger_timestamp``;
- ``ODOM x y theta tv rv accel ipc_timestamp host logger_timestamp``.

Timestamps are the ``ipc_timestamp`` (seconds), which is what the Freiburg relation files refer to.
"""

from __future__ import annotations

import bz2
import gzip
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from frontends.base import FrontEndError

log = logging.getLogger(__name__)

LASER_MESSAGES = ("FLASER", "RLASER")


@dataclass(frozen=True)
class LaserScan:
    """One planar scan. ``ranges`` in metres, beam ``i`` at ``start_angle + i * angle_increment`` (rad) in the
    laser frame; ``T_odom_laser`` and ``T_odom_robot`` are ``(x, y, theta)`` in the odometry frame (m, rad)."""

    stamp: float
    ranges: np.ndarray
    start_angle: float
    angle_increment: float
    max_range: float
    T_odom_laser: tuple[float, float, float]
    T_odom_robot: tuple[float, float, float]
    message: str

    def angles(self) -> np.ndarray:
        return self.start_angle + self.angle_increment * np.arange(self.ranges.size)

    def points(self, min_range: float = 0.0, max_range: float | None = None) -> np.ndarray:
        """The valid returns as an ``(N, 2)`` array in the laser frame (m): out of range and max-range
        readings (no return) are dropped."""
        upper = self.max_range if max_range is None else min(max_range, self.max_range)
        r = self.ranges
        valid = (r > min_range) & (r < upper) & np.isfinite(r)
        a = self.angles()[valid]
        return np.column_stack((r[valid] * np.cos(a), r[valid] * np.sin(a)))


@dataclass(frozen=True)
class Odometry:
    """An ``ODOM`` message: ``T_odom_robot`` as ``(x, y, theta)`` (m, rad), velocities in m/s and rad/s."""

    stamp: float
    T_odom_robot: tuple[float, float, float]
    tv: float
    rv: float


def guess_fov(n: int) -> float:
    """CARMEN's ``carmen_laser_guess_fov`` (rad) for the old laser messages, which carry no geometry."""
    degrees = {181: 180.0, 180: 179.0, 361: 180.0, 360: 179.5, 401: 100.0, 400: 99.75}
    return math.radians(degrees.get(n, 180.0))


def guess_angle_increment(n: int) -> float:
    """CARMEN's ``carmen_laser_guess_angle_increment`` (rad)."""
    if n in (180, 181):
        return math.pi / 180.0
    if n in (360, 361):
        return math.pi / 360.0
    if n in (400, 401):
        return math.pi / 720.0
    return guess_fov(n) / (n - 1)


def _open(path: Path):
    if path.suffix == ".bz2":
        return bz2.open(path, "rt", encoding="ascii", errors="replace")
    if path.suffix == ".gz":
        return gzip.open(path, "rt", encoding="ascii", errors="replace")
    return path.open("r", encoding="ascii", errors="replace")


def _floats(fields: list[str], start: int, count: int, where: str) -> list[float]:
    if len(fields) < start + count:
        raise FrontEndError(f"{where}: expected at least {start + count} fields, got {len(fields)}")
    try:
        return [float(v) for v in fields[start:start + count]]
    except ValueError as exc:
        raise FrontEndError(f"{where}: expected numbers in fields {start}..{start + count - 1}: {exc}") from exc


def _old_laser(fields: list[str], where: str, max_range: float) -> LaserScan:
    n = int(_floats(fields, 1, 1, where)[0])
    ranges = np.asarray(_floats(fields, 2, n, where))
    x, y, th, ox, oy, oth, stamp = _floats(fields, 2 + n, 7, where)
    return LaserScan(stamp, ranges, -math.pi / 2, guess_angle_increment(n), max_range, (x, y, th), (ox, oy, oth),
                     fields[0])


def _robot_laser(fields: list[str], where: str) -> LaserScan:
    _, start, _fov, resolution, max_range, _acc, _mode, n = _floats(fields, 1, 8, where)
    n = int(n)
    ranges = np.asarray(_floats(fields, 9, n, where))
    m = int(_floats(fields, 9 + n, 1, where)[0])
    lx, ly, lth, rx, ry, rth, _tv, _rv, _fwd, _side, _axis, stamp = _floats(fields, 10 + n + m, 12, where)
    return LaserScan(stamp, ranges, start, resolution, max_range, (lx, ly, lth), (rx, ry, rth), fields[0])


def _odometry(fields: list[str], where: str) -> Odometry:
    x, y, th, tv, rv, _accel, stamp = _floats(fields, 1, 7, where)
    return Odometry(stamp, (x, y, th), tv, rv)


def read_carmen(path: Path | str, lasers: tuple[str, ...] = ("FLASER", "ROBOTLASER1"),
                max_range: float = 81.9) -> Iterator[LaserScan | Odometry]:
    """The log's laser scans (of the message types in ``lasers``) and odometry, in file order.

    ``max_range`` (m) is used for the old laser messages, which do not carry it (SICK LMS: 81.9 m); readings at
    or beyond it are treated as no return."""
    path = Path(path)
    if not path.is_file():
        raise FrontEndError(f"expected a CARMEN log (.clf or .clf.bz2), {path} is not a file")
    with _open(path) as f:
        for number, line in enumerate(f, 1):
            fields = line.split()
            if not fields or fields[0].startswith("#"):
                continue
            kind, where = fields[0], f"{path.name}:{number} ({fields[0]})"
            if kind == "ODOM":
                yield _odometry(fields, where)
            elif kind in lasers and kind in LASER_MESSAGES:
                yield _old_laser(fields, where, max_range)
            elif kind in lasers and kind == "ROBOTLASER1":
                yield _robot_laser(fields, where)


def read_scans(path: Path | str, lasers: tuple[str, ...] = ("FLASER", "ROBOTLASER1"),
               max_range: float = 81.9) -> list[LaserScan]:
    """Only the laser scans of :func:`read_carmen`, in file order (the order they were logged in: the Intel
    log's ipc timestamps step back by up to 0.6 s 631 times, so they are not sorted by)."""
    scans = [m for m in read_carmen(path, lasers, max_range) if isinstance(m, LaserScan)]
    if not scans:
        raise FrontEndError(f"{path}: expected {' or '.join(lasers)} messages, found none")
    backwards = int(np.sum(np.diff([s.stamp for s in scans]) < 0))
    if backwards:
        log.warning("%s: laser timestamps step back %d times; keeping the file's order", path, backwards)
    return scans
