"""Pedestrian dead reckoning: steps from the accelerometer, Weinberg step lengths, heading from the AHRS/gyro,
and keyframe-to-keyframe relative poses with a covariance propagated from per-step noise.

Frames: the world is East-North-Up (the AHRS frame); a keyframe's body frame is planar, x along the walking
direction of its last step. Headings are radians counter-clockwise from East.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, filtfilt, find_peaks
from scipy.spatial.transform import Rotation, Slerp

from frontends.base import FrontEndError
from frontends.magnetic.config import HeadingConfig, KeyframeConfig, StepConfig
from frontends.magnetic.reader import SensorLog

GRAVITY_MS2 = 9.80665


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angles in (-π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a), 2.0 * np.pi)


def rotations_world_device(log: SensorLog, t: np.ndarray) -> Rotation:
    """``R_world_device`` (ENU ← device) at times ``t`` (s), slerped between AHRS samples (clamped at the ends)."""
    q = log.ahrs_quat_wxyz
    slerp = Slerp(q[:, 0], Rotation.from_quat(q[:, [2, 3, 4, 1]]))
    return slerp(np.clip(t, q[0, 0], q[-1, 0]))


def forward_heading(R_world_device: Rotation) -> np.ndarray:
    """Heading (rad, CCW from East) of the phone's +y axis projected on the horizontal plane."""
    y_world = R_world_device.apply(np.array([0.0, 1.0, 0.0]))
    return np.arctan2(y_world[:, 1], y_world[:, 0])


@dataclass(frozen=True)
class Steps:
    """Detected steps: time (s), Weinberg feature ``(a_max − a_min)^¼``, length (m) and heading (rad) each."""

    t: np.ndarray
    feature: np.ndarray
    length: np.ndarray
    heading: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    @property
    def distance(self) -> np.ndarray:
        """Distance walked after each step (m)."""
        return np.cumsum(self.length)

    def positions(self, xy0: np.ndarray) -> np.ndarray:
        """``(N, 2)`` positions after each step, from ``xy0`` (m)."""
        steps = self.length[:, None] * np.column_stack([np.cos(self.heading), np.sin(self.heading)])
        return np.asarray(xy0, dtype=float) + np.cumsum(steps, axis=0)


