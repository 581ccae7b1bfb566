"""The consistency verifier: a χ² gate against the current estimate, then a fit check that can retract.

Online, per candidate, deterministic (decisions depend only on the stream and the estimate, in index order):

1. ``decide`` judges every candidate before its batch reaches iSAM2: a pose the batch creates is taken at its
   initial value (the previous estimate composed with the batch's odometry, ``predicted_pose``), so a closure
   accepted here rides in the batch's own update (no second iSAM2 update per batch).
2. Gate: the innovation ``e = Log(z⁻¹ · T̂_a⁻¹ T̂_b)`` (GTSAM's ``BetweenFactor`` error) is tested with
   ``d² = eᵀ S⁻¹ e`` against the χ²(6) quantile ``gate_probability``, ``S = J Σ_rel Jᵀ + R`` with ``R`` the
   measurement covariance and ``Σ_rel`` the covariance of ``T_a⁻¹T_b``. ``covariance="path"`` (default) bounds
   ``Σ_rel`` from above by the lightest path of odometry and accepted closures between the two poses
   (:mod:`backend.verification.geometry`; measured on intel: 1.03-1.8x the exact joint marginal in its tightest
   direction, 2-30x in its loosest, 0.09 ms a query, against 3.5 ms for iSAM2's ``jointMarginalCovariance``
   there and 90-500 ms on sphere2500). ``"newest"`` uses the later pose's marginal (4,800x too loose at intel
   pose 1077), ``"joint"`` the exact joint marginal (tests, small graphs).
3. A candidate passing a *strong* gate (prediction variance at most ``weak_gate_ratio`` times the measurement's
   in every direction) is accepted, after a pairwise-consistency check against the other strong candidates of
   its batch (competing hypotheses of one edge cannot both be right: the largest mutually consistent set wins,
   the rest wait, and while a closure that won over one stands, its strong gate alone does not accept it). A
   candidate passing a *weak* gate (its poses are linked only by a long, uncertain path) waits for support: it
   is accepted when a mutually consistent set (PCM maximum clique, the search bounded by ``clique_budget``
   nodes) of at least ``min_support`` candidates holds it, or (``support_share``, off by default) when it agrees
   with that share of the clique's members (the clique is often the recent accepted closures themselves, one of
   which may refuse a true candidate whose cycle with it runs through a bent stretch of the estimate). Weakly
   gated candidates outside that clique are accepted as a second consistent set of ``second_set`` candidates when
   none of them fails the pairwise test with a member of the clique on short legs (``informative_span``): the test
   neglects the estimate's uncertainty along the legs, so a loop closed far from the supports fails it with some
   of them however true it is (manhattan random 10 %: 43 true closures timed out, ATE 0.894 m against 0.772 m
   outlier-free; with the second set 0.774 m). For the same reason a clique on long legs alone does not admit a
   candidate whose gate is no evidence (weaker than ``informed_ratio``): ``informed_support`` of its members must
   close their cycle with it on short legs. A weak candidate in neither is rejected after
   ``max_pending_reviews``; pending candidates are re-gated every ``regate_every`` reviews if a
   closure came or went (accepted closures tighten the paths).
4. Accepted closures enter behind a robust kernel (the client's, else Cauchy, widened to the innovation).
5. Fit check: after each update, closures accepted within ``recent_batches`` (and every accepted closure
   every ``full_check_every`` updates) are re-tested with their whitened residual ``eᵀR⁻¹e``; one above the
   χ²(6) quantile ``retract_probability`` no longer fits and is ``retracted``. A retracted closure is
   re-gated at each full check and re-admitted (``accepted``) if it fits again.
6. Calibration: every χ² test but the pairwise one is taken over σ0², the variance factor of the stated
   covariances, estimated from the innovations of accepted closures (``calibration_quantile``; clipped to
   ``[min_variance_factor, 1]``): intel's stated covariances are ~50x too large, so uncalibrated gates pass
   false closures its data rules out. The quantile is taken over the lowest cluster of innovations, below the first
   gap of ``calibration_gap`` (``calibration_climb``): a quantile over all of them breaks down once false closures
   make up its tail, and on garage local 500 % the first 26 closures accepted were false. When an estimate of σ0²
   falls by more than that gap below the last one (not its first estimate), every accepted closure is fit-checked
   at the next review and what was rejected meanwhile is judged again: what the old σ0² let in bends the estimate
   candidates are gated against. Before the first loop closes there is nothing to calibrate with. σ0² rises
   as closures arrive, so a candidate the gate rejected is judged again (at a full check) once its d² over the
   risen σ0² would pass. While provisional groups stand, an innovation is measured against the measurements
   without them: a false group bends the estimate, and true closures measured on it would loosen σ0² until more
   false groups pass. A group's members calibrate nothing while it is provisional (it must not calibrate the test
   that judges it); once it is confirmed they do, measured the same way (``calibrate_confirmed``).
7. Provisional groups: closures accepted on mutual support behind a weak gate form a group; closures accepted
   later on a strong gate whose path runs through it lean on it. Groups are judged again against the
   measurements that include none of them (dead reckoning along the lightest path of odometry and confirmed
   closures, :meth:`PathCovariance.measured`), because a false group bends the estimate until it fits: a group
   that fails, or that fits worse by ``hypothesis_margin`` than one it conflicts with, is retracted for good,
   with the members the fit check had retracted (re-admitted, they would be judged against the bend of their
   group-mates), and what leaned on it or was rejected while it stood is judged again. A candidate the estimate
   refuses only because of a group waits to compete with it. Groups that stand ``confirm_after`` reviews once σ0²
   is known are confirmed; those confirmed before σ0² settled (``settled_min_samples``) are judged once more when
   it has.
   A group is judged by its median, but at either judgement each member must also fit on its own (d² within the
   retraction quantile): a group grows by cliques that share a member, and the uncalibrated pairwise test can
   let true closures into a false group (or false ones into a true group), whose median they then carry.
   A confirmed group is not beyond appeal: a later group that fails against the measurements with it but fits
   without it re-opens it, and the two compete as provisional groups; each member of a re-opened group must then
   pass the gate itself. That later group must first be accepted against an estimate the confirmed group bent:
   with ``contest_confirmed``, a candidate the estimate refuses but the measurements without the confirmed groups
   on its lightest path pass waits to compete with them too, and is accepted only in a consistent set with more
   candidates than the largest of them has live members (never on ``support_share``). A group confirmed on weak
   gates met only the evidence of its time; a later loop of many closures, each weak against it, outweighs it.
   Off by default (measurements in its description).
8. A solve from dead reckoning: retracting closures that bent the map can leave the estimate in another basin of
   the factors that remain, where iSAM2 stays. After retractions (at a full check, or at the review after a group
   is refuted), if the estimate strains some odometry factor beyond the retraction quantile, the verifier asks the
   session (``resolve_reason``) to solve again from dead reckoning, at most once every ``resolve_every`` reviews;
   the session keeps that solution only if the graph's error at least halves there.
9. A batch test (``batch_check``, off by default): at full checks, clusters of confirmed groups (closures whose
   ends both lie near each other's) must not raise the least-squares minimum of the measurements without the
   provisional groups beyond the retraction quantile of their degrees of freedom. A false group at one rigid
   offset can fit closure by closure and still fail as a whole once later loops hold the trajectory it bends.
10. Clean streams (``clean_odds``, 0.25 by default): real closures' innovations have heavier tails than χ²'s (intel:
   3 of 785 true closures read d²/σ0² 32-63, where the gate is 27.9), so quantiles strict enough for a stream with
   as many false candidates as true ones cost a clean stream its true tails. While few new candidates fail their
   first gate at the strict quantile, the tests that judge a closure on its own evidence (a strong gate, the fit
   check, re-admission, a group member's own fit) are taken at the clean quantiles. The tests that mutual support
   decides stay strict (:meth:`ConsistencyVerifier._gate_of`): a weak gate, and the judging again of what a weak
   gate rejected; a group's judgement against the measurements without the groups, and a candidate's conflict with
   one; the pairwise test; the fit check of a provisional group's member behind a widened kernel, which pulls the
   map to itself (:meth:`ConsistencyVerifier._fit_gate`). False groups pass their first gates behind weak gates,
   where the contamination measure cannot see them: with those tests clean too, w10000 local-group 100 % accepted
   158 false closures against 149 (7 false candidates rejected at d²/σ0² 34-57, judged again at the clean gate,
   joined a clique of 45), under the clean pairwise quantile false ones joined cliques on w10000 random 10 % (41
   accepted for a while, 2,033 retractions, ATE 1.3 -> 70.8 mm), and under the clean fit check one false member
   there bent the map (5,914 retractions, ATE 1.3 -> 3.4 mm). Nor does the pairwise test add the odometry along its
   legs, which it neglects: measured with the chain's path bound added while the stream is clean, manhattan's 10 %
   rows gained recall (0.960-0.967 -> 0.977-0.980; 0.982-0.986 and ATE 0.84-0.86 -> 0.75 m with what it had refused
   for want of a consistent set judged again), but with both sphere2500 random 1000 let 8 false closures into
   cliques for a while and lost 31 true ones (recall 1.0 -> 0.987, ATE 0.203 -> 0.214 m). The failures are counted
   at the strict gate whichever quantiles are in force, so a clean stream does not read cleaner for being judged as
   one, and only once σ0² has settled (``settled_min_samples``) below 1: before, the gate may be blind to what the
   stated covariances overstate (garage random 500 %: σ0² read 0.93-1.0 before it settled, 1,000x above where it
   settles, and the strict gate passed nearly every false candidate). A stream that is not clean is judged the same
   way while the strict gate's near misses look like true closures' tails (``tail_odds``,
   :attr:`ConsistencyVerifier.tail_clean`): strong first gates just beyond the clean gate are no more than those
   between the two gates, which false claims, spread over a wide d² range, would fill alike (intel 50 % and more:
   every true closure stands, ATE 5.2 -> 0.1 mm; manhattan's, garage's, sphere2500's and w10000's rows decide as
   before).

A front-end's ``score`` and ``source`` are quoted in the reasons but never change the rules.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal, Protocol

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.linalg import lapack
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.stats import chi2, norm

from backend.factors.specs import RobustKernel
from backend.verification import kernels
from backend.verification.base import Candidate, Decision, SessionView, Status, Verifier
from backend.verification.geometry import (
    PathCovariance,
    between_errors,
    lapack_solve,
    mahalanobis2,
    mahalanobis2_one,
    pose_arrays,
    relative_covariance,
)
from backend.verification.robust import KernelName, make_kernel


class ConsistencyConfig(BaseModel):
    """Thresholds of :class:`ConsistencyVerifier` (probabilities of the χ²(6) distribution)."""

    model_config = ConfigDict(extra="forbid")

    name: Literal["consistency"] = "consistency"
    gate_probability: float = Field(default=0.9999, gt=0, lt=1, description="χ² gate of a new candidate.")
    retract_probability: float = Field(default=0.999999, gt=0, lt=1,
                                       description="Whitened residual of an accepted closure that retracts it.")
    clean_gate_probability: float = Field(default=1 - 1e-11, gt=0, lt=1, description="Every test taken at "
                                          "``gate_probability`` but the pairwise test, while the stream is clean: "
                                          "χ²(6)=63.2, the d²/σ0² intel's largest true innovation reads at the end "
                                          "of random 10 % (seed 1).")
    clean_retract_probability: float = Field(default=1 - 1e-13, gt=0, lt=1, description="Every test taken at "
                                             "``retract_probability`` but the batch test's, while the stream is clean "
                                             "(χ²(6)=73.0).")
    clean_odds: float = Field(default=0.25, ge=0, description="The stream is clean while the candidates that "
                              "failed their first gate (at ``gate_probability``) number at most this many per "
                              "candidate that passed it, among the last ``contamination_window``; 0: never. Measured "
                              "over the verifier benchmark (seed 1), 0.25 against 0: every intel 10 % row accepts all "
                              "785 true closures (ATE 5.2 -> 0.1 mm, the outlier-free 0.1); w10000 random 10 % "
                              "decides as without it (recall 1.0, ATE 1.3 mm), now that the fit check of a provisional "
                              "member behind a widened kernel stays strict (:meth:`ConsistencyVerifier._fit_gate`; "
                              "before: 5,914 retractions, ATE 3.4 mm); w10000 local-group 100 % accepts 149 false "
                              "closures, as without it (158 while what weak gates had rejected was judged again at the "
                              "clean gate: :meth:`ConsistencyVerifier._regate_rejected`). It costs manhattan random "
                              "10 % 8 true closures (recall 0.9667 -> 0.9626, ATE 0.859 -> 0.853 m).")
    tail_odds: float = Field(default=1.0, ge=0, description="Outside a clean stream, every test is still taken at "
                             "the clean quantiles while the strict gate's near misses look like true closures' tails: "
                             "strong first gates (prediction/measurement variance within ``weak_gate_ratio``) in "
                             "the shoulder, d²/σ0² in (clean gate, ``tail_shoulder`` × clean gate], number at most "
                             "this many per strong first gate in the band between the strict and the clean gate, "
                             "among the last ``contamination_window`` (and ``tail_min`` in the band at least); 0, or "
                             "``clean_odds`` 0: never. See :attr:`ConsistencyVerifier.tail_clean`.")
    tail_shoulder: float = Field(default=16.0, gt=1, description="Upper end of the shoulder (``tail_odds``), in "
                                 "clean gates.")
    tail_min: int = Field(default=3, ge=1, description="Strong first gates in the band before the tails can open.")
    contamination_window: int = Field(default=2000, ge=1, description="First gates the stream's contamination is "
                                      "read over.")
    contamination_min: int = Field(default=200, ge=1, description="First gates before a stream can be clean.")
    clean_confidence: float = Field(default=0.99, gt=0, lt=1, description="The stream is clean only when the "
                                    "upper bound of this confidence (Wilson's) on its share of failed first gates "
                                    "is within ``clean_odds``.")
    covariance: Literal["path", "newest", "joint"] = Field(default="path")
    refine_weak: bool = Field(default=False, description="Re-gate a weakly gated pending candidate once with iSAM2's "
                              "exact joint marginal, at its first review (its poses exist then); 3.5 ms a call on "
                              "intel, 90-500 ms on sphere2500. Measured on w10000 local-group 100 %: 151 -> 72 false "
                              "closures accepted, stream 5.8x -> 3.4x the plain one (first 3,000 poses, seed 2: "
                              "33 -> 7); off by default: manhattan local-group 500 % took 5x the CPU (20 -> 100 s) "
                              "for 59 -> 60 false, garage random-group 100 % 1.8x (23 -> 42 s) and lost recall "
                              "(0.970 -> 0.942). Measured since (seed 1): w10000 random-group 50 % 80 -> 20 false, "
                              "stream 6.4x -> 3.8x, ATE 13.3 -> 25.4 m (the 20 are one group 74 m off); garage "
                              "random-group 100 % 0 -> 20 false, random-group 500 % 0 -> 1 (ATE 11.4 m).")
    recent_batches: int = Field(default=5, ge=0, description="Fit-check accepted closures this recent.")
    full_check_every: int = Field(default=50, ge=1, description="Fit-check all accepted closures this often.")
    max_pending_reviews: int = Field(default=50, ge=1,
                                     description="A candidate still pending after this many reviews is rejected.")
    weak_gate_ratio: float = Field(default=9.0, gt=0, description="A gate is weak when the prediction's variance "
                                   "exceeds this multiple of the measurement's along some direction.")
    min_support: int = Field(default=3, ge=1, description="A weak-gated candidate needs a mutually consistent set "
                             "of at least this many candidates (itself included).")
    support_share: float = Field(default=0.0, ge=0, le=1, description="A weakly gated candidate outside the "
                                 "maximum clique joins a consistent set with the clique's members it agrees with "
                                 "when they are this share of the clique (0: never). Measured at 0.8 (seed 1, side "
                                 "by side with 0): manhattan ATE lower on 16 of 17 rows (random 10 % 0.894 -> 0.848 "
                                 "m, recall 0.963 -> 0.981; local 500 % 0.795 -> 0.854 m) but random 500 % 0 -> 1 "
                                 "false: a false closure that fits the estimate agrees with every support, since "
                                 "the pairwise test reads the estimate, so the share adds little to the weak gate; "
                                 "intel identical on all 17 rows; garage random 500 % ATE 1.013 -> 0.298 mm "
                                 "(outlier-free), no false. Off until a share says more than the gate. See "
                                 ":meth:`ConsistencyVerifier._agreeing`.")
    second_set: int = Field(default=2, ge=0, description="Weakly gated candidates outside the maximum clique are "
                            "accepted as a second mutually consistent set of at least this many candidates (0: "
                            "never) while the maximum clique holds ``min_support``, none of them fails the pairwise "
                            "test with one of its members on informative legs (``informative_span``), and they "
                            "agree over σ0² with their legs' odometry. Measured (seed 1): manhattan's 17 rows ATE "
                            "0.862-0.965 -> 0.729-0.784 m (0.772 outlier-free), recall 0.944-0.968 -> 0.956-0.974, "
                            "local 500 % 12 -> 11 false closures, local-group 500 % 59 -> 56; garage local 500 % "
                            "ATE 7.4 -> 4.9 mm; intel's 17 rows, garage's other 16 and sphere2500 local-group 50 % "
                            "and 100 % as before. See :meth:`ConsistencyVerifier._second_set`.")
    second_pool: int = Field(default=64, ge=1, description="Most recent weakly gated candidates outside the maximum "
                             "clique a second set is searched among: the pool changes at every review, and on "
                             "garage local 500 % (seed 1) searches over up to 250 of them ran the row past 7 CPU "
                             "minutes (167 s without second sets; with at most 64, 111 s, ATE 7.4 -> 2.4 mm). "
                             "manhattan random 10 % and local-group 500 % decide alike (decision logs identical).")
    informative_span: int = Field(default=50, ge=0, description="A pairwise test is informative when each end of one "
                                  "closure lies within this many poses of an end of the other along one odometry "
                                  "chain: the estimate's legs between them, which the test neglects, are short.")
    informed_support: int = Field(default=1, ge=0, description="A candidate whose gate is weaker than "
                                  "``informed_ratio`` and that the maximum clique admits needs this many other "
                                  "members on informative legs (``informative_span``); else it waits (0: never). "
                                  "See :meth:`ConsistencyVerifier._informed`.")
    informed_ratio: float = Field(default=1000.0, gt=0, description="The prediction/measurement variance past which "
                                  "a gate is no evidence and a clique's long legs none either: ``informed_support``. "
                                  "Garage random 50 % and 500 % (seed 1) keep no false closure at 10³ or 10⁴ (one "
                                  "each without); manhattan random 10 % accepts 1,898 and 1,888 true (1,909 without).")
    clique_budget: int = Field(default=20_000, ge=1, description="Nodes a maximum-clique search may visit; past "
                               "them the best clique found is taken (the branch cut completed greedily) and the "
                               "reason says so. 30-70 µs a node on random pools of 120-250 at density 0.8-0.9 "
                               "(0.6-1.4 s at 20,000). Garage local 500 % (seed 1): 1,815 searches, 55 s of a "
                               "157 s stream, the largest 50,572 nodes (4.0 s, pool 259, clique 43; cut at 20,000 "
                               "it returns the same clique, every decision identical); the next 6,583.")
    max_support: int = Field(default=15, ge=0, description="Most recent accepted closures in a clique search.")
    max_pool: int = Field(default=256, ge=1, description="Most recent pending candidates in a clique search; older "
                          "ones wait outside it until they expire. Garage local 500 % had 700-1,600 pending by pose "
                          "200 and a search of 1-6 s at every review (the stream did not end in 25 minutes); with "
                          "256 it ends in 325 s. Measured on garage, where pools pass 256: local-group 100 % recall "
                          "0.963 -> 0.984, random 500 % 1 -> 0 false and recall 0.715 -> 0.821.")
    moved_factor: float = Field(default=4.0, ge=0, description="At full checks, a candidate the gate rejected "
                                "whose whitened residual² at the estimate fell by this factor since, to within the "
                                "gate, is judged again, and so, once, is a closure refuted with its group that fits "
                                "the estimate within ``spare_probability``'s quantile "
                                "(:meth:`ConsistencyVerifier._regate_moved`); 0: "
                                "neither. Measured (seed 1): garage's recall 1.0 and ATE within 0.1 % of the "
                                "outlier-free one on 15 of its 17 rows (before: 2).")
    spare_probability: float = Field(default=0.95, gt=0, lt=1, description="A closure refuted with its group is "
                                     "judged again once its whitened residual² at the estimate is within this "
                                     "quantile (``moved_factor``; χ²(6)=12.6): false groups at one rigid offset can "
                                     "fit closure by closure up to the gate.")
    timeout_regates: int = Field(default=3, ge=0, description="A candidate rejected for want of a consistent set "
                                 "is judged again, up to this many times, at a full check where it fits the "
                                 "estimate within ``spare_probability``'s quantile (:meth:`ConsistencyVerifier."
                                 "_regate_moved`; ``moved_factor`` 0 turns it off too); 0: never. Judged again, "
                                 "it needs a consistent set of ``min_support`` candidates, supports aside. Measured "
                                 "(seed 1): garage random 500 % recall 0.9957 -> 0.9996, manhattan local 500 % "
                                 "0.9447 -> 0.9504 (ATE 0.823 -> 0.795 m; 11 -> 12 false closures).")
    regate_every: int = Field(default=5, ge=1, description="Re-gate a pending candidate at most this often "
                              "(reviews), and only if a closure came or went since its last gate.")
    default_kernel: KernelName = Field(default="cauchy")
    group_sample: int = Field(default=7, ge=1, description="Closures of a provisional group tested at a check.")
    batch_check: bool = Field(default=False, description="At full checks once σ0² has settled, test clusters of "
                              "confirmed groups (:func:`_clusters`) in batch: the least-squares minimum of the "
                              "measurements without the provisional groups may grow by at most the retraction "
                              "quantile of a cluster's degrees of freedom, over σb² (``batch_calibrate``), when it "
                              "joins them (Levenberg-Marquardt, Gaussian noise). A false group at one rigid offset "
                              "can fit closure by closure and fail as a whole. Off by default: measured (seed 1) on "
                              "manhattan local-group 500 %, 59 -> 29 false closures and recall 0.948 -> 0.959, but "
                              "intel local-group 500 % recall 0.992 -> 0.985, and twice the CPU on manhattan random "
                              "10 % (15-17 -> 31-33 s, side by side), 1.6x on intel.")
    batch_calibrate: bool = Field(default=True, description="σb² is the batch test's own variance factor "
                                  "(:meth:`ConsistencyVerifier._batch_factor`); without it, σ0². Measured with σ0² "
                                  "(seed 1): manhattan local-group 500 % 0-2 false closures, recall 0.963, but "
                                  "sphere2500 local-group 500 % recall 0.995 -> 0.974 (ATE 0.21 -> 0.60 m) and intel "
                                  "random-group 100 % 0.992 -> 0.980: σ0² is calibrated on path bounds, looser "
                                  "than a solve (intel's true clusters grew by up to 1.8x their χ²(0.9999) quantile "
                                  "over it).")
    batch_per_check: int = Field(default=8, ge=1, description="Clusters tested in batch at one full check: those "
                                 "never tested first, then those that came closest to failing.")
    batch_recheck_after: int = Field(default=100, ge=1, description="Reviews before a cluster is tested again.")
    cluster_gap: int = Field(default=2, ge=0, description="Closures of a group whose earlier poses and later poses "
                             "are both within this many keys of another's are one cluster (a claim that one stretch "
                             "of trajectory meets another) in the batch test.")
    confirm_after: int = Field(default=50, ge=0, description="Reviews a provisional group stands before it can "
                               "be confirmed (once σ0² is calibrated).")
    hypothesis_margin: float = Field(default=9.0, gt=0, description="Of two conflicting provisional groups, the "
                                     "one whose closures fit the measurements worse by this much (median d², a "
                                     "likelihood ratio of e^(margin/2)) is refuted.")
    contest_confirmed: bool = Field(default=False, description="A candidate the estimate refuses may also wait "
                                    "to compete with a confirmed group on its lightest path, when it fits the "
                                    "measurements without it (as with a provisional group); it is accepted only in "
                                    "a consistent set with more candidates than the group has live members. "
                                    "Measured (seed 1) on w10000 random-group 50 %: 45 false closures stand instead "
                                    "of 80 (a false group that turned away about 400 true closures of later "
                                    "revisits waits, competes and is refuted), recall 0.9956 (0.9925), but ATE "
                                    "37.5 m (13.3): with that group out, another false group, 74 m off, fits the "
                                    "weak dead reckoning and stands. On random-group 100 % it is worse in every "
                                    "column: 125 false (85), recall 0.851 (0.996), ATE 29.6 m (12.4), 13.9x the "
                                    "plain stream (7.0x). Off by default; also garage local-group 100 % loses one true "
                                    "closure (ATE 1.7 mm against 0.30), manhattan local-group 500 % keeps 60 false "
                                    "(59), local 500 % 11 (12); manhattan's rows move recall by -0.010..+0.006 and "
                                    "ATE by -0.05..+0.09 m; intel's rows and the other garage rows but local 500 % "
                                    "end the same, sphere2500's within 0.2 mm of ATE. It costs time where false "
                                    "candidates are many: sphere2500 random 500 % streamed in 15.0x the plain time "
                                    "(1.7x without), random 100 % 3.9x (1.5x), random-group 500 % 4.6x (1.5x): each "
                                    "contest waits up to ``max_pending_reviews`` and is re-gated without the large "
                                    "confirmed groups on its path (a masked path search). Much of the random-group "
                                    "100 % collapse was members the fit check had retracted, re-admitted at the full "
                                    "check that refuted their group: since those fall with their group, that row "
                                    "reads 118 false (59 with the defaults), recall 0.995 (0.9957), ATE 17.7 m "
                                    "(16.8).")
    calibrate: bool = Field(default=True, description="Scale every χ² test by the variance factor σ0² estimated "
                            "from the innovations of accepted closures (stated covariances are often pessimistic).")
    calibration_quantile: float = Field(default=0.9, gt=0, lt=1, description="σ0² matches this quantile of the "
                                        "accepted innovations to χ²'s: above the median, since path bounds make "
                                        "their tail heavier than χ²'s (manhattan: q0.99/q0.5 = 21 against 4.8).")
    calibrate_without_groups: bool = Field(default=True, description="While provisional groups stand, σ0² takes "
                                           "each closure's d² against the measurements without them (and without "
                                           "it), not against the estimate they bend. Measured on garage "
                                           "local-group 50 %: against the estimate σ0² read 0.24 at pose 700 (it "
                                           "is 1e-3) and 72 false closures stood; without the groups, 0.")
    calibrate_confirmed: bool = Field(default=True, description="A group confirmed calibrates σ0² with its members' "
                                      "d² against the measurements without any provisional group (its own "
                                      "included): where most closures are accepted in groups, σ0² otherwise rests "
                                      "on the few accepted on strong gates. Measured on garage random 500 % seed 2: "
                                      "σ0² read 1 (its true value 1e-3) for 721 reviews, false closures passed the "
                                      "loose gates and, when σ0² fell, the fit check retracted 474 true closures "
                                      "bent by them (ATE 12.4 m); with it 0 false, ATE 0.30 mm as outlier-free.")
    calibration_min_samples: int = Field(default=20, ge=1, description="Accepted closures before σ0² is used.")
    calibration_climb: bool = Field(default=True, description="σ0² is the quantile of the lowest cluster of the "
                                    "window's innovations (:meth:`ConsistencyVerifier._climb`), not of the whole "
                                    "window: a quantile breaks down once false closures make up its tail. Measured "
                                    "(seed 1) on garage local 500 %: 326 -> 0 false closures, recall 0.850 -> 0.995, "
                                    "ATE 56 m -> 7.4 mm, stream 116x -> 18x the plain one.")
    calibration_gap: float = Field(default=10.0, gt=1, description="Ratio between two sorted units in a row that ends "
                                   "the lowest cluster (``calibration_climb``): garage's true and false closures "
                                   "lie 40x or more apart; manhattan's heavy tail (q0.99/q0.5 21, χ²'s 4.8) has no "
                                   "such gap (local 500 % decides as without the climb).")
    settled_min_samples: int = Field(default=100, ge=1, description="Accepted closures σ0² must rest on to be "
                                     "settled. Groups confirmed before are judged once more when it is: measured "
                                     "on sphere2500 local-group 100 %, two false groups were confirmed while σ0² "
                                     "read 0.98 (20 closures; it settles at 0.14) and stayed.")
    calibration_window: int = Field(default=500, ge=1, description="σ0² is taken over this many of the most "
                                    "recently accepted closures.")
    min_variance_factor: float = Field(default=1e-3, gt=0, le=1, description="Floor of σ0² (its ceiling is 1: "
                                       "the gate never becomes looser than the stated covariances).")
    resolve_strained: bool = Field(default=True, description="After retractions, ask the session to solve its "
                                   "estimate again from dead reckoning when it strains its own odometry (an "
                                   "odometry factor's calibrated whitened residual² above the retraction quantile). "
                                   "Measured on garage local 100 %: after false groups were refuted at pose 591 the "
                                   "estimate stayed in another basin (graph error 3.6 where dead reckoning and LM "
                                   "reach 0.10) and 529 true closures failed the gate against it.")
    resolve_every: int = Field(default=50, ge=1, description="Reviews between two such requests at least (a solve "
                               "is a batch solve of the whole graph). Measured on garage local 500 %: without "
                               "it, 30 or more solves in the first 300 poses, and the stream did not end in 25 "
                               "minutes.")


def linear_quantile(ascending: Sequence[float], q: float) -> float:
    """``np.quantile(values, q)`` (its default, linear method) of values sorted ascending, computed as numpy does
    (same index, same two-sided interpolation), so the result is the same float."""
    n = len(ascending)
    virtual = (n - 1) * q
    lo = int(np.floor(virtual))
    if lo >= n - 1:
        return float(ascending[-1])
    gamma = virtual - lo
    a, b = ascending[lo], ascending[lo + 1]
    return float(b - (b - a) * (1 - gamma) if gamma >= 0.5 else a + (b - a) * gamma)


def between_jacobians(T_a: gtsam.Pose3, T_b: gtsam.Pose3, z: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray,
                                                                                      np.ndarray]:
    """``(e, H_a, H_b)``: ``e = Log(z⁻¹ T_a⁻¹ T_b)`` and its derivatives for right perturbations
    ``T ← T·Exp(δ)`` (GTSAM's convention): ``H_a = -J_r⁻¹(e)·Ad(h⁻¹)``, ``H_b = J_r⁻¹(e)``, ``h = T_a⁻¹T_b``."""
    e, h, Jinv = _between_error(T_a, T_b, z)
    return e, _jacobian_a(h, Jinv), Jinv


def _between_error(T_a: gtsam.Pose3, T_b: gtsam.Pose3, z: gtsam.Pose3) -> tuple[np.ndarray, gtsam.Pose3, np.ndarray]:
    """``(e, h, H_b)`` of :func:`between_jacobians`: what a test that needs no ``H_a`` (a path bound) takes."""
    h = T_a.between(T_b)
    e = gtsam.Pose3.Logmap(z.between(h))
    return e, h, gtsam.Pose3.LogmapDerivative(e)


def _jacobian_a(h: gtsam.Pose3, H_b: np.ndarray) -> np.ndarray:
    return -H_b @ h.inverse().AdjointMap()


@dataclass
class _Entry:
    candidate: Candidate
    R: np.ndarray  # measurement covariance
    info: np.ndarray  # its inverse
    status: Status
    batch: int  # review count when it last changed status
    reviews: int = 0
    edge: int | None = None  # in the path graph, once accepted
    reason: str = ""  # of the last status change
    gated: tuple[int, float, float] | None = None  # (path-graph version, d², ratio) of the last gate
    kernel: RobustKernel | None = None
    raw_d2: float = 0.0  # uncalibrated d² of its latest gate
    dof: int = 6
    group: int | None = None  # provisional group: accepted on mutual support behind a weak gate
    refuted: bool = False  # retracted with its group: never re-admitted
    leans: int | None = None  # accepted on a strong gate whose path ran through this provisional group
    refined: bool = False  # its weak gate re-taken with the exact joint marginal (refine_weak)
    rivals: tuple[int, ...] = ()  # the closures of its batch that won over it (pairwise inconsistent)
    weak: bool | None = False  # its latest gate rejection was behind a weak gate: judged again at the strict
    # quantile (None: not known yet, ``first_S`` tells)
    first_S: np.ndarray | None = None  # the innovation covariance of a rejection whose gate power is not known yet
    rejected_r2: float | None = None  # whitened residual² (uncalibrated) at the estimate of its latest rejection
    spared: bool = False  # refuted with a group, then judged again (:meth:`ConsistencyVerifier._regate_moved`)
    timed_out: int = 0  # times it was rejected for want of a consistent set; > 0 while its latest rejection is one
    fitted: bool = False  # judged again after a time-out because it fits the estimate: its set excludes supports
    contested: int = 0  # live members of the largest confirmed group its latest gate contests
    conflicts: bool = False  # its latest gate passed only without the provisional (or confirmed) groups

    @property
    def Z(self) -> np.ndarray:
        """The measurement as a 4x4 matrix (read once per candidate, by :class:`_Measures`)."""
        return self.candidate.T_from_to.matrix()


class _Measures:
    """Every judged candidate's ends, measurement and information, stacked in rows as a full check first meets
    them: a full check takes thousands of closures' residuals at once, and stacking their Python objects anew
    each time (``np.array`` of ends, ``Z`` and ``info``) cost 5 ms a check on intel random-group 500 %."""

    def __init__(self) -> None:
        self._row: dict[int, int] = {}  # candidate index -> row
        self.ends = np.zeros((0, 2), dtype=np.uint64)
        self.Z = np.zeros((0, 4, 4))
        self.info = np.zeros((0, 6, 6))

    def rows(self, entries: list[_Entry]) -> np.ndarray:
        """The rows of ``entries``, those not stacked yet added."""
        row = self._row
        new = list({e.candidate.index: e for e in entries if e.candidate.index not in row}.values())
        if new:
            n = len(row)
            for k, e in enumerate(new):
                row[e.candidate.index] = n + k
            self._grow(n + len(new))
            self.ends[n:n + len(new)] = [(e.candidate.key_from, e.candidate.key_to) for e in new]
            self.Z[n:n + len(new)] = [e.Z for e in new]
            self.info[n:n + len(new)] = [e.info for e in new]
        return np.fromiter((row[e.candidate.index] for e in entries), dtype=np.int64, count=len(entries))

    def _grow(self, n: int) -> None:
        if n > len(self.ends):  # doubling: a stream adds candidates a few at a time
            size = max(n, 2 * len(self.ends), 256)
            self.ends, self.Z, self.info = (np.concatenate([a, np.zeros((size - len(a), *a.shape[1:]), a.dtype)])
                                            for a in (self.ends, self.Z, self.info))


class MarginalView(SessionView, Protocol):
    """What this verifier needs beyond :class:`SessionView`."""

    def pose_marginal_covariance(self, gtsam_key: int) -> np.ndarray: ...

    def predicted_pose(self, gtsam_key: int) -> gtsam.Pose3 | None: ...

    def estimate(self) -> gtsam.Values: ...

    def relative_factors(self, start: int = 0) -> tuple[int, list[gtsam.BetweenFactorPose3]]: ...


class ConsistencyVerifier(Verifier):
    """χ² gate on a path bound of the relative covariance + pairwise consistency + robust kernel + retraction."""

    name = "consistency"

    def __init__(self, config: ConsistencyConfig | None = None) -> None:
        self.config = config or ConsistencyConfig()
        kernels.warm_up()  # compiled here, not in the first batch that needs them
        self._strict = (self.config.gate_probability, self.config.retract_probability)
        self._clean = (self.config.clean_gate_probability, self.config.clean_retract_probability)
        self._clean_quantiles = tuple(float(chi2.ppf(p, 6)) for p in self._clean)  # (gate, retraction)
        self._gate_p, self._retract_p = self._strict
        self.gate = self.strict_gate = float(chi2.ppf(self.config.gate_probability, 6))
        self.retract_gate = self.strict_retract = float(chi2.ppf(self.config.retract_probability, 6))
        self.spare_gate = float(chi2.ppf(self.config.spare_probability, 6))
        self._default_parameter = make_kernel(None, self.config.default_kernel)[1]  # what _kernel widens from
        self._first_gates: list[bool] = []  # failed the strict gate, per new candidate: the stream's contamination
        self._failed_first = 0  # ... of them True
        # per new candidate: 1 a strong first gate in the band, 2 in the shoulder, else 0 (tail_clean); and counts
        self._tails: list[int] = []
        self._tail_counts = [0, 0, 0]
        self._clean_z = float(norm.ppf(self.config.clean_confidence))
        self._regated_threshold: float | None = None  # gate·σ0² at the last _regate_rejected
        self._entries: dict[int, _Entry] = {}
        self._pending: list[int] = []
        self._reviews = 0
        self._marginals: dict[int, np.ndarray] = {}
        self._poses: dict[int, gtsam.Pose3] = {}
        # PCM verdicts, cached by a pair's first candidate a in the order a search met it: (every b of a pair (a, b)
        # tested, those that passed the strict gate). Sets of candidates, not a map of pairs: garage 500 % caches
        # millions, and a clique search finds a pool's untested pairs and its adjacency by set operations
        self._pair_rows: dict[int, tuple[set[int], set[int]]] = {}
        self._paths = PathCovariance()
        self._stacked: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # every pose, at a full review
        self._measures: _Measures | None = None  # the judged candidates' measurements, stacked: a cache
        self._status_changes = 0
        self._group_by_edge: tuple[tuple, dict[int | None, int]] = ((), {})  # (key, by edge): _leaning's
        # (changes, group by edge, edges by group): _confirmed_edges's
        self._confirmed_by_edge: tuple[int, dict[int, int], dict[int, list[int]]] = (-1, {}, {})
        self._confirmed_changes = 0  # changes to the confirmed groups' membership
        self._cursor = 0
        self._accepted: list[int] = []  # candidate indices in order of acceptance
        self._accepted_at: list[tuple[int, int]] = []  # (review, candidate index) of every acceptance
        self._clique_memo: tuple[tuple[int, ...], set[int], bool] = ((), set(), False)  # (pool, clique, cut)
        self._second_memo: tuple[tuple[int, ...], set[int]] = ((), set())  # (candidates outside it, second set)
        self._view: MarginalView | None = None
        self._units: list[float] = []  # d² / median χ²(dof) of accepted closures at their gate
        self._sorted_window: tuple[int, list[float]] | None = None  # (len(_units), its window sorted): a cache
        self._groups: dict[int, tuple[int, list[int]]] = {}  # provisional: id -> (review accepted, members)
        self._groups_changed = False
        self._next_group = 0
        self._dependents: dict[int, list[int]] = {}  # group -> closures whose gate leaned on it
        self._indirect: dict[int, list[int]] = {}  # group -> closures whose gate leaned on its dependents
        self._lean_changes = 0  # bumps when a group, its dependents or indirect dependents change: _leaning's cache
        self._through: tuple[int, dict[int, tuple[int, _Entry]]] = (-1, {})  # (_lean_changes, by edge): _leaning's
        # groups confirmed before σ0² settled: id -> (review accepted, members, dependents), judged once more then
        self._early: dict[int, tuple[int, list[int], list[int]]] = {}
        # every group confirmed, the same way: re-opened when a later group fits only without it (_appeal)
        self._confirmed: dict[int, tuple[int, list[int], list[int]]] = {}
        self._reopened: set[int] = set()  # re-opened groups: each member must pass the gate at their judgement
        self._retractions = 0  # closures retracted so far
        self._gate_rejected: set[int] = set()  # candidates whose latest decision is a gate rejection σ0² could turn
        self._batch_tests: dict[int, tuple[int, float]] = {}  # cluster (its first member) -> (review, growth/gate)
        self._batch_units: list[float] = []  # growth / χ²(dof) quantile of every batch test passed: σb² samples
        self._strain_at = 0  # ... when the odometry's strain was last found (not again until more are)
        self._strain_next = False  # a group was refuted: look for strain at the next review
        self._resolve: str | None = None  # what resolve_reason returns once
        self._restack = False  # restack every pose at the next review (the session may have solved again)
        self._asked_at: int | None = None  # review of the last request
        self._collapsed = False  # σ0² fell by more than calibration_gap: fit-check every closure at the next review
        self.variance_factor = 1.0

    # ------------------------------------------------------------------------------------- interface
    def export_state(self) -> dict:
        state = dict(self.__dict__)
        state["_view"], state["_poses"], state["_marginals"], state["_sorted_window"] = None, {}, {}, None
        state["_stacked"], state["_measures"] = None, None
        return state

    def restore_state(self, state: object) -> None:
        self.__dict__.update({"_sorted_window": None, "_stacked": None, "_status_changes": 0,  # type: ignore[arg-type]
                              "_confirmed": {}, "_confirmed_changes": 0, "_indirect": {}, "_reopened": set(),
                              "_retractions": 0, "_strain_at": 0,
                              "_strain_next": False, "_resolve": None, "_restack": False, "_asked_at": None,
                              "_batch_tests": {}, "_batch_units": [], "_gate_rejected": set(),
                              "_regated_threshold": None, "_first_gates": [], "_tails": [], "_gate_p": self._strict[0],
                              "_retract_p": self._strict[1], "_collapsed": False,
                              **state,
                              "_group_by_edge": ((), {}), "_confirmed_by_edge": (-1, {}, {}), "_through": (-1, {}),
                              "_lean_changes": 0,
                              "_clique_memo": ((), set(), False), "_second_memo": ((), set()),
                              "_measures": None})
        self._failed_first = sum(self._first_gates)
        # checkpoints before the tail measure: their first gates count as neither band nor shoulder
        self._tails = [0] * (len(self._first_gates) - len(self._tails)) + self._tails
        self._tail_counts = [self._tails.count(k) for k in range(3)]
        self.__dict__.pop("_rows", None)  # a cache of _pairs that a609a8d's checkpoints carry (as None)
        pairs = self.__dict__.pop("_pairs", None)
        if pairs is not None:  # checkpoints before the rows kept a map of pairs: of verdicts, or of d² earlier
            self._pair_rows = {}
            for (a, b), v in pairs.items():
                self._row_add(a, [b], [b] if (v if isinstance(v, bool) else v <= self.strict_gate) else [])

    def decide(self, candidates: Sequence[Candidate], view: SessionView) -> list[Decision]:
        self._begin(view)
        out: list[Decision] = []
        strong: list[tuple[int, float, float]] = []
        for c in candidates:
            entry = self._entries[c.index] = _Entry(c, *_moments(c.noise_model), Status.PENDING, self._reviews)
            entry.reviews = 1
            _, S, d2 = self.innovation(c, view)
            # counted only once σ0² has settled below 1: else the gate may be blind to what the stated covariances
            # overstate
            ratio = self._ratio(entry, S) if d2 <= self.gate else float("inf")
            if self.config.clean_odds and self.settled and self.variance_factor < 1.0:
                self._count_first_gate(d2 > self.strict_gate, self._tail_of(entry, S, d2, ratio))
            gate = self._gate_of(ratio)
            entry.gated = (self._paths.version, d2, ratio)
            conflict = self._conflict_d2(entry, d2)
            if conflict is not None:
                entry.gated = (self._paths.version, conflict[0], max(ratio, self.config.weak_gate_ratio * 2))
                self._pending.append(c.index)
                self._set(entry, Status.PENDING, self._conflict_reason(entry, d2, *conflict))
            elif d2 > gate[0]:
                unknown = None
                if math.isinf(ratio) and entry.raw_d2 <= self.gate:  # σ0² could turn it: its gate's power counts
                    if self.gate == self.strict_gate:  # the reason names this gate at any power: wanted later if at all
                        unknown = S
                    else:
                        ratio = self._ratio(entry, S)
                self._reject(entry, d2, ratio, unknown)
            elif ratio <= self.config.weak_gate_ratio:
                strong.append((c.index, d2, ratio))
            else:
                self._pending.append(c.index)
                self._set(entry, Status.PENDING, f"{_who(c)}: {self._d2_text(d2)} ≤ {gate[0]:.1f} but a weak "
                          f"gate (prediction/measurement variance {ratio:.0f} > {self.config.weak_gate_ratio:g}); "
                          f"waiting for a consistent set of {self.config.min_support}")
        if strong:
            found, cut = self._max_clique([i for i, _, _ in strong]) if len(strong) > 1 else ([strong[0][0]], False)
            clique = set(found)
            for index, d2, ratio in strong:
                entry = self._entries[index]
                why = (f"{self._d2_text(d2)} ≤ {_chi2_text(self._gate_p, self.gate)}, "
                       f"prediction/measurement variance {ratio:.1f}")
                if index in clique:
                    self._accept(entry, why + (f", consistent with {len(clique) - 1} other(s) of its batch"
                                               f"{self._cut_text(cut)}" if len(strong) > 1 else ""))
                else:
                    entry.rivals = tuple(j for j in sorted(clique) if not self._pair_ok(index, j))
                    self._pending.append(index)
                    self._set(entry, Status.PENDING, f"{_who(entry.candidate)}: {why} but inconsistent with a "
                              f"larger consistent set of {len(clique)} in its batch{self._cut_text(cut)}")
        for c in candidates:
            entry = self._entries[c.index]
            out.append(Decision(c, entry.status, entry.reason, entry.kernel))
        self._set_mode()
        return out

    @property
    def clean(self) -> bool:
        """The stream is clean: of the last ``contamination_window`` new candidates (once σ0² has settled below 1, and
        ``contamination_min`` of them at least), those that failed the strict gate number at most ``clean_odds``
        per candidate that passed it, at ``clean_confidence``: false candidates need not arrive evenly (a random
        pair's later pose, where it is inserted, falls late more often than early)."""
        n = len(self._first_gates)
        if self.config.clean_odds == 0 or n < self.config.contamination_min:
            return False
        share, z = self._failed_first / n, self._clean_z
        upper = (share + z * z / (2 * n) + z * math.sqrt(share * (1 - share) / n + z * z / (4 * n * n))) / (
            1 + z * z / n)
        return upper <= self.config.clean_odds / (1 + self.config.clean_odds)

    @property
    def tail_clean(self) -> bool:
        """The strict gate's near misses are true closures' tails, not false closures: among the last
        ``contamination_window`` new candidates (counted as for :attr:`clean`), strong first gates just beyond the
        clean gate (the shoulder) number at most ``tail_odds`` per strong first gate between the two gates (the
        band the clean gate opens). False claims spread over a wide d² range, so they fill the shoulder about as
        much as the band; true closures' heavy tails fill the band alone. A weak gate stays strict either way
        (:meth:`_gate_of`). Measured over whole streams at the strict quantiles (seed 1, band / shoulder at 16 clean
        gates): intel random 50 % 10 true / 1 true, local 500 % 7 true / 1 true + 1 false; manhattan local 500 %
        1 true + 2 false / 12 false, random 500 % 1 true / 2 false; garage local 100 % and random 500 %, sphere2500
        random 1000 none in either."""
        band, shoulder = self._tail_counts[1], self._tail_counts[2]
        return bool(self.config.tail_odds) and len(self._tails) >= self.config.contamination_min and (
            band >= self.config.tail_min and shoulder <= self.config.tail_odds * band)

    def _tail_of(self, entry: _Entry, S: np.ndarray, d2: float, ratio: float) -> int:
        """1 for a strong first gate in the band, 2 in the shoulder (:attr:`tail_clean`), else 0."""
        clean_gate = self._clean_quantiles[0]
        if d2 <= self.strict_gate or d2 > self.config.tail_shoulder * clean_gate:
            return 0
        if math.isinf(ratio):  # not computed beyond the gate in force: S ≤ (1 + weak_gate_ratio)·R, a Cholesky away
            M = (1.0 + self.config.weak_gate_ratio) * entry.R - S
            if M.diagonal().min() <= 0.0:  # where Cholesky fails at once (most weak gates)
                return 0
            try:
                np.linalg.cholesky(M)
            except np.linalg.LinAlgError:
                return 0
        elif ratio > self.config.weak_gate_ratio:
            return 0
        return 1 if d2 <= clean_gate else 2

    def _count_first_gate(self, failed: bool, tail: int) -> None:
        self._first_gates.append(failed)
        self._failed_first += failed
        self._tails.append(tail)
        self._tail_counts[tail] += 1
        if len(self._first_gates) > self.config.contamination_window:
            self._failed_first -= self._first_gates.pop(0)
            self._tail_counts[self._tails.pop(0)] -= 1

    def _set_mode(self) -> None:
        """Gate and retract at the clean quantiles while the stream is clean or its near misses are tails
        (:attr:`tail_clean`), else at the strict ones (the pairwise test is always strict). The strict gate counts
        the failures and places the band, so the mode does not feed its own measures."""
        clean = self.clean or self.tail_clean
        probabilities = self._clean if clean else self._strict
        if probabilities != (self._gate_p, self._retract_p):
            self._gate_p, self._retract_p = probabilities
            self.gate, self.retract_gate = self._clean_quantiles if clean else (self.strict_gate, self.strict_retract)

    def review(self, view: SessionView) -> list[Decision]:
        self._reviews += 1
        self._begin(view)
        changes: list[Decision] = []
        collapsed, self._collapsed = self._collapsed, False
        full = self._reviews % self.config.full_check_every == 0 or collapsed
        strain = self.config.resolve_strained and self._retractions != self._strain_at and (
            full or self._strain_next) and (
            self._asked_at is None or self._reviews - self._asked_at >= self.config.resolve_every)
        if full or strain or self._restack:
            values = self._view.estimate()  # one solve for every pose, not one per pose
            self._stacked = pose_arrays(values)
            self._paths.refresh(*self._stacked)
            self._restack = False
        if strain:
            self._strain_next = False
            self._resolve = self._strain()
            if self._resolve is not None:
                self._asked_at = self._reviews
        if self._pending:
            changes += self._judge_pending()
        changes += self._fit_check(full)
        if full or self._groups_changed:
            changes += self._check_groups(full)
            self._groups_changed = False
        if full and self._early and self.settled:
            changes += self._judge_early()
        if full and self.config.batch_check and self._confirmed and self.settled:
            changes += self._batch_check()
        if full:
            changes += self._readmit()
            self._regate_rejected()
            self._regate_moved()
            if collapsed:  # rejected since σ0² fell, against the estimate this check straightens
                self._requeue_rejected(self._reviews - 1)
        last = {d.candidate.index: d for d in changes}  # one decision per candidate: its latest
        return [d for d in changes if last[d.candidate.index] is d]

    def resolve_reason(self) -> str | None:
        reason, self._resolve = self._resolve, None
        self._restack = self._restack or reason is not None  # the paths' covariances follow a new estimate
        return reason

    # ------------------------------------------------------------------------------------- estimate
    def _strain(self) -> str | None:
        """Why the estimate should be solved again, if it strains the odometry: some odometry factor's calibrated
        whitened residual² is above the retraction quantile (measured: at most 4.5 on garage and 15 on
        manhattan where nothing was wrong; 80-200 on 71-335 factors where garage's estimate had stayed bent)."""
        key_u, key_v, Z, cov = self._paths.chain_factors()
        keys = self._stacked[0]
        rows_u = np.minimum(np.searchsorted(keys, key_u), len(keys) - 1)
        rows_v = np.minimum(np.searchsorted(keys, key_v), len(keys) - 1)
        held = (keys[rows_u] == key_u) & (keys[rows_v] == key_v)  # both poses in the estimate
        r2 = self._whitened2(rows_u[held], rows_v[held], Z[held], np.linalg.inv(cov[held]))
        strained = int(np.count_nonzero(r2 > self.retract_gate))
        self._strain_at = self._retractions
        if not strained:  # (r2 is not empty: a review follows an update, so the estimate holds poses)
            return None
        return (f"after {self._retractions} retractions the estimate strains {strained} odometry factors (whitened "
                f"residual²/σ0² up to {float(r2.max()):.0f} > {self.retract_gate:.1f}, σ0²={self.variance_factor:.3g})")

    def _begin(self, view: SessionView) -> None:
        self._view = view  # type: ignore[assignment]
        self._poses = {}
        self._marginals = {}
        start, factors = view.relative_factors(self._cursor)  # type: ignore[attr-defined]
        self._cursor = start
        for f in factors:
            u, v = f.keys()[0], f.keys()[1]
            if not self._paths.has_edge(u, v):
                self._paths.add(u, v, _covariance(f.noiseModel()), self._pose(v), f.measured())

    def _pose(self, key: int) -> gtsam.Pose3:
        pose = self._poses.get(key)
        if pose is None:
            view = self._view
            pose = view.predicted_pose(key)
            if pose is None:
                pose = view.pose_estimate(key)
            self._poses[key] = pose
        return pose

    # ------------------------------------------------------------------------------------- judgement
    def innovation(self, c: Candidate, view: SessionView | None = None, exact: bool = False
                   ) -> tuple[np.ndarray, np.ndarray, float]:
        """``(e, S, d²)`` of candidate ``c`` against the current estimate (see module docstring)."""
        if view is not None and view is not self._view:
            self._begin(view)
        T_a, T_b = self._pose(c.key_from), self._pose(c.key_to)
        e, h, Hb = _between_error(T_a, T_b, c.T_from_to)
        entry = self._entries[c.index]
        mode = "joint" if exact else self.config.covariance
        S = None
        if mode == "path":
            W = self._paths.chain_world(c.key_from, c.key_to)
            if W is not None:  # the odometry chain's bound, O(1): enough to refuse most false candidates
                S = Hb @ relative_covariance(W, T_b) @ Hb.T + entry.R
                raw = mahalanobis2_one(e, S)
                if raw / self.variance_factor > self.gate:
                    entry.raw_d2, entry.dof = raw, _dof(e)
                    return e, S, raw / self.variance_factor
            W = self._paths.world(c.key_from, c.key_to)
            if W is not None:
                S = Hb @ relative_covariance(W, T_b) @ Hb.T + entry.R
        if S is None and mode == "joint" and self._view.predicted_pose(c.key_from) is None and \
                self._view.predicted_pose(c.key_to) is None:
            P = self._view.joint_marginal_covariance(c.key_from, c.key_to)
            H = np.hstack([_jacobian_a(h, Hb), Hb])
            S = H @ P @ H.T + entry.R
        if S is None:
            later = max(c.key_from, c.key_to)
            H = Hb if later == c.key_to else _jacobian_a(h, Hb)
            S = H @ self._marginal(later) @ H.T + entry.R
        raw = mahalanobis2_one(e, S)
        entry.raw_d2, entry.dof = raw, _dof(e)
        return e, S, raw / self.variance_factor

    def _calibrate(self, entry: _Entry) -> None:
        """σ0²: a quantile of accepted innovations over χ²'s (``calibration_quantile``). Innovations of true
        closures on a graph whose covariances are k times too large are k times too small (intel: 1/50), so an
        uncalibrated gate passes a false closure that a calibrated one refuses. While provisional groups stand,
        the innovation is taken against the measurements without them (``calibrate_without_groups``)."""
        if not self.config.calibrate or not np.isfinite(entry.raw_d2):
            return
        raw = entry.raw_d2
        if self._groups and self.config.calibrate_without_groups:
            prov = self._provisional_edges()
            c = entry.candidate
            if not set(prov).intersection(self._paths.path_edges(c.key_from, c.key_to)):
                prov = []  # the lightest path avoids them: the same path, searched already, without a mask
            d2 = self._cycle_d2(entry, prov)
            if d2 is None or not np.isfinite(d2):
                return
            raw = d2 * self.variance_factor  # uncalibrated
        self._calibrate_raw(raw, entry.dof)

    def _calibrate_raw(self, raw: float, dof: int) -> None:
        q = self.config.calibration_quantile
        self._units.append(raw / _chi2_quantile(q, dof))
        if len(self._units) >= self.config.calibration_min_samples:
            before = self.variance_factor if len(self._units) > self.config.calibration_min_samples else None
            self.variance_factor = float(np.clip(self._climb() if self.config.calibration_climb else
                                                 self._window_quantile(q), self.config.min_variance_factor, 1.0))
            # what the old σ0² let in bends the estimate the next candidates meet: test every closure at the next
            # review, and judge what was rejected meanwhile again. Not at σ0²'s first estimate: measured on
            # manhattan (1 -> 0.09 there), recall 0.960-0.967 -> 0.953-0.959
            self._collapsed |= before is not None and self.variance_factor * self.config.calibration_gap < before

    def _calibrate_group(self, live: list[_Entry], hidden: list[int]) -> None:
        """σ0² from the members of a group just confirmed (``calibrate_confirmed``), each measured against the
        measurements without ``hidden`` (every provisional group's factors, the group's own among them): as
        :meth:`_calibrate` measures a closure accepted while groups stand, and never against the estimate the
        group bent, nor along the member itself."""
        if not (self.config.calibrate and self.config.calibrate_confirmed):
            return
        for e, d2 in zip(live, self._cycles_d2(live, hidden), strict=True):
            if d2 is not None and np.isfinite(d2):
                self._calibrate_raw(d2 * self.variance_factor, e.dof)

    def _climb(self) -> float:
        """σ0² from the lowest cluster of units: the window's smallest units up to the first gap of
        ``calibration_gap`` between two in a row, above the ``calibration_min_samples`` smallest (no gap: the
        whole window). Measured on garage local 500 % (seed 1): the first 26 closures accepted were false, at σ0²=1
        (stated covariances 1,000x too large), and false closures stayed more than 10 % of those accepted, so the
        window's 0.9 quantile read 1.0 to the end (326 false closures stood); true closures' units lie 40x or more
        below false ones' there."""
        q = self.config.calibration_quantile
        whole = self._window_quantile(q)  # and the window, sorted
        window = self._sorted_window[1]  # type: ignore[index]
        m = self.config.calibration_min_samples
        if len(window) > m:
            units = np.asarray(window[m - 1:])
            gaps = np.flatnonzero(units[1:] > self.config.calibration_gap * units[:-1])
            if gaps.size:
                return linear_quantile(window[:m + int(gaps[0])], q)
        return whole

    def _window_quantile(self, q: float) -> float:
        """``np.quantile`` (linear) of the last ``calibration_window`` units, on a copy of the window kept sorted as
        units arrive (one insertion and one removal per closure instead of a selection over the window)."""
        units, size = self._units, self.config.calibration_window
        cached = self._sorted_window
        if cached is None or cached[0] != len(units) - 1:
            window = sorted(units[-size:])
        else:
            window = cached[1]
            bisect.insort(window, units[-1])
            if len(units) > size:
                del window[bisect.bisect_left(window, units[-size - 1])]
        self._sorted_window = (len(units), window)
        return linear_quantile(window, q)

    def _marginal(self, key: int) -> np.ndarray:
        if key not in self._marginals:
            if self._view.predicted_pose(key) is not None:  # not in iSAM2 yet: the gate is as weak as it gets
                self._marginals[key] = np.eye(6) * 1e6
            else:
                self._marginals[key] = self._view.pose_marginal_covariance(key)
        return self._marginals[key]

    @staticmethod
    def _ratio(entry: _Entry, S: np.ndarray) -> float:
        """Gate power: the prediction's variance relative to the measurement's (1 = as certain as it)."""
        if not np.all(np.isfinite(S)):
            return float("inf")
        M = lapack_solve(entry.R, S - entry.R)
        if M is None:
            raise np.linalg.LinAlgError(f"singular measurement covariance of {_who(entry.candidate)}")
        # eigvals' own LAPACK routine, as for the solve: the same floats, 41 against 96 µs with both
        return float(np.max(lapack.dgeev(M, compute_vl=0, compute_vr=0)[0]))

    def _cut_text(self, cut: bool) -> str:
        """What a reason adds when its maximum-clique search was cut at ``clique_budget``."""
        return f", the search cut at {self.config.clique_budget:,} nodes" if cut else ""

    def _d2_text(self, d2: float) -> str:
        """A calibrated d² as the reasons quote it: with σ0² once it differs from 1."""
        return f"d²={d2:.1f}" if self.variance_factor == 1.0 else f"d²/σ0²={d2:.1f} (σ0²={self.variance_factor:.3g})"

    def _gate_of(self, ratio: float) -> tuple[float, float]:
        """``(χ²(6) quantile, its probability)`` a candidate with this gate power is gated at. A weak gate stays
        at the strict quantile in a clean stream: mutual support decides such a candidate, and false groups pass
        their first gates behind weak gates, where the stream's contamination measure cannot see them."""
        if ratio > self.config.weak_gate_ratio:
            return self.strict_gate, self.config.gate_probability
        return self.gate, self._gate_p

    def _reject_reason(self, c: Candidate, d2: float, gate: tuple[float, float]) -> str:
        quantile, p = gate
        return f"{_who(c)}: {self._d2_text(d2)} > {_chi2_text(p, quantile)} against the current estimate"

    def _reject(self, entry: _Entry, d2: float, ratio: float, unknown: np.ndarray | None = None
                ) -> Decision | None:
        """Reject a candidate the gate of its power (``ratio``, :meth:`_gate_of`) refuses; it is judged again if σ0²
        rises until its d² would pass that gate (:meth:`_regate_rejected`). With its innovation covariance
        ``unknown`` instead of its power, the power is computed when that needs it (:meth:`_weak`)."""
        decision = self._set(entry, Status.REJECTED, self._reject_reason(entry.candidate, d2, self._gate_of(ratio)))
        entry.weak = ratio > self.config.weak_gate_ratio
        entry.rejected_r2 = self._residual2(entry, calibrated=False)
        if entry.raw_d2 <= self.gate:  # else it fails at any σ0² (σ0² ≤ 1) at today's gate
            self._gate_rejected.add(entry.candidate.index)
            if unknown is not None:
                entry.weak, entry.first_S = None, unknown
        return decision

    def _regate_rejected(self) -> None:
        """Candidates the gate rejected while σ0² (or the gate: a clean stream) read lower, whose d² over today's
        σ0² would pass today's gate (the strict one, if a weak gate rejected them: :meth:`_gate_of`), are judged
        again from the next review (the estimate and paths may have moved, so only a fresh gate decides). Measured
        on w10000 local-group 100 % with clean streams, judged again at the clean gate: 7 false candidates rejected
        at d²/σ0² 34-57 passed fresh weak gates (3.5-27.1) and joined a clique of 45 (158 false closures at the end
        of the stream against 149).
        σ0² is a quantile estimate that grows as closures arrive: measured on manhattan random 10 %, true closures
        82->122 and 196->221 were rejected at σ0²=0.094 (d²/σ0² 150-165); from pose 500 on it reads 0.66-0.74,
        where they pass."""
        threshold = self.gate * self.variance_factor  # the raw d² that passes
        risen = self._regated_threshold is None or threshold > self._regated_threshold
        self._regated_threshold = threshold
        if not risen:
            return
        pending = set(self._pending)  # requeued since (_requeue_rejected): judged again already
        again = [i for i in self._gate_rejected if i not in pending and self._entries[i].raw_d2 /
                 self.variance_factor <= (self.strict_gate if self._weak(self._entries[i]) else self.gate)]
        self._gate_rejected.difference_update(again)
        self._requeue(again)

    def _regate_moved(self) -> None:
        """Candidates that fit today's estimate (calibrated whitened residual², the measurement's covariance alone)
        after the verifier turned them away are judged again from the next review:

        - rejected by the gate against an estimate that has since moved towards them (the residual², now within
          the gate, fell by ``moved_factor`` since). A gate against a path bound trusts the estimate between the
          two poses; where it was off and later closures corrected it, nothing else reconsiders them. Measured on
          garage local 100 % (seed 1): 23 true closures were rejected at d²/σ0² 29-30,238 and fitted the final
          estimate that lacked them (ATE 5.1 mm, the outlier-free 0.3);
        - refuted with their group, once (``spared``), within the quantile of ``spare_probability``, from the full
          check after the review that refuted them (the estimate of that review is the one they bent). A group grows
          by cliques that share a member, so true closures can sit in a false group and fall with it: measured on
          garage random-group 100 %, 82 true closures refuted with groups fitted the final estimate that lacked
          them (recall 0.982, ATE 10.4 mm);
        - rejected for want of a consistent set (at most ``timeout_regates`` times), within the same quantile. A
          loop closed by a few closures that arrive more than ``max_pending_reviews`` apart never has three of
          them pending at once; judged again together once the estimate fits them, they support each other.
          Measured on garage random 500 %: 20 true closures timed out behind weak gates and fitted the final
          estimate (residual² 0.0-0.7); judged again, 18 of them are accepted. A candidate that fits the estimate
          passes the pairwise test with every support, so its set must hold ``min_support`` candidates."""
        if not self.config.moved_factor:
            return
        pending = set(self._pending)
        entries = [e for e in self._entries.values() if e.candidate.index not in pending and (
            (e.status is Status.REJECTED and e.rejected_r2 is not None and not e.refuted) or (
                # not in the review that refuted them: its estimate is still the one they bent
                e.refuted and not e.spared and e.status in (Status.REJECTED, Status.RETRACTED)
                and e.batch != self._reviews) or (
                e.status is Status.REJECTED and 0 < e.timed_out <= self.config.timeout_regates))]
        again = []
        for e, r2 in zip(entries, self._residuals2(entries), strict=True):
            if e.timed_out > 0:  # its latest rejection: no consistent set
                if r2 > self.spare_gate:
                    continue
                e.fitted = True
            elif e.refuted:  # judged as a new candidate: outside any group, and refuted for good if refuted again
                if r2 > self.spare_gate:
                    continue
                e.refuted, e.spared, e.group, e.leans = False, True, None, None
                for _, members, _ in self._confirmed.values():  # a stray of a confirmed group leaves it
                    if e.candidate.index in members:
                        members.remove(e.candidate.index)
                        self._confirmed_changes += 1
            elif r2 > self.gate or r2 * self.variance_factor * self.config.moved_factor > e.rejected_r2:
                continue
            e.rejected_r2 = None  # measured again if its fresh gate rejects it
            again.append(e.candidate.index)
        self._requeue(again)

    def _weak(self, entry: _Entry) -> bool:
        """Whether a gate rejection was behind a weak gate (its power computed on first need, :meth:`decide`)."""
        if entry.weak is None:
            entry.weak = self._ratio(entry, entry.first_S) > self.config.weak_gate_ratio
            entry.first_S = None
        return entry.weak

    def _judge_pending(self) -> list[Decision]:
        changes: list[Decision | None] = []
        weak: list[tuple[int, float, float]] = []
        for index in self._pending:
            entry = self._entries[index]
            entry.reviews += 1
            c = entry.candidate
            # A weak gate taken at decide (new poses at their initial values) is refined once its poses exist.
            unrefined = self.config.refine_weak and not entry.refined and entry.gated is not None and (
                entry.gated[2] > self.config.weak_gate_ratio and entry.gated[1] <= self.gate)
            if entry.gated is None or self.config.covariance != "path" or unrefined or (
                    entry.gated[0] != self._paths.version and entry.reviews % self.config.regate_every == 0):
                # Re-gate only when a path between existing poses may have changed (a closure came or went).
                _, S, d2 = self.innovation(c)
                ratio = self._ratio(entry, S)
                if self.config.refine_weak and ratio > self.config.weak_gate_ratio and d2 <= self.gate:
                    _, S, d2 = self.innovation(c, exact=True)
                    ratio = self._ratio(entry, S)
                    entry.refined = True
                conflict = self._conflict_d2(entry, d2)
                if conflict is not None:
                    d2, ratio = conflict[0], max(ratio, self.config.weak_gate_ratio * 2)
                entry.gated = (self._paths.version, d2, ratio)
            _, d2, ratio = entry.gated
            if d2 > self._gate_of(ratio)[0]:
                changes.append(self._reject(entry, d2, ratio))
                continue
            weak.append((index, d2, ratio))
        still: list[int] = []
        if weak:
            support: list[int] = []
            for i in reversed(self._accepted):
                if len(support) == self.config.max_support:
                    break
                e = self._entries[i]
                if e.status is Status.ACCEPTED and e.batch >= self._reviews - self.config.max_pending_reviews:
                    support.append(i)
            pool = [i for i, _, _ in weak][-self.config.max_pool:] + support[::-1]
            key = tuple(pool)
            if self._clique_memo[0] != key:  # pair results are cached, so the same pool has the same clique
                found, cut = self._max_clique(pool)
                self._clique_memo = (key, set(found), cut)
            _, clique, cut = self._clique_memo
            over = f"{len(pool)}{self._cut_text(cut)}"
            # a candidate that fits the estimate is consistent with every support (the pairwise test reads the
            # estimate), so one judged again after a time-out because it fits must find its set among the candidates
            candidates = len(clique - set(support))
            second = self._second_set([i for i, _, _ in weak], clique)
            for index, d2, ratio in weak:
                entry = self._entries[index]
                strong = ratio <= self.config.weak_gate_ratio
                power = (f"prediction/measurement variance {ratio:.1f}" if strong else
                         f"a weak gate (prediction/measurement variance {ratio:.0f} > {self.config.weak_gate_ratio:g})")
                # not accepted while a closure that won over it stands, by its gate or by a clique: the pool holds
                # only the most recent supports, so the rival need not be in it (measured on manhattan local 100 %
                # with 5 supports: the false closure 2954->2964 of _beaten was accepted in a set of 5 without it)
                beaten = self._beaten(entry)
                if beaten:
                    power = f"{power}, inconsistent with {beaten} closure(s) that won over it"
                why = f"{self._d2_text(d2)} ≤ {self._gate_of(ratio)[0]:.1f}, {power}"
                # a candidate contesting a confirmed group needs more candidates in its set than the group has members
                joins = index in clique and len(clique) >= self.config.min_support and (
                    not entry.fitted or candidates >= self.config.min_support) and candidates > entry.contested
                uninformed = joins and ratio > self.config.informed_ratio and not self._informed(index, clique)
                joins = joins and not uninformed
                in_second = not joins and index in second and not entry.contested  # second holds no clique member
                joins = joins or in_second
                agreeing = None if strong or joins or uninformed or entry.fitted or entry.contested else (
                    self._agreeing(index, clique))
                among = f", {candidates} of them candidates: judged again after a time-out" if entry.fitted else ""
                bare = (f", in which fewer than {self.config.informed_support} share short legs with it"
                        if uninformed else "")
                wanted = f"{self.config.min_support}" + (f" with more than {entry.contested} candidates (the live "
                                                         "members of the confirmed group it contests)"
                                                         if entry.contested else "")
                if not beaten and (strong or joins or agreeing):
                    if not strong:
                        entry.group = self._group_of({index, *agreeing} if agreeing else second if in_second
                                                     else clique)
                    why += (f"; agrees with {len(agreeing)} of the maximum clique of {len(clique)} over {over} "
                            "(PCM)" if agreeing else
                            f"; in a second consistent set of {len(second)}, in no informative conflict with the "
                            f"maximum clique of {len(clique)} over {over}" if in_second else
                            f"; in a mutually consistent set of {len(clique)} (PCM maximum clique over {over})")
                    changes.append(self._accept(entry, why))
                elif entry.reviews >= self.config.max_pending_reviews:
                    entry.timed_out, entry.rejected_r2 = abs(entry.timed_out) + 1, None
                    changes.append(self._set(entry, Status.REJECTED,
                                             f"{_who(entry.candidate)}: {why}; no consistent set of "
                                             f"{wanted} after {entry.reviews} reviews (largest "
                                             f"{len(clique)}{' without it' if index not in clique else ''}"
                                             f"{among}{bare})"))
                else:
                    still.append(index)
                    changes.append(self._set(entry, Status.PENDING,
                                             f"{_who(entry.candidate)}: {why}; waiting for a consistent set of "
                                             f"{wanted} (largest now {len(clique)}{among}{bare})"))
        self._pending = still
        return [c for c in changes if c is not None]

    def _second_set(self, weak: list[int], clique: set[int]) -> set[int]:
        """Weakly gated candidates outside the maximum clique that form a consistent set of ``second_set`` (empty if
        none). The maximum clique over a pool is one set, mostly the recent accepted closures that support it, and
        the pairwise test neglects the estimate's uncertainty along the cycle's legs: a loop closed far from them
        fails it with some of them however true it is, and its candidates time out. Measured on manhattan random
        10 % at review 560: a true candidate 529 -> 553 (d²/σ0² 4.2) failed with 5 of 15 supports at d² 28-96,
        and 1.4-4.9 with the odometry of the legs added (its covariance 3-9 times the closure's). So a second set
        is held back only by a conflict the test can tell: with a member of the maximum clique whose ends lie
        within ``informative_span`` poses of its own. Its members are candidates (no supports), and two claims of
        one loop that agree are evidence a support is not: a candidate that fits the estimate passes the test
        with every support (so candidates judged again after a time-out may join). Candidates that pass only
        without the groups they contradict are left to the maximum clique's rules: measured on w10000 random-group 10 %
        (seed 1), two members of a false group that way formed a second set of 2 at review 1,785, the rest of
        the group followed in cliques, and 20 false closures stood at pose 4,000 (none without second sets).
        With no supports to answer to, its members' agreement is also tested over σ0² (:meth:`_agree`), once σ0² is
        known (``calibration_min_samples``). Measured on garage local 100 %, first 700 poses, without that: 62 of
        76 closures accepted in second sets were false, 53 false closures stood, graph error 6,151 (0.113 with
        it). Waiting for σ0² to settle instead cost manhattan random 10 % its gain (ATE 0.828 m against 0.774)."""
        need = self.config.second_set
        rest = [i for i in weak if i not in clique and not self._entries[i].conflicts][-self.config.second_pool:]
        if not need or len(rest) < need or len(clique) < self.config.min_support or not self.calibrated:
            return set()
        key = (*rest, -1, *sorted(clique), self.variance_factor)  # pair results are cached: the same set
        if self._second_memo[0] != key:
            self._second_memo = (key, self._second_of(rest, clique))
        return self._second_memo[1]

    def _second_of(self, rest: list[int], clique: set[int]) -> set[int]:
        found, _ = self._max_clique(rest)
        if len(found) < self.config.second_set:
            return set()
        if not self._agree([self._entries[i].candidate for i in found]):
            return set()
        for m in found:
            for c in clique:
                if not self._pair_ok(m, c) and self._informative(self._entries[m].candidate,
                                                                 self._entries[c].candidate):
                    return set()
        return set(found)

    def _agree(self, cands: list[Candidate]) -> bool:
        """Every pair of a second set closes its cycle over σ0², the odometry of its legs included (chain bounds;
        a leg off every chain fails). The pairwise test takes the stated covariances and neglects the legs:
        garage's stated covariances are so pessimistic (σ0² ~1e-3) that any two of its claims of one place pass
        it, while on manhattan the legs' covariance is 3-9 times a closure's."""
        pairs = [(a, b) for k, a in enumerate(cands) for b in cands[k + 1:]]
        e, Ad_i, Ad_j, R_i, R_j = self._composed_cycles(pairs)
        S = _cycles_cov(Ad_i, Ad_j, R_i, R_j)
        for n, (i, j) in enumerate(pairs):
            W_B = self._paths.chain_world(i.key_to, j.key_to)
            W_A = self._paths.chain_world(j.key_from, i.key_from)
            if W_B is None or W_A is None:
                return False
            S[n] += (Ad_j[n] @ relative_covariance(W_B, self._pose(j.key_to)) @ Ad_j[n].T
                     + relative_covariance(W_A, self._pose(i.key_from)))
        return bool((mahalanobis2(e, S) / self.variance_factor <= self.strict_gate).all())

    def _informative(self, i: Candidate, j: Candidate) -> bool:
        """Whether the pairwise test of ``i`` and ``j`` has short legs: each end of ``i`` within
        ``informative_span`` poses of an end of ``j``, along one odometry chain, in either orientation."""
        span = self.config.informative_span

        def near(key_a: int, key_b: int) -> bool:
            apart = self._paths.chain_apart(key_a, key_b)
            return apart is not None and apart <= span

        return (near(i.key_from, j.key_from) and near(i.key_to, j.key_to)) or (
            near(i.key_from, j.key_to) and near(i.key_to, j.key_from))

    def _informed(self, index: int, clique: set[int]) -> bool:
        """Whether ``informed_support`` other members of the clique close their cycle with candidate ``index`` on
        short legs (:meth:`_informative`). A weak gate says nothing of a candidate, and a pairwise test on long
        legs little more: it neglects the legs, so a false closure that shares only its near end with true
        closures of its batch passes with all of them. Measured on garage random 50 % (seed 1): the false closure
        r/1279 -> r/1489 (gate ratio 20,633) was accepted in a clique of 23 at review 1,490 with no informative
        member, and folded the map; of the closures accepted on gates above 10³, 17 of the 25 false ones had
        none, and 12 of the 1,064 true ones."""
        need = self.config.informed_support
        if not need:
            return True
        c = self._entries[index].candidate
        found = 0
        for j in clique:
            if j != index and self._informative(c, self._entries[j].candidate):
                found += 1
                if found >= need:
                    return True
        return False

    def _agreeing(self, index: int, clique: set[int]) -> list[int] | None:
        """The members of the maximum clique that a candidate outside it agrees with, if they are
        ``support_share`` of it (``min_support - 1`` at least): with them it forms a consistent set, as they are one
        (else None). While the pool holds few candidates the maximum clique is mostly the accepted closures that
        support it, so a candidate that one of them refuses is left out of it and may time out although it agrees
        with the rest of the map. Measured on manhattan (seed 1), candidates that timed out: the true ones agreed
        with 80 % of the clique or more in 17 of 35 (random 10 %), 16 of 57 (local 500 %) and 26 of 57
        (local-group 500 %), the false ones in 0, 1 of 86 and 1 of 64. Against the supports alone, false
        members of a group on garage random-group 100 % agreed with all 15 of them and with few of the true
        candidates that made up the rest of a clique of 99: they are not among its 80 %."""
        share = self.config.support_share
        if not share or len(clique) < self.config.min_support - 1:
            return None
        agree = [j for j in clique if self._pair_ok(index, j)]
        return agree if len(agree) >= max(self.config.min_support - 1, math.ceil(share * len(clique) - 1e-9)) \
            else None

    def _pair_ok(self, i: int, j: int) -> bool:
        """The cached PCM test of a pair, in either order, passed (untested: it does not)."""
        rows = self._pair_rows
        if i in rows and j in rows[i][0]:  # the order a search met it first, as a search reads it
            return j in rows[i][1]
        return j in rows and i in rows[j][1]

    def _beaten(self, entry: _Entry) -> int:
        """How many of the closures that won over ``entry`` in its batch are still accepted: a strong gate does not
        overrule the pairwise test it lost (measured on manhattan local 100 %: a false closure 2954->2964, 0.58 m
        off, lost to a true one of its batch and was accepted on its strong gate at the next review)."""
        return sum(1 for j in entry.rivals if self._entries[j].status is Status.ACCEPTED)

    def _accept(self, entry: _Entry, why: str) -> Decision | None:
        if entry.group is None and self._groups:
            entry.leans, indirect = self._leaning(entry)  # strong only thanks to a provisional group: falls with it
            if entry.leans is not None:
                self._dependents.setdefault(entry.leans, []).append(entry.candidate.index)
                self._lean_changes += 1
            elif indirect is not None:
                self._indirect.setdefault(indirect, []).append(entry.candidate.index)
                self._lean_changes += 1
        kernel = self._kernel(entry)
        c = entry.candidate
        behind = "no robust kernel" if kernel.parameter is None else f"a {kernel.name} kernel (k={kernel.parameter:g})"
        decision = self._set(entry, Status.ACCEPTED, f"{_who(c)}: {why}; behind {behind}", kernel)
        if entry.group is None:  # a provisional group must not calibrate the test that will judge it
            self._calibrate(entry)  # before it joins the path graph: measured without itself
        self._link(entry, True)
        self._accepted.append(c.index)
        self._accepted_at.append((self._reviews, c.index))
        if entry.group is not None:
            self._groups[entry.group][1].append(c.index)
            self._groups_changed = True
        return decision

    def _group_of(self, clique: set[int]) -> int:
        """The provisional group a weakly gated clique joins: that of a member already in one, else a new one."""
        for i in sorted(clique):
            group = self._entries[i].group
            if group is not None and group in self._groups:
                return group
        group = self._next_group = self._next_group + 1
        self._groups[group] = (self._reviews, [])
        self._lean_changes += 1
        return group

    @property
    def calibrated(self) -> bool:
        return not self.config.calibrate or len(self._units) >= self.config.calibration_min_samples

    @property
    def settled(self) -> bool:
        """σ0² rests on ``settled_min_samples`` accepted closures (from 20, a quantile estimate is still rough)."""
        return not self.config.calibrate or len(self._units) >= self.config.settled_min_samples

    def _leaning(self, entry: _Entry) -> tuple[int | None, int | None]:
        """``(group, indirect)``: the provisional group whose accepted members lie on the lightest path between
        ``entry``'s poses, if any (its gate leaned on it); else the one whose dependents (or closures that leaned
        on those) do (its gate leaned on the group through them). Measured on sphere2500 local-group 500 %: such
        false closures stayed in the measurements a false group's members were judged against once σ0² settled;
        16 false closures fitted there and stood to the end of the stream."""
        # by graph edge, the group of each accepted member: rebuilt when a status changes or a group grows or goes
        key = (self._status_changes, tuple((g, len(members)) for g, (_, members) in self._groups.items()))
        if self._group_by_edge[0] != key:
            self._group_by_edge = (key, {self._entries[i].edge: g for g, (_, members) in self._groups.items()
                                         for i in members if self._entries[i].status is Status.ACCEPTED})
        c = entry.candidate
        path = self._paths.path_edges(c.key_from, c.key_to)
        group = _first_on(path, self._group_by_edge[1])
        if group is not None:
            return group, None
        # by graph edge, the group and entry of each dependent (direct or indirect), live or not: rebuilt only when
        # a group's dependents change, where a map of the live ones was rebuilt at every acceptance (measured on
        # intel random 500 %: 0.18 s of the verifier's 2.7)
        if self._through[0] != self._lean_changes:
            self._through = (self._lean_changes, {
                e.edge: (g, e) for g in self._groups for e in (self._entries[i] for i in (
                    self._dependents.get(g, []) + self._indirect.get(g, []))) if e.edge is not None})
        through = self._through[1]
        return None, next((through[e][0] for e in path if e in through and through[e][1].status is Status.ACCEPTED),
                          None)

    def _provisional_edges(self) -> list[int]:
        """The graph edges of every provisional group and of the closures that leaned on one."""
        return [e for g in self._groups for e in self._group_edges(g)]

    def _group_edges(self, group: int) -> list[int]:
        return self._live_edges(self._groups[group][1] + self._dependents.get(group, []))

    def _live(self, indices: list[int]) -> list[_Entry]:
        """The accepted closures among ``indices``."""
        return [e for e in (self._entries[i] for i in indices) if e.status is Status.ACCEPTED]

    def _fitted_out(self, indices: list[int]) -> list[_Entry]:
        """The closures among ``indices`` the fit check retracted and nothing refuted yet."""
        return [e for e in (self._entries[i] for i in indices) if e.status is Status.RETRACTED and not e.refuted]

    def _live_edges(self, indices: list[int]) -> list[int]:
        """The graph edges of the accepted closures among ``indices``."""
        return [e.edge for e in self._live(indices) if e.edge is not None]

    def _conflict_d2(self, entry: _Entry, d2: float) -> tuple[float, bool] | None:
        """For a candidate the estimate refuses while provisional groups stand: ``(d², confirmed)``, its d² against
        the measurements without them if that passes (the candidate contradicts a group, not the evidence); else
        None. With ``contest_confirmed``, also without the confirmed groups on its lightest path (``confirmed``
        True; ``entry.contested`` is then the largest one's live members, which its set must outnumber)."""
        entry.contested, entry.conflicts = 0, False
        contest = self.config.contest_confirmed and bool(self._confirmed)
        if d2 <= self.strict_gate or not (self._groups or contest):
            return None
        c = entry.candidate
        chain = self._paths.chain_measured(c.key_from, c.key_to)
        if chain is not None and self._measured_d2(entry, *chain) > self.strict_gate:
            return None  # it contradicts the odometry itself (the O(1) test refuses most false candidates)
        prov = self._provisional_edges()
        path = self._paths.path_edges(c.key_from, c.key_to)
        confirmed, groups = self._confirmed_on(path) if contest else ([], set())
        if confirmed:
            alone = self._cycle_d2(entry, prov + confirmed)
            if alone is not None and alone <= self.strict_gate:  # its set must outnumber them (_judge_pending)
                entry.contested = max(len(self._live(self._confirmed[g][1])) for g in groups)
                entry.conflicts = True
                return alone, True
        if not set(prov).intersection(path):
            return None  # its poses are not linked through a group: no group is what it contradicts
        alone = self._cycle_d2(entry, prov)
        entry.conflicts = alone is not None and alone <= self.strict_gate
        return (alone, False) if entry.conflicts else None

    def _confirmed_on(self, path: list[int]) -> tuple[list[int], set[int]]:
        """The graph edges (members' and dependents') of the confirmed groups with an edge on ``path``, and those
        groups."""
        by_edge = self._confirmed_edges()
        found = {by_edge[e] for e in path if e in by_edge}
        edges = self._confirmed_by_edge[2]
        return [e for g in found for e in edges[g]], found

    def _confirmed_edges(self) -> dict[int, int]:
        """Confirmed group by graph edge, over its members and dependents. An entry keeps its edge once linked and
        a path runs over active edges only, so the map need not follow the statuses: it is rebuilt when a group is
        confirmed, re-opened, refuted or loses a member (rebuilt on every status change, it cost hours on w10000)."""
        if self._confirmed_by_edge[0] != self._confirmed_changes:
            by_edge = {e.edge: g for g, (_, members, dependents) in self._confirmed.items()
                       for e in (self._entries[i] for i in members + dependents) if e.edge is not None}
            edges: dict[int, list[int]] = {}  # an edge in two groups counts for the last, as in by_edge
            for e, g in by_edge.items():
                edges.setdefault(g, []).append(e)
            self._confirmed_by_edge = (self._confirmed_changes, by_edge, edges)
        return self._confirmed_by_edge[1]

    def _conflict_reason(self, entry: _Entry, d2: float, alone: float, confirmed: bool) -> str:
        c = entry.candidate
        groups = "group(s), confirmed ones included," if confirmed else "provisional group(s)"
        more = f" with more than {entry.contested} candidates" if confirmed else ""
        return (f"{_who(c)}: d²/σ0²={d2:.1f} > {self.strict_gate:.1f} against the estimate but {alone:.1f} against the "
                f"measurements without the {groups} it contradicts; waiting for a consistent set of "
                f"{self.config.min_support}{more} to compete with them")

    def _check_groups(self, full: bool) -> list[Decision]:
        """Judge the provisional groups (closures accepted on mutual support behind a weak gate) against the
        measurements that include none of them: dead reckoning along the lightest path of odometry and confirmed
        closures. A false group bends the estimate until it fits it, so only that test can refute it.

        - A group that fails it is refuted. Of conflicting groups (each fits alone, not with the others), the
          one that fits worse by ``hypothesis_margin`` is refuted.
        - A refuted group is retracted for good, and the candidates rejected while it stood are judged again.
        - At a full check, once σ0² is calibrated, a group that fits is confirmed (no longer provisional)."""
        if not self._groups:
            return []
        prov = self._provisional_edges()
        alone: dict[int, float] = {}
        with_others: dict[int, float] = {}
        for group, (_, members) in self._groups.items():
            live = self._live(members)
            own = self._group_edges(group)
            d2 = self._group_d2(live, prov)
            if d2 is not None:
                alone[group] = d2
                if len(self._groups) > 1:
                    others = self._group_d2(live, own)
                    with_others[group] = d2 if others is None else others
        refuted = {g for g, d2 in alone.items() if d2 > self.strict_gate}
        appeals = {g: self._appeal(g, prov) for g in sorted(refuted)}
        held = {g for g, reopen in appeals.items() if reopen}  # judged again next review, with what it contradicts
        if held:
            refuted -= held
            self._reopen(sorted({h for reopen in appeals.values() for h in reopen}))
            self._groups_changed = True
        conflicted = [g for g in alone if g not in refuted and (
            g in held or with_others.get(g, 0.0) > self.strict_gate)]
        if len(conflicted) >= 1:
            best = min(alone[g] for g in alone if g not in refuted)
            refuted |= {g for g in conflicted if alone[g] - best > self.config.hypothesis_margin}
        changes: list[Decision] = []
        self._lean_changes += 1  # groups refuted or confirmed below leave _groups with their dependents
        for group in sorted(refuted):
            since, members = self._groups.pop(group)
            why = (f"refuted by the measurements without provisional groups: median d²/σ0²={alone[group]:.1f} (best "
                   f"competing {min(alone.values()):.1f}, gate {self.strict_gate:.1f}, σ0²={self.variance_factor:.3g})")
            self._reopened.discard(group)
            self._indirect.pop(group, None)
            changes += self._refute(since, members, self._dependents.pop(group, []), why)
        if self.calibrated:  # old enough to have met its competitors: confirmed, without its strays
            for group in [g for g in alone if g not in refuted and g not in conflicted and
                          self._groups[g][0] <= self._reviews - self.config.confirm_after]:
                since, members = self._groups.pop(group)
                dependents = self._dependents.pop(group, [])
                strict = group in self._reopened  # it stood against a later group: as new candidates are
                self._reopened.discard(group)
                strays = self._strays(members, prov, strict)
                if strays:
                    changes += self._refute_strays(since, members, strays, dependents, "at its confirmation",
                                                   "provisional groups", strict)
                    dependents = []  # judged again
                for i in members:
                    self._entries[i].group = None
                for i in dependents:
                    self._entries[i].leans = None
                # what leaned on it only through its dependents is hidden with it when it is judged again
                dependents = dependents + [e.candidate.index for e in self._live(self._indirect.pop(group, []))]
                self._confirmed[group] = (since, members, dependents)
                self._calibrate_group(self._live(members), prov)
                self._confirmed_changes += 1
                if not self.settled:
                    self._early[group] = (since, members, dependents)
        return changes

    def _appeal(self, group: int, hidden: list[int]) -> list[int]:
        """The confirmed groups a group refuted by the measurements without ``hidden`` contradicts: those on its
        closures' lightest paths, when without them it fits (median d² within the gate). A group confirmed on
        weak gates met only the evidence of its time; a later loop can show it false (measured on garage
        random-group 100 %: a false group between poses 120-139 and 950-969, 20-29 m off, passed every check,
        then refuted a group of 17 true closures from poses 87-109 to 1390-1411 and kept all 74 of that loop out).
        The groups found are re-opened, to compete with it as provisional groups do."""
        if not self._confirmed:
            return []
        by_edge = self._confirmed_edges()
        live = self._live(self._groups[group][1])
        found = sorted({by_edge[e] for entry in _spread(live, self.config.group_sample)
                        for e in self._paths.path_edges(entry.candidate.key_from, entry.candidate.key_to, hidden)
                        if e in by_edge})
        if not found:
            return []
        without = hidden + [e for e, g in by_edge.items() if g in found]
        d2 = self._group_d2(live, without)
        return found if d2 is not None and d2 <= self.strict_gate else []

    def _reopen(self, groups: list[int]) -> None:
        """Confirmed groups made provisional again (their closures stay accepted until judged)."""
        for group in groups:
            since, members, dependents = self._confirmed.pop(group)
            self._confirmed_changes += 1
            self._early.pop(group, None)
            live = [e.candidate.index for e in self._live(members)]
            leaning = [e.candidate.index for e in self._live(dependents)]
            for i in live:
                self._entries[i].group = group
            for i in leaning:
                self._entries[i].leans = group
            self._groups[group] = (since, live)
            self._dependents[group] = leaning
            self._lean_changes += 1
            self._reopened.add(group)

    def _stray_gate(self, strict: bool) -> tuple[float, str]:
        """The d² a group's member must fit within on its own, and its name: the retraction quantile, or the
        gate itself (``strict``) for a group re-opened by a later one (:meth:`_appeal`)."""
        if strict:
            return self.strict_gate, _chi2_text(self.config.gate_probability, self.strict_gate)
        return self.retract_gate, _chi2_text(self._retract_p, self.retract_gate)

    def _strays(self, members: list[int], hidden: list[int], strict: bool = False) -> dict[int, float]:
        """Members of a group that passes by its median but fail, each on its own, against the measurements
        without ``hidden`` (d² over :meth:`_stray_gate`): index -> d². A group grows by cliques that share a
        member, and the pairwise test is uncalibrated, so true closures can join a false group (measured on garage
        local-group 10 %: a group of 24 true closures, d² ≤ 0.01, and 20 false ones, d² 620-820, with median
        0.004) and carry it: the median judges the group, every member must fit on its own."""
        gate = self._stray_gate(strict)[0]
        live = [e for e in (self._entries[i] for i in members) if e.status is Status.ACCEPTED]
        return {e.candidate.index: d2 for e, d2 in zip(live, self._cycles_d2(live, hidden), strict=True)
                if d2 is not None and d2 > gate}

    def _refute_strays(self, since: int, members: list[int], strays: dict[int, float], dependents: list[int],
                       when: str, without: str, strict: bool = False) -> list[Decision]:
        """Retract a group's strays for good; the group's dependents (their paths may run through a stray) and
        the candidates rejected while the strays stood are judged again."""
        live = sum(1 for i in members if self._entries[i].status is Status.ACCEPTED)
        gate = self._stray_gate(strict)[1]
        reasons = {i: (f"refuted {when}: d²/σ0²={d2:.1f} > {gate} against the measurements without {without}"
                       f"{', re-opened by a later group it contradicts' if strict else ''}, while its "
                       f"group of {live} fits them (σ0²={self.variance_factor:.3g})") for i, d2 in strays.items()}
        return self._refute(since, sorted(strays), dependents, reasons)

    def _refute(self, since: int, members: list[int], dependents: list[int], why: str | dict[int, str],
                final: bool = False) -> list[Decision]:
        """Retract a group (or, with a reason per member, those members) for good, with the members the fit check
        had retracted: a false group's members fit the estimate its other members bent, and :meth:`_readmit` took
        them back at the full check that refuted the rest (measured on w10000 random-group 100 % with
        ``contest_confirmed``, seed 1: 10 members of a false group, residual² 3-20). With the defaults there, 59
        false closures stand against 85 without the rule (two false groups of 20 stay out, 12 and 5 of two others
        come in late), recall 0.9957 (0.9964), ATE 16.8 m (12.4); random-group 50 % ends the same. What leaned on
        it, or was rejected while it stood, is judged again. Unless ``final``, a member that fits the estimate
        without it later, from the next full check, is judged once more (:meth:`_regate_moved`)."""
        changes: list[Decision] = []
        live = self._live(members)
        fitted = self._fitted_out(members)  # its claim falls with the group: not re-admitted against their bend
        self._strain_next = self._strain_next or bool(live)  # the estimate they bent is solved without them

        def text(e: _Entry) -> str:
            return why[e.candidate.index] if isinstance(why, dict) else f"its group of {len(live)} is {why}"

        for e in fitted + live:
            e.refuted = True
            e.spared = e.spared or final
        for e in fitted:  # already out of the graph: a new reason, not a second retraction
            e.batch, e.reason = self._reviews, f"{_who(e.candidate)}: retracted by the fit check, then {text(e)}"
            changes.append(Decision(e.candidate, Status.RETRACTED, e.reason))
        for e in live:
            # accepted in this very review: it never reached the graph, so it is simply rejected
            status = Status.REJECTED if e.batch == self._reviews else Status.RETRACTED
            changes.append(self._set(e, status, f"{_who(e.candidate)}: {text(e)}"))
            self._link(e, False)
        for i in dependents:  # they leaned on it: judged again, from the next review
            e = self._entries[i]
            if e.status is Status.ACCEPTED:
                e.leans, e.gated, e.reviews = None, None, 0
                changes.append(self._set(e, Status.PENDING, f"{_who(e.candidate)}: judged again: its gate "
                                         "leaned on a group since refuted"))
                self._link(e, False)
                self._pending.append(i)
        self._requeue_rejected(since)
        return changes

    def _batch_check(self) -> list[Decision]:
        """Test the clusters of confirmed groups that are due in batch (``batch_check``): together first, one
        by one only if together they fail. A cluster that fails alone is retracted for good, and what leaned on
        its group or was rejected while it stood is judged again."""
        due = self._due_clusters()
        if not due:
            return []
        prov = self._provisional_edges()
        base = self._paths.least_squares(self._view.estimate(), prov)
        if base is None:
            return []
        # until σb² is known, every cluster is tested alone: each test calibrates it
        together = self._growth(base, prov, [e for _, cluster, _ in due for e in cluster]) if (
            len(due) > 1 and np.isfinite(self._batch_factor())) else None
        if together is not None and not self._fails(*together):
            for _, cluster, _ in due:  # every one fits at least as well as the set
                self._batch_tests[cluster[0].candidate.index] = (self._reviews, self._batch_ratio(together))
            self._batch_pass(together)
            return []
        for since, cluster, dependents in due:
            found = self._growth(base, prov, cluster)
            self._batch_tests[cluster[0].candidate.index] = (self._reviews, self._batch_ratio(found))
            if found is not None and self._fails(*found):
                grow, dof = found
                why = (f"refuted by the batch test: its cluster of {len(cluster)} raises the least-squares minimum of "
                       f"the measurements without provisional groups by Δχ²/σb²={grow / self._batch_factor():.1f} > "
                       f"χ²({dof}, {self.config.retract_probability})="
                       f"{_chi2_quantile(self.config.retract_probability, dof):.1f} (σb²={self._batch_factor():.3g})")
                # the minimum held the refuted cluster: the rest wait for the next check
                # final: its closures fit one by one (that is how they were confirmed), they fail only together
                return self._refute(since, [e.candidate.index for e in cluster], dependents,
                                    {e.candidate.index: why for e in cluster}, final=True)
            self._batch_pass(found)
        return []

    def _batch_factor(self) -> float:
        """σb², the variance factor of the batch test: the ``calibration_quantile`` of the growths of the tests
        passed over their χ² quantile (σ0² is calibrated on path bounds, looser than a solve: measured at the end
        of intel local-group 500 %, true clusters grew by up to 1.8x their χ²(0.9999) quantile over σ0²). Inf
        until ``calibration_min_samples`` tests passed: until then no cluster fails. σ0² without ``batch_calibrate``."""
        if not self.config.batch_calibrate:
            return self.variance_factor
        if len(self._batch_units) < self.config.calibration_min_samples:
            return float("inf")
        window = sorted(self._batch_units[-self.config.calibration_window:])
        return linear_quantile(window, self.config.calibration_quantile)

    def _fails(self, grow: float, dof: int) -> bool:
        return grow / self._batch_factor() > _chi2_quantile(self.config.retract_probability, dof)

    def _batch_ratio(self, found: tuple[float, int] | None) -> float:
        """Growth over its gate, for scheduling (an uncalibrated test counts as close)."""
        if found is None:
            return 0.0
        factor = self._batch_factor()
        return 1.0 if not np.isfinite(factor) else found[0] / factor / _chi2_quantile(
            self.config.retract_probability, found[1])

    def _batch_pass(self, found: tuple[float, int] | None) -> None:
        if found is not None and found[1]:
            self._batch_units.append(max(found[0], 0.0) / _chi2_quantile(self.config.calibration_quantile, found[1]))

    def _due_clusters(self) -> list[tuple[int, list[_Entry], list[int]]]:
        """``(since, cluster, its group's dependents)`` of up to ``batch_per_check`` clusters of confirmed groups
        (their members and dependents, :func:`_clusters`) due a batch test: never tested first, then those that
        came within half their quantile ``batch_recheck_after`` reviews ago or more, closest first."""
        due = []
        for since, members, dependents in self._confirmed.values():
            for cluster in _clusters(self._live(members + dependents), self.config.cluster_gap):
                tested, ratio = self._batch_tests.get(cluster[0].candidate.index, (None, float("inf")))
                if len(cluster) >= self.config.min_support and (tested is None or (
                        ratio >= 0.5 and self._reviews - tested >= self.config.batch_recheck_after)):
                    due.append((-ratio, cluster[0].candidate.index, (since, cluster, dependents)))
        return [item for *_, item in sorted(due, key=lambda d: d[:2])[:self.config.batch_per_check]]

    def _growth(self, base: tuple[float, gtsam.Values], hidden: list[int], closures: list[_Entry]
                ) -> tuple[float, int] | None:
        """``(growth, dof)``: growth of the least-squares minimum ``base`` of the measurements without ``hidden``
        when ``closures`` join them (uncalibrated χ²), and their degrees of freedom."""
        without = self._paths.least_squares(base[1], hidden + [e.edge for e in closures if e.edge is not None])
        if without is None:
            return None
        return 2.0 * (base[0] - without[0]), sum(e.dof for e in closures)

    def _judge_early(self) -> list[Decision]:
        """Once σ0² has settled, judge the groups confirmed before it had once more, against the measurements
        without any of them (nor the provisional groups): a false group that passed against a rough σ0² (0.98 on
        sphere2500 where it settles at 0.14) fails there. Of these groups only those that fail are refuted."""
        early, self._early = self._early, {}
        hidden = self._provisional_edges() + [
            e for (_, members, dependents) in early.values() for e in self._live_edges(members + dependents)]
        changes: list[Decision] = []
        for group, (since, members, dependents) in early.items():
            d2 = self._group_d2(self._live(members), hidden)
            if d2 is not None and d2 > self.strict_gate:
                self._confirmed.pop(group, None)
                self._confirmed_changes += 1
                why = (f"refuted once σ0² settled ({self.variance_factor:.3g}, on {len(self._units)} closures): "
                       f"median d²/σ0²={d2:.1f} > {self.strict_gate:.1f} against the measurements without the groups "
                       "confirmed before")
                changes += self._refute(since, members, dependents, why)
            elif d2 is not None:
                strays = self._strays(members, hidden)
                if strays:
                    changes += self._refute_strays(since, members, strays, dependents, "once σ0² settled",
                                                   "the groups confirmed before")
        return changes

    def _group_d2(self, live: list[_Entry], hidden: list[int]) -> float | None:
        """Median d² of a group's closures against the measurements without ``hidden`` (None if no path): a group
        is judged by its median, so an even sample of ``group_sample`` of them will do."""
        d2s = [d2 for d2 in self._cycles_d2(_spread(live, self.config.group_sample), hidden) if d2 is not None]
        return float(np.median(d2s)) if d2s else None

    def _cycles_d2(self, entries: list[_Entry], without: list[int]) -> list[float | None]:
        """:meth:`_cycle_d2` of each of ``entries``, the graph without ``without`` looked up once."""
        found = self._paths.measured_many([(e.candidate.key_from, e.candidate.key_to) for e in entries], without)
        return [None if f is None else self._measured_d2(e, *f) for e, f in zip(entries, found, strict=True)]

    def _cycle_d2(self, entry: _Entry, without: list[int]) -> float | None:
        c = entry.candidate
        found = self._paths.measured(c.key_from, c.key_to, without)
        return None if found is None else self._measured_d2(entry, *found)

    def _measured_d2(self, entry: _Entry, h: gtsam.Pose3, W: np.ndarray) -> float:
        """Calibrated d² of ``entry`` against the dead-reckoned ``h ≈ T_a⁻¹T_b`` with world covariance ``W``."""
        c = entry.candidate
        e = gtsam.Pose3.Logmap(c.T_from_to.between(h))
        Jinv = gtsam.Pose3.LogmapDerivative(e)
        S = Jinv @ relative_covariance(W, self._pose(c.key_to)) @ Jinv.T + entry.R
        return mahalanobis2_one(e, S) / self.variance_factor

    def _requeue_rejected(self, since: int) -> None:
        """Candidates the gate rejected since review ``since`` (a refuted group may have bent the estimate they
        were judged against) are judged again from the next review on."""
        pending = set(self._pending)
        self._requeue([index for index, entry in self._entries.items() if entry.status is Status.REJECTED
                       and not entry.refuted and entry.batch >= since and index not in pending])

    def _requeue(self, indices: list[int]) -> None:
        """Rejected candidates back in the pending pool, gated afresh from the next review (their status stays
        until they are judged)."""
        for index in indices:
            entry = self._entries[index]
            entry.gated, entry.reviews = None, 0
            entry.timed_out = -abs(entry.timed_out)  # its time-outs still count, but the latest rejection is not one
        self._pending = sorted(self._pending + indices)

    def _link(self, entry: _Entry, active: bool) -> None:
        c = entry.candidate
        if entry.edge is None:
            if active:
                entry.edge = self._paths.add(c.key_from, c.key_to, entry.R, self._pose(c.key_to), c.T_from_to)
        else:
            self._paths.set_active(entry.edge, active)

    def pair_consistent(self, i: Candidate, j: Candidate, view: SessionView | None = None) -> tuple[bool, float]:
        """PCM's test of one pair (see :meth:`_pairs_d2`): ``(consistent, d²)``."""
        if view is not None and view is not self._view:
            self._begin(view)
        d2 = float(self._pairs_d2([(i, j)])[0])
        return d2 <= self.strict_gate, d2

    def _pairs_d2(self, pairs: Sequence[tuple[Candidate, Candidate]]) -> np.ndarray:
        """PCM's test, for many pairs at once: the cycle z_i · T̂(b_i→b_j) · z_j⁻¹ · T̂(a_j→a_i) closes within
        the χ² gate, with the covariance of both measurements (the estimate's own uncertainty along the cycle is
        neglected: for competing hypotheses of one edge it is zero). Not calibrated: neglecting that uncertainty
        makes the test strict already. Right perturbations of z_i and z_j are moved to the cycle's right end.
        Each pose and each candidate is gathered once (a pool's pairs share them) and the cycles are tested in a
        compiled loop (:func:`kernels.pairs_d2`: composed pair by pair in GTSAM, a pair took 16.5 µs on manhattan
        random 10 %), but those near a half turn, which GTSAM composes."""
        if not pairs:
            return np.zeros(0)
        rows: dict[int, int] = {}  # candidate index -> its row in Z and R (dicts: np.unique costs 60 µs a call)
        cands: list[Candidate] = []
        i = np.empty(len(pairs), dtype=np.int64)
        j = np.empty(len(pairs), dtype=np.int64)
        for k, (a, b) in enumerate(pairs):
            for c in (a, b):
                if c.index not in rows:
                    rows[c.index] = len(cands)
                    cands.append(c)
            i[k], j[k] = rows[a.index], rows[b.index]
        at: dict[int, int] = {}  # pose key -> its row in T
        ends = np.empty((len(cands), 2), dtype=np.int64)
        for n, c in enumerate(cands):
            ends[n, 0] = at.setdefault(c.key_from, len(at))
            ends[n, 1] = at.setdefault(c.key_to, len(at))
        T = np.array([self._pose(key).matrix() for key in at])
        Z = np.array([c.T_from_to.matrix() for c in cands])
        R = np.array([self._entries[c.index].R for c in cands])
        d2, near_pi = kernels.pairs_d2(T, Z, R, ends, i, j)
        if near_pi.any():
            near = np.flatnonzero(near_pi)
            d2[near] = _cycles_d2(*self._composed_cycles([pairs[k] for k in near]))
        return d2

    def _composed_cycles(self, pairs: Sequence[tuple[Candidate, Candidate]]) -> tuple[np.ndarray, ...]:
        """``(e, Ad_i, Ad_j, R_i, R_j)`` of PCM's cycles (:meth:`_pairs_d2`), composed pair by pair in GTSAM: the
        cycle errors and the adjoints that move right perturbations of ``z_i`` and ``z_j`` to the cycle's right
        end, and both closures' covariances."""
        est = self._pose
        e, Ad_i, Ad_j = [], [], []
        for i, j in pairs:
            B = est(i.key_to).between(est(j.key_to))
            A = est(j.key_from).between(est(i.key_from))
            tail = B.compose(j.T_from_to.inverse()).compose(A)
            e.append(gtsam.Pose3.Logmap(i.T_from_to.compose(tail)))
            Ad_i.append(tail.inverse().AdjointMap())
            Ad_j.append(A.inverse().compose(j.T_from_to).AdjointMap())
        R_i = np.array([self._entries[i.index].R for i, _ in pairs])
        R_j = np.array([self._entries[j.index].R for _, j in pairs])
        return np.array(e), np.array(Ad_i), np.array(Ad_j), R_i, R_j

    def _row_add(self, a: int, tested: Iterable[int], passed: Iterable[int]) -> None:
        """Pairs (a, b) tested, for each b of ``tested``, and those of them that ``passed``."""
        row = self._pair_rows.setdefault(a, (set(), set()))
        row[0].update(tested)
        row[1].update(passed)

    def _max_clique(self, indices: list[int]) -> tuple[list[int], bool]:
        """The first largest clique of pairwise consistent candidates among ``indices``, branch and bound over the
        pool's order (positions as bits), bounded by greedy colourings (Tomita's), compiled
        (:func:`kernels.max_clique`). Past ``clique_budget`` nodes it returns the largest clique found, the branch
        it cut completed greedily. Returns the clique and whether the search was cut."""
        cands = [self._entries[i].candidate for i in indices]
        n = len(cands)
        at: dict[int, list[int]] = {}  # positions of each candidate in the pool
        for k, i in enumerate(indices):
            at.setdefault(i, []).append(k)
        pool, rows = set(at), self._pair_rows
        untested: list[tuple[int, list[int]]] = []  # (p, positions q > p of the pairs the cache lacks), p ascending
        for p, a in enumerate(indices):
            qs = sorted(q for b in (pool - rows[a][0] if a in rows else pool) for q in at[b] if q > p)
            if qs:
                untested.append((p, qs))
        # Pair results are cached: the estimate each was first tested on decides it. Known: the cache is keyed in
        # the order a search meets a pair, and a review's pool (pending first, then support) can meet a batch's pair
        # reversed and test it again on a newer estimate. Keyed in one order (measured on garage, seed 1): local
        # 500 % 326 -> 78 false closures, but random 500 % 0 -> 8 and recall 0.999 -> 0.643; with every pair also
        # tested again after a refutation or a solve, random 500 % held (0, 0.982) but local 500 % ran past 40 min.
        if untested:
            missing = [(cands[p], cands[q]) for p, qs in untested for q in qs]
            passed = (self._pairs_d2(missing) <= self.strict_gate).tolist()  # the pairwise test is always strict
            k = 0
            for p, qs in untested:
                self._row_add(indices[p], (indices[q] for q in qs),
                              (indices[q] for q, ok in zip(qs, passed[k:k + len(qs)], strict=True) if ok))
                k += len(qs)
        adj = [0] * n  # bit q of adj[p]: the pair at positions p, q passed (as cached in pool order)
        for p, a in enumerate(indices):
            for b in (pool & rows[a][1] if a in rows else ()):
                for q in at[b]:
                    if q > p:
                        adj[p] |= 1 << q
                        adj[q] |= 1 << p
        found, visited = kernels.max_clique(kernels.bit_rows(adj, n), n, self.config.clique_budget)
        return [indices[k] for k in found.tolist()], visited > self.config.clique_budget

    def _residual2(self, entry: _Entry, calibrated: bool = True) -> float:
        """Whitened residual² of ``entry`` at the current estimate, over σ0² when ``calibrated``."""
        c = entry.candidate
        e = gtsam.Pose3.Logmap(c.T_from_to.between(self._pose(c.key_from).between(self._pose(c.key_to))))
        return float(e @ entry.info @ e) / (self.variance_factor if calibrated else 1.0)

    def _residuals2(self, entries: list[_Entry]) -> np.ndarray:
        """:meth:`_residual2` of many entries at once, at a full review (every pose stacked)."""
        if not entries:
            return np.zeros(0)
        if self._measures is None:
            self._measures = _Measures()
        m = self._measures
        at = m.rows(entries)
        rows = np.searchsorted(self._stacked[0], m.ends[at])
        return self._whitened2(rows[:, 0], rows[:, 1], m.Z[at], m.info[at])

    def _whitened2(self, rows_a: np.ndarray, rows_b: np.ndarray, Z: np.ndarray, info: np.ndarray) -> np.ndarray:
        """Calibrated whitened residual² of between factors ``Z ≈ T_a⁻¹T_b`` (4x4, information ``info``) at the
        stacked estimate, ``a`` and ``b`` given by their rows in it."""
        _, R, t = self._stacked
        err = between_errors(R[rows_a], t[rows_a], R[rows_b], t[rows_b], Z[:, :3, :3], Z[:, :3, 3])
        return np.einsum("ni,nij,nj->n", err, info, err) / self.variance_factor

    def _fit_check(self, full: bool) -> list[Decision]:
        changes = []
        horizon = self._reviews - self.config.recent_batches
        if full:
            entries = list(self._entries.values())
        else:  # only the recently accepted: walk the acceptance log back to the horizon
            recent = []
            for review, index in reversed(self._accepted_at):
                if review < horizon:
                    break
                recent.append(index)
            entries = [self._entries[i] for i in sorted(set(recent))]
        entries = [e for e in entries if e.status is Status.ACCEPTED and e.batch != self._reviews and (
            full or e.batch >= horizon)]
        residuals = self._residuals2(entries) if full else [self._residual2(e) for e in entries]
        for entry, r2 in zip(entries, residuals, strict=True):
            limit = self._fit_gate(entry)
            if r2 > limit:
                name = (_chi2_text(self._retract_p, limit) if limit == self.retract_gate else
                        f"{_chi2_text(self._strict[1], limit)} (widened kernel)")
                why = f"{_who(entry.candidate)}: no longer fits: whitened residual² {r2:.1f} > {name}"
                changes.append(self._set(entry, Status.RETRACTED, why))
                self._link(entry, False)
        return changes

    def _fit_gate(self, entry: _Entry) -> float:
        """The whitened residual² an accepted closure is retracted above: the retraction quantile in force, but
        the strict one for a provisional group's member whose kernel was widened. Such a closure
        passed a weak gate with a large innovation, on mutual support alone, and behind its widened kernel it
        pulls the map towards itself until it fits: its residual is not evidence a clean stream's tails excuse.
        Measured on w10000 random 10 % (seed 1, clean mode): a false member, 614→1957, widened to k=122, read
        residual² 43.3 five reviews on; under the clean quantile (73.0) it stood and bent the map, and 5,914
        closures were retracted (ATE 1.3 -> 3.4 mm). Intel's true member that needs the clean quantile keeps the
        default kernel (346→1375, k=5; with every member fit-checked at the strict quantile it was retracted at
        residual² 39.9). Called for every accepted closure at a full check: the cheap tests go first."""
        if self.retract_gate == self.strict_retract or entry.group is None or entry.candidate.spec.kernel is not None:
            return self.retract_gate
        kernel, default = entry.kernel, self._default_parameter
        widened = kernel is not None and kernel.parameter is not None and default is not None and (
            kernel.parameter > default)
        return self.strict_retract if widened else self.retract_gate

    def _readmit(self) -> list[Decision]:
        changes = []
        entries = [e for e in self._entries.values() if e.status is Status.RETRACTED and not e.refuted]
        for entry, r2 in zip(entries, self._residuals2(entries), strict=True):
            if r2 <= self.gate:
                changes.append(self._set(entry, Status.ACCEPTED,
                                         f"{_who(entry.candidate)}: re-admitted: fits the estimate again, whitened "
                                         f"residual² {r2:.1f} ≤ {self.gate:.1f}", self._kernel(entry)))
                self._link(entry, True)
                self._accepted_at.append((self._reviews, entry.candidate.index))
        return changes

    def _kernel(self, entry: _Entry) -> RobustKernel:
        """The client's kernel, else the default widened so the closure's current whitened residual sits in its
        quadratic region: a closure that passed the gate with a large innovation (drift) must be able to pull
        the map, or its residual stays large and the fit check retracts it."""
        c = entry.candidate
        if c.spec.kernel is not None:
            name, parameter, _ = make_kernel(c.spec.kernel, self.config.default_kernel)
            return RobustKernel(name=name, parameter=parameter)
        name, parameter = self.config.default_kernel, self._default_parameter
        if parameter is not None:
            parameter = float(max(parameter, np.ceil(2 * np.sqrt(self._residual2(entry, calibrated=False)))))
        return RobustKernel(name=name, parameter=parameter)

    def _set(self, entry: _Entry, status: Status, reason: str, kernel: RobustKernel | None = None
             ) -> Decision | None:
        unchanged = entry.status is status and status is Status.PENDING and entry.reviews > 1
        self._gate_rejected.discard(entry.candidate.index)  # the latest gate rejections only
        entry.first_S = None
        self._status_changes += 1
        if status is Status.RETRACTED:
            self._retractions += 1
        entry.status = status
        entry.batch = self._reviews
        entry.reason, entry.kernel = reason, kernel
        return None if unchanged else Decision(entry.candidate, status, reason, kernel)

    @property
    def statuses(self) -> dict[int, Status]:
        return {i: e.status for i, e in self._entries.items()}


def _cycles_d2(e: np.ndarray, Ad_i: np.ndarray, Ad_j: np.ndarray, R_i: np.ndarray, R_j: np.ndarray) -> np.ndarray:
    """PCM's d² of stacked cycles, both measurements' covariances moved to the cycle's right end."""
    return mahalanobis2(e, _cycles_cov(Ad_i, Ad_j, R_i, R_j))


def _cycles_cov(Ad_i: np.ndarray, Ad_j: np.ndarray, R_i: np.ndarray, R_j: np.ndarray) -> np.ndarray:
    """Both measurements' covariances of stacked cycles, moved to the cycle's right end."""
    return Ad_i @ R_i @ np.swapaxes(Ad_i, 1, 2) + Ad_j @ R_j @ np.swapaxes(Ad_j, 1, 2)


def _clusters(entries: list[_Entry], gap: int) -> list[list[_Entry]]:
    """``entries`` split into clusters: two closures whose earlier poses and later poses are both within ``gap``
    keys of each other's are in one (a claim that one stretch of trajectory meets another)."""
    if not entries:
        return []
    ends = np.array([sorted((e.candidate.key_from, e.candidate.key_to)) for e in entries], dtype=np.uint64)
    ends = ends.astype(np.int64)  # gtsam.Symbol keys stay below 2⁶³
    near = (np.abs(ends[:, None, 0] - ends[None, :, 0]) <= gap) & (np.abs(ends[:, None, 1] - ends[None, :, 1]) <= gap)
    count, labels = connected_components(csr_matrix(near), directed=False)
    return [[e for e, label in zip(entries, labels, strict=True) if label == k] for k in range(count)]


def _first_on(path: list[int], by_edge: dict[int | None, int]) -> int | None:
    """The group of the first edge of ``path`` that ``by_edge`` maps to one (None if none)."""
    return next((by_edge[e] for e in path if e in by_edge), None)


def _spread(items: list, n: int) -> list:
    """At most ``n`` of ``items``, evenly spread (first and last included)."""
    if len(items) <= n:
        return items
    return [items[int(round(k * (len(items) - 1) / (n - 1)))] for k in range(n)] if n > 1 else items[-1:]




@lru_cache(maxsize=16)
def _chi2_quantile(q: float, dof: int) -> float:
    return float(chi2.ppf(q, dof))



def _dof(e: np.ndarray) -> int:
    """3 for a planar innovation (a 2D graph lifted to SE(3): rx, ry, tz exactly zero), else 6."""
    return 3 if max(abs(e[0]), abs(e[1]), abs(e[5])) < 1e-9 else 6


def _chi2_text(p: float, quantile: float) -> str:
    """How a reason names a χ²(6) quantile: its probability and its value."""
    return f"χ²(6, {p:.12g})={quantile:.1f}"


def _who(c: Candidate) -> str:
    spec = c.spec
    score = "" if spec.score is None else f", score {spec.score:g}"
    return f"{spec.from_}->{spec.to} ({spec.source}{score})"


#: Covariances and their inverses by the bytes of their noise model's R: a stream's factors share a few noise
#: models, and the inversions cost more than the lookup. Read-only arrays, shared by the factors that have them.
_COVARIANCES: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}


def _covariance(noise: gtsam.noiseModel.Base) -> np.ndarray:
    return _moments(noise)[0]


@lru_cache(maxsize=8)
def _identity(n: int) -> np.ndarray:
    """A read-only identity (``np.identity`` is a Python function over ``np.eye``: 1 % of intel's stream)."""
    eye = np.identity(n)
    eye.flags.writeable = False
    return eye


def _moments(noise: gtsam.noiseModel.Base) -> tuple[np.ndarray, np.ndarray]:
    """``(Σ, Σ⁻¹)`` of a Gaussian noise model (of a robust one's Gaussian)."""
    if isinstance(noise, gtsam.noiseModel.Robust):
        noise = noise.noise()
    R = noise.R()
    key = R.tobytes()
    moments = _COVARIANCES.get(key)
    if moments is None:
        if len(_COVARIANCES) >= 4096:
            _COVARIANCES.clear()
        info = R.T @ R
        cov = lapack_solve(info, _identity(len(info)))
        if cov is None:
            raise np.linalg.LinAlgError("singular information matrix in a noise model")
        moments = _COVARIANCES[key] = (cov, info)
        for m in moments:
            m.flags.writeable = False
    return moments
