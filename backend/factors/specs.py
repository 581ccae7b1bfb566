"""Validated factor specifications: what a client sends, checked against the wire conventions.

These pydantic models are the single definition of every factor type. ``api/`` uses them as request bodies
(a discriminated union on ``type``), the session consumes them, the durable log stores their JSON. Each model
converts its poses and uncertainties to GTSAM objects once, at validation, so later stages never re-parse.
Per-field checks that need more than the JSON schema (unit quaternions, SPD covariances) raise ``InputError``,
a ``ValueError``, which pydantic reports as a 422 on the offending field.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import gtsam
import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PrivateAttr,
    ValidatorFunctionWrapHandler,
    WrapValidator,
    model_validator,
)

from backend import conventions as conv
from backend.errors import InputError

FactorId = Annotated[str, Field(min_length=1, max_length=128, description="Client id; re-sending it is a no-op.")]
KeyStr = Annotated[str, Field(pattern=conv.KEY_PATTERN.pattern, examples=["robot1/0"])]
Stamp = Annotated[float, Field(allow_inf_nan=False, description="Time of the pose, seconds.")]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class Pose3In(_Strict):
    """``T_world_body`` (or a relative ``T_from_to``): translation in metres, unit quaternion ``[w, x, y, z]``."""

    t: list[FiniteFloat] = Field(min_length=3, max_length=3, examples=[[1.0, 0.0, 0.0]])
    q_wxyz: list[FiniteFloat] = Field(min_length=4, max_length=4, examples=[[1.0, 0.0, 0.0, 0.0]])

    _pose: Any = PrivateAttr(default=None)

    def to_gtsam(self) -> gtsam.Pose3:
        return self.__pydantic_private__["_pose"]

    @model_validator(mode="after")
    def _unit_quaternion(self) -> Pose3In:
        # The schema already guarantees 3 + 4 finite numbers; only the norm is left to check.
        self._pose = conv.pose_from_checked(self.t, self.q_wxyz)
        return self


class PlanarPoseIn(_Strict):
    """Planar shorthand, lifted to SE(3) with z = roll = pitch = 0. Metres and radians."""

    x: FiniteFloat
    y: FiniteFloat
    theta: FiniteFloat

    def to_gtsam(self) -> gtsam.Pose3:
        return conv.pose_from_planar(self.x, self.y, self.theta)


PoseIn = Pose3In | PlanarPoseIn
Matrix = list[list[FiniteFloat]] | list[FiniteFloat]


class PoseUncertainty(_Strict):
    """Exactly one of ``covariance`` (GTSAM order [rx, ry, rz, tx, ty, tz]), ``covariance_ros`` (ROS order
    [x, y, z, roll, pitch, yaw]), ``sigmas`` (6, GTSAM order) or ``information`` (6x6, GTSAM order).

    A 3x3 ``covariance`` or ``information``, or 3 ``sigmas``, is the planar shorthand in (x, y, theta) order;
    it is lifted with tight out-of-plane sigmas.
    """

    covariance: Matrix | None = Field(default=None, description="6x6 row-major, GTSAM order, body frame.")
    covariance_ros: Matrix | None = Field(default=None, description="6x6 row-major, ROS order.")
    sigmas: list[FiniteFloat] | None = Field(default=None, description="Standard deviations, GTSAM order.")
    information: Matrix | None = Field(default=None, description="Inverse covariance, GTSAM order.")

    _noise: Any = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _exactly_one(self) -> PoseUncertainty:
        given = [n for n in ("covariance", "covariance_ros", "sigmas", "information") if getattr(self, n) is not None]
        if len(given) != 1:
            raise InputError(
                "give exactly one of covariance, covariance_ros, sigmas or information"
                + (f" (got {', '.join(given)})" if given else "")
            )
        self._noise = _pose_noise(given[0], getattr(self, given[0]))
        return self

    @property
    def noise_model(self) -> gtsam.noiseModel.Base:
        # Read the private slot directly: pydantic's __getattr__ costs ~1.7 us per access on the hot path.
        return self.__pydantic_private__["_noise"]


def _pose_noise(name: str, value: Any) -> gtsam.noiseModel.Base:
    if name == "sigmas":
        sigmas = np.asarray(value, dtype=float)
        if not np.all(sigmas > 0):
            raise InputError(f"sigmas must be positive, got {value}", field=name)
        if sigmas.shape == (3,):
            sigmas = np.sqrt(np.diag(conv.lift_planar_covariance(np.diag(sigmas**2))))
        if sigmas.shape != (6,) or not np.all(sigmas > 0):
            raise InputError(f"sigmas must be 6 (or 3 planar) positive numbers, got {value}", field=name)
        return _cached_diagonal(sigmas)
    n = 3 if np.size(value) == 9 or (len(value) == 3) else 6
    matrix = conv.as_square(value, n, name, name)
    cache_key = (name, matrix.tobytes())
    model = _NOISE_CACHE.get(cache_key)
    if model is not None:  # this exact matrix passed the checks before
        return model
    matrix = conv.check_spd(matrix, name, name)
    if name == "covariance_ros":
        if n != 6:
            raise InputError("covariance_ros must be 6x6", field=name)
        matrix = conv.ros_to_gtsam(matrix)
    if n == 3:
        cov = matrix if name == "covariance" else np.linalg.inv(matrix)
        model = _cached_gaussian(conv.lift_planar_covariance(cov), is_information=False)
    else:
        model = _cached_gaussian(matrix, is_information=(name == "information"))
    if len(_NOISE_CACHE) < _NOISE_CACHE_LIMIT:
        _NOISE_CACHE[cache_key] = model
    return model


# Datasets and robots repeat the same uncertainty across thousands of factors; GTSAM noise models are
# immutable and shareable, so one object per distinct matrix saves both the factorisation and the memory.
_NOISE_CACHE: dict[tuple[object, bytes], gtsam.noiseModel.Base] = {}
_NOISE_CACHE_LIMIT = 4096


def _cached_gaussian(matrix: np.ndarray, *, is_information: bool) -> gtsam.noiseModel.Base:
    key = (is_information, np.ascontiguousarray(matrix).tobytes())
    model = _NOISE_CACHE.get(key)
    if model is None:
        if is_information:
            model = gtsam.noiseModel.Gaussian.Information(matrix)
        else:
            model = gtsam.noiseModel.Gaussian.Covariance(matrix)
        if len(_NOISE_CACHE) < _NOISE_CACHE_LIMIT:
            _NOISE_CACHE[key] = model
    return model


def _cached_diagonal(sigmas: np.ndarray) -> gtsam.noiseModel.Base:
    key = (False, b"diag" + sigmas.tobytes())
    model = _NOISE_CACHE.get(key)
    if model is None:
        model = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
        if len(_NOISE_CACHE) < _NOISE_CACHE_LIMIT:
            _NOISE_CACHE[key] = model
    return model


class RobustKernel(_Strict):
    """A robust kernel for a loop closure; ``parameter`` is in whitened units (sigmas)."""

    name: Literal["huber", "cauchy", "dcs", "gm", "tukey", "welsch", "none"]
    parameter: float | None = Field(default=None, gt=0, allow_inf_nan=False)


class _FactorBase(_Strict):
    id: FactorId | None = None

    def content(self) -> dict[str, Any]:
        """Everything but the id: what idempotency compares."""
        return self.model_dump(exclude={"id"}, by_alias=True, exclude_none=True)


class _Relative(PoseUncertainty):
    from_: KeyStr = Field(alias="from")
    to: KeyStr
    measured: PoseIn
    from_stamp: Stamp | None = None
    to_stamp: Stamp | None = None

    _measured: Any = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _convert(self) -> _Relative:
        if self.from_ == self.to:
            raise InputError(f"'from' and 'to' must differ, both are {self.to!r}")
        self._measured = self.measured.to_gtsam()
        return self

    @property
    def T_from_to(self) -> gtsam.Pose3:
        return self.__pydantic_private__["_measured"]

    def stamps(self) -> dict[str, float]:
        out = {}
        if self.from_stamp is not None:
            out[self.from_] = self.from_stamp
        if self.to_stamp is not None:
            out[self.to] = self.to_stamp
        return out


class PriorFactor(_FactorBase, PoseUncertainty):
    """Anchors ``key`` at ``pose`` (``T_world_body``)."""

    type: Literal["prior"] = "prior"
    key: KeyStr
    pose: PoseIn
    stamp: Stamp | None = None

    _pose: Any = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _convert(self) -> PriorFactor:
        self._pose = self.pose.to_gtsam()
        return self

    @property
    def T_world_body(self) -> gtsam.Pose3:
        return self.__pydantic_private__["_pose"]

    def keys(self) -> tuple[str, ...]:
        return (self.key,)

    def stamps(self) -> dict[str, float]:
        return {} if self.stamp is None else {self.key: self.stamp}


class BetweenFactor(_FactorBase, _Relative):
    """Odometry ``T_from_to``; creates whichever endpoint is new, initialised from the other."""

    type: Literal["between"] = "between"

    def keys(self) -> tuple[str, ...]:
        return (self.from_, self.to)


class LoopClosureFactor(_FactorBase, _Relative):
    """A loop-closure candidate ``T_from_to`` between existing poses; the verifier decides its fate."""

    type: Literal["loop_closure"] = "loop_closure"
    source: str = Field(default="unknown", max_length=64, description="Front-end that proposed it.")
    score: FiniteFloat | None = Field(default=None, description="The front-end's own match score.")
    kernel: RobustKernel | None = None

    def keys(self) -> tuple[str, ...]:
        return (self.from_, self.to)


class PositionFactor(_FactorBase):
    """A position fix (GPS-style) of ``key``'s body origin in the map frame, metres, 3x3 covariance (m²)."""

    type: Literal["position"] = "position"
    key: KeyStr
    position: list[FiniteFloat] = Field(min_length=3, max_length=3)
    covariance: Matrix | None = None
    sigmas: list[FiniteFloat] | None = Field(default=None, min_length=3, max_length=3)
    stamp: Stamp | None = None

    _noise: Any = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _convert(self) -> PositionFactor:
        if (self.covariance is None) == (self.sigmas is None):
            raise InputError("give exactly one of covariance (3x3, m²) or sigmas (3, m)")
        if self.sigmas is not None:
            sigmas = np.asarray(self.sigmas, dtype=float)
            if not np.all(sigmas > 0):
                raise InputError("sigmas must be positive", field="sigmas")
            self._noise = _cached_diagonal(sigmas)
        else:
            square = conv.as_square(self.covariance, 3, "covariance", "covariance")
            cov = conv.check_spd(square, "covariance", "covariance")
            self._noise = _cached_gaussian(cov, is_information=False)
        return self

    @property
    def noise_model(self) -> gtsam.noiseModel.Base:
        return self.__pydantic_private__["_noise"]

    def keys(self) -> tuple[str, ...]:
        return (self.key,)

    def stamps(self) -> dict[str, float]:
        return {} if self.stamp is None else {self.key: self.stamp}


