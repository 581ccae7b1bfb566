"""IMU factors in the session: preintegration against GTSAM's own, end interpolation, rejections, outputs,
checkpoint/restore with velocity and bias states."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from pydantic import TypeAdapter, ValidationError

from api.render import trajectory_json
from backend import imu
from backend.conventions import PoseKey
from backend.errors import ConflictError, InputError
from backend.factors.specs import FactorSpec, ImuParams
from backend.session import Session

ADAPTER = TypeAdapter(FactorSpec)
PARAMS = {"accel_noise_density": 2e-3, "gyro_noise_density": 1.7e-4, "accel_bias_random_walk": 3e-3,
          "gyro_bias_random_walk": 2e-5, "integration_sigma": 1e-7, "gravity": [0.0, 0.0, -9.81],
          "initial_bias": [0.01, -0.02, 0.03, 1e-3, -2e-3, 3e-3], "max_sample_gap_s": 0.02}
ACC = np.array([0.5, -0.2, 9.81])  # constant specific force, m/s²
GYRO = np.array([0.05, -0.1, 0.3])  # constant rate, rad/s


def samples(t0: float, t1: float, rate: float = 200.0, offset: float = 0.0) -> list[list[float]]:
    ts = np.arange(t0 + offset, t1 + 1.0 / rate, 1.0 / rate)
    return [[float(t), *ACC, *GYRO] for t in ts]


def spec(**fields):
    return ADAPTER.validate_python(fields)


def prior(key="r/0", stamp=0.0):
    return spec(type="prior", key=key, stamp=stamp, pose={"t": [1.0, 2.0, 3.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]},
                sigmas=[1e-3] * 6)


def imu_factor(a: int, b: int, t0: float, t1: float, first: bool = False, **extra):
    fields = {"type": "imu", "from": f"r/{a}", "to": f"r/{b}", "to_stamp": t1, "samples": samples(t0, t1)}
    if first:
        fields.update(params=PARAMS, from_velocity=[1.0, 0.0, 0.0], from_velocity_sigma=0.01)
    fields.update(extra)
    return spec(**fields)


def imu_session(n: int = 3, dt: float = 0.2) -> Session:
    s = Session()
    s.apply([prior()])
    for k in range(n):
        s.apply([imu_factor(k, k + 1, k * dt, (k + 1) * dt, first=(k == 0))])
    return s


def snapshot(s: Session):
    values = s.estimate()
    return (s.num_factors, s.num_poses, s.version, len(s.records), dict(s._stamps), set(s._imu_keys),
            dict(s._imu_params), [values.atPose3(k).matrix().tobytes() for k in sorted(s._known)])


# --- preintegration ----------------------------------------------------------------------------------------
def test_session_factor_equals_a_hand_built_combined_imu_factor():
    s = imu_session(1)
    record = next(r for r in s.records if r.spec.type == "imu" and r.role is None)
    p = ImuParams(**PARAMS)
    gparams = gtsam.PreintegrationCombinedParams(np.array(PARAMS["gravity"]))
    for setter, sigma in ((gparams.setAccelerometerCovariance, p.accel_noise_density),
                          (gparams.setGyroscopeCovariance, p.gyro_noise_density),
                          (gparams.setIntegrationCovariance, p.integration_sigma),
                          (gparams.setBiasAccCovariance, p.accel_bias_random_walk),
                          (gparams.setBiasOmegaCovariance, p.gyro_bias_random_walk)):
        setter(np.eye(3) * sigma**2)
    b = np.array(PARAMS["initial_bias"])
    pim = gtsam.PreintegratedCombinedMeasurements(gparams, gtsam.imuBias.ConstantBias(b[:3], b[3:]))
    # Samples on a 5 ms grid from 0 to 0.2 s: 40 sub-intervals of the (constant) signal.
    for _ in range(40):
        pim.integrateMeasurement(ACC, GYRO, 0.005)
    codec = s.codec
    k0, k1 = PoseKey("r", 0), PoseKey("r", 1)
    ours = record.gtsam_factor
    theirs = gtsam.CombinedImuFactor(codec.pose(k0), codec.velocity(k0), codec.pose(k1), codec.velocity(k1),
                                     codec.bias(k0), codec.bias(k1), pim)
    values = gtsam.Values(s.estimate())
    rng = np.random.default_rng(1)
    for _ in range(3):  # at the estimate and at perturbed points
        assert ours.error(values) == pytest.approx(theirs.error(values), rel=1e-9, abs=1e-12)
        values.update(codec.pose(k1), values.atPose3(codec.pose(k1)).retract(rng.normal(0, 0.01, 6)))
        values.update(codec.bias(k0), gtsam.imuBias.ConstantBias(rng.normal(0, 0.01, 3), rng.normal(0, 1e-3, 3)))
    # The new pose is the IMU prediction from the prior and the first velocity.
    predicted = pim.predict(gtsam.NavState(s.pose(k0), np.array([1.0, 0.0, 0.0])),
                            gtsam.imuBias.ConstantBias(b[:3], b[3:]))
    assert np.allclose(s.pose(k1).translation(), predicted.pose().translation(), atol=1e-3)


def test_end_interpolation_is_exact_for_a_linear_signal():
    t = np.arange(0.0, 0.31, 0.01)
    signal = np.column_stack([t, 1 + 2 * t, -t, 9.8 + 0 * t, 0.1 * t, 0.2 + 0 * t, -0.3 * t])
    t0, t1 = 0.0137, 0.2861  # between samples at both ends
    acc, gyro, dt = imu.resample(signal, t0, t1, ImuParams(max_sample_gap_s=0.02))
    assert dt.sum() == pytest.approx(t1 - t0, abs=1e-15)
    knots = np.concatenate(([t0], np.cumsum(dt) + t0))
    mid = 0.5 * (knots[:-1] + knots[1:])
    assert knots[1] == pytest.approx(0.02) and knots[-2] == pytest.approx(0.28)
    assert np.allclose(acc[:, 0], 1 + 2 * mid, atol=1e-12)
    assert np.allclose(gyro[:, 2], -0.3 * mid, atol=1e-12)
    # Splitting the interval at any stamp integrates the same sub-intervals.
    a1, _, d1 = imu.resample(signal[t < 0.165], t0, 0.15, ImuParams(max_sample_gap_s=0.02))
    a2, _, d2 = imu.resample(signal[t > 0.135], 0.15, t1, ImuParams(max_sample_gap_s=0.02))
    assert np.allclose(np.concatenate((a1, a2))[:, 0], 1 + 2 * np.concatenate((
        0.5 * (np.r_[t0, t[(t > t0) & (t < 0.15)]] + np.r_[t[(t > t0) & (t < 0.15)], 0.15]),
        0.5 * (np.r_[0.15, t[(t > 0.15) & (t < t1)]] + np.r_[t[(t > 0.15) & (t < t1)], t1]))), atol=1e-12)
    assert d1.sum() + d2.sum() == pytest.approx(t1 - t0, abs=1e-15)


def test_sub_intervals_take_the_interpolated_signal_at_their_midpoints():
    """The definition, on random signals and intervals (ends between samples, on them, or beyond them)."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        t = np.cumsum(rng.uniform(0.002, 0.01, size=int(rng.integers(1, 40))))
        signal = np.column_stack([t, rng.normal(size=(len(t), 6))])
        t0 = t[0] + rng.choice([0.0, rng.uniform(-0.01, 0.01)])
        t1 = max(t[-1] + rng.choice([0.0, rng.uniform(-0.01, 0.01)]), t0 + 1e-3)
        acc, gyro, dt = imu.resample(signal, t0, t1, ImuParams(max_sample_gap_s=0.02))
        knots = np.concatenate(([t0], t[(t > t0 + imu.STAMP_TOLERANCE) & (t < t1 - imu.STAMP_TOLERANCE)], [t1]))
        np.testing.assert_allclose(dt, np.diff(knots), rtol=0, atol=1e-15)
        mid = 0.5 * (knots[:-1] + knots[1:])
        expected = np.column_stack([np.interp(mid, t, signal[:, 1 + i]) for i in range(6)])
        np.testing.assert_allclose(np.hstack((acc, gyro)), expected, rtol=0, atol=1e-12)


