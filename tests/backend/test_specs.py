"""Factor specs (``backend/factors/specs.py``) validated the way the API does: through the tagged union."""

from __future__ import annotations

import copy
import math

import gtsam
import numpy as np
import pytest
from pydantic import TypeAdapter, ValidationError

from backend.factors.specs import (
    BetweenFactor,
    FactorSpec,
    ImuFactor,
    LoopClosureFactor,
    PositionFactor,
    PriorFactor,
)

ADAPTER = TypeAdapter(FactorSpec)

POSE = {"t": [1.0, 2.0, 3.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]}
ROT = gtsam.Rot3.Expmap(np.array([0.3, -0.2, 0.9])).toQuaternion()
Q = [ROT.w(), ROT.x(), ROT.y(), ROT.z()]
COV = (np.diag([0.01, 0.02, 0.03, 0.1, 0.2, 0.3]) + 0.001).tolist()

PRIOR = {"type": "prior", "key": "a/0", "pose": POSE, "sigmas": [0.1] * 6}
BETWEEN = {"type": "between", "from": "a/0", "to": "a/1", "measured": {"t": [1.0, 0.0, 0.0], "q_wxyz": Q},
           "covariance": COV}
LOOP = {"type": "loop_closure", "from": "a/5", "to": "a/1", "measured": {"x": 1.0, "y": 0.5, "theta": 0.2},
        "information": np.linalg.inv(np.array(COV)).tolist(), "source": "scan-matcher", "score": 0.9}
POSITION = {"type": "position", "key": "a/2", "position": [1.0, 2.0, 3.0], "sigmas": [1.0, 1.0, 2.0]}
IMU = {"type": "imu", "from": "a/0", "to": "a/1",
       "samples": [[0.0, 0.0, 0.0, 9.81, 0.0, 0.0, 0.0], [0.01, 0.1, 0.0, 9.81, 0.0, 0.0, 0.01]]}
VALID = {"prior": PRIOR, "between": BETWEEN, "loop_closure": LOOP, "position": POSITION, "imu": IMU}


def make(base: dict, **changes) -> dict:
    out = copy.deepcopy(base)
    for k, v in changes.items():
        if v is _DROP:
            out.pop(k, None)
        else:
            out[k] = v
    return out


_DROP = object()


def errors_of(data: dict) -> list[dict]:
    with pytest.raises(ValidationError) as err:
        ADAPTER.validate_python(data)
    return err.value.errors()


def locs(errors: list[dict]) -> list[tuple]:
    return [tuple(e["loc"]) for e in errors]


def messages(errors: list[dict]) -> str:
    return " | ".join(e["msg"] for e in errors)


# --- accepted -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind,cls", [("prior", PriorFactor), ("between", BetweenFactor),
                                      ("loop_closure", LoopClosureFactor), ("position", PositionFactor),
                                      ("imu", ImuFactor)])
def test_valid_factors_validate_to_their_class(kind, cls):
    spec = ADAPTER.validate_python(VALID[kind])
    assert type(spec) is cls
    assert spec.type == kind


def test_converted_gtsam_objects():
    between = ADAPTER.validate_python(BETWEEN)
    ref = gtsam.Pose3(gtsam.Rot3.Quaternion(*Q), np.array([1.0, 0.0, 0.0]))
    assert between.T_from_to.equals(ref, 1e-12)
    np.testing.assert_allclose(between.noise_model.covariance(), COV, rtol=1e-9)
    assert between.keys() == ("a/0", "a/1")
    loop = ADAPTER.validate_python(LOOP)
    assert loop.T_from_to.equals(gtsam.Pose3(gtsam.Rot3.Rz(0.2), np.array([1.0, 0.5, 0.0])), 1e-12)
    np.testing.assert_allclose(loop.noise_model.covariance(), COV, rtol=1e-8)
    prior = ADAPTER.validate_python(PRIOR)
    assert prior.T_world_body.equals(gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 2.0, 3.0])), 0.0)
    # The wire name is "from"; content() (idempotency) and dumps use it too.
    assert between.content()["from"] == "a/0" and "id" not in between.content()


def test_quaternion_within_tolerance_is_normalised():
    scale = 1 + 5e-7
    spec = ADAPTER.validate_python(make(BETWEEN, measured={"t": [1.0, 0.0, 0.0], "q_wxyz": [v * scale for v in Q]}))
    q = spec.T_from_to.rotation().toQuaternion()
    assert abs(math.sqrt(q.w() ** 2 + q.x() ** 2 + q.y() ** 2 + q.z() ** 2) - 1.0) < 1e-12
    assert spec.T_from_to.rotation().equals(gtsam.Rot3.Quaternion(*Q), 1e-12)
    # The rotation matrix is orthonormal (normalised before GTSAM saw it).
    r = spec.T_from_to.rotation().matrix()
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-13)


