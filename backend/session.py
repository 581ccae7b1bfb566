"""One map: an iSAM2 smoother on Pose3, fed atomic batches of validated factors.

State model: the iSAM2 object is a deterministic function of a *checkpoint* (a factor graph and the values it
was seeded with, empty at first) and the *journal* of ``ISAM2.update`` calls made since. That gives
- atomic batches: a batch that GTSAM rejects half-way is undone by rebuilding from checkpoint + journal;
- batch-quality answers: :meth:`Session.refine` solves the whole graph with Levenberg-Marquardt and installs the
  result as a new checkpoint, replaying whatever arrived meanwhile, so the stream never waits for it;
- the same estimate after a restart, by replaying the same batches.

The session is not thread-safe; the service serialises writers per session (see ``api``).
"""

from __future__ import annotations

import bisect
import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import astuple, dataclass, field
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, Field

from backend.batch import BatchPlan
from backend.conventions import KeyCodec, PoseKey
from backend.errors import (
    ConflictError,
    NotFoundError,
    OptimizationError,
)
from backend.factors.specs import (
    BetweenFactor,
    ImuFactor,
    ImuParams,
    LoopClosureFactor,
    PositionFactor,
    PriorFactor,
    RobustKernel,
)
from backend.records import BatchResult, DecisionEvent, FactorRecord, FactorResult, Spec, Update
from backend.validation import parse_factors
from backend.verification import (
    Candidate,
    Decision,
    RobustKernelConfig,
    Status,
    Verifier,
    VerifierConfig,
    closure_factor,
    make_verifier,
)

log = logging.getLogger(__name__)

#: How many of each robot's newest poses a batch re-seed keeps at the root of the Bayes tree.
NEWEST_LAST = 3


#: Least relative drop of the graph's error for which a solution from dead reckoning replaces the estimate (and
#: 1e-9 absolute: an error of 0 cannot drop). Another basin is far off: where garage's estimate had stayed bent
#: the drops were 97-99.99 %; a drop of 9 % (manhattan local-group 500 %, pose 288) is the same basin, refined,
#: and there re-seeding changed later decisions for the worse (59 -> 64 false closures, measured).
RESOLVE_GAIN = 0.5
#: A solve from dead reckoning is skipped while the graph's error is below this multiple of the error the last one
#: reached, per active factor, times today's factors: it could not lower the error by RESOLVE_GAIN unless the minimum
#: per factor fell by a quarter since (see Session._resolve).
RESOLVE_EXPECTED = 1.5


def _dead_reckoning(records: Sequence[FactorRecord], values: gtsam.Values) -> gtsam.Values:
    """``values`` with each pose an odometry (between) factor reaches set from the pose it is reached from, in the
    records' order: each chain starts at its first pose's value. A factor may point either way: w10000's odometry
    runs from the newer pose to the older (``r/1 -> r/0``), and setting its ``to`` end from its ``from`` end left
    every pose at the estimate's value of its successor. A pose is reached by a between factor or a prior; a
    between factor whose two poses were both reached (a loop) sets neither."""
    out = gtsam.Values(values)
    reached: set[int] = set()
    for record in records:
        if isinstance(record.spec, BetweenFactor):
            key_u, key_v = record.gtsam_factor.keys()
            T_u_v = record.gtsam_factor.measured()
            if key_v in reached and key_u not in reached:
                out.update(key_u, out.atPose3(key_v).compose(T_u_v.inverse()))
            elif key_v not in reached:
                out.update(key_v, out.atPose3(key_u).compose(T_u_v))
            reached.update((key_u, key_v))
        elif isinstance(record.spec, PriorFactor):
            reached.update(record.gtsam_factor.keys())
    return out


class SessionConfig(BaseModel):
    """iSAM2 and refinement settings of one session."""

    factorization: Literal["CHOLESKY", "QR"] = Field(
        default="CHOLESKY", description="Cholesky is ~2x faster; QR survives nearly singular information."
    )
    qr_fallback: bool = Field(
        default=True, description="Use QR where Cholesky cannot solve (and for a while after repeated failures)."
    )
    qr_window: int = Field(
        default=0, ge=0, description="A second Cholesky failure within this many batches switches to QR until "
        "the next checkpoint. Off by default: on w10000 re-seeding with LM on Cholesky at each of 9 failures "
        "streamed all 10,000 poses in 173 s, while QR after the second failure had not finished in 2,050 s.")
    cholesky_retry: int = Field(
        default=100, ge=0, description="A session that fell back to QR because Cholesky could not seed it re-seeds "
        "on Cholesky at its estimate after this many batches (twice as many each time Cholesky fails again within "
        "the last wait); 0: QR until its next checkpoint. Measured on manhattan random 10 % with the verifier's "
        "clean streams (seed 1), where a Cholesky seed failed at batch 2,125: back on Cholesky at 2,225, iSAM2's "
        "updates took 19.1 s against 39.8 s on QR to the end of the stream (side by side).")
    relinearize_threshold: float = Field(default=0.1, gt=0)
    relinearize_skip: int = Field(default=10, ge=1)
    settle_min_created: int = Field(
        default=2, ge=1, description="Batches creating at least this many poses get extra relinearising updates.")
    settle_updates: int = Field(default=3, ge=0, description="How many extra updates such a batch gets.")
    merge_reviews: bool = Field(
        default=True, description="A verifier review's changes (closures it accepts or retracts after an update) "
        "enter iSAM2 with the next batch's update, one update instead of two, if that batch brings no loop "
        "closure and nothing reads the estimate before it; any read, and a batch with loop closures (its "
        "verifier reads the estimate), applies them first. Measured on manhattan local 100 % (seed 1, "
        "interleaved in one process): 0.90 of the stream's time.")
    refine_max_iterations: int = Field(default=100, ge=1)
    refine_relative_tolerance: float = Field(default=1e-7, gt=0)
    verifier: VerifierConfig = Field(
        default_factory=RobustKernelConfig, description="How loop closures are judged: `robust-kernel` accepts "
        "every closure behind a robust kernel; `consistency` gates each against the estimate (calibrated χ²), "
        "needs mutual support where the gate is weak, and retracts closures that stop fitting.")

    def isam2_params(self, factorization: str | None = None) -> gtsam.ISAM2Params:
        params = gtsam.ISAM2Params()
        params.setFactorization(factorization or self.factorization)
        params.setRelinearizeThreshold(self.relinearize_threshold)
        params.relinearizeSkip = self.relinearize_skip
        return params


