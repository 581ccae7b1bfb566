"""Loop-closure verification: the contract the session calls, and the verifiers that implement it."""

from typing import Annotated

from pydantic import Field

from backend.verification.base import Candidate, Decision, SessionView, Status, Verifier
from backend.verification.consistency import ConsistencyConfig, ConsistencyVerifier, between_jacobians
from backend.verification.robust import RobustKernelConfig, RobustKernelVerifier, closure_factor, make_kernel

#: A session's choice of verifier, by ``name`` (``robust-kernel``, the default, or ``consistency``).
VerifierConfig = Annotated[RobustKernelConfig | ConsistencyConfig, Field(discriminator="name")]


def make_verifier(config: RobustKernelConfig | ConsistencyConfig) -> Verifier:
    if isinstance(config, ConsistencyConfig):
        return ConsistencyVerifier(config)
    return RobustKernelVerifier(config.default_kernel)


__all__ = ["Candidate", "Decision", "SessionView", "Status", "Verifier", "ConsistencyConfig", "ConsistencyVerifier",
           "RobustKernelConfig", "VerifierConfig", "between_jacobians", "RobustKernelVerifier", "closure_factor",
           "make_kernel", "make_verifier"]
