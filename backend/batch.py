"""Validating one batch against a session and turning it into GTSAM factors and initial values.

Everything here is checked before iSAM2 is touched, so a refused batch changes nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import gtsam
import numpy as np

from backend import imu
from backend.conventions import PoseKey
from backend.errors import ConflictError, InputError, NotAnchoredError, UnknownKeyError
from backend.factors.specs import (
    BetweenFactor,
    ImuFactor,
    ImuParams,
    LoopClosureFactor,
    PositionFactor,
    PriorFactor,
)
from backend.records import FactorRecord, FactorResult, Spec, Update
from backend.verification import Candidate, Decision, Status, closure_factor

if TYPE_CHECKING:
    from backend.session import Session


class BatchPlan:
    """Validates one batch against the session and turns it into GTSAM factors and initial values."""

    def __init__(self, session: Session, specs: Sequence[Spec]) -> None:
        self.s = session
        self.specs = specs
        self.slots: list[FactorRecord | tuple[FactorRecord, bool]] = []  # per spec: new record or (old, dup)
        self.new_records: list[FactorRecord] = []
        self.new_keys: dict[int, PoseKey] = {}
        self.initial: dict[int, gtsam.Pose3] = {}
        self.created: list[PoseKey] = []
        self.new_stamps: dict[int, float] = {}
        self.candidates: list[Candidate] = []
        self.touched_robots: dict[str, None] = {}
        self.initial_imu: dict[int, object] = {}  # velocity (Point3) and bias values of new IMU states
        self.new_imu_keys: dict[int, PoseKey] = {}  # pose keys whose IMU states this batch creates
        self.new_imu_params: dict[str, ImuParams] = {}
        self._aux: list[FactorRecord] = []

    # validation ------------------------------------------------------------------------------------
    def validate(self) -> None:
        batch_ids: dict[str, FactorRecord] = {}
        next_index = len(self.s._records)
        for n, spec in enumerate(self.specs):
            where = f"factors[{n}]"
            previous = self._previous(spec, batch_ids, where)
            if previous is not None:
                self.slots.append((previous, True))
                continue
            record = FactorRecord(next_index + len(self.new_records), spec, 0, "applied", "")
            self._validate_one(spec, record, where)
            self.new_records.append(record)
            self.slots.append(record)
            for aux in self._aux:  # an imu factor's priors on the states it creates, right after it
                aux.index = next_index + len(self.new_records)
                self.new_records.append(aux)
            self._aux = []
            if spec.id is not None:
                batch_ids[spec.id] = record

    def _previous(self, spec: Spec, batch_ids: dict[str, FactorRecord], where: str) -> FactorRecord | None:
        if spec.id is None:
            return None
        previous = self.s._by_id.get(spec.id) or batch_ids.get(spec.id)
        if previous is not None and previous.spec.content() != spec.content():
            raise ConflictError(
                f"factor id {spec.id!r} was already used for a different factor (a retry must resend the same "
                "content; use a new id for a new factor)", field=f"{where}.id")
        return previous

    def _key(self, text: str, field: str) -> tuple[PoseKey, int]:
        memo = self.s._key_memo.get(text)
        if memo is None:
            # Specs validated every key against KEY_PATTERN already; splitting is enough (and 10x cheaper).
            robot, _, index = text.rpartition("/")
            key = PoseKey(robot, int(index))
            memo = (key, self.s.codec.pose(key))
            if len(self.s._key_memo) < 1_000_000:
                self.s._key_memo[text] = memo
        return memo

    def _exists(self, gkey: int) -> bool:
        return gkey in self.s._known or gkey in self.new_keys

    def _current(self, gkey: int) -> gtsam.Pose3:
        if gkey in self.initial:
            return self.initial[gkey]
        for state in self.s._robots.values():
            if state.latest_key == gkey and state.fresh:
                return state.latest_pose
        return self.s.pose_estimate(gkey)

    def _create(self, key: PoseKey, gkey: int, value: gtsam.Pose3) -> None:
        self.new_keys[gkey] = key
        self.initial[gkey] = value
        self.created.append(key)

    def describe(self, spec: Spec, record: FactorRecord) -> None:
        """The GTSAM factor (or candidate) of a spec already known to be valid, for restoring a session."""
        if isinstance(spec, PriorFactor):
            record.gtsam_factor = gtsam.PriorFactorPose3(self._key(spec.key, "key")[1], spec.T_world_body,
                                                         spec.noise_model)
        elif isinstance(spec, PositionFactor):
            record.gtsam_factor = gtsam.GPSFactor(self._key(spec.key, "key")[1],
                                                  np.asarray(spec.position, dtype=float), spec.noise_model)
        elif isinstance(spec, ImuFactor):
            self._describe_imu(spec, record)
        else:
            ga, gb = self._key(spec.from_, "from")[1], self._key(spec.to, "to")[1]
            if isinstance(spec, LoopClosureFactor):
                record.candidate = Candidate(record.index, spec, ga, gb, spec.T_from_to, spec.noise_model)
            else:
                record.gtsam_factor = gtsam.BetweenFactorPose3(ga, gb, spec.T_from_to, spec.noise_model)

    def _validate_one(self, spec: Spec, record: FactorRecord, where: str) -> None:
        if isinstance(spec, ImuFactor):
            self._validate_imu(spec, record, where)
        elif isinstance(spec, PriorFactor):
            key, gkey = self._key(spec.key, f"{where}.key")
            if not self._exists(gkey):
                self._create(key, gkey, spec.T_world_body)
            record.gtsam_factor = gtsam.PriorFactorPose3(gkey, spec.T_world_body, spec.noise_model)
            self._touch(key)
        elif isinstance(spec, PositionFactor):
            key, gkey = self._key(spec.key, f"{where}.key")
            self._require(gkey, key, f"{where}.key", "a position fix")
            record.gtsam_factor = gtsam.GPSFactor(gkey, np.asarray(spec.position, dtype=float), spec.noise_model)
            self._touch(key)
        else:
            self._validate_relative(spec, record, where)
        self._take_stamps(spec, where)

    def _validate_relative(self, spec: BetweenFactor | LoopClosureFactor, record: FactorRecord, where: str) -> None:
        key_a, ga = self._key(spec.from_, f"{where}.from")
        key_b, gb = self._key(spec.to, f"{where}.to")
        if isinstance(spec, LoopClosureFactor):
            self._require(ga, key_a, f"{where}.from", "a loop closure")
            self._require(gb, key_b, f"{where}.to", "a loop closure")
            record.candidate = Candidate(record.index, spec, ga, gb, spec.T_from_to, spec.noise_model)
            self.candidates.append(record.candidate)
        else:
            has_a, has_b = self._exists(ga), self._exists(gb)
            if not has_a and not has_b:
                raise NotAnchoredError(
                    f"neither {key_a} nor {key_b} exists: a robot's first pose must be anchored by a prior or "
                    "connected by a between factor to an existing pose", field=f"{where}.from")
            if not has_b:
                self._create(key_b, gb, self._current(ga).compose(spec.T_from_to))
            elif not has_a:
                self._create(key_a, ga, self._current(gb).compose(spec.T_from_to.inverse()))
            record.gtsam_factor = gtsam.BetweenFactorPose3(ga, gb, spec.T_from_to, spec.noise_model)
        self._touch(key_a)
        self._touch(key_b)

    # imu ---------------------------------------------------------------------------------------------
    def _has_imu(self, gkey: int) -> bool:
        return gkey in self.s._imu_keys or gkey in self.new_imu_keys

    def _robot_imu_params(self, robot: str, spec: ImuFactor, where: str) -> ImuParams:
        known = self.new_imu_params.get(robot) or self.s._imu_params.get(robot)
        if spec.params is None:
            if known is None:
                raise InputError(f"robot {robot!r} has no IMU parameters yet: its first imu factor must carry "
                                 "params", field=f"{where}.params")
            return known
        if known is None:
            self.new_imu_params[robot] = spec.params
            return spec.params
        if known.model_dump() != spec.params.model_dump():
            raise InputError(f"robot {robot!r} already has IMU parameters and they differ from these; they are sent "
                             "once per robot (omit params or repeat them unchanged)", field=f"{where}.params")
        return known

    def _imu_stamp(self, gkey: int, given: float | None) -> float | None:
        if given is not None:
            return given
        known = self.s._stamps.get(gkey)
        return self.new_stamps.get(gkey) if known is None else known

    def _preintegration(self, spec: ImuFactor, params: ImuParams, ga: int, gb: int,
                        where: str) -> gtsam.PreintegratedCombinedMeasurements:
        t0, t1 = self._imu_stamp(ga, spec.from_stamp), self._imu_stamp(gb, spec.to_stamp)
        if spec.preintegrated is not None:
            if t0 is not None and t1 is not None and abs((t1 - t0) - spec.preintegrated.delta_t) > 1e-6:
                raise InputError(f"preintegrated.delta_t is {spec.preintegrated.delta_t!r} but the keyframe stamps "
                                 f"are {t1 - t0!r} s apart", field=f"{where}.preintegrated.delta_t")
            return imu.from_summary(params, spec.preintegrated)
        for stamp, name, text in ((t0, "from_stamp", spec.from_), (t1, "to_stamp", spec.to)):
            if stamp is None:
                raise InputError(f"raw imu samples need the stamp of {text}: send {name} (or the pose's stamp on an "
                                 "earlier factor)", field=f"{where}.{name}")
        if not t1 > t0:
            raise InputError(f"to's stamp {t1!r} must be later than from's stamp {t0!r}", field=f"{where}.to_stamp")
        acc, gyro, dt = imu.resample(np.asarray(spec.samples, dtype=float), t0, t1, params, f"{where}.samples")
        return imu.preintegrate(params, acc, gyro, dt)

    def _validate_imu(self, spec: ImuFactor, record: FactorRecord, where: str) -> None:
        s, codec = self.s, self.s.codec
        key_a, ga = self._key(spec.from_, f"{where}.from")
        key_b, gb = self._key(spec.to, f"{where}.to")
        if key_a.robot != key_b.robot:
            raise InputError(f"an imu factor links two keyframes of one robot, not {key_a} and {key_b}",
                             field=f"{where}.to")
        self._require(ga, key_a, f"{where}.from", "an imu factor")
        params = self._robot_imu_params(key_a.robot, spec, where)
        pim = self._preintegration(spec, params, ga, gb, where)
        va, ba, vb, bb = codec.velocity(key_a), codec.bias(key_a), codec.velocity(key_b), codec.bias(key_b)
        if not self._has_imu(ga):
            self.initial_imu[va] = np.asarray(spec.from_velocity or [0.0, 0.0, 0.0], dtype=float)
            self.initial_imu[ba] = imu.initial_bias(params)
            self.new_imu_keys[ga] = key_a
            for role in ("velocity_prior", "bias_prior"):
                aux = FactorRecord(-1, spec, 0, "applied", "", role=role)
                self._describe_imu(spec, aux, params)
                self._aux.append(aux)
        elif spec.from_velocity is not None:
            raise InputError(f"from_velocity is the prior of a velocity state this factor creates, but {key_a} has "
                             "one already", field=f"{where}.from_velocity")
        velocity_a = self.initial_imu.get(va)
        if velocity_a is None:
            velocity_a = s._isam.calculateEstimatePoint3(va)
        bias_a = self.initial_imu.get(ba)
        if bias_a is None:
            bias_a = s._isam.calculateEstimateConstantBias(ba)
        predicted = pim.predict(gtsam.NavState(self._current(ga), velocity_a), bias_a)
        if not self._exists(gb):
            self._create(key_b, gb, predicted.pose())
        if not self._has_imu(gb):
            self.initial_imu[vb] = np.asarray(predicted.velocity(), dtype=float)
            self.initial_imu[bb] = bias_a
            self.new_imu_keys[gb] = key_b
        record.gtsam_factor = gtsam.CombinedImuFactor(ga, va, gb, vb, ba, bb, pim)
        self._touch(key_a)

    def _describe_imu(self, spec: ImuFactor, record: FactorRecord, params: ImuParams | None = None) -> None:
        key_a, ga = self._key(spec.from_, "from")
        params = params or self.s._imu_params[key_a.robot]
        codec = self.s.codec
        if record.role == "velocity_prior":
            sigma = spec.from_velocity_sigma or params.velocity_prior_sigma
            record.gtsam_factor = gtsam.PriorFactorPoint3(
                codec.velocity(key_a), np.asarray(spec.from_velocity or [0.0, 0.0, 0.0], dtype=float),
                gtsam.noiseModel.Isotropic.Sigma(3, sigma))
        elif record.role == "bias_prior":
            record.gtsam_factor = gtsam.PriorFactorConstantBias(codec.bias(key_a), imu.initial_bias(params),
                                                                imu.bias_prior_noise(params))
        else:
            key_b, gb = self._key(spec.to, "to")
            pim = self._preintegration(spec, params, ga, gb, "factor")
            record.gtsam_factor = gtsam.CombinedImuFactor(ga, codec.velocity(key_a), gb, codec.velocity(key_b),
                                                          codec.bias(key_a), codec.bias(key_b), pim)

    def _require(self, gkey: int, key: PoseKey, field: str, what: str) -> None:
        if not self._exists(gkey):
            raise UnknownKeyError(
                f"{what} needs existing poses: {key} neither exists nor is created earlier in this batch",
                field=field)

    def _touch(self, key: PoseKey) -> None:
        self.touched_robots[key.robot] = None

    def _take_stamps(self, spec: Spec, where: str) -> None:
        for text, stamp in spec.stamps().items():
            gkey = self.s.codec.pose(PoseKey.parse(text))
            known = self.s._stamps.get(gkey, self.new_stamps.get(gkey))
            if known is not None and known != stamp:
                raise InputError(f"pose {text} already has stamp {known!r}, this factor says {stamp!r}",
                                 field=f"{where}.stamp")
            self.new_stamps[gkey] = stamp

    # building --------------------------------------------------------------------------------------
    def build(self, batch: int, decisions: list[Decision]) -> Update:
        by_index = {d.candidate.index: d for d in decisions}
        factors = gtsam.NonlinearFactorGraph()
        entering: list[FactorRecord] = []
        for record in self.new_records:
            record.batch = batch
            decision = by_index.get(record.index)
            if decision is not None:
                record.status, record.reason = decision.status.value, decision.reason
                if decision.status is not Status.ACCEPTED:
                    continue
                record.kernel = decision.kernel
                record.gtsam_factor = closure_factor(record.candidate, decision.kernel)
            factors.add(record.gtsam_factor)
            entering.append(record)
        values = gtsam.Values()
        for gkey, pose in self.initial.items():
            values.insert(gkey, pose)
        for gkey, value in self.initial_imu.items():
            values.insert(gkey, value)
        return Update(factors, values, entering)

    def results(self) -> list[FactorResult]:
        out = []
        for slot in self.slots:
            if isinstance(slot, tuple):
                out.append(slot[0].result(duplicate=True))
            else:
                out.append(slot.result())
        return out