class ImuParams(_Strict):
    """A robot's IMU: continuous-time noise, bias model, gravity, mounting, and the input limits (SI units).

    Sent once per robot, on its first ``imu`` factor (later factors may omit it or repeat it unchanged)."""

    accel_noise_density: float = Field(default=2.0e-3, gt=0, allow_inf_nan=False,
                                       description="m/s²/√Hz")
    gyro_noise_density: float = Field(default=1.7e-4, gt=0, allow_inf_nan=False, description="rad/s/√Hz")
    accel_bias_random_walk: float = Field(default=3.0e-3, gt=0, allow_inf_nan=False, description="m/s³/√Hz")
    gyro_bias_random_walk: float = Field(default=2.0e-5, gt=0, allow_inf_nan=False, description="rad/s²/√Hz")
    integration_sigma: float = Field(default=1e-8, gt=0, allow_inf_nan=False,
                                     description="m/s/√Hz, integration uncertainty")
    gravity: list[FiniteFloat] = Field(default=[0.0, 0.0, -9.81], min_length=3, max_length=3,
                                       description="m/s², in the map frame (magnitude and direction)")
    body_P_sensor: Pose3In | None = Field(default=None, description="Pose of the IMU in the body frame; "
                                          "identity when omitted.")
    initial_bias: list[FiniteFloat] = Field(default=[0.0] * 6, min_length=6, max_length=6,
                                            description="[ax, ay, az, gx, gy, gz] (m/s², rad/s): the bias prior's "
                                            "mean and the preintegration's linearisation point")
    bias_prior_sigmas: list[Annotated[float, Field(gt=0, allow_inf_nan=False)]] = Field(
        default=[0.1, 0.1, 0.1, 0.01, 0.01, 0.01], min_length=6, max_length=6,
        description="Sigmas of the prior on the first bias state (m/s², rad/s)")
    velocity_prior_sigma: float = Field(default=100.0, gt=0, allow_inf_nan=False,
                                        description="m/s: the wide prior on a first velocity the client did not send")
    max_sample_gap_s: float = Field(default=0.1, gt=0, allow_inf_nan=False,
                                    description="Longest allowed gap between samples, or between a keyframe stamp "
                                    "and the nearest sample; also how far samples may lie outside the interval")
    max_accel: float = Field(default=400.0, gt=0, allow_inf_nan=False, description="m/s²: larger is rejected")
    max_gyro: float = Field(default=50.0, gt=0, allow_inf_nan=False, description="rad/s: larger is rejected")