def test_preintegrated_summary_reproduces_the_raw_factor():
    s = imu_session(1)
    raw = next(r for r in s.records if r.spec.type == "imu" and r.role is None).gtsam_factor
    pim = raw.preintegratedMeasurements()
    tokens = pim.serialize().split()  # the bias Jacobians are not exposed by the bindings
    H_acc = np.array(tokens[-285:-258], dtype=float).reshape(9, 3, order="F")
    H_omega = np.array(tokens[-256:-229], dtype=float).reshape(9, 3, order="F")
    q = pim.deltaRij().toQuaternion()
    summary = {"delta_q_wxyz": [q.w(), q.x(), q.y(), q.z()], "delta_p": pim.deltaPij().tolist(),
               "delta_v": pim.deltaVij().tolist(), "delta_t": pim.deltaTij(),
               "covariance": pim.preintMeasCov().tolist(), "bias": PARAMS["initial_bias"],
               "bias_jacobian": np.hstack((H_acc, H_omega)).tolist()}
    s2 = Session()
    s2.apply([prior(), spec(type="imu", **{"from": "r/0"}, to="r/1", preintegrated=summary, params=PARAMS,
                            from_velocity=[1.0, 0.0, 0.0], from_velocity_sigma=0.01)])
    other = next(r for r in s2.records if r.spec.type == "imu" and r.role is None).gtsam_factor
    values = gtsam.Values(s.estimate())
    values.update(s.codec.bias(PoseKey("r", 0)), gtsam.imuBias.ConstantBias(np.full(3, 0.05), np.full(3, 0.01)))
    assert other.error(values) == pytest.approx(raw.error(values), rel=1e-6)


