"""Loop-closure verification: the contract the session calls, and the verifiers that implement it."""

from backend.verification.base import Candidate, Decision, SessionView, Status, Verifier
from backend.verification.consistency import ConsistencyConfig, ConsistencyVerifier, between_jacobians
from backend.verification.robust import RobustKernelVerifier, closure_factor, make_kernel

__all__ = ["Candidate", "Decision", "SessionView", "Status", "Verifier", "ConsistencyConfig", "ConsistencyVerifier",
           "between_jacobians", "RobustKernelVerifier", "closure_factor", "make_kernel"]