@dataclass
class RefineJob:
    """A batch solve of a snapshot of the graph; run :meth:`run` without holding the session."""

    journal_length: int
    checkpoint_id: int
    graph: gtsam.NonlinearFactorGraph
    records: list[FactorRecord]
    initial: gtsam.Values
    params: gtsam.LevenbergMarquardtParams
    result: gtsam.Values | None = None
    initial_error: float = float("nan")
    final_error: float = float("nan")
    iterations: int = 0
    seconds: float = 0.0

    def run(self, should_stop: Callable[[], bool] | None = None) -> RefineJob:
        """Levenberg-Marquardt to convergence; ``should_stop`` is polled between iterations and abandons the
        solve (``result`` stays None) when it returns True, so a waiting writer never waits long."""
        start = time.perf_counter()
        optimizer = gtsam.LevenbergMarquardtOptimizer(self.graph, self.initial, self.params)
        self.initial_error = error = optimizer.error()
        p = self.params
        for _ in range(p.getMaxIterations()):
            if should_stop is not None and should_stop():
                self.seconds = time.perf_counter() - start
                return self
            optimizer.iterate()
            new_error = optimizer.error()
            if gtsam.checkConvergence(p.getRelativeErrorTol(), p.getAbsoluteErrorTol(), p.getErrorTol(),
                                      error, new_error):
                break
            error = new_error
        self.result = optimizer.values()
        self.iterations = optimizer.iterations()
        self.final_error = optimizer.error()
        self.seconds = time.perf_counter() - start
        return self


@dataclass
class RefineResult:
    installed: bool
    initial_error: float
    final_error: float
    iterations: int
    solve_s: float
    install_s: float
    replayed_updates: int
    asked_for: str | None = None  # a solve from dead reckoning: why the verifier asked for it
    after_batch: int | None = None  # ... and after which batch
    skipped: bool = False  # ... not run: the last solve's minimum said it could not gain enough


@dataclass(slots=True)
class _RobotState:
    latest_index: int = -1
    latest_key: int = 0
    latest_pose: gtsam.Pose3 | None = None
    fresh: bool = False  # latest_pose reflects the last update
    indices: list[int] = field(default_factory=list)


