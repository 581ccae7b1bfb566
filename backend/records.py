"""What a session holds and reports: factor records, per-factor and per-batch results, decision events, and
the journal entries (replayable ``ISAM2.update`` calls) its smoother is rebuilt from."""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam

from backend.conventions import PoseKey
from backend.factors.specs import (
    BetweenFactor,
    ImuFactor,
    LoopClosureFactor,
    PositionFactor,
    PriorFactor,
    RobustKernel,
)
from backend.verification import Candidate

Spec = PriorFactor | BetweenFactor | LoopClosureFactor | PositionFactor | ImuFactor


@dataclass(slots=True)
class FactorRecord:
    """A factor the session holds (or held): its spec, what entered GTSAM, and its fate."""

    index: int
    spec: Spec
    batch: int
    status: str  # "applied" for non-closures, else a verification Status value
    reason: str
    gtsam_factor: gtsam.NonlinearFactor | None = None
    slot: int | None = None  # index in iSAM2's factor list while active
    candidate: Candidate | None = None
    kernel: RobustKernel | None = None  # an accepted closure's kernel, as the verifier chose it
    role: str | None = None  # an imu factor's auxiliary prior: "velocity_prior" or "bias_prior"

    @property
    def active(self) -> bool:
        return self.slot is not None

    def result(self, duplicate: bool = False) -> FactorResult:
        return FactorResult(
            index=self.index, id=self.spec.id, type=self.spec.type, status=self.status, reason=self.reason,
            duplicate=duplicate,
        )


@dataclass(frozen=True, slots=True)
class FactorResult:
    """Per-factor outcome of a batch."""

    index: int
    id: str | None
    type: str
    status: str
    reason: str
    duplicate: bool = False

    def as_dict(self) -> dict:
        """``dataclasses.asdict`` without its recursion: 6x cheaper, which shows on batches of 50+ factors."""
        return {"index": self.index, "id": self.id, "type": self.type, "status": self.status,
                "reason": self.reason, "duplicate": self.duplicate}


@dataclass(frozen=True, slots=True)
class DecisionEvent:
    """One entry of the loop-closure decision log."""

    index: int
    id: str | None
    from_: str
    to: str
    source: str
    score: float | None
    status: str
    reason: str
    batch: int
    wall_time: float


@dataclass
class BatchResult:
    batch: int
    factors: list[FactorResult]
    latest: dict[str, tuple[PoseKey, gtsam.Pose3]]
    created: list[PoseKey]
    update_s: float


@dataclass(slots=True)
class Update:
    """One journaled ``ISAM2.update`` call, replayable onto any iSAM2 holding the same records.

    Removals are records, not slot numbers: slots are resolved when the update runs, so the same journal
    entry replays after a rebuild or onto a re-seeded smoother.
    """

    factors: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    added: list[FactorRecord]  # records whose factors are ``factors``, in order
    removed: list[FactorRecord] = field(default_factory=list)
    relinearize: bool = False  # force relinearisation of every variable past the threshold
    # keys iSAM2 eliminates last in an update without new variables: fixed at its first run, so a replay orders
    # the Bayes tree as the live smoother did (see Session._isam_update)
    root: list[int] | None = None
