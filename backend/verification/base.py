"""The contract between the session and a loop-closure verifier.

The session hands every loop-closure candidate to ``Verifier.decide`` before the batch reaches iSAM2, and calls
``Verifier.review`` after every update so a verifier can retract accepted closures that no longer fit or admit
pending ones. A verifier never touches iSAM2: it returns decisions, the session applies (and journals) them; it may
also ask the session to solve its estimate again (``resolve_reason``), which the session does only if it helps.
Swapping verifiers therefore never touches the session.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import gtsam
import numpy as np

from backend.factors.specs import LoopClosureFactor, RobustKernel


class Status(enum.StrEnum):
    ACCEPTED = "accepted"
    REJECTED = "rejected"
    PENDING = "pending"
    RETRACTED = "retracted"


@dataclass(frozen=True, slots=True)
class Candidate:
    """A loop closure as the verifier sees it: the spec plus its GTSAM keys and Gaussian noise model."""

    index: int  # session-wide factor index, stable for the session's life
    spec: LoopClosureFactor
    key_from: int
    key_to: int
    T_from_to: gtsam.Pose3
    noise_model: gtsam.noiseModel.Base


@dataclass(frozen=True)
class Decision:
    """What to do with a candidate. An ACCEPTED closure enters the graph as a ``BetweenFactorPose3`` behind
    ``kernel`` (``None`` or name ``none``: Gaussian). Decisions are plain data so the log can replay them."""

    candidate: Candidate
    status: Status
    reason: str
    kernel: RobustKernel | None = None


class SessionView(Protocol):
    """Read-only queries a verifier may make of the session's current estimate."""

    def pose_estimate(self, gtsam_key: int) -> gtsam.Pose3: ...

    def joint_marginal_covariance(self, key_a: int, key_b: int) -> np.ndarray: ...

    def accepted_candidates(self) -> Sequence[Candidate]: ...


class Verifier(ABC):
    """Decides the fate of loop-closure candidates. Implementations must be deterministic functions of their
    inputs, so that replaying a session's log reaches the same decisions."""

    name: str = "verifier"

    @abstractmethod
    def decide(self, candidates: Sequence[Candidate], view: SessionView) -> list[Decision]:
        """One decision per candidate (same order), judged against the estimate before this batch."""

    def export_state(self) -> object | None:
        """What a checkpoint must hold to restore this verifier exactly (picklable); ``None``: stateless."""
        return None

    def restore_state(self, state: object) -> None:
        """Inverse of :meth:`export_state`, on a verifier built from the same configuration."""
        del state  # a stateless verifier has nothing to restore

    def review(self, view: SessionView) -> list[Decision]:
        """After an update: decisions that change earlier ones (``retracted`` accepted closures, ``accepted``
        pending ones). The default verifier never changes its mind."""
        return []

    def resolve_reason(self) -> str | None:
        """After :meth:`review`: why the session should solve its estimate again from dead reckoning, or None.
        Retracting closures that bent the map can leave the estimate in another basin of the factors that
        remain; the session keeps the new solution only where the graph's error is lower."""
        return None
