"""The front-end contract: what a sensor plug-in is, how it talks to the service, how it is found.

A front-end turns one recorded or live sensor stream into factors (``between`` odometry, ``loop_closure``
candidates, ``position`` fixes) and posts them through :class:`ServiceLink` only, so the same plug-in runs
against an in-test server on loopback or a remote one. Plug-ins register under the entry-point group
``posegraphd.frontends`` (see ``pyproject.toml``) and are loaded by name with :func:`load_frontend`; a class that
does not subclass :class:`FrontEnd` is refused rather than probed for methods.

Wire conventions (``T_world_body`` poses as ``{"t", "q_wxyz"}``, GTSAM-order covariances, keys
``"<robot>/<index>"``) are those of ``../shared/design/CONVENTIONS.md``; :func:`pose_wire` and
:func:`key` produce them.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, ClassVar

import gtsam
import numpy as np

from backend.conventions import pose_to_t_q
from backend.errors import InputError, PosegraphError
from frontends.client import BatchResult, Pose, PosegraphClient
from frontends.replay_http import trajectory_poses

ENTRY_POINT_GROUP = "posegraphd.frontends"


class FrontEndError(PosegraphError):
    """A front-end could not read its input or produce constraints from it."""


def key(robot: str, index: int) -> str:
    """The wire key of a robot's ``index``-th pose."""
    return f"{robot}/{int(index)}"


def pose_wire(T_world_body: gtsam.Pose3) -> dict[str, list[float]]:
    """A ``Pose3`` as the wire's ``{"t": [x, y, z] (m), "q_wxyz": [w, x, y, z]}``."""
    t, q_wxyz = pose_to_t_q(T_world_body)
    return {"t": t, "q_wxyz": q_wxyz}


def covariance_wire(cov_gtsam: np.ndarray) -> list[list[float]]:
    """A 6x6 covariance in GTSAM order ``[rx, ry, rz, tx, ty, tz]`` (rad², m²), symmetrised, as nested lists."""
    cov = np.asarray(cov_gtsam, dtype=float)
    if cov.shape not in ((6, 6), (3, 3)):
        raise InputError(f"expected a 6x6 (or planar 3x3) covariance, got shape {cov.shape}")
    return (0.5 * (cov + cov.T)).tolist()


@dataclass
class ServiceLink:
    """One session of one service, as a front-end sees it: post batches, read the estimate back.

    ``post`` sends at once (a loop-closure candidate's decision is in the reply); ``add`` queues odometry and
    sends ``max_batch`` factors at a time, and ``flush`` sends what is queued. Every read flushes first, so a
    front-end always reads an estimate that includes what it sent."""

    client: PosegraphClient
    session: str
    max_batch: int = 1
    pending: list[dict[str, Any]] = field(default_factory=list)
    results: list[BatchResult] = field(default_factory=list)

    def post(self, factors: Iterable[dict[str, Any]]) -> BatchResult:
        batch = self.pending + list(factors)
        self.pending = []
        result = self.client.post_factors(self.session, batch)
        self.results.append(result)
        return result

    def add(self, factor: dict[str, Any]) -> BatchResult | None:
        if factor.get("id") is None:
            factor = {**factor, "id": self.client.new_factor_id()}
        self.pending.append(factor)
        return self.flush() if len(self.pending) >= self.max_batch else None

    def flush(self) -> BatchResult | None:
        return self.post([]) if self.pending else None

    def trajectory(self, robot: str) -> dict[int, gtsam.Pose3]:
        """The current estimate ``T_world_body`` of every pose of ``robot``, by index."""
        self.flush()
        robots = self.client.trajectory(self.session, robot=robot)["robots"]
        return trajectory_poses(robots[robot]) if robot in robots else {}

    def pose(self, robot: str, index: int) -> tuple[gtsam.Pose3, np.ndarray]:
        """One pose and its 6x6 marginal covariance in GTSAM order."""
        self.flush()
        reply: Pose = self.client.pose(self.session, key(robot, index))
        T = gtsam.Pose3(gtsam.Rot3.Quaternion(*reply["q_wxyz"]), np.asarray(reply["t"], dtype=float))
        return T, np.asarray(reply["covariance"], dtype=float)


@dataclass
class FrontEndReport:
    """What a front-end did with a stream: counts and timings; ``extra`` holds plug-in specific figures."""

    frontend: str
    robot: str
    measurements: int = 0
    keyframes: int = 0
    loop_closures_posted: int = 0
    loop_closures_accepted: int = 0
    wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


class FrontEnd(ABC):
    """A sensor plug-in. Subclasses set ``name`` (the entry-point name) and implement :meth:`run`.

    The contract:
    - :meth:`run` reads ``source`` (a file or folder the user gives), posts the factors of ``robot`` through
      ``link`` (the first pose anchored by a ``prior``, or by ``anchor`` when the robot joins a map), and returns
      a :class:`FrontEndReport`. It never imports the backend's session machinery: everything goes over the API.
    - Relative poses carry a covariance the plug-in computed from its own estimator, never a constant.
    - Loop-closure candidates are posted as ``loop_closure`` factors with ``source`` (the plug-in's name) and
      ``score`` (its own match score); the server's verifier decides, and the reply carries its decision.
    - Errors in the input raise :class:`FrontEndError` with a message that says what was expected.
    """

    name: ClassVar[str]

    @abstractmethod
    def run(self, source: Path, link: ServiceLink, robot: str) -> FrontEndReport:
        """Replay ``source`` as ``robot`` into ``link``'s session."""


def available_frontends() -> dict[str, Any]:
    """The registered plug-ins' entry points, by name (nothing is imported yet)."""
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def load_frontend(name: str) -> type[FrontEnd]:
    """The :class:`FrontEnd` class registered as ``name``."""
    registered = available_frontends()
    if name not in registered:
        known = ", ".join(sorted(registered)) or "none (is the package installed?)"
        raise FrontEndError(f"no front-end named {name!r}; registered: {known}")
    cls = registered[name].load()
    if not (isinstance(cls, type) and issubclass(cls, FrontEnd)):
        raise FrontEndError(f"entry point {name!r} ({registered[name].value}) is not a FrontEnd subclass")
    return cls