class Session:
    """A map: iSAM2 on Pose3 over any number of robots, keys ``"<robot>/<index>"``."""

    def __init__(self, name: str = "default", config: SessionConfig | None = None,
                 verifier: Verifier | None = None) -> None:
        self.name = name
        self.config = config or SessionConfig()
        self.verifier = verifier or make_verifier(self.config.verifier)
        self.codec = KeyCodec()
        self._factorization = self.config.factorization
        self._isam = gtsam.ISAM2(self.config.isam2_params(self._factorization))
        self._checkpoint: tuple[gtsam.NonlinearFactorGraph, gtsam.Values, list[FactorRecord]] | None = None
        self._checkpoint_id = 0
        self._journal: list[Update] = []
        self._records: list[FactorRecord] = []
        self._by_id: dict[str, FactorRecord] = {}
        self._robots: dict[str, _RobotState] = {}
        self._known: set[int] = set()
        self._stamps: dict[int, float] = {}
        self._imu_params: dict[str, ImuParams] = {}  # per robot, from its first imu factor
        self._imu_keys: set[int] = set()  # pose keys that have velocity and bias states
        self._imu_cache: tuple[int, dict] | None = None
        self._decisions: list[DecisionEvent] = []
        self._batches = 0
        self._key_memo: dict[str, tuple[PoseKey, int]] = {}
        self._last_failure_batch = -(1 << 62)
        self._qr_until_checkpoint = False
        self._cholesky_retry: tuple[int, int] | None = None  # (batch, wait): when a session on QR tries Cholesky
        self._cholesky_back: tuple[int, int] | None = None  # (batch, wait) of its last return to Cholesky
        self._arrays: tuple[int, dict] | None = None
        self._estimate: gtsam.Values | None = None
        self._error_cache: tuple[gtsam.Values, float] | None = None  # (the estimate it was computed on, error)
        self.resolves: list[RefineResult] = []  # solves from dead reckoning the verifier asked for (this process)
        self._minimum_per_factor: float | None = None  # the last such solve's error per active factor
        self.version = 0  # bumps on every change of the estimate
        # A review's changes iSAM2 has not taken yet (merge_reviews): decided, logged and in the records' statuses
        self._review: Update | None = None
        self.on_flush: Callable[[], None] | None = None  # after each flush_review that ran (a durable host logs it)

    # ------------------------------------------------------------------------------------ properties
    @property
    def factorization(self) -> str:
        return self._factorization

    @property
    def robots(self) -> list[str]:
        return list(self._robots)

    @property
    def num_poses(self) -> int:
        return len(self._known)

    @property
    def num_factors(self) -> int:
        self.flush_review()
        return sum(1 for r in self._records if r.active)

    @property
    def records(self) -> Sequence[FactorRecord]:
        self.flush_review()  # a record's ``active`` is its slot in iSAM2
        return self._records

    @property
    def review_pending(self) -> bool:
        """Whether a review's changes wait for the next batch's update (:meth:`flush_review`)."""
        return self._review is not None

    @property
    def decisions(self) -> Sequence[DecisionEvent]:
        return self._decisions

    def stamp(self, key: PoseKey) -> float | None:
        return self._stamps.get(self.codec.pose(key))

    # ---------------------------------------------------------------------------------------- writes
    def apply(self, specs: Sequence[Spec]) -> BatchResult:
        """Validate ``specs`` as a whole, then apply them in one iSAM2 update; all or nothing."""
        start = time.perf_counter()
        if self._review is not None and any(isinstance(spec, LoopClosureFactor) for spec in specs):
            self.flush_review()  # the verifier's decide reads the estimate, and predicts new poses from it
        plan = BatchPlan(self, specs)
        plan.validate()
        batch = self._batches + 1
        if not plan.new_records:  # a retry: answer as the first attempt was answered, with today's poses
            self._batches = batch
            robots = dict.fromkeys(PoseKey.parse(k).robot for spec in specs for k in spec.keys())
            latest = {robot: self.latest_pose(robot) for robot in robots if robot in self._robots}
            return BatchResult(batch, plan.results(), latest, [], time.perf_counter() - start)
        decisions = self._decide(plan)
        update = self._with_review(plan.build(batch, decisions))
        self._run_update(update, what=f"batch {batch}")
        self._review = None
        self._commit(plan, update, batch, decisions)
        self._settle(len(plan.created))
        latest = self._refresh_latest(plan.touched_robots)
        self._after_update()
        self._retry_cholesky()
        return BatchResult(batch, plan.results(), latest, plan.created, time.perf_counter() - start)

    def retract(self, factor_id: str) -> FactorResult:
        """Remove the active factor with client id ``factor_id`` from the graph."""
        self.flush_review()
        record = self._by_id.get(factor_id)
        if record is None:
            raise NotFoundError(f"no factor with id {factor_id!r} in session {self.name!r}", field="id")
        if not record.active:
            return record.result(duplicate=True)
        self._check_retractable(record)
        update = Update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], [record])
        self._run_update(update, what=f"retraction of {factor_id!r}")
        self._batches += 1
        self._journal.append(update)
        # iSAM2 stays linearised where the closure pulled the map and relinearises only every relinearize_skip
        # updates: without this the estimate right after is one linear step from there (1 rad off in the test)
        self._relinearize()
        if isinstance(record.spec, LoopClosureFactor):
            self._set_status(record, Status.RETRACTED.value, "retracted by the client")
        else:
            record.status, record.reason = "retracted", "retracted by the client"
        self._mark_all_stale()
        self._after_update()
        return record.result()

    # --------------------------------------------------------------------------------------- reads
    def latest_pose(self, robot: str) -> tuple[PoseKey, gtsam.Pose3]:
        self.flush_review()
        state = self._robot(robot)
        if not state.fresh:
            state.latest_pose = self._isam.calculateEstimatePose3(state.latest_key)
            state.fresh = True
        return PoseKey(robot, state.latest_index), state.latest_pose

    def pose(self, key: PoseKey) -> gtsam.Pose3:
        self.flush_review()
        gkey = self._existing(key)
        if self._estimate is not None:
            return self._estimate.atPose3(gkey)
        return self._isam.calculateEstimatePose3(gkey)

    def estimate(self) -> gtsam.Values:
        """All values (poses and, with IMU, velocities and biases); cached until the next update."""
        self.flush_review()
        if self._estimate is None:
            self._estimate = self._isam.calculateEstimate()
        return self._estimate

    def arrays_stale(self) -> bool:
        """Whether :meth:`trajectory_arrays` would have to recompute."""
        return bool(self._robots) and (self._arrays is None or self._arrays[0] != self.version)

    def trajectory_arrays(self) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per robot ``(indices, T_world_body rows (N,12: R row-major, t), stamps (NaN if none))``.

        One vectorised extraction for all robots: pose keys sort by robot slot, then index, so each robot's
        poses are one contiguous block of ``extractPose3``'s rows."""
        if self._arrays is not None and self._arrays[0] == self.version:
            return self._arrays[1]
        rows = gtsam.utilities.extractPose3(self.estimate())
        out = {}
        offset = 0
        for robot in self.codec._robots:
            state = self._robots.get(robot)
            if state is None:
                continue
            indices = np.asarray(state.indices, dtype=np.int64)
            keys = [self.codec.pose(PoseKey(robot, int(i))) for i in indices]
            stamps = np.array([self._stamps.get(k, np.nan) for k in keys], dtype=float)
            out[robot] = (indices, rows[offset:offset + len(indices)], stamps)
            offset += len(indices)
        self._arrays = (self.version, out)
        return out

    def imu_arrays(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per robot with IMU states ``(velocities (N,3) m/s map frame, biases (N,6) [ax, ay, az, gx, gy, gz])``,
        rows as in :meth:`trajectory_arrays`, NaN for keyframes without IMU states."""
        if self._imu_cache is not None and self._imu_cache[0] == self.version:
            return self._imu_cache[1]
        values = self.estimate() if self._imu_keys else None
        out = {}
        for robot, state in self._robots.items():
            if robot not in self._imu_params:
                continue
            n = len(state.indices)
            velocities, biases = np.full((n, 3), np.nan), np.full((n, 6), np.nan)
            for row, index in enumerate(state.indices):
                key = PoseKey(robot, index)
                if self.codec.pose(key) in self._imu_keys:
                    velocities[row] = values.atPoint3(self.codec.velocity(key))
                    biases[row] = values.atConstantBias(self.codec.bias(key)).vector()
            out[robot] = (velocities, biases)
        self._imu_cache = (self.version, out)
        return out

    def velocity(self, key: PoseKey) -> np.ndarray:
        """Velocity (m/s, map frame) of a keyframe with IMU states."""
        gkey = self._existing(key)
        if gkey not in self._imu_keys:
            raise NotFoundError(f"pose {key} has no IMU states", field="key")
        return np.asarray(self.estimate().atPoint3(self.codec.velocity(key)))

    def bias(self, key: PoseKey) -> gtsam.imuBias.ConstantBias:
        gkey = self._existing(key)
        if gkey not in self._imu_keys:
            raise NotFoundError(f"pose {key} has no IMU states", field="key")
        return self.estimate().atConstantBias(self.codec.bias(key))

    def trajectory(self, robot: str) -> tuple[list[int], np.ndarray, list[float | None]]:
        """``(indices, T_world_body (N,4,4), stamps)`` of ``robot`` in index order, from the cached estimate."""
        self._robot(robot)
        indices, rows, stamps = self.trajectory_arrays()[robot]
        matrices = np.zeros((len(indices), 4, 4))
        matrices[:, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
        matrices[:, :3, 3] = rows[:, 9:12]
        matrices[:, 3, 3] = 1.0
        return indices.tolist(), matrices, [None if np.isnan(t) else float(t) for t in stamps]

    def marginal_covariance(self, key: PoseKey) -> np.ndarray:
        """6x6 marginal covariance of a pose, GTSAM order [rx, ry, rz, tx, ty, tz], body frame."""
        self.flush_review()
        return self._isam.marginalCovariance(self._existing(key))

    # SessionView for verifiers
    def pose_estimate(self, gtsam_key: int) -> gtsam.Pose3:
        self.flush_review()
        if self._estimate is not None:
            return self._estimate.atPose3(gtsam_key)
        return self._isam.calculateEstimatePose3(gtsam_key)

    def joint_marginal_covariance(self, key_a: int, key_b: int) -> np.ndarray:
        self.flush_review()
        keys = gtsam.KeyVector([key_a, key_b])
        return self._isam.jointMarginalCovariance(keys).fullMatrix()

    def pose_marginal_covariance(self, gtsam_key: int) -> np.ndarray:
        """6x6 marginal of one pose (cheap for the newest: it sits at the Bayes-tree root)."""
        self.flush_review()
        return self._isam.marginalCovariance(gtsam_key)

    def predicted_pose(self, gtsam_key: int) -> gtsam.Pose3 | None:
        """Inside ``Verifier.decide``: the initial value of a pose the batch under decision creates, else None."""
        plan = getattr(self, "_deciding", None)
        return None if plan is None else plan.initial.get(gtsam_key)

    def relative_factors(self, start: int = 0) -> tuple[int, list[gtsam.BetweenFactorPose3]]:
        """The between factors (odometry) of records ``start`` on, and the next ``start``; inside
        ``Verifier.decide`` the batch under decision's between factors follow (not counted in the next start)."""
        plan = getattr(self, "_deciding", None)
        records = self._records[start:] + (plan.new_records if plan is not None else [])
        return len(self._records), [r.gtsam_factor for r in records if isinstance(r.spec, BetweenFactor)]

    def accepted_candidates(self) -> list[Candidate]:
        self.flush_review()
        return [r.candidate for r in self._records if r.candidate is not None and r.active]

    def graph(self) -> gtsam.NonlinearFactorGraph:
        """The active factors, as they are in iSAM2 (robust kernels included)."""
        self.flush_review()
        graph = gtsam.NonlinearFactorGraph()
        for record in self._active_records():
            graph.add(record.gtsam_factor)
        return graph

    def error(self) -> float:
        """The graph's error at the current estimate (cached with the estimate: on 10k poses it takes ~50 ms)."""
        estimate = self.estimate()
        cached = self._error_cache
        if cached is None or cached[0] is not estimate:
            cached = self._error_cache = (estimate, self.graph().error(estimate))
        return cached[1]

    def has_pose(self, key: PoseKey) -> bool:
        return key.robot in self._robots and self.codec.pose(key) in self._known

    # ------------------------------------------------------------------------------------ refinement
    def begin_refine(self) -> RefineJob:
        """Snapshot the graph and estimate for a batch solve that may run off the session's lock."""
        self.flush_review()
        records = self._active_records()
        graph = gtsam.NonlinearFactorGraph()
        for record in records:
            graph.add(record.gtsam_factor)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.config.refine_max_iterations)
        params.setRelativeErrorTol(self.config.refine_relative_tolerance)
        params.setAbsoluteErrorTol(0.0)
        initial = gtsam.Values(self.estimate())
        return RefineJob(len(self._journal), self._checkpoint_id, graph, records, initial, params)

    def finish_refine(self, job: RefineJob, on_installed: Callable[[], None] | None = None) -> RefineResult:
        """Install a finished job as the new checkpoint (if it improved) and replay what arrived since.

        ``on_installed`` runs right after the new seed is in place, before the verifier's review: the moment
        :meth:`export_state` describes (the durable log checkpoints there)."""
        start = time.perf_counter()
        stale = job.checkpoint_id != self._checkpoint_id
        if job.result is None or stale or not job.final_error < job.initial_error:
            return RefineResult(False, job.initial_error, job.final_error, job.iterations, job.seconds, 0.0, 0)
        later = self._journal[job.journal_length:]
        # What arrived during the solve (including removals of snapshot factors) replays onto the new seed.
        self._checkpoint = (job.graph, job.result, job.records)
        self._checkpoint_id += 1
        self._journal = later
        self._qr_until_checkpoint = False  # a fresh seed gets Cholesky again
        self._factorization = self.config.factorization
        try:
            self._rebuild()
        except RuntimeError:
            self._factorization = "QR"
            self._rebuild()
        if on_installed is not None:
            on_installed()
        self._after_update()
        return RefineResult(True, job.initial_error, job.final_error, job.iterations, job.seconds,
                            time.perf_counter() - start, len(later))

    def refine(self) -> RefineResult:
        """Solve the whole graph in batch (Levenberg-Marquardt from the current estimate) and re-seed iSAM2."""
        return self.finish_refine(self.begin_refine().run())

    def checkpoint(self, on_installed: Callable[[], None] | None = None) -> RefineResult:
        """Re-seed iSAM2 at the current estimate (a refine without the solve): bounds replay and restart."""
        job = self.begin_refine()
        job.result, job.initial_error = job.initial, 0.0
        job.final_error = -1.0  # force installation
        return self.finish_refine(job, on_installed)

    @property
    def checkpoint_id(self) -> int:
        return self._checkpoint_id

    @property
    def journal_length(self) -> int:
        return len(self._journal)

    # ------------------------------------------------------------------------------------ persistence
    def export_state(self) -> dict:
        """Everything but iSAM2, as plain data, valid right after a checkpoint (empty journal).

        :meth:`from_state` rebuilds an identical smoother from it: the same factors in the same order seeded
        with the same values, which is exactly what the live session holds after installing the checkpoint.
        """
        if self._journal or self._checkpoint is None or self._review is not None:
            raise RuntimeError("export_state needs a fresh checkpoint (call checkpoint() or refine() first)")
        _, values, records = self._checkpoint
        keys = list(values.keys())
        kinds = [chr(gtsam.Symbol(k).chr()) for k in keys]
        pose_keys = [k for k, c in zip(keys, kinds, strict=True) if c == "x"]
        velocity_keys = [k for k, c in zip(keys, kinds, strict=True) if c == "v"]
        bias_keys = [k for k, c in zip(keys, kinds, strict=True) if c == "b"]
        return {
            "format": 1,
            "name": self.name,
            "config": self.config.model_dump(),
            "factorization": self._factorization,
            "robots": self.codec._robots[:],
            "batches": self._batches,
            "version": self.version,
            "checkpoint_id": self._checkpoint_id,
            "records": [
                (r.index, r.batch, r.spec.model_dump(mode="json", by_alias=True, exclude_none=True), r.status,
                 r.reason, None if r.kernel is None else r.kernel.model_dump(), r.active, r.role)
                for r in self._records
            ],
            "seed_records": [r.index for r in records],
            "seed_keys": np.array(pose_keys, dtype=np.uint64),
            "seed_poses": gtsam.utilities.extractPose3(values).reshape(-1, 12) if pose_keys else np.zeros((0, 12)),
            # Velocities (Point3) and biases as plain numbers: float64 round-trips bit-exactly.
            "seed_velocity_keys": np.array(velocity_keys, dtype=np.uint64),
            "seed_velocities": (gtsam.utilities.extractPoint3(values).reshape(-1, 3) if velocity_keys
                                else np.zeros((0, 3))),
            "seed_bias_keys": np.array(bias_keys, dtype=np.uint64),
            "seed_biases": np.array([values.atConstantBias(k).vector() for k in bias_keys]).reshape(-1, 6),
            "decisions": [astuple(d) for d in self._decisions],
            "verifier": self.verifier.export_state(),
            "stamps": dict(self._stamps),
            "robot_indices": {name: state.indices[:] for name, state in self._robots.items()},
        }

    @classmethod
    def from_state(cls, state: dict, verifier: Verifier | None = None) -> Session:
        """The session :meth:`export_state` described, with an identical iSAM2. It runs the verifier's review
        that followed the checkpoint, so the state must be exported before that review: in
        :meth:`checkpoint`'s ``on_installed``, as the worker does (exported after ``checkpoint()`` returns, the
        restored verifier is one review ahead of the live one)."""
        session = cls(state["name"], SessionConfig(**state["config"]), verifier)
        session._factorization = state["factorization"]
        for robot in state["robots"]:
            session.codec.slot(robot)
        specs = parse_factors([row[2] for row in state["records"]])
        session._stamps = dict(state["stamps"])
        for spec in specs:  # a robot's IMU parameters are those of its first imu factor
            if isinstance(spec, ImuFactor) and spec.params is not None:
                session._imu_params.setdefault(PoseKey.parse(spec.from_).robot, spec.params)
        for row, spec in zip(state["records"], specs, strict=True):
            index, batch, _, status, reason, kernel = row[:6]
            role = row[7] if len(row) > 7 else None
            record = FactorRecord(index, spec, batch, status, reason, role=role)
            if isinstance(spec, ImuFactor) and role is None:
                for text in (spec.from_, spec.to):
                    session._imu_keys.add(session.codec.pose(PoseKey.parse(text)))
            plan_key = BatchPlan(session, [])
            plan_key.describe(spec, record)
            if kernel is not None:
                record.kernel = RobustKernel(**kernel)
                record.gtsam_factor = closure_factor(record.candidate, record.kernel)
            session._records.append(record)
            if spec.id is not None and role is None:
                session._by_id[spec.id] = record
        for robot, indices in state["robot_indices"].items():
            robot_state = session._robots[robot] = _RobotState(indices=list(indices))
            robot_state.latest_index = max(indices)
            robot_state.latest_key = session.codec.pose(PoseKey(robot, robot_state.latest_index))
            session._known.update(session.codec.pose(PoseKey(robot, i)) for i in indices)
        session._decisions = [DecisionEvent(*row) for row in state["decisions"]]
        if state.get("verifier") is not None:
            session.verifier.restore_state(state["verifier"])
        session._batches = state["batches"]
        seed = [session._records[i] for i in state["seed_records"]]
        graph = gtsam.NonlinearFactorGraph()
        for record in seed:
            graph.add(record.gtsam_factor)
        values = gtsam.Values()
        for key, row in zip(state["seed_keys"].tolist(), state["seed_poses"], strict=True):
            values.insert(int(key), _pose_from_row(row))
        for key, row in zip(np.asarray(state.get("seed_velocity_keys", [])).tolist(),
                            state.get("seed_velocities", []), strict=True):
            values.insert(int(key), np.array(row, dtype=float))
        for key, row in zip(np.asarray(state.get("seed_bias_keys", [])).tolist(),
                            state.get("seed_biases", []), strict=True):
            row = np.asarray(row, dtype=float)
            values.insert(int(key), gtsam.imuBias.ConstantBias(row[:3], row[3:]))
        session._checkpoint = (graph, values, seed)
        session._checkpoint_id = state["checkpoint_id"]
        session._rebuild()
        session.version = state["version"]
        session._after_update()  # the review the live session ran right after installing this checkpoint
        return session

    # ------------------------------------------------------------------------------------- internals
    def _robot(self, robot: str) -> _RobotState:
        state = self._robots.get(robot)
        if state is None:
            raise NotFoundError(f"session {self.name!r} has no robot {robot!r}", field="robot")
        return state

    def _existing(self, key: PoseKey) -> int:
        if not self.has_pose(key):
            raise NotFoundError(f"session {self.name!r} has no pose {key}", field="key")
        return self.codec.pose(key)

    def _active_records(self) -> list[FactorRecord]:
        return [r for r in self._records if r.active]

    def _decide(self, plan: BatchPlan) -> list[Decision]:
        if not plan.candidates:
            return []
        self._deciding = plan  # read by predicted_pose / relative_factors during decide only
        try:
            decisions = self.verifier.decide(plan.candidates, self)
        finally:
            self._deciding = None
        if len(decisions) != len(plan.candidates):
            raise RuntimeError(f"verifier {self.verifier.name} returned {len(decisions)} decisions "
                               f"for {len(plan.candidates)} candidates")
        return decisions

    def _run_update(self, update: Update, what: str) -> int:
        """Run one iSAM2 update; returns how many variables it relinearised.

        If GTSAM throws (an indeterminate system: incremental relinearisation can leave Pose3 factors linearised
        far from their fit, where the Logmap Jacobian degenerates), solve the session's
        own factor list plus the update's factors with Levenberg-Marquardt (its damping keeps the system
        positive definite) from the failed smoother's linearisation point, and re-seed a fresh smoother there
        (Cholesky first, QR if that fails too). Re-seeding at the unsolved point was measured to fail again
        within a few updates on w10000 (49 times by pose 5,066); the solved estimate is consistent.
        If nothing solves, re-seed without the update's factors and raise: the session keeps every earlier
        factor and is never left broken."""
        try:
            return self._isam_update(update).getVariablesRelinearized()
        except RuntimeError as exc:
            failure = exc
        log.warning("session %s: GTSAM failed on %s (%s); re-seeding", self.name, what,
                    " ".join(str(failure).split())[:160])
        theta = gtsam.Values(self._isam.getLinearizationPoint())
        for key in update.values.keys():
            if not theta.exists(key):
                _copy_value(update.values, theta, key)
        gone = {id(r) for r in update.removed}
        previous = self._active_records()
        before = [r for r in previous if id(r) not in gone]
        self._escalate_after_failure()
        try:
            self._reseed(before + list(update.added), theta, solve=True)
            for record in update.removed:
                record.slot = None
            return 0
        except RuntimeError as exc:
            failure = exc
        for key in update.values.keys():
            theta.erase(key)
        self._reseed(previous, theta, solve=True)
        raise OptimizationError(f"GTSAM could not solve {what}; the session keeps its earlier state: "
                                f"{' '.join(str(failure).split())[:300]}")

    def _newest_last(self, values: gtsam.Values) -> gtsam.KeyGroupMap:
        """Ordering constraint for seeding a smoother in one batch: each robot's newest poses are eliminated
        last, at the root, where the incremental updates to come will touch them. Without it COLAMD may bury
        them deep in the tree and every later update re-eliminates far more (garage: 1.9x slower after a
        re-seed)."""
        return _last(self._newest_keys(values.exists))

    def _newest_keys(self, exists: Callable[[int], bool]) -> list[int]:
        """Each robot's ``NEWEST_LAST`` newest poses (and their IMU states) for which ``exists``."""
        keys = []
        for robot, state in self._robots.items():
            for index in state.indices[-NEWEST_LAST:]:
                pose_key = PoseKey(robot, index)
                for key in (self.codec.pose(pose_key), self.codec.velocity(pose_key), self.codec.bias(pose_key)):
                    if exists(key):
                        keys.append(key)
        return keys

    def _settle(self, created: int) -> None:
        """A batch that creates several poses brings them in at predicted (dead-reckoned) values, and one iSAM2
        update is one Gauss-Newton step: relinearise with a few extra journaled updates, as GTSAM's own IMU
        examples do, so the live estimate converges without waiting for a refinement. Measured on KITTI with
        50 IMU keyframes per POST: the unsettled live estimate was 53.7 m off at the used GPS fixes."""
        if created >= self.config.settle_min_created:
            self._relinearize()

    def _relinearize(self) -> None:
        """Up to ``settle_updates`` journaled updates that relinearise, until every delta is below the threshold."""
        for _ in range(self.config.settle_updates):
            update = Update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], relinearize=True)
            relinearized = self._run_update(update, what="settling")
            self._journal.append(update)
            if relinearized == 0:  # converged: every delta is below the relinearisation threshold
                break

    def _escalate_after_failure(self) -> None:
        """Count Cholesky failures; a second one within ``qr_window`` updates of the first keeps the session on
        QR until its next checkpoint. Measured on w10000 lifted to Pose3: incremental Cholesky fails at pose
        4110 and again within a few updates after every re-seed, where QR streams on (3.5x slower)."""
        if self._factorization == "CHOLESKY" and self._batches - self._last_failure_batch <= self.config.qr_window:
            self._qr_until_checkpoint = self.config.qr_fallback
        self._last_failure_batch = self._batches

    def _retry_cholesky(self) -> None:
        """A session on QR only because Cholesky could not seed it (not the configured factorisation, nor kept on
        QR by repeated failures) re-seeds on Cholesky at its estimate after ``cholesky_retry`` batches: a failure
        is local to the linearisation point, and QR eliminates about 2x slower for as long as it stays. If
        Cholesky fails again, at the seed or within the last wait, the next wait is twice as long."""
        wait = self.config.cholesky_retry
        if not wait or self._factorization == self.config.factorization or self._qr_until_checkpoint:
            self._cholesky_retry = None
            return
        if self._cholesky_retry is None:  # a new spell on QR
            back = self._cholesky_back
            if back is not None and self._batches - back[0] <= back[1]:
                wait = 2 * back[1]
            self._cholesky_retry = (self._batches + wait, wait)
            return
        at, wait = self._cholesky_retry
        if self._batches < at:
            return
        self.flush_review()
        records, values = self._active_records(), gtsam.Values(self.estimate())
        try:
            self._reseed(records, values)
        except RuntimeError as exc:  # neither factorisation seeds there: the state before, from the checkpoint
            log.warning("session %s: re-seeding on Cholesky failed (%s)", self.name, " ".join(str(exc).split())[:160])
            self._rebuild()
        if self._factorization == self.config.factorization:
            self._cholesky_back, self._cholesky_retry = (self._batches, wait), None
        else:
            self._cholesky_retry = (self._batches + 2 * wait, 2 * wait)

    def _preferred_factorization(self) -> str:
        return "QR" if self._qr_until_checkpoint else self.config.factorization

    def _reseed(self, records: list[FactorRecord], values: gtsam.Values, solve: bool = False) -> None:
        """A fresh iSAM2 holding ``records`` linearised at ``values`` (first solved with Levenberg-Marquardt if
        ``solve``), installed as the new checkpoint.

        Tries the configured factorisation first and QR second (if allowed), so a session that needed QR once
        goes back to the faster Cholesky at its next re-seed."""
        graph = gtsam.NonlinearFactorGraph()
        for record in records:
            graph.add(record.gtsam_factor)
        if solve:
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(self.config.refine_max_iterations)
            params.setRelativeErrorTol(self.config.refine_relative_tolerance)
            try:
                values = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
            except RuntimeError as exc:
                log.warning("session %s: Levenberg-Marquardt failed too (%s)", self.name, str(exc)[:120])
        choices = [self._preferred_factorization()]
        if self.config.qr_fallback and "QR" not in choices:
            choices.append("QR")
        failure: RuntimeError | None = None
        for factorization in choices:
            for record in self._records:
                record.slot = None
            self._isam = gtsam.ISAM2(self.config.isam2_params(factorization))
            try:
                self._isam_update(Update(graph, values, records), self._newest_last(values))
            except RuntimeError as exc:
                failure = exc
                continue
            self._factorization = factorization
            self._checkpoint = (graph, gtsam.Values(values), records)
            self._checkpoint_id += 1
            self._journal = []
            self._mark_all_stale()
            return
        raise failure

    def _isam_update(self, update: Update, constrained: gtsam.KeyGroupMap | None = None) -> gtsam.ISAM2Result:
        remove = [r.slot for r in update.removed]
        if constrained is None and update.values.empty() and (update.factors.size() or remove):
            # Without new variables (a review's closures, a retraction) iSAM2 would root the Bayes tree at the new
            # factors' old poses. Measured on manhattan random 100 %: incremental Cholesky then failed 33 times (a
            # batch re-seed each, 5.1 s of a 20 s stream); with the newest poses kept at the root, none.
            if update.root is None:
                update.root = self._newest_keys(self._isam.valueExists)
            constrained = _last(update.root) if update.root else None
        if update.relinearize:
            result = self._isam.update(update.factors, update.values, remove, constrained, None, None, True)
        else:
            result = self._isam.update(update.factors, update.values, remove, constrained)
        for record, slot in zip(update.added, result.getNewFactorsIndices(), strict=True):
            record.slot = slot
        for record in update.removed:
            record.slot = None
        return result

    def _rebuild(self) -> None:
        """A fresh iSAM2 from the checkpoint and the journal: the state after the last successful update."""
        for record in self._records:
            record.slot = None
        self._isam = gtsam.ISAM2(self.config.isam2_params(self._factorization))
        if self._checkpoint is not None:
            graph, values, records = self._checkpoint
            self._isam_update(Update(graph, values, records), self._newest_last(values))
        for update in self._journal:
            self._isam_update(update)
        self._mark_all_stale()

    def _commit(self, plan: BatchPlan, update: Update, batch: int, decisions: list[Decision]) -> None:
        self._journal.append(update)
        self._batches = batch
        for record in plan.new_records:
            self._records.append(record)
            if record.spec.id is not None and record.role is None:
                self._by_id[record.spec.id] = record
            if record.candidate is not None:
                self._log_decision(record)
        for gkey in plan.new_keys:
            self._known.add(gkey)
        self._stamps.update(plan.new_stamps)
        self._imu_params.update(plan.new_imu_params)
        self._imu_keys.update(plan.new_imu_keys)
        for key in plan.created:
            state = self._robots.setdefault(key.robot, _RobotState())
            if key.index > state.latest_index:  # the usual case: poses arrive in index order
                state.indices.append(key.index)
                state.latest_index = key.index
                state.latest_key = self.codec.pose(key)
            else:
                bisect.insort(state.indices, key.index)

    def _refresh_latest(self, robots: Iterable[str]) -> dict[str, tuple[PoseKey, gtsam.Pose3]]:
        self._mark_all_stale()
        return {robot: self.latest_pose(robot) for robot in robots}

    def _mark_all_stale(self) -> None:
        self._estimate = None
        for state in self._robots.values():
            state.fresh = False

    def _after_update(self) -> None:
        self.version += 1
        changes = self.verifier.review(self)
        if changes:
            self._apply_review(changes)
        reason = self.verifier.resolve_reason()
        if reason is not None:
            self._resolve(reason)

    def _resolve(self, reason: str) -> RefineResult:
        """Solve the graph again from dead reckoning, at the verifier's request (``reason``), and keep the solution
        only if the graph's error there is at most ``1 - RESOLVE_GAIN`` of the current estimate's. Retracting
        closures that bent the map can leave the estimate in another basin of the factors that remain, where iSAM2
        and a solve from the estimate stay (measured on garage local 100 % at pose 1,331: error 5.09 at the
        estimate and after Levenberg-Marquardt from it; 0.53 from dead reckoning, as at the outlier-free
        solution).

        Not run while the error is below ``RESOLVE_EXPECTED`` times the last solve's minimum per active factor
        times today's factors. The minimum moves slowly as a graph grows (w10000 random 50 %: 0.008-0.018 per
        pose over its 15 solves), and a solve is kept only where it lowers the error by ``RESOLVE_GAIN``. Replayed
        per batch on the resolve logs (seed 1) of w10000 random-group 50 % (44 solves, 5 kept), random 50 % (15, 6)
        and garage local 500 % (13, 12), it skips 38, 5 and 1 solves, none of them one that was kept. A skipped
        solve changes nothing: one not kept leaves the estimate as it was."""
        current = self.error()
        factors = len(self._active_records())
        expected = None if self._minimum_per_factor is None else self._minimum_per_factor * factors
        if expected is not None and current < RESOLVE_EXPECTED * expected:  # before the solve's snapshot
            result = RefineResult(False, current, current, 0, 0.0, 0.0, 0, reason, self._batches, skipped=True)
            self.resolves.append(result)
            log.info("session %s: %s; not solved again: error %.4g is below %.3g x %.4g, the last solve's minimum "
                     "per factor times %d factors", self.name, reason, current, RESOLVE_EXPECTED, expected, factors)
            return result
        job = self.begin_refine()
        job.initial = _dead_reckoning(job.records, job.initial)
        job.run()
        if np.isfinite(job.final_error):
            self._minimum_per_factor = job.final_error / max(len(job.records), 1)
        if job.result is not None and not job.final_error < current * (1 - RESOLVE_GAIN) - 1e-9:
            job.result = None  # no better than the estimate: kept as it is
        job.initial_error = current
        result = self.finish_refine(job)
        result.asked_for, result.after_batch = reason, self._batches
        self.resolves.append(result)
        log.info("session %s: %s; solved again from dead reckoning: error %.4g -> %.4g (%s)", self.name, reason,
                 current, job.final_error, "kept" if result.installed else "not kept")
        return result

    def _apply_review(self, changes: list[Decision]) -> None:
        by_index = {d.candidate.index: self._records[d.candidate.index] for d in changes}  # records[i].index == i
        factors = gtsam.NonlinearFactorGraph()
        added: list[FactorRecord] = []
        removed: list[FactorRecord] = []
        for decision in changes:
            record = by_index[decision.candidate.index]
            if decision.status is Status.ACCEPTED and not record.active:
                record.kernel = decision.kernel
                record.gtsam_factor = closure_factor(record.candidate, decision.kernel)
                factors.add(record.gtsam_factor)
                added.append(record)
            elif decision.status in (Status.RETRACTED, Status.REJECTED) and record.active:
                removed.append(record)
            elif decision.status is Status.PENDING and record.active:
                removed.append(record)
            record.status, record.reason = decision.status.value, decision.reason
        self._review = Update(factors, gtsam.Values(), added, removed)
        for decision in changes:
            self._log_decision(by_index[decision.candidate.index])
        self.version += 1
        if not self.config.merge_reviews:
            self.flush_review()

    def flush_review(self) -> bool:
        """Run the review's changes that wait for the next batch (``merge_reviews``) as their own update, as
        every read does first; whether there were any. One update or two give other floats, so a durable host
        logs the flushes that no logged write reproduces (reads'), and its replay flushes there too (``on_flush``);
        a replayed flush with nothing waiting changes nothing."""
        update, self._review = self._review, None
        if update is None:
            return False
        self._run_update(update, what="verifier review")
        self._journal.append(update)
        self._mark_all_stale()
        if self.on_flush is not None:
            self.on_flush()
        return True

    def _with_review(self, update: Update) -> Update:
        """A batch's update with the waiting review's changes in front: one iSAM2 update. The batch's new poses
        were predicted from the estimate before the review (validation reads the newest pose as the batch before
        left it), a guess iSAM2 linearises around and corrects in the same update. The review waits on until the
        update succeeds: if GTSAM fails on it, the session keeps its state before, and the review still waits."""
        review = self._review
        if review is None:
            return update
        factors = gtsam.NonlinearFactorGraph(review.factors)
        factors.push_back(update.factors)
        return Update(factors, update.values, review.added + update.added, review.removed + update.removed,
                      update.relinearize, update.root)

    def _set_status(self, record: FactorRecord, status: str, reason: str) -> None:
        record.status, record.reason = status, reason
        self._log_decision(record)

    def _log_decision(self, record: FactorRecord) -> None:
        spec = record.spec
        self._decisions.append(DecisionEvent(
            record.index, spec.id, spec.from_, spec.to, spec.source, spec.score, record.status, record.reason,
            self._batches, time.time(),
        ))

    def _check_retractable(self, record: FactorRecord) -> None:
        """Refuse a retraction that would leave a pose without a 6-DoF path to a prior."""
        if isinstance(record.spec, (LoopClosureFactor, PositionFactor)):
            return
        if isinstance(record.spec, ImuFactor):
            raise ConflictError(f"imu factor {record.spec.id!r} cannot be retracted: the velocity and bias states it "
                                "links would be left unconstrained", field="id")
        adjacency: dict[int, list[int]] = {}
        anchors: set[int] = set()
        for r in self._active_records():
            if r is record:
                continue
            if isinstance(r.spec, PriorFactor):
                anchors.add(self.codec.pose(PoseKey.parse(r.spec.key)))
            elif isinstance(r.spec, (BetweenFactor, LoopClosureFactor)) or (
                    isinstance(r.spec, ImuFactor) and r.role is None):
                a = self.codec.pose(PoseKey.parse(r.spec.from_))
                b = self.codec.pose(PoseKey.parse(r.spec.to))
                adjacency.setdefault(a, []).append(b)
                adjacency.setdefault(b, []).append(a)
        reached = set(anchors)
        frontier = list(anchors)
        while frontier:
            node = frontier.pop()
            for other in adjacency.get(node, ()):
                if other not in reached:
                    reached.add(other)
                    frontier.append(other)
        orphans = self._known - reached
        if orphans:
            kind, example = self.codec.decode(min(orphans))
            raise ConflictError(
                f"retracting factor {record.spec.id!r} would leave {len(orphans)} pose(s) such as {example} "
                "without a prior or a chain of relative factors to one", field="id")


def _last(keys: list[int]) -> gtsam.KeyGroupMap:
    """iSAM2's ``constrainedKeys``: ``keys`` in the last group (eliminated last, at the root)."""
    constrained = gtsam.KeyGroupMap()
    for key in keys:
        constrained.insert2(key, 1)
    return constrained


def _copy_value(source: gtsam.Values, target: gtsam.Values, key: int) -> None:
    """Insert ``source``'s value at ``key`` into ``target``: a pose (``x``), velocity (``v``) or bias (``b``)."""
    kind = chr(gtsam.Symbol(key).chr())
    if kind == "v":
        target.insert(key, source.atPoint3(key))
    elif kind == "b":
        target.insert(key, source.atConstantBias(key))
    else:
        target.insert(key, source.atPose3(key))


def _pose_from_row(row: np.ndarray) -> gtsam.Pose3:
    """A Pose3 from ``gtsam.utilities.extractPose3``'s 12 numbers (R row-major, then t): bit-exact."""
    return gtsam.Pose3(gtsam.Rot3(np.asarray(row[:9]).reshape(3, 3)), np.asarray(row[9:12]))
