"""IMU preintegration: raw samples or an on-board summary into GTSAM's ``PreintegratedCombinedMeasurements``.

Pure functions of validated input (no session state), so a restored session rebuilds bit-identical factors:
- :func:`combined_params` turns a robot's :class:`~backend.factors.specs.ImuParams` into GTSAM's parameters;
- :func:`resample` checks raw samples against the keyframe interval and cuts them into the sub-intervals that
  are integrated: the signal is the piecewise-linear interpolation of the samples (held constant before the
  first and after the last), the knots are ``from.stamp``, every sample strictly inside, ``to.stamp``, and each
  sub-interval is integrated with the signal's value at its midpoint (the mean of its ends). The durations sum
  to exactly ``to.stamp - from.stamp``;
- :func:`preintegrate` runs GTSAM's integration; :func:`from_summary` rebuilds the same object from an on-board
  summary (``ΔR, Δp, Δv, Δt``, covariance, bias, bias Jacobians).

The preintegration is linearised about the robot's ``initial_bias`` (a pure function of the spec, never of the
estimate); the combined factor's first-order bias correction accounts for the estimate's departure from it.
"""

from __future__ import annotations

import math
from functools import lru_cache

import gtsam
import numpy as np

from backend.errors import InputError
from backend.factors.specs import ImuParams, ImuSummary

#: Seconds: samples this close to a keyframe stamp count as lying on it.
STAMP_TOLERANCE = 1e-9


@lru_cache(maxsize=256)
def _params_from_json(text: str) -> gtsam.PreintegrationCombinedParams:
    p = ImuParams.model_validate_json(text)
    params = gtsam.PreintegrationCombinedParams(np.asarray(p.gravity, dtype=float))
    eye = np.eye(3)
    params.setAccelerometerCovariance(eye * p.accel_noise_density**2)
    params.setGyroscopeCovariance(eye * p.gyro_noise_density**2)
    params.setIntegrationCovariance(eye * p.integration_sigma**2)
    params.setBiasAccCovariance(eye * p.accel_bias_random_walk**2)
    params.setBiasOmegaCovariance(eye * p.gyro_bias_random_walk**2)
    if p.body_P_sensor is not None:
        params.setBodyPSensor(p.body_P_sensor.to_gtsam())
    return params


def combined_params(p: ImuParams) -> gtsam.PreintegrationCombinedParams:
    """GTSAM's parameters of ``p`` (one shared object per distinct parameter set)."""
    return _params_from_json(p.model_dump_json())


def initial_bias(p: ImuParams) -> gtsam.imuBias.ConstantBias:
    b = np.asarray(p.initial_bias, dtype=float)
    return gtsam.imuBias.ConstantBias(b[:3], b[3:])


def bias_prior_noise(p: ImuParams) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(p.bias_prior_sigmas, dtype=float))


def resample(samples: np.ndarray, t0: float, t1: float, p: ImuParams,
             field: str = "samples") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(acc (M,3), gyro (M,3), dt (M,))`` integrating ``samples`` (N,7) exactly over ``[t0, t1]``.

    Raises :class:`InputError` naming the sample for: magnitudes above ``max_accel``/``max_gyro``, samples more
    than ``max_sample_gap_s`` outside the interval, gaps longer than ``max_sample_gap_s`` (between samples or
    between a keyframe stamp and the nearest sample), an interval with no sample near it. Timestamps are known
    to increase strictly (the spec checks it)."""
    if not t1 > t0:
        raise InputError(f"to.stamp ({t1!r}) must be later than from.stamp ({t0!r})", field="to_stamp")
    if not np.isfinite(samples).all():
        bad = int(np.argwhere(~np.isfinite(samples))[0, 0])
        raise InputError(f"samples[{bad}] is not finite", field=f"{field}[{bad}]")
    t = samples[:, 0]
    _check_magnitudes(samples, p, field)
    gap, tol = p.max_sample_gap_s, STAMP_TOLERANCE
    if t[0] < t0 - gap - tol or t[-1] > t1 + gap + tol:  # t increases, so the ends tell
        bad = 0 if t[0] < t0 - gap - tol else int(np.searchsorted(t, t1 + gap + tol, side="right"))
        raise InputError(f"samples[{bad}] at t={float(t[bad])!r} lies outside the interval [{t0!r}, {t1!r}] "
                         f"by more than max_sample_gap_s={gap:g}", field=f"{field}[{bad}]")
    if t[0] > t0 + gap + tol or t[-1] < t1 - gap - tol:
        raise InputError(f"samples cover [{float(t[0])!r}, {float(t[-1])!r}], which leaves more than "
                         f"max_sample_gap_s={gap:g} of the interval [{t0!r}, {t1!r}] without data", field=field)
    gaps = np.diff(t)
    if len(gaps) and gaps.max() > gap + tol:
        bad = int(np.argmax(gaps > gap + tol)) + 1
        raise InputError(f"samples[{bad - 1}] and samples[{bad}] are {gaps[bad - 1]:.6g} s apart, more than "
                         f"max_sample_gap_s={gap:g}", field=f"{field}[{bad}]")
    # Knots: t0, every sample strictly inside, t1. The signal is linear between consecutive knots, so its value
    # at a sub-interval's midpoint is the mean of its values at the two knots.
    first = int(np.searchsorted(t, t0 + tol, side="right"))
    last = max(first, int(np.searchsorted(t, t1 - tol, side="left")))
    knots = np.empty(last - first + 2)
    knots[0], knots[-1], knots[1:-1] = t0, t1, t[first:last]
    signal = samples[:, 1:7]
    at_knots = np.empty((len(knots), 6))
    at_knots[0], at_knots[1:-1], at_knots[-1] = _value_at(t0, t, signal), signal[first:last], _value_at(t1, t, signal)
    values = 0.5 * (at_knots[:-1] + at_knots[1:])
    # Contiguous rows reach integrateMeasurement without a copy each (measured: 1.9 against 2.2 µs a sample).
    return np.ascontiguousarray(values[:, :3]), np.ascontiguousarray(values[:, 3:]), np.diff(knots)


def _check_magnitudes(samples: np.ndarray, p: ImuParams, field: str) -> None:
    """Accelerometer and gyroscope norms against ``max_accel`` and ``max_gyro``, both in one pass."""
    sensors = samples[:, 1:7].reshape(-1, 2, 3)
    squared = np.einsum("ijk,ijk->ij", sensors, sensors)
    over = squared > (p.max_accel**2, p.max_gyro**2)
    if not over.any():
        return
    bad, column = (int(x) for x in np.argwhere(over)[0])
    norm = math.sqrt(squared[bad, column])
    name, limit, unit, which = (("accelerometer", p.max_accel, "m/s²", "accel") if column == 0 else
                                ("gyroscope", p.max_gyro, "rad/s", "gyro"))
    raise InputError(f"samples[{bad}] has a {name} magnitude of {norm:.6g} {unit}, above the "
                     f"limit {limit:g} (params.max_{which})", field=f"{field}[{bad}]")


def _value_at(x: float, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The row of ``values`` (sampled at increasing ``t``) linearly interpolated at ``x``, held constant outside
    ``[t[0], t[-1]]`` (the documented extrapolation). Scalar code: numpy's vector calls cost more at two points."""
    j = int(np.searchsorted(t, x, side="right")) - 1
    if j < 0:
        return values[0]
    if j >= len(t) - 1:
        return values[-1]
    w = (x - t[j]) / (t[j + 1] - t[j])
    return values[j] * (1.0 - w) + values[j + 1] * w