def detect_steps(acce: np.ndarray, config: StepConfig, t_start: float, t_end: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``(step times, Weinberg features)`` in ``[t_start, t_end]`` from ``(N, 4)`` rows ``[t, ax, ay, az]``.

    A step is a peak of the low-passed |a| at least ``min_peak_ms2`` above g; its feature is
    ``(max − min)^¼`` of |a| between the previous step (or ``max_interval_s`` before) and this one."""
    t = acce[:, 0]
    rate = 1.0 / np.median(np.diff(t))
    if rate < 4 * config.lowpass_hz:
        raise FrontEndError(f"accelerometer rate {rate:.1f} Hz is too low for a {config.lowpass_hz} Hz low-pass")
    b, a = butter(2, config.lowpass_hz / (0.5 * rate))
    magnitude = filtfilt(b, a, np.linalg.norm(acce[:, 1:4], axis=1))
    peaks, _ = find_peaks(magnitude, height=GRAVITY_MS2 + config.min_peak_ms2,
                          prominence=config.min_prominence_ms2, distance=max(1, int(config.min_interval_s * rate)))
    peaks = peaks[(t[peaks] >= t_start) & (t[peaks] <= t_end)]
    features = np.empty(len(peaks))
    for n, p in enumerate(peaks):
        first = np.searchsorted(t, t[p] - config.max_interval_s)
        if n > 0:
            first = max(first, peaks[n - 1])
        window = magnitude[first:p + 1]
        features[n] = (window.max() - window.min()) ** 0.25
    return t[peaks], features


def _gyro_heading(log: SensorLog, t: np.ndarray, t_start: float, align_s: float) -> np.ndarray:
    """Heading at ``t``: the yaw rate about gravity integrated from ``t_start``, offset so that it agrees on
    average with the AHRS heading over the first ``align_s`` seconds. No bias is removed: on these logs a bias
    from the still phase before the walk made dead reckoning worse (6.2 m against 6.0 m mean error)."""
    gyro = log.gyro
    rates = rotations_world_device(log, gyro[:, 0]).apply(gyro[:, 1:4])[:, 2]
    yaw = np.cumsum(rates * np.diff(gyro[:, 0], prepend=gyro[0, 0]))
    window = np.linspace(t_start, t_start + align_s, 50)
    offset = np.angle(np.mean(np.exp(1j * (forward_heading(rotations_world_device(log, window))
                                           - np.interp(window, gyro[:, 0], yaw)))))
    return wrap_angle(offset + np.interp(t, gyro[:, 0], yaw))


def step_headings(log: SensorLog, step_t: np.ndarray, config: HeadingConfig, t_start: float) -> np.ndarray:
    """Walking heading of each step: the circular mean over the step of the phone's forward heading."""
    edges = np.concatenate([[step_t[0] - 0.6], step_t]) if len(step_t) else np.array([t_start])
    dense = np.linspace(0.0, 1.0, 9)
    samples = edges[:-1, None] + dense[None, :] * np.diff(edges)[:, None]
    if config.source == "ahrs":
        heading = forward_heading(rotations_world_device(log, samples.ravel()))
    else:
        heading = _gyro_heading(log, samples.ravel(), t_start, config.align_s)
    heading = heading.reshape(samples.shape)
    return np.angle(np.mean(np.exp(1j * heading), axis=1))


def dead_reckon(log: SensorLog, steps_cfg: StepConfig, heading_cfg: HeadingConfig) -> Steps:
    """The steps of ``log`` between its first and last ``POSI`` time (the walk; the phone is waved and held
    still before it)."""
    t, feature = detect_steps(log.acce, steps_cfg, log.start_s, log.end_s)
    if len(t) < 2:
        raise FrontEndError(f"{log.path}: expected a walk, found {len(t)} steps between "
                            f"{log.start_s:.1f} s and {log.end_s:.1f} s")
    return Steps(t, feature, steps_cfg.weinberg_k * feature, step_headings(log, t, heading_cfg, log.start_s))


def calibrate_weinberg(features: list[np.ndarray], distances_m: list[float]) -> float:
    """The Weinberg K that makes the summed step lengths of each walk equal its known length (least squares)."""
    sums = np.array([np.sum(f) for f in features])
    d = np.asarray(distances_m, dtype=float)
    if len(sums) == 0 or np.any(sums <= 0):
        raise FrontEndError("Weinberg calibration needs walks with steps")
    return float(sums @ d / (sums @ sums))


def keyframe_steps(steps: Steps, config: KeyframeConfig) -> np.ndarray:
    """Indices of the steps after which a keyframe is placed (every N steps or M metres, and the last step).

    Keyframe 0 is the start, before step 0; entry ``k`` of the result (k >= 1) is keyframe k's last step."""
    chosen = []
    last, walked = -1, 0.0
    for i, length in enumerate(steps.length):
        walked += length
        if i - last >= config.every_steps or walked >= config.every_m:
            chosen.append(i)
            last, walked = i, 0.0
    if not chosen or chosen[-1] != len(steps) - 1:
        chosen.append(len(steps) - 1)
    return np.asarray(chosen, dtype=int)


def relative_motion(lengths: np.ndarray, headings: np.ndarray, heading_from: float, steps_cfg: StepConfig,
                    heading_cfg: HeadingConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(T_from_to as [x, y, θ], 3x3 covariance)`` of walking ``lengths`` (m) at ``headings`` (rad) from a
    keyframe whose heading is ``heading_from``; the end keyframe's heading is the last step's.

    Noise model: independent step lengths (``σ = σ_rel·L + σ_floor``), a heading random walk (variance
    ``q·L`` per step), white noise on each step's direction and on the end keyframe's heading reading. The
    covariance is that of GTSAM's Pose2 tangent at the measurement (right perturbation ``T·Exp(ξ)``:
    translation in the ``to`` frame), so it is what the server's planar shorthand expects."""
    phi = headings - heading_from
    u = np.column_stack([np.cos(phi), np.sin(phi)])
    u_perp = np.column_stack([-np.sin(phi), np.cos(phi)])
    xy = lengths @ u
    theta = float(wrap_angle(phi[-1]))
    n = len(lengths)
    J = np.zeros((3, 3 * n + 1))
    J[0:2, :n] = u.T  # d xy / d L_k
    # heading random walk w_j enters every step k >= j: d xy / d w_j = sum_{k>=j} L_k u_perp_k
    tail = np.cumsum((lengths[:, None] * u_perp)[::-1], axis=0)[::-1]
    J[0:2, n:2 * n] = tail.T
    J[2, n:2 * n] = 1.0
    J[0:2, 2 * n:3 * n] = (lengths[:, None] * u_perp).T  # white direction noise of each step
    J[2, 3 * n] = 1.0  # the end keyframe's own heading reading
    sigma_l = steps_cfg.length_sigma_rel * lengths + steps_cfg.length_sigma_m
    variances = np.concatenate([sigma_l**2, heading_cfg.sigma_rad_per_sqrt_m**2 * lengths,
                                np.full(n, heading_cfg.step_sigma_rad**2), [heading_cfg.end_sigma_rad**2]])
    cov_additive = (J * variances) @ J.T
    c, s = np.cos(theta), np.sin(theta)
    A = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # additive [x, y, θ] -> tangent at T_from_to
    cov = A @ cov_additive @ A.T
    return np.array([xy[0], xy[1], theta]), 0.5 * (cov + cov.T)