class ImuSummary(_Strict):
    """An on-board preintegration from ``from`` to ``to`` (GTSAM's tangent preintegration convention).

    ``covariance`` is 9x9 in the order [rotation (Log ΔR), Δp, Δv] or 15x15 adding [accelerometer bias,
    gyroscope bias]; a 9x9 one gets the robot's bias random walk over ``delta_t`` as its bias block.
    ``bias_jacobian`` (9x6, rows as the covariance, columns [ba, bg]) is d[Log ΔR, Δp, Δv]/d bias at ``bias``;
    without it the factor applies no first-order bias correction.
    """

    delta_q_wxyz: list[FiniteFloat] = Field(min_length=4, max_length=4, description="ΔR as a unit quaternion")
    delta_p: list[FiniteFloat] = Field(min_length=3, max_length=3, description="m, in the from-body frame")
    delta_v: list[FiniteFloat] = Field(min_length=3, max_length=3, description="m/s, in the from-body frame")
    delta_t: float = Field(gt=0, allow_inf_nan=False, description="s")
    covariance: Matrix
    bias: list[FiniteFloat] = Field(default=[0.0] * 6, min_length=6, max_length=6,
                                    description="[ax, ay, az, gx, gy, gz] the integration used")
    bias_jacobian: Matrix | None = None

    _rot: Any = PrivateAttr(default=None)
    _cov: Any = PrivateAttr(default=None)
    _H: Any = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _convert(self) -> ImuSummary:
        self._rot = conv.pose_from_checked([0.0, 0.0, 0.0], self.delta_q_wxyz).rotation()
        n = 9 if np.size(self.covariance) == 81 or len(self.covariance) == 9 else 15
        square = conv.as_square(self.covariance, n, "covariance", "covariance")
        self._cov = conv.check_spd(square, "covariance", "covariance")
        if self.bias_jacobian is None:
            self._H = np.zeros((9, 6))
        else:
            H = np.asarray(self.bias_jacobian, dtype=float)
            if H.size != 54:
                raise InputError("bias_jacobian must be 9x6 (rows [Log ΔR, Δp, Δv], columns [ba, bg])",
                                 field="bias_jacobian")
            self._H = H.reshape(9, 6)
        return self

    @property
    def delta_R(self) -> gtsam.Rot3:
        return self.__pydantic_private__["_rot"]

    @property
    def bias_jacobian_matrix(self) -> np.ndarray:
        return self.__pydantic_private__["_H"]

    def covariance_matrix(self, params: ImuParams) -> np.ndarray:
        cov = self.__pydantic_private__["_cov"]
        if cov.shape == (15, 15):
            return cov
        full = np.zeros((15, 15))
        full[:9, :9] = cov
        full[9:12, 9:12] = np.eye(3) * params.accel_bias_random_walk**2 * self.delta_t
        full[12:, 12:] = np.eye(3) * params.gyro_bias_random_walk**2 * self.delta_t
        return full