def preintegrate(p: ImuParams, acc: np.ndarray, gyro: np.ndarray,
                 dt: np.ndarray) -> gtsam.PreintegratedCombinedMeasurements:
    pim = gtsam.PreintegratedCombinedMeasurements(combined_params(p), initial_bias(p))
    integrate = pim.integrateMeasurement
    for a, w, d in zip(acc, gyro, dt.tolist(), strict=True):
        integrate(a, w, d)
    return pim


# ------------------------------------------------------------------------------- on-board summaries
_TEMPLATE_TAIL = 2 + 9 + 2 + 2 + 27 + 2 + 27 + 2 + 2 + 225  # tokens from deltaTij's end to the archive's end


def from_summary(p: ImuParams, s: ImuSummary) -> gtsam.PreintegratedCombinedMeasurements:
    """A ``PreintegratedCombinedMeasurements`` holding an on-board summary.

    GTSAM's Python bindings offer no constructor from these fields, so the object is deserialised from GTSAM's
    own archive of a fresh one with the fields replaced. The layout (tangent preintegration: ``deltaTij``, the
    9-vector ``[Log ΔR, Δp, Δv]``, the 9x3 bias Jacobians w.r.t. accelerometer and gyroscope bias, the 15x15
    covariance, all column-major) is checked on every call; a GTSAM with another layout raises RuntimeError.
    """
    bias = gtsam.imuBias.ConstantBias(np.asarray(s.bias[:3], dtype=float), np.asarray(s.bias[3:], dtype=float))
    template = gtsam.PreintegratedCombinedMeasurements(combined_params(p), bias)
    tokens = template.serialize().split()
    n = len(tokens)
    base = n - _TEMPLATE_TAIL - 1  # index of deltaTij
    expected = {base + 1: "0", base + 2: "0", base + 12: "0", base + 13: "0", base + 14: "9", base + 15: "3",
                base + 43: "9", base + 44: "3", base + 72: "0", base + 73: "0", base + 74: "15", base + 75: "15"}
    if any(tokens[i] != v for i, v in expected.items()) or float(tokens[base]) != 0.0:
        raise RuntimeError("this GTSAM build's PreintegratedCombinedMeasurements archive has an unexpected layout")
    preintegrated = np.concatenate((gtsam.Rot3.Logmap(s.delta_R), s.delta_p, s.delta_v))
    H = s.bias_jacobian_matrix
    cov = s.covariance_matrix(p)

    def fmt(values: np.ndarray) -> list[str]:
        return [repr(float(v)) for v in np.asarray(values, dtype=float).ravel(order="F")]

    tokens[base] = repr(float(s.delta_t))
    tokens[base + 3:base + 12] = fmt(preintegrated)
    tokens[base + 16:base + 43] = fmt(H[:, :3])
    tokens[base + 45:base + 72] = fmt(H[:, 3:])
    tokens[base + 76:base + 301] = fmt(cov)
    pim = gtsam.PreintegratedCombinedMeasurements(combined_params(p), bias)
    pim.deserialize(" ".join(tokens))
    if not math.isclose(pim.deltaTij(), s.delta_t, rel_tol=0, abs_tol=0):
        raise RuntimeError("GTSAM did not read back the preintegrated summary")
    return pim