# --- rejections --------------------------------------------------------------------------------------------
def _bad(kind: str):
    good = samples(0.6, 0.8)
    if kind == "unsorted":
        return {"samples": [good[1], good[0], *good[2:]]}
    if kind == "repeated":
        return {"samples": [good[0], good[0], *good[1:]]}
    if kind == "gap":
        return {"samples": good[:10] + good[16:]}
    if kind == "outside":
        return {"samples": good + [[1.5, *ACC, *GYRO]]}
    if kind == "not covering":
        return {"samples": good[:20]}
    if kind == "absurd":
        rows = [list(r) for r in good]
        rows[5][1] = 1e6
        return {"samples": rows}
    if kind == "nan":
        rows = [list(r) for r in good]
        rows[5][4] = float("nan")
        return {"samples": rows}
    if kind == "none":
        return {"samples": []}
    if kind == "no stamp":
        return {"to_stamp": None}
    if kind == "from after to":
        return {"to_stamp": 0.5, "samples": samples(0.5, 0.6)}
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["unsorted", "repeated", "gap", "outside", "not covering", "absurd", "nan",
                                  "none", "no stamp", "from after to"])
def test_bad_imu_input_is_rejected_and_changes_nothing(kind):
    s = imu_session(3)
    before = snapshot(s)
    fields = {"type": "imu", "from": "r/3", "to": "r/4", "to_stamp": 0.8, "samples": samples(0.6, 0.8),
              **_bad(kind)}
    fields = {k: v for k, v in fields.items() if v is not None}
    with pytest.raises((InputError, ValidationError)) as info:
        s.apply([prior("r/9", 5.0), spec(**fields)])
    if isinstance(info.value, InputError):
        assert info.value.field and info.value.field.startswith("factors[1]."), info.value.field
    assert snapshot(s) == before


def test_params_are_sent_once_and_required_first():
    s = Session()
    s.apply([prior()])
    with pytest.raises(InputError) as info:
        s.apply([imu_factor(0, 1, 0.0, 0.2)])
    assert info.value.field == "factors[0].params"
    s.apply([imu_factor(0, 1, 0.0, 0.2, first=True)])
    with pytest.raises(InputError) as info:
        s.apply([imu_factor(1, 2, 0.2, 0.4, params={**PARAMS, "gravity": [0, 0, -9.8]})])
    assert info.value.field == "factors[0].params"
    s.apply([imu_factor(1, 2, 0.2, 0.4, params=PARAMS)])  # identical: accepted


def test_imu_factors_cannot_be_retracted():
    s = Session()
    s.apply([prior(), imu_factor(0, 1, 0.0, 0.2, first=True, id="imu-1")])
    with pytest.raises(ConflictError):
        s.retract("imu-1")


# --- outputs -----------------------------------------------------------------------------------------------
def test_velocity_and_bias_appear_in_the_trajectory_json():
    s = imu_session(3)
    data = {"version": s.version, "robots": s.trajectory_arrays(), "imu": s.imu_arrays()}
    robot = trajectory_json("default", data)["robots"]["r"]
    assert len(robot["velocity"]) == len(robot["bias"]) == 4
    # constant body acceleration plus gravity compensation: speed grows from 1 m/s along the motion
    assert robot["velocity"][0] == pytest.approx([1.0, 0.0, 0.0], abs=0.05)
    assert np.linalg.norm(robot["velocity"][3]) > 1.1
    assert all(len(b) == 6 for b in robot["bias"])
    assert np.allclose(s.velocity(PoseKey("r", 3)), robot["velocity"][3])


# --- persistence -------------------------------------------------------------------------------------------
def test_checkpoint_restore_is_bit_identical_and_continues_identically():
    live = imu_session(3)
    live.checkpoint()
    restored = Session.from_state(live.export_state())

    def state(s: Session):
        values = s.estimate()
        return [(k, values.atPose3(s.codec.pose(PoseKey("r", i))).matrix().tobytes(),
                 np.asarray(values.atPoint3(s.codec.velocity(PoseKey("r", i)))).tobytes(),
                 values.atConstantBias(s.codec.bias(PoseKey("r", i))).vector().tobytes())
                for k, i in enumerate(s.trajectory_arrays()["r"][0].tolist())]

    assert state(restored) == state(live)
    for s in (live, restored):
        s.apply([imu_factor(3, 4, 0.6, 0.8), spec(type="position", key="r/4", position=[1.3, 2.0, 3.0],
                                                   sigmas=[0.1] * 3)])
        s.apply([imu_factor(4, 5, 0.8, 1.0)])
    assert state(restored) == state(live)
    assert [r.index for r in restored.records] == [r.index for r in live.records]


def test_interpolation_matches_numpy_interp_with_constant_ends() -> None:
    from backend.imu import _value_at

    rng = np.random.default_rng(11)
    for n in (1, 2, 7, 40):
        t = np.cumsum(rng.uniform(0.001, 0.01, size=n))
        values = rng.normal(size=(n, 6))
        x = np.sort(rng.uniform(t[0] - 0.02, t[-1] + 0.02, size=25))
        expected = np.column_stack([np.interp(x, t, values[:, i]) for i in range(6)])
        got = np.array([_value_at(float(xi), t, values) for xi in x])
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