def _sample_rows(value: Any, handler: ValidatorFunctionWrapHandler) -> np.ndarray:
    """Raw IMU samples as an (N, 7) float array: rows ``[t, ax, ay, az, gx, gy, gz]``, finite, ``t`` strictly
    increasing. A regular batch is checked in numpy; pydantic's per-number validation (about 3 µs a sample,
    a tenth of an IMU stream's time through the API) runs only to name what is wrong with an irregular one."""
    try:
        rows = np.array(value, dtype=float)
    except (TypeError, ValueError, OverflowError):  # ragged, or holding something that is not a number
        rows = None
    if rows is None or rows.ndim != 2 or rows.shape[1] != 7 or not len(rows) or not np.isfinite(rows).all():
        checked = handler(value)  # raises for an empty list, a non-number, a non-finite number
        for i, row in enumerate(checked):
            if len(row) != 7:
                raise InputError(f"samples[{i}] must be [t, ax, ay, az, gx, gy, gz], got {len(row)} numbers")
        rows = np.array(checked, dtype=float)
    steps = np.diff(rows[:, 0])
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0)) + 1
        raise InputError(f"sample timestamps must increase strictly, samples[{i}] has t={float(rows[i, 0])}")
    return rows


#: The wire's list of rows (the JSON schema says so), held as an (N, 7) array once validated.
SampleRows = Annotated[list[list[FiniteFloat]], Field(min_length=1), WrapValidator(_sample_rows),
                       PlainSerializer(lambda rows: rows.tolist(), return_type=list[list[float]])]


