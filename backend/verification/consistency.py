"""The consistency verifier: a χ² gate against the current estimate, then a fit check that can retract.

Online, per candidate, deterministic (decisions depend only on the stream and the estimate, in index order):

1. ``decide``: a candidate in a batch usually touches the pose that batch creates, which iSAM2 does not hold
   yet; every candidate is therefore ``pending`` until the review right after the batch's update.
2. ``review`` (gate): the innovation ``e = Log(z⁻¹ · T̂_a⁻¹ T̂_b)`` (GTSAM's ``BetweenFactor`` error at the
   current estimate) is tested with ``d² = eᵀ S⁻¹ e`` against the χ²(6) quantile ``gate_probability``, where
   ``S = J P Jᵀ + R``: ``R`` the measurement covariance and ``P`` the covariance of the two poses propagated
   through the right-perturbation Jacobians of the between (:func:`between_jacobians`). ``P`` comes from
   iSAM2 marginals, not the joint marginal: measured on sphere2500 (2,500 poses) ``jointMarginalCovariance``
   costs 90-500 ms per call and is never cached, whereas ``marginalCovariance`` of the newest pose (the
   Bayes-tree root) costs 0.1 ms. ``covariance="newest"`` (default) uses the later pose's marginal as the
   relative uncertainty (exact when the earlier pose is the anchor, permissive when both poses drift
   together); ``"joint"`` uses the exact joint marginal (for tests and small graphs).
3. Pairwise consistency (PCM) of candidates that pass the gate in the same review: two candidates whose
   cycle (``z_i``, the estimate between their later poses, ``z_j⁻¹``, the estimate between their earlier
   poses) does not close within the same χ² test cannot both be right; the largest mutually consistent set
   (maximum clique) is judged, the rest stay pending for the next review (competing hypotheses).
4. Accepted closures enter behind a robust kernel (the client's, else Cauchy k=5).
5. Fit check: after each update, closures accepted within ``recent_batches`` (and every accepted closure
   every ``full_check_every`` updates) are re-tested with their whitened residual ``eᵀR⁻¹e``; one above the
   χ²(6) quantile ``retract_probability`` no longer fits and is ``retracted``. A retracted closure is
   re-gated at each full check and re-admitted (``accepted``) if it fits again.

A front-end's ``score`` and ``source`` are quoted in the reasons but never change the rules.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import gtsam
import numpy as np
from pydantic import BaseModel, Field
from scipy.stats import chi2

from backend.factors.specs import RobustKernel
from backend.verification.base import Candidate, Decision, SessionView, Status, Verifier
from backend.verification.robust import make_kernel


class ConsistencyConfig(BaseModel):
    """Thresholds of :class:`ConsistencyVerifier` (probabilities of the χ²(6) distribution)."""

    gate_probability: float = Field(default=0.9999, gt=0, lt=1, description="χ² gate of a new candidate.")
    retract_probability: float = Field(default=0.999999, gt=0, lt=1,
                                       description="Whitened residual of an accepted closure that retracts it.")
    covariance: Literal["newest", "joint"] = Field(default="newest")
    recent_batches: int = Field(default=5, ge=0, description="Fit-check accepted closures this recent.")
    full_check_every: int = Field(default=50, ge=1, description="Fit-check all accepted closures this often.")
    max_pending_reviews: int = Field(default=50, ge=1,
                                     description="A candidate still pending after this many reviews is rejected.")
    weak_gate_ratio: float = Field(default=9.0, gt=0, description="A gate is weak when the prediction's variance "
                                   "exceeds this multiple of the measurement's along some direction.")
    min_support: int = Field(default=3, ge=1, description="A weak-gated candidate needs a mutually consistent set "
                             "of at least this many candidates (itself included).")
    max_support: int = Field(default=15, ge=0, description="Most recent accepted closures in a clique search.")
    default_kernel: str = Field(default="cauchy")


def between_jacobians(T_a: gtsam.Pose3, T_b: gtsam.Pose3, z: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray,
                                                                                      np.ndarray]:
    """``(e, H_a, H_b)``: ``e = Log(z⁻¹ T_a⁻¹ T_b)`` and its derivatives for right perturbations
    ``T ← T·Exp(δ)`` (GTSAM's convention): ``H_a = -J_r⁻¹(e)·Ad(h⁻¹)``, ``H_b = J_r⁻¹(e)``, ``h = T_a⁻¹T_b``."""
    h = T_a.between(T_b)
    e = gtsam.Pose3.Logmap(z.between(h))
    Jinv = gtsam.Pose3.LogmapDerivative(e)
    return e, -Jinv @ h.inverse().AdjointMap(), Jinv


@dataclass
class _Entry:
    candidate: Candidate
    R: np.ndarray  # measurement covariance
    info: np.ndarray  # its inverse
    status: Status
    batch: int  # review count when it last changed status
    reviews: int = 0


class MarginalView(SessionView, Protocol):
    """What this verifier needs beyond :class:`SessionView`: one pose's marginal (cheap for the newest)."""

    def pose_marginal_covariance(self, gtsam_key: int) -> np.ndarray: ...


class ConsistencyVerifier(Verifier):
    """χ² gate with marginal covariance + pairwise consistency + robust kernel + fit check with retraction."""

    name = "consistency"

    def __init__(self, config: ConsistencyConfig | None = None) -> None:
        self.config = config or ConsistencyConfig()
        self.gate = float(chi2.ppf(self.config.gate_probability, 6))
        self.retract_gate = float(chi2.ppf(self.config.retract_probability, 6))
        self._entries: dict[int, _Entry] = {}
        self._pending: list[int] = []
        self._reviews = 0
        self._marginals: tuple[int, dict[int, np.ndarray]] = (-1, {})
        self._pairs: dict[tuple[int, int], bool] = {}

    # ------------------------------------------------------------------------------------- interface
    def decide(self, candidates: Sequence[Candidate], view: SessionView) -> list[Decision]:
        out = []
        for c in candidates:
            cov = _covariance(c.noise_model)
            self._entries[c.index] = _Entry(c, cov, np.linalg.inv(cov), Status.PENDING, self._reviews)
            self._pending.append(c.index)
            out.append(Decision(c, Status.PENDING, f"{_who(c)}: pending until the update that brings its poses "
                                "into the estimate, then χ²-gated"))
        return out

    def review(self, view: SessionView) -> list[Decision]:
        self._reviews += 1
        self._marginals = (self._reviews, {})
        changes: list[Decision] = []
        full = self._reviews % self.config.full_check_every == 0
        if self._pending:
            changes += self._judge_pending(view)
        changes += self._fit_check(view, full)
        if full:
            changes += self._readmit(view)
        return changes

    # ------------------------------------------------------------------------------------- judgement
    def innovation(self, c: Candidate, view: SessionView) -> tuple[np.ndarray, np.ndarray, float]:
        """``(e, S, d²)`` of candidate ``c`` against the current estimate (see module docstring)."""
        e, Ha, Hb = between_jacobians(view.pose_estimate(c.key_from), view.pose_estimate(c.key_to), c.T_from_to)
        entry = self._entries[c.index]
        if self.config.covariance == "joint":
            P = view.joint_marginal_covariance(c.key_from, c.key_to)
            H = np.hstack([Ha, Hb])
            S = H @ P @ H.T + entry.R
        else:
            later = max(c.key_from, c.key_to, key=lambda k: self._age(k))
            H = Hb if later == c.key_to else Ha
            S = H @ self._marginal(view, later) @ H.T + entry.R
        d2 = float(e @ np.linalg.solve(S, e))
        return e, S, d2

    def _age(self, key: int) -> int:
        return key  # keys of one robot grow with the index; the larger is the later pose

    def _marginal(self, view: SessionView, key: int) -> np.ndarray:
        cache = self._marginals[1]
        if key not in cache:
            cache[key] = view.pose_marginal_covariance(key)
        return cache[key]

    def _judge_pending(self, view: SessionView) -> list[Decision]:
        changes: list[Decision | None] = []
        weak: list[tuple[int, float, float]] = []
        for index in self._pending:
            entry = self._entries[index]
            entry.reviews += 1
            c = entry.candidate
            _, S, d2 = self.innovation(c, view)
            if d2 > self.gate:
                changes.append(self._set(entry, Status.REJECTED,
                                         f"{_who(c)}: d²={d2:.1f} > χ²(6, {self.config.gate_probability})"
                                         f"={self.gate:.1f} against the current estimate"))
                continue
            # Gate power: the prediction's variance relative to the measurement's (1 = as certain as it).
            ratio = float(np.max(np.linalg.eigvals(np.linalg.solve(entry.R, S - entry.R)).real))
            if ratio <= self.config.weak_gate_ratio:
                changes.append(self._accept(entry, view, f"d²={d2:.1f} ≤ χ²(6, {self.config.gate_probability})="
                                            f"{self.gate:.1f}, prediction/measurement variance {ratio:.1f}"))
            else:
                weak.append((index, d2, ratio))
        still: list[int] = []
        if weak:
            support = [i for i, e in self._entries.items() if e.status is Status.ACCEPTED
                       and e.batch >= self._reviews - self.config.max_pending_reviews]
            pool = [i for i, _, _ in weak] + support[-self.config.max_support:]
            clique = set(self._max_clique(pool, view))
            for index, d2, ratio in weak:
                entry = self._entries[index]
                why = (f"d²={d2:.1f} ≤ {self.gate:.1f} but a weak gate (prediction/measurement variance "
                       f"{ratio:.0f} > {self.config.weak_gate_ratio:g})")
                if index in clique and len(clique) >= self.config.min_support:
                    changes.append(self._accept(entry, view, f"{why}; in a mutually consistent set of "
                                                f"{len(clique)} (PCM maximum clique over {len(pool)})"))
                elif entry.reviews >= self.config.max_pending_reviews:
                    changes.append(self._set(entry, Status.REJECTED,
                                             f"{_who(entry.candidate)}: {why}; no consistent set of "
                                             f"{self.config.min_support} after {entry.reviews} reviews (largest "
                                             f"{len(clique)}{' without it' if index not in clique else ''})"))
                else:
                    still.append(index)
                    changes.append(self._set(entry, Status.PENDING,
                                             f"{_who(entry.candidate)}: {why}; waiting for a consistent set of "
                                             f"{self.config.min_support} (largest now {len(clique)})"))
        self._pending = still
        return [c for c in changes if c is not None]

    def _accept(self, entry: _Entry, view: SessionView, why: str) -> Decision:
        kernel = self._kernel(entry, view)
        return self._set(entry, Status.ACCEPTED,
                         f"{_who(entry.candidate)}: {why}; behind a {kernel.name} kernel (k={kernel.parameter:g})",
                         kernel)

    def _pair(self, i: Candidate, j: Candidate, view: SessionView) -> bool:
        key = (i.index, j.index)
        found = self._pairs.get(key)
        if found is None:
            found = self._pairs[key] = self.pair_consistent(i, j, view)[0]
        return found

    def pair_consistent(self, i: Candidate, j: Candidate, view: SessionView) -> tuple[bool, float]:
        """PCM's test: the cycle z_i · T̂(b_i→b_j) · z_j⁻¹ · T̂(a_j→a_i) closes within the χ² gate, with the
        covariance of both measurements (the estimate's own uncertainty along the cycle is neglected: for
        competing hypotheses of one edge it is zero)."""
        est = view.pose_estimate
        B = est(i.key_to).between(est(j.key_to))
        A = est(j.key_from).between(est(i.key_from))
        zj_inv = j.T_from_to.inverse()
        cycle = i.T_from_to.compose(B).compose(zj_inv).compose(A)
        e = gtsam.Pose3.Logmap(cycle)
        # Right-perturbation of z_i and z_j moved to the cycle's right end.
        Ad_i = B.compose(zj_inv).compose(A).inverse().AdjointMap()
        Ad_j = A.inverse().compose(j.T_from_to).AdjointMap()
        S = Ad_i @ self._entries[i.index].R @ Ad_i.T + Ad_j @ self._entries[j.index].R @ Ad_j.T
        d2 = float(e @ np.linalg.solve(S, e))
        return d2 <= self.gate, d2

    def _max_clique(self, indices: list[int], view: SessionView) -> list[int]:
        cands = [self._entries[i].candidate for i in indices]
        n = len(cands)
        adj = [set() for _ in range(n)]
        for p in range(n):
            for q in range(p + 1, n):
                if self._pair(cands[p], cands[q], view):
                    adj[p].add(q)
                    adj[q].add(p)
        best: list[int] = []

        def expand(clique: list[int], options: list[int]) -> None:
            nonlocal best
            if len(clique) + len(options) <= len(best):
                return
            if not options:
                best = clique
                return
            for k, v in enumerate(options):
                if len(clique) + len(options) - k <= len(best):
                    return
                expand(clique + [v], [u for u in options[k + 1:] if u in adj[v]])

        expand([], list(range(n)))
        return [indices[k] for k in best]

    def _fit_check(self, view: SessionView, full: bool) -> list[Decision]:
        changes = []
        horizon = self._reviews - self.config.recent_batches
        for entry in list(self._entries.values()):
            if entry.status is not Status.ACCEPTED or entry.batch == self._reviews or (
                    not full and entry.batch < horizon):
                continue
            c = entry.candidate
            e, _, _ = between_jacobians(view.pose_estimate(c.key_from), view.pose_estimate(c.key_to), c.T_from_to)
            r2 = float(e @ entry.info @ e)
            if r2 > self.retract_gate:
                changes.append(self._set(entry, Status.RETRACTED,
                                         f"{_who(c)}: no longer fits: whitened residual² {r2:.1f} > χ²(6, "
                                         f"{self.config.retract_probability})={self.retract_gate:.1f}"))
        return changes

    def _readmit(self, view: SessionView) -> list[Decision]:
        changes = []
        for entry in list(self._entries.values()):
            if entry.status is not Status.RETRACTED:
                continue
            c = entry.candidate
            e, _, _ = between_jacobians(view.pose_estimate(c.key_from), view.pose_estimate(c.key_to), c.T_from_to)
            r2 = float(e @ entry.info @ e)
            if r2 <= self.gate:
                changes.append(self._set(entry, Status.ACCEPTED,
                                         f"{_who(c)}: re-admitted: fits the estimate again, whitened residual² "
                                         f"{r2:.1f} ≤ {self.gate:.1f}",
                                         self._kernel(entry, view)))
        return changes

    def _kernel(self, entry: _Entry, view: SessionView) -> RobustKernel:
        """The client's kernel, else the default widened so the closure's current whitened residual sits in its
        quadratic region: a closure that passed the gate with a large innovation (drift) must be able to pull
        the map, or its residual stays large and the fit check retracts it."""
        c = entry.candidate
        if c.spec.kernel is not None:
            name, parameter, _ = make_kernel(c.spec.kernel, self.config.default_kernel)
            return RobustKernel(name=name, parameter=parameter)
        name, parameter, _ = make_kernel(None, self.config.default_kernel)
        if parameter is not None:
            e, _, _ = between_jacobians(view.pose_estimate(c.key_from), view.pose_estimate(c.key_to), c.T_from_to)
            residual = float(np.sqrt(e @ entry.info @ e))
            parameter = float(max(parameter, np.ceil(2 * residual)))
        return RobustKernel(name=name, parameter=parameter)

    def _set(self, entry: _Entry, status: Status, reason: str, kernel: RobustKernel | None = None
             ) -> Decision | None:
        unchanged = entry.status is status and status is Status.PENDING and entry.reviews > 1
        entry.status = status
        entry.batch = self._reviews
        return None if unchanged else Decision(entry.candidate, status, reason, kernel)

    @property
    def statuses(self) -> dict[int, Status]:
        return {i: e.status for i, e in self._entries.items()}


def _who(c: Candidate) -> str:
    spec = c.spec
    score = "" if spec.score is None else f", score {spec.score:g}"
    return f"{spec.from_}->{spec.to} ({spec.source}{score})"


def _covariance(noise: gtsam.noiseModel.Base) -> np.ndarray:
    R = noise.R()
    return np.linalg.inv(R.T @ R)