@pytest.mark.parametrize("scale", [1 + 1e-3, 1 - 1e-3, 1 + 2e-6, 0.0])
def test_non_unit_quaternion_is_rejected_naming_the_pose(scale):
    errs = errors_of(make(PRIOR, pose={"t": [0.0, 0.0, 0.0], "q_wxyz": [v * scale for v in Q]}))
    assert all(loc[:2] == ("prior", "pose") for loc in locs(errs))
    assert "unit quaternion" in messages(errs)


# --- non-finite numbers ---------------------------------------------------------------------------------------

_NAN_CASES = [
    ("prior", ("pose", "t", 1)),
    ("prior", ("pose", "q_wxyz", 0)),
    ("prior", ("sigmas", 2)),
    ("prior", ("stamp",)),
    ("between", ("measured", "t", 0)),
    ("between", ("covariance", 3, 3)),
    ("loop_closure", ("measured", "theta")),
    ("loop_closure", ("information", 0, 0)),
    ("loop_closure", ("score",)),
    ("position", ("position", 2)),
    ("position", ("sigmas", 0)),
    ("imu", ("samples", 1, 4)),
    ("imu", ("to_stamp",)),
]


def _set_path(data: dict, path: tuple, value) -> dict:
    target = data
    for p in path[:-1]:
        target = target[p]
    target[path[-1]] = value
    return data


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("kind,path", _NAN_CASES)
def test_non_finite_numbers_are_rejected_and_located(kind, path, value):
    data = _set_path(copy.deepcopy(VALID[kind]), path, value)
    errs = errors_of(data)
    # The field holding the non-finite number is named by every error's location.
    assert all(loc[0] == kind and path[0] in loc for loc in locs(errs)), locs(errs)
    assert any(e["type"] == "finite_number" for e in errs)


@pytest.mark.parametrize("name", ["accel_noise_density", "gyro_bias_random_walk", "integration_sigma"])
def test_imu_params_reject_infinity(name):
    errs = errors_of(make(IMU, params={name: math.inf}))
    assert any(name in e["loc"] for e in errs)


def test_imu_params_reject_nan_and_non_positive():
    for value in (math.nan, 0.0, -1.0):
        errs = errors_of(make(IMU, params={"gyro_noise_density": value}))
        assert ("imu", "params", "gyro_noise_density") in locs(errs)
    errs = errors_of(make(IMU, params={"gravity": [0.0, 0.0, math.nan]}))
    assert ("imu", "params", "gravity", 2) in locs(errs)


# --- covariances ----------------------------------------------------------------------------------------------


def test_non_symmetric_covariance_is_rejected():
    cov = np.array(COV)
    cov[1, 4] += 1e-6
    errs = errors_of(make(BETWEEN, covariance=cov.tolist()))
    assert "symmetric" in messages(errs)
    # Within 1e-9 relative is accepted (and symmetrised).
    cov = np.array(COV)
    cov[1, 4] += 1e-13
    spec = ADAPTER.validate_python(make(BETWEEN, covariance=cov.tolist()))
    c = spec.noise_model.covariance()
    np.testing.assert_allclose(c, c.T, atol=1e-15)


@pytest.mark.parametrize("field", ["covariance", "covariance_ros", "information"])
def test_non_positive_definite_matrices_are_rejected(field):
    indefinite = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, -0.5])
    singular = np.ones((6, 6))
    for m in (indefinite, singular, np.zeros((6, 6))):
        data = make(BETWEEN, covariance=_DROP)
        data[field] = m.tolist()
        errs = errors_of(data)
        assert "positive definite" in messages(errs), messages(errs)


@pytest.mark.parametrize("bad", [
    [[1.0, 0.0], [0.0, 1.0]],  # 2x2
    [1.0] * 35,  # not a square count
    [[1.0] * 6] * 5,  # 5x6
    [1.0, 2.0, 3.0],  # flat 3
])
def test_wrong_matrix_shapes_are_rejected(bad):
    errs = errors_of(make(BETWEEN, covariance=bad))
    assert errs and all(loc[0] == "between" for loc in locs(errs))


def test_wrong_shapes_of_vectors_are_rejected_and_located():
    errs = errors_of(make(PRIOR, pose={"t": [0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]}))
    assert any(loc[:2] == ("prior", "pose") and "t" in loc for loc in locs(errs))
    errs = errors_of(make(PRIOR, pose={"t": [0.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0]}))
    assert any("q_wxyz" in loc for loc in locs(errs))
    errs = errors_of(make(PRIOR, sigmas=[0.1] * 5))
    assert "sigmas" in messages(errs)
    errs = errors_of(make(POSITION, position=[1.0, 2.0]))
    assert ("position", "position") in locs(errs)
    errs = errors_of(make(POSITION, sigmas=_DROP, covariance=np.eye(6).tolist()))
    assert "3x3" in messages(errs)
    errs = errors_of(make(BETWEEN, covariance=_DROP, covariance_ros=np.eye(3).tolist()))
    assert "6x6" in messages(errs)


