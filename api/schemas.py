"""Request and response bodies of the HTTP API.

Factor bodies are the backend's own models (:data:`backend.factors.specs.FactorSpec`, a discriminated union
on ``type``); nothing here redefines them. Response models document the wire format in OpenAPI; the routes
serialise with orjson directly (see :mod:`api.responses`), so these are never used to re-validate output.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from backend.factors.specs import FactorSpec
from backend.session import SessionConfig
from backend.storage import SESSION_NAME


class _Out(BaseModel):
    model_config = ConfigDict(populate_by_name=True)


# ---------------------------------------------------------------------------------------------- errors
class ErrorDetail(_Out):
    code: str = Field(description="Stable machine-readable code, e.g. invalid_input, unknown_key, conflict.")
    message: str
    field: str | None = Field(default=None, description="The offending input, e.g. factors[3].pose.q_wxyz.")


class ErrorPublic(_Out):
    error: ErrorDetail


# -------------------------------------------------------------------------------------------- sessions
class SessionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=SESSION_NAME.pattern, examples=["warehouse"],
                      description="Letters, digits, _ . - (not starting with . or -), at most 64 characters.")
    config: SessionConfig | None = Field(default=None, description="iSAM2 settings; defaults when omitted.")


class SessionPublic(_Out):
    name: str
    robots: list[str]
    poses: int
    factors: int = Field(description="Active factors in the graph.")
    batches: int
    version: int = Field(description="Bumps on every change of the estimate.")
    factorization: str
    verifier: str
    durable: bool
    log_entries: int
    restore_s: float = Field(description="Seconds the host took to restore the session from its log.")
    error: float | None = Field(default=None, description="The graph's error (GTSAM's 0.5·Σ whitened residual², "
                                "robust kernels included) at the current estimate.")
    config: SessionConfig


class SessionSummary(_Out):
    name: str


class SessionListPublic(_Out):
    sessions: list[SessionSummary]


class RefinePublic(_Out):
    installed: bool = Field(description="Whether the batch solution replaced the incremental one.")
    initial_error: float | None = None
    final_error: float | None = None
    iterations: int = 0
    solve_s: float = 0.0
    install_s: float = 0.0
    replayed_updates: int = 0
    reason: str | None = None


# --------------------------------------------------------------------------------------------- factors
class FactorBatchCreate(BaseModel):
    """A batch of factors, applied atomically: all of them or, on any error, none."""

    model_config = ConfigDict(extra="forbid")

    factors: list[FactorSpec] = Field(min_length=1, description="At most max_batch_factors (default 10,000).")


class PoseOut(_Out):
    """``T_world_body``: translation in metres, unit quaternion ``[w, x, y, z]`` with ``w >= 0``."""

    key: str = Field(examples=["robot1/42"])
    t: list[float] = Field(min_length=3, max_length=3)
    q_wxyz: list[float] = Field(min_length=4, max_length=4)
    stamp: float | None = Field(default=None, description="Seconds, when the client sent one.")


class FactorResultPublic(_Out):
    index: int = Field(description="Session-wide factor index.")
    id: str | None
    type: str
    status: str = Field(description="applied | accepted | rejected | pending | retracted")
    reason: str = Field(description="Why a loop closure got its status (empty for other factors).")
    duplicate: bool = Field(description="The id was applied before; this is the original result.")
    decision: str | None = Field(default=None, description="Loop closures only: accepted | rejected | pending "
                                 "(the same as status).")


class BatchPublic(_Out):
    batch: int
    version: int
    factors: list[FactorResultPublic] = Field(description="One per factor sent, in order.")
    latest: dict[str, PoseOut] = Field(description="Per robot touched by the batch: its newest pose.")
    created: list[str] = Field(description="Keys of the poses this batch created.")
    update_ms: float = Field(description="Time the iSAM2 update took, milliseconds.")


class RetractPublic(_Out):
    factor: FactorResultPublic
    version: int


# ------------------------------------------------------------------------------------------- estimates
class PosePublic(PoseOut):
    """One pose with its marginal covariance (6x6, row-major, body frame)."""

    covariance: list[list[float]] = Field(description="GTSAM order [rx, ry, rz, tx, ty, tz] (rad², m²).")
    covariance_ros: list[list[float]] = Field(description="ROS order [x, y, z, roll, pitch, yaw].")
    version: int


class RobotTrajectory(_Out):
    """One robot's poses ``T_world_body`` in index order, columnar: row n of each array is pose n."""

    indices: list[int] = Field(description="Pose indices; the key of row n is `<robot>/<indices[n]>`.")
    t: list[list[float]] = Field(description="(N, 3) translations, metres.")
    q_wxyz: list[list[float]] = Field(description="(N, 4) unit quaternions [w, x, y, z], w >= 0.")
    stamps: list[float | None] = Field(description="(N,) seconds; null where the client sent no stamp.")
    velocity: list[list[float] | None] | None = Field(
        default=None, description="Robots with imu factors: (N, 3) velocity, m/s in the map frame; null rows for "
        "keyframes without IMU states.")
    bias: list[list[float] | None] | None = Field(
        default=None, description="Robots with imu factors: (N, 6) IMU bias [ax, ay, az, gx, gy, gz] (m/s², "
        "rad/s); null rows for keyframes without IMU states.")