class ImuFactor(_FactorBase):
    """IMU between two keyframes: raw ``samples`` ``[t, ax, ay, az, gx, gy, gz]`` (s, m/s², rad/s, in the IMU
    frame), preintegrated on the server, or an on-board ``preintegrated`` summary. Exactly one of them."""

    type: Literal["imu"] = "imu"
    from_: KeyStr = Field(alias="from")
    to: KeyStr
    samples: SampleRows | None = None
    preintegrated: ImuSummary | None = None
    params: ImuParams | None = None
    from_stamp: Stamp | None = None
    to_stamp: Stamp | None = None
    from_velocity: list[FiniteFloat] | None = Field(
        default=None, min_length=3, max_length=3,
        description="m/s in the map frame: prior mean of from's velocity when this factor creates that state")
    from_velocity_sigma: float | None = Field(default=None, gt=0, allow_inf_nan=False,
                                              description="m/s, the sigma of that prior")

    @model_validator(mode="after")
    def _one_kind(self) -> ImuFactor:
        if (self.samples is None) == (self.preintegrated is None):
            raise InputError("give exactly one of samples (raw) or preintegrated (an on-board summary)")
        if self.from_ == self.to:
            raise InputError(f"'from' and 'to' must differ, both are {self.to!r}")
        return self

    def keys(self) -> tuple[str, ...]:
        return (self.from_, self.to)

    def stamps(self) -> dict[str, float]:
        out = {}
        if self.from_stamp is not None:
            out[self.from_] = self.from_stamp
        if self.to_stamp is not None:
            out[self.to] = self.to_stamp
        return out


FactorSpec = Annotated[
    PriorFactor | BetweenFactor | LoopClosureFactor | PositionFactor | ImuFactor,
    Field(discriminator="type"),
]
FACTOR_TYPES = (PriorFactor, BetweenFactor, LoopClosureFactor, PositionFactor, ImuFactor)