def test_zero_or_negative_sigmas_are_rejected():
    for sigmas in ([0.1, 0.1, 0.0, 0.1, 0.1, 0.1], [0.1, 0.1, -0.1, 0.1, 0.1, 0.1], [0.0] * 6, [0.1, 0.0, 0.1]):
        errs = errors_of(make(PRIOR, sigmas=sigmas))
        assert "positive" in messages(errs)


def test_negative_planar_sigmas_are_rejected():
    errs = errors_of(make(PRIOR, sigmas=[0.1, -0.1, 0.1]))
    assert "positive" in messages(errs)


def test_exactly_one_uncertainty_field():
    errs = errors_of(make(PRIOR, sigmas=_DROP))
    assert "exactly one" in messages(errs)
    errs = errors_of(make(PRIOR, covariance=np.eye(6).tolist()))
    assert "exactly one" in messages(errs) and "sigmas" in messages(errs) and "covariance" in messages(errs)
    errs = errors_of(make(BETWEEN, information=np.eye(6).tolist()))
    assert "exactly one" in messages(errs)
    errs = errors_of(make(POSITION, covariance=np.eye(3).tolist()))
    assert "exactly one" in messages(errs)
    errs = errors_of(make(POSITION, sigmas=_DROP))
    assert "exactly one" in messages(errs)


# --- structure ------------------------------------------------------------------------------------------------


def test_unknown_type_is_rejected():
    errs = errors_of(make(BETWEEN, type="odometry"))
    assert errs[0]["type"] == "union_tag_invalid"
    errs = errors_of({k: v for k, v in BETWEEN.items() if k != "type"})
    assert errs[0]["type"] == "union_tag_not_found"


@pytest.mark.parametrize("kind", list(VALID))
def test_extra_fields_are_rejected_and_named(kind):
    errs = errors_of(make(VALID[kind], colour="red"))
    assert (kind, "colour") in locs(errs)
    assert errs[0]["type"] == "extra_forbidden"


def test_extra_field_inside_a_pose_is_rejected():
    errs = errors_of(make(PRIOR, pose={**POSE, "frame": "map"}))
    assert any(loc[:2] == ("prior", "pose") and "frame" in loc for loc in locs(errs))


@pytest.mark.parametrize("kind", ["between", "loop_closure"])
def test_relative_factor_with_from_equal_to_is_rejected(kind):
    errs = errors_of(make(VALID[kind], to=VALID[kind]["from"]))
    assert "must differ" in messages(errs)


@pytest.mark.parametrize("key", ["a", "a/-1", "a/01", "a b/1", "R" * 65 + "/0"])
def test_bad_keys_are_rejected_and_located(key):
    errs = errors_of(make(PRIOR, key=key))
    assert ("prior", "key") in locs(errs)
    errs = errors_of(make(LOOP, **{"from": key}))
    assert ("loop_closure", "from") in locs(errs)


def test_id_length_limits():
    assert ADAPTER.validate_python(make(PRIOR, id="x" * 128)).id == "x" * 128
    assert ("prior", "id") in locs(errors_of(make(PRIOR, id="x" * 129)))
    assert ("prior", "id") in locs(errors_of(make(PRIOR, id="")))


def test_unknown_robust_kernel_is_rejected():
    assert ADAPTER.validate_python(make(LOOP, kernel={"name": "huber", "parameter": 2.0})).kernel.name == "huber"
    assert any("kernel" in loc for loc in locs(errors_of(make(LOOP, kernel={"name": "l7"}))))
    assert any("kernel" in loc for loc in locs(errors_of(make(LOOP, kernel={"name": "huber", "parameter": 0}))))


# --- imu samples ----------------------------------------------------------------------------------------------


def test_imu_samples_must_increase_strictly():
    samples = [[0.0] + [0.0] * 6, [0.02] + [0.0] * 6, [0.01] + [0.0] * 6]
    errs = errors_of(make(IMU, samples=samples))
    assert ("imu", "samples") in locs(errs)
    assert "samples[2]" in messages(errs)
    repeated = [[0.0] + [0.0] * 6, [0.0] + [0.0] * 6]
    assert ("imu", "samples") in locs(errors_of(make(IMU, samples=repeated)))


@pytest.mark.parametrize("row", [[0.01] + [0.0] * 5, [0.01] + [0.0] * 7, []])
def test_imu_sample_rows_must_have_seven_numbers(row):
    errs = errors_of(make(IMU, samples=[[0.0] + [0.0] * 6, row]))
    assert ("imu", "samples") in locs(errs)
    assert "samples[1]" in messages(errs)


def test_imu_needs_at_least_one_sample():
    assert ("imu", "samples") in locs(errors_of(make(IMU, samples=[])))
