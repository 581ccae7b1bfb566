"""The default verifier: accept every loop closure, behind a robust kernel."""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache
from typing import Literal

import gtsam
from pydantic import BaseModel, ConfigDict

from backend.factors.specs import RobustKernel
from backend.verification.base import Candidate, Decision, SessionView, Status, Verifier

# Default parameters in whitened units (sigmas of the whole residual, GTSAM's block reweighting).
# Cauchy at 5: measured to move the Gaussian optimum of manhattan by 0.44 % (1.8 % at 3, 81 % at 1), so
# inliers keep their batch-quality solution while a gross outlier is down-weighted ~1/(e/5)².
DEFAULT_PARAMETERS = {"huber": 1.345, "cauchy": 5.0, "dcs": 10.0, "gm": 5.0, "tukey": 4.685, "welsch": 2.985}

_FACTORIES = {
    "huber": gtsam.noiseModel.mEstimator.Huber.Create,
    "cauchy": gtsam.noiseModel.mEstimator.Cauchy.Create,
    "dcs": gtsam.noiseModel.mEstimator.DCS.Create,
    "gm": gtsam.noiseModel.mEstimator.GemanMcClure.Create,
    "tukey": gtsam.noiseModel.mEstimator.Tukey.Create,
    "welsch": gtsam.noiseModel.mEstimator.Welsch.Create,
}


_ESTIMATORS: dict[tuple[str, float], object] = {}


def make_kernel(kernel: RobustKernel | None, default: str = "cauchy") -> tuple[str, float | None, object | None]:
    """``(name, parameter, mEstimator)`` for a client's kernel choice; ``none`` yields no mEstimator.

    mEstimators are immutable in GTSAM, so one instance per (name, parameter) is shared by all factors.
    """
    name = kernel.name if kernel is not None else default
    if name == "none":
        return name, None, None
    parameter = kernel.parameter if kernel is not None and kernel.parameter is not None else DEFAULT_PARAMETERS[name]
    estimator = _ESTIMATORS.get((name, parameter))
    if estimator is None:
        estimator = _ESTIMATORS.setdefault((name, parameter), _FACTORIES[name](parameter))
    return name, parameter, estimator


def closure_factor(candidate: Candidate, kernel: RobustKernel | None) -> gtsam.NonlinearFactor:
    """The factor an accepted candidate becomes: its Gaussian noise behind ``kernel`` (if any)."""
    noise = candidate.noise_model
    estimator = make_kernel(kernel)[2] if kernel is not None else None
    if estimator is not None:
        noise = gtsam.noiseModel.Robust.Create(estimator, noise)
    return gtsam.BetweenFactorPose3(candidate.key_from, candidate.key_to, candidate.T_from_to, noise)


@lru_cache(maxsize=64)
def _kernel_spec(name: str, parameter: float | None) -> RobustKernel:
    """One (immutable by convention) kernel spec per choice: building a pydantic model per closure is costly."""
    return RobustKernel(name=name, parameter=parameter)


@lru_cache(maxsize=64)
def _accept_reason(name: str, parameter: float | None) -> str:
    kernel_text = "no robust kernel" if parameter is None else f"a robust {name} kernel (k={parameter:g})"
    return f"accepted without verification by the default verifier, with {kernel_text}"


KernelName = Literal["huber", "cauchy", "dcs", "gm", "tukey", "welsch", "none"]


class RobustKernelConfig(BaseModel):
    """The default verifier's one setting: the kernel of a closure whose client chose none."""

    model_config = ConfigDict(extra="forbid")

    name: Literal["robust-kernel"] = "robust-kernel"
    default_kernel: KernelName = "cauchy"


class RobustKernelVerifier(Verifier):
    """Accepts every candidate; the robust kernel (the client's, else Cauchy) limits a false one's damage."""

    name = "robust-kernel"

    def __init__(self, default_kernel: str = "cauchy") -> None:
        self.default_kernel = default_kernel

    _reason = staticmethod(_accept_reason)

    def decide(self, candidates: Sequence[Candidate], view: SessionView) -> list[Decision]:
        decisions = []
        for c in candidates:
            name, parameter, _ = make_kernel(c.spec.kernel, self.default_kernel)
            kernel = _kernel_spec(name, parameter)
            decisions.append(Decision(c, Status.ACCEPTED, self._reason(name, parameter), kernel))
        return decisions