class TrajectoryPublic(_Out):
    session: str
    version: int = Field(description="The estimate's version; bumps on every change.")
    robots: dict[str, RobotTrajectory]


class DecisionPublic(_Out):
    index: int = Field(description="Session-wide factor index of the loop closure.")
    id: str | None
    from_: str = Field(alias="from")
    to: str
    source: str
    score: float | None
    status: str = Field(description="accepted | rejected | pending | retracted")
    reason: str
    batch: int
    wall_time: float = Field(description="Unix time of the decision, seconds.")


class DecisionsPublic(_Out):
    next: int = Field(description="Pass as ?since= to get only newer decisions.")
    decisions: list[DecisionPublic]


class EstimateEvent(_Out):
    """The ``data`` of an ``event: estimate`` server-sent event: a batch, a retraction or a refinement."""

    session: str
    version: int
    kind: Literal["batch", "retract", "refine"]
    latest: dict[str, PoseOut] | None = None
    detail: dict[str, Any] | None = None


# ---------------------------------------------------------------------------------------------- health
class HealthPublic(_Out):
    status: Literal["ok"]
    sessions: int
    uptime_s: float
    start_s: float = Field(description="Seconds the service took to restore its sessions at start.")
    version: str


# ------------------------------------------------------------------------------------ OpenAPI examples
_I6 = [0.01, 0.01, 0.01, 0.05, 0.05, 0.05]
FACTOR_EXAMPLES: dict[str, dict[str, Any]] = {
    "prior": {
        "summary": "prior: anchor robot1's first pose",
        "value": {"factors": [{
            "type": "prior", "id": "robot1-prior", "key": "robot1/0", "stamp": 0.0,
            "pose": {"t": [0.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]},
            "sigmas": [1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3],
        }]},
    },
    "between": {
        "summary": "between: odometry creating robot1/1 (1 m forward)",
        "value": {"factors": [{
            "type": "between", "id": "robot1-odom-1", "from": "robot1/0", "to": "robot1/1", "to_stamp": 0.1,
            "measured": {"t": [1.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]},
            "sigmas": _I6,
        }]},
    },
    "planar_between": {
        "summary": "between, planar shorthand (x, y, theta) with a 3x3 covariance",
        "value": {"factors": [{
            "type": "between", "id": "robot1-odom-2", "from": "robot1/1", "to": "robot1/2",
            "measured": {"x": 1.0, "y": 0.0, "theta": 0.1},
            "covariance": [[0.0025, 0.0, 0.0], [0.0, 0.0025, 0.0], [0.0, 0.0, 0.0001]],
        }]},
    },
    "loop_closure": {
        "summary": "loop_closure: a candidate the verifier decides on",
        "value": {"factors": [{
            "type": "loop_closure", "id": "robot1-lc-7", "from": "robot1/2", "to": "robot1/0",
            "measured": {"t": [-2.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]},
            "covariance_ros": [[0.04 if i == j else 0.0 for j in range(6)] for i in range(6)],
            "source": "scan-context", "score": 0.83, "kernel": {"name": "cauchy", "parameter": 1.0},
        }]},
    },
    "position": {
        "summary": "position: a GPS fix of robot1/1 in the map frame",
        "value": {"factors": [{
            "type": "position", "id": "robot1-gps-1", "key": "robot1/1", "position": [1.02, -0.01, 0.0],
            "covariance": [[0.25, 0.0, 0.0], [0.0, 0.25, 0.0], [0.0, 0.0, 1.0]],
        }]},
    },
    "imu": {
        "summary": "imu: raw samples between two keyframes, preintegrated on the server (robot1's first imu "
                   "factor, so it carries the robot's IMU parameters and the first velocity's prior)",
        "value": {"factors": [{
            "type": "imu", "id": "robot1-imu-1", "from": "robot1/0", "to": "robot1/1",
            "from_stamp": 0.0, "to_stamp": 0.1,
            "samples": [[0.00, 0.0, 0.0, 9.81, 0.0, 0.0, 0.0], [0.05, 0.0, 0.0, 9.81, 0.0, 0.0, 0.0],
                        [0.10, 0.0, 0.0, 9.81, 0.0, 0.0, 0.0]],
            "from_velocity": [0.0, 0.0, 0.0], "from_velocity_sigma": 0.1,
            "params": {"accel_noise_density": 2e-3, "gyro_noise_density": 1.7e-4,
                       "accel_bias_random_walk": 3e-3, "gyro_bias_random_walk": 2e-5,
                       "integration_sigma": 1e-8, "gravity": [0.0, 0.0, -9.81],
                       "body_P_sensor": {"t": [0.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]},
                       "initial_bias": [0.0] * 6, "bias_prior_sigmas": [0.1, 0.1, 0.1, 0.01, 0.01, 0.01],
                       "max_sample_gap_s": 0.1},
        }]},
    },
    "imu_preintegrated": {
        "summary": "imu with an on-board preintegration (dR, dp, dv, dt, 9x9 covariance, bias used); creates "
                   "robot1/9 at the IMU prediction",
        "value": {"factors": [{
            "type": "imu", "id": "robot1-imu-pre-1", "from": "robot1/1", "to": "robot1/9", "to_stamp": 0.2,
            "preintegrated": {
                "delta_q_wxyz": [1.0, 0.0, 0.0, 0.0], "delta_p": [0.0, 0.0, 0.0], "delta_v": [0.0, 0.0, 0.0],
                "delta_t": 0.1, "bias": [0.0] * 6,
                "covariance": [[1e-6 if i == j else 0.0 for j in range(9)] for i in range(9)],
            },
        }]},
    },
    "batch": {
        "summary": "a whole batch: prior, two odometry steps and a loop closure, applied atomically",
        "value": {"factors": [
            {"type": "prior", "id": "p0", "key": "robot1/0",
             "pose": {"t": [0.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]}, "sigmas": [1e-3] * 6},
            {"type": "between", "id": "o1", "from": "robot1/0", "to": "robot1/1",
             "measured": {"t": [1.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]}, "sigmas": _I6},
            {"type": "between", "id": "o2", "from": "robot1/1", "to": "robot1/2",
             "measured": {"t": [1.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]}, "sigmas": _I6},
            {"type": "loop_closure", "id": "l1", "from": "robot1/2", "to": "robot1/0",
             "measured": {"t": [-2.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]}, "sigmas": _I6},
        ]},
    },
}

ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorPublic, "description": "No or invalid bearer token (when tokens are configured)."},
    403: {"model": ErrorPublic, "description": "The token is not valid for this session."},
    404: {"model": ErrorPublic, "description": "No such session, robot, pose or factor."},
    422: {"model": ErrorPublic, "description": "Input breaking the conventions; `field` names it."},
    503: {"model": ErrorPublic, "description": "The session's host is restarting; retry."},
}
