"""The session (``backend/session.py``): atomic batches, idempotent ids, retraction, refinement, GTSAM failures."""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np
import pytest
from pydantic import TypeAdapter

from backend.conventions import PoseKey, pose_to_t_q
from backend.errors import (
    ConflictError,
    InputError,
    NotAnchoredError,
    NotFoundError,
    OptimizationError,
    UnknownKeyError,
)
from backend.factors.specs import FactorSpec
from backend.session import Session, SessionConfig
from backend.verification import Candidate, Decision, SessionView, Status, Verifier

ADAPTER = TypeAdapter(FactorSpec)


# --- helpers --------------------------------------------------------------------------------------------------


def wire(pose: gtsam.Pose3) -> dict:
    t, q = pose_to_t_q(pose)
    return {"t": t, "q_wxyz": q}


IDENTITY = gtsam.Pose3()


def prior(key: str, pose: gtsam.Pose3 = IDENTITY, sigma: float = 1e-3, **extra):
    return ADAPTER.validate_python({"type": "prior", "key": key, "pose": wire(pose), "sigmas": [sigma] * 6,
                                    **extra})


def between(a: str, b: str, T: gtsam.Pose3, sigma: float = 0.05, **extra):
    return ADAPTER.validate_python({"type": "between", "from": a, "to": b, "measured": wire(T),
                                    "sigmas": [sigma] * 6, **extra})


def loop(a: str, b: str, T: gtsam.Pose3, sigma: float = 0.05, **extra):
    return ADAPTER.validate_python({"type": "loop_closure", "from": a, "to": b, "measured": wire(T),
                                    "sigmas": [sigma] * 6, **extra})


def odometry(seed: int, n: int) -> list[gtsam.Pose3]:
    rng = np.random.default_rng(seed)
    steps = []
    for _ in range(n):
        xi = np.concatenate([rng.normal(scale=0.15, size=3), [1.0, 0.0, 0.0] + rng.normal(scale=0.1, size=3)])
        steps.append(gtsam.Pose3.Expmap(xi))
    return steps


def chain(start: gtsam.Pose3, steps: Sequence[gtsam.Pose3]) -> list[gtsam.Pose3]:
    poses = [start]
    for T in steps:
        poses.append(poses[-1].compose(T))
    return poses


START = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, -0.1, 0.05), np.array([2.0, -1.0, 0.5]))


def odometry_session(n: int = 5, seed: int = 1, config: SessionConfig | None = None,
                     ids: bool = True) -> tuple[Session, list[gtsam.Pose3]]:
    """Robot ``a``: a prior on a/0 at START and ``n`` betweens (ids ``odo1..odon``)."""
    s = Session(config=config)
    s.apply([prior("a/0", START, id="p0" if ids else None)])
    steps = odometry(seed, n)
    for i, T in enumerate(steps, start=1):
        s.apply([between(f"a/{i - 1}", f"a/{i}", T, **({"id": f"odo{i}"} if ids else {}))])
    return s, chain(START, steps)


def snapshot(s: Session) -> dict:
    """Everything observable about a session, exactly (no tolerances)."""
    est = s.estimate()
    trajectories = {}
    for robot in s.robots:
        indices, matrices, stamps = s.trajectory(robot)
        trajectories[robot] = (list(indices), matrices.tobytes(), list(stamps))
    return {
        "num_poses": s.num_poses,
        "num_factors": s.num_factors,
        "robots": list(s.robots),
        "records": [(r.index, r.spec.id, r.spec.type, r.status, r.reason, r.batch, r.slot) for r in s.records],
        "decisions": [(d.index, d.id, d.status, d.reason, d.batch) for d in s.decisions],
        "values": {k: est.atPose3(k).matrix().tobytes() for k in est.keys()},
        "trajectories": trajectories,
        "latest": {r: (s.latest_pose(r)[0], s.latest_pose(r)[1].matrix().tobytes()) for r in s.robots},
        "factorization": s.factorization,
        "version": s.version,
    }


def assert_same_estimate(a: Session, b: Session, tol: float) -> None:
    ea, eb = a.estimate(), b.estimate()
    assert set(ea.keys()) == set(eb.keys())
    for k in ea.keys():
        assert ea.atPose3(k).equals(eb.atPose3(k), tol), gtsam.Symbol(k)


def pose_of(s: Session, key: str) -> gtsam.Pose3:
    return s.pose(PoseKey.parse(key))


# --- building graphs ------------------------------------------------------------------------------------------


def test_latest_pose_is_the_composed_odometry_after_every_batch():
    s = Session()
    result = s.apply([prior("a/0", START)])
    assert result.created == [PoseKey("a", 0)]
    assert result.latest["a"][1].equals(START, 1e-9)
    expected = START
    for i, T in enumerate(odometry(2, 12), start=1):
        expected = expected.compose(T)
        result = s.apply([between(f"a/{i - 1}", f"a/{i}", T)])
        assert result.created == [PoseKey("a", i)]
        key, pose = s.latest_pose("a")
        assert key == PoseKey("a", i)
        assert pose.equals(expected, 1e-9)
        assert result.latest["a"][0] == key and result.latest["a"][1].equals(expected, 1e-9)
        assert s.num_poses == i + 1 and s.num_factors == i + 1
    indices, matrices, _ = s.trajectory("a")
    assert indices == list(range(13))
    np.testing.assert_allclose(matrices[-1], expected.matrix(), atol=1e-9)


def test_several_factors_in_one_batch_chain_their_initial_values():
    steps = odometry(3, 4)
    s = Session()
    batch = [prior("a/0", START)] + [between(f"a/{i}", f"a/{i + 1}", T) for i, T in enumerate(steps)]
    result = s.apply(batch)
    assert [r.index for r in result.factors] == list(range(5))
    assert result.created == [PoseKey("a", i) for i in range(5)]
    for i, pose in enumerate(chain(START, steps)):
        assert pose_of(s, f"a/{i}").equals(pose, 1e-9)


def test_new_poses_start_at_the_composed_odometry():
    # iSAM2 solves a lone chain of betweens exactly from any initial value; a consistent position fix on each
    # new pose makes only the right initial values give the exact answer in one step.
    steps = odometry(6, 4)
    poses = chain(START, steps)
    s = Session()
    s.apply([prior("a/0", START)])
    for i, T in enumerate(steps, start=1):
        fix = ADAPTER.validate_python({"type": "position", "key": f"a/{i}",
                                       "position": poses[i].translation().tolist(), "sigmas": [0.01] * 3})
        s.apply([between(f"a/{i - 1}", f"a/{i}", T), fix])
        assert s.latest_pose("a")[1].equals(poses[i], 1e-9)


def test_between_pointing_backwards_creates_from_from_to():
    s = Session()
    s.apply([prior("a/0", START)])
    T = gtsam.Pose3(gtsam.Rot3.Rz(0.7), np.array([1.0, 2.0, -0.5]))
    result = s.apply([between("a/1", "a/0", T)])  # T_a1_a0: a/1 is new
    assert result.created == [PoseKey("a", 1)]
    expected = START.compose(T.inverse())
    assert pose_of(s, "a/1").equals(expected, 1e-9)
    assert pose_of(s, "a/1").between(pose_of(s, "a/0")).equals(T, 1e-9)
    # One step of iSAM2 solves a lone between exactly from any initial value; with a second factor on the new
    # pose (a consistent position fix) only the right initial value gives the exact answer at once.
    a2 = START.compose(T.inverse()).compose(T.inverse())
    fix = ADAPTER.validate_python({"type": "position", "key": "a/2", "position": a2.translation().tolist(),
                                   "sigmas": [0.01] * 3})
    s.apply([between("a/2", "a/1", T), fix])
    assert pose_of(s, "a/2").equals(a2, 1e-9)


def test_two_robots_joined_by_a_between():
    s, a_poses = odometry_session(4, seed=4)
    link = gtsam.Pose3(gtsam.Rot3.Rx(0.4), np.array([0.0, 3.0, 0.0]))
    result = s.apply([between("a/3", "b/0", link, id="link")])
    assert result.created == [PoseKey("b", 0)]
    steps = odometry(5, 3)
    for i, T in enumerate(steps, start=1):
        s.apply([between(f"b/{i - 1}", f"b/{i}", T)])
    assert s.robots == ["a", "b"]
    b_expected = chain(a_poses[3].compose(link), steps)
    indices, matrices, _ = s.trajectory("b")
    assert indices == [0, 1, 2, 3]
    for m, pose in zip(matrices, b_expected, strict=True):
        np.testing.assert_allclose(m, pose.matrix(), atol=1e-9)
    key, latest = s.latest_pose("b")
    assert key == PoseKey("b", 3) and latest.equals(b_expected[-1], 1e-9)
    # a is untouched by b's odometry.
    assert s.latest_pose("a")[1].equals(a_poses[-1], 1e-9)
    assert s.num_poses == 5 + 4


def test_a_second_robot_with_its_own_prior():
    s, _ = odometry_session(2)
    other = gtsam.Pose3(gtsam.Rot3.Rz(-1.0), np.array([10.0, 0.0, 0.0]))
    s.apply([prior("b/7", other), between("b/7", "b/8", gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0, 0])))])
    assert s.latest_pose("b")[0] == PoseKey("b", 8)
    assert pose_of(s, "b/8").equals(other.compose(gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0, 0]))), 1e-9)
    with pytest.raises(NotFoundError):
        s.latest_pose("c")
    with pytest.raises(NotFoundError):
        s.pose(PoseKey("b", 9))


def test_trajectory_is_in_index_order_when_a_batch_creates_out_of_order():
    s = Session()
    step = gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0.0, 0.0]))
    s.apply([prior("a/0"), between("a/0", "a/3", step.compose(step).compose(step)), between("a/0", "a/1", step),
             between("a/1", "a/2", step)])
    indices, matrices, _ = s.trajectory("a")
    assert indices == [0, 1, 2, 3]
    np.testing.assert_allclose(matrices[:, 0, 3], [0.0, 1.0, 2.0, 3.0], atol=1e-9)


# --- rejected batches leave the session unchanged -------------------------------------------------------------

STEP = gtsam.Pose3(gtsam.Rot3.Rz(0.1), np.array([1.0, 0.0, 0.0]))


def _rejections():
    return {
        "unknown key in a loop closure": (
            lambda: [between("a/5", "a/6", STEP, id="new1"), loop("a/6", "zz/0", STEP)],
            UnknownKeyError, "factors[1].to"),
        "loop closure to a pose created later": (
            lambda: [loop("a/5", "a/6", STEP), between("a/5", "a/6", STEP)], UnknownKeyError, "factors[0].to"),
        "non-anchored new robot": (
            lambda: [between("a/5", "a/6", STEP), between("b/0", "b/1", STEP)], NotAnchoredError, "factors[1].from"),
        "conflicting id": (
            lambda: [between("a/5", "a/6", STEP, id="new1"), between("a/0", "a/1", STEP, id="odo1")],
            ConflictError, "factors[1].id"),
        "conflicting id inside the batch": (
            lambda: [between("a/5", "a/6", STEP, id="dup"), between("a/6", "a/7", STEP, id="dup")],
            ConflictError, "factors[1].id"),
        "conflicting stamp": (
            lambda: [between("a/5", "a/6", STEP, to_stamp=7.0), between("a/6", "a/7", STEP, from_stamp=8.0)],
            InputError, "factors[1].stamp"),
        "position fix on an unknown pose": (
            lambda: [between("a/5", "a/6", STEP),
                     ADAPTER.validate_python({"type": "position", "key": "a/9", "position": [0, 0, 0],
                                              "sigmas": [1, 1, 1]})],
            UnknownKeyError, "factors[1].key"),
        "imu factor without keyframe stamps": (
            lambda: [between("a/5", "a/6", STEP),
                     ADAPTER.validate_python({"type": "imu", "from": "a/5", "to": "a/6", "params": {},
                                              "samples": [[0, 0, 0, 9.81, 0, 0, 0], [0.01, 0, 0, 9.81, 0, 0, 0]]})],
            InputError, "factors[1].from_stamp"),
    }


@pytest.mark.parametrize("case", list(_rejections()))
def test_a_rejected_batch_leaves_the_session_exactly_as_before(case):
    make_batch, error, field = _rejections()[case]
    s, _ = odometry_session(5)
    s.apply([loop("a/5", "a/0", gtsam.Pose3(), id="lc")])
    before = snapshot(s)
    with pytest.raises(error) as err:
        s.apply(make_batch())
    assert type(err.value) is error
    assert err.value.field == field
    assert snapshot(s) == before
    # The session still takes batches, and factor indices continue where they were.
    n = len(s.records)
    result = s.apply([between("a/5", "a/6", STEP, id="new1")])
    assert result.factors[0].index == n and not result.factors[0].duplicate
    assert s.num_poses == before["num_poses"] + 1
    assert s.latest_pose("a")[0] == PoseKey("a", 6)


# --- idempotent ids -------------------------------------------------------------------------------------------


def test_resending_a_batch_is_a_no_op_returning_the_original_results():
    s, _ = odometry_session(3)
    batch = [between("a/3", "a/4", STEP, id="b4"), loop("a/4", "a/0", gtsam.Pose3(), id="lc4")]
    first = s.apply(batch)
    before = snapshot(s)
    again = s.apply([between("a/3", "a/4", STEP, id="b4"), loop("a/4", "a/0", gtsam.Pose3(), id="lc4")])
    assert [r.duplicate for r in again.factors] == [True, True]
    assert [r.index for r in again.factors] == [r.index for r in first.factors]
    assert [(r.id, r.type, r.status, r.reason) for r in again.factors] == \
        [(r.id, r.type, r.status, r.reason) for r in first.factors]
    assert again.created == []
    assert snapshot(s) == before


def test_a_batch_mixing_a_duplicate_and_a_new_factor():
    s, _ = odometry_session(3)
    result = s.apply([between("a/2", "a/3", odometry(1, 3)[2], id="odo3"), between("a/3", "a/4", STEP, id="b4")])
    assert [r.duplicate for r in result.factors] == [True, False]
    assert result.factors[0].index == 3  # p0, odo1, odo2, odo3
    assert result.created == [PoseKey("a", 4)]
    assert s.num_factors == 5


def test_same_id_twice_in_one_batch_with_the_same_content():
    s = Session()
    result = s.apply([prior("a/0", id="p"), prior("a/0", id="p")])
    assert [r.duplicate for r in result.factors] == [False, True]
    assert result.factors[0].index == result.factors[1].index == 0
    assert s.num_factors == 1


def test_same_id_with_different_content_is_a_conflict():
    s, _ = odometry_session(2)
    before = snapshot(s)
    different = odometry(1, 2)[1].compose(gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 1e-6])))
    with pytest.raises(ConflictError):
        s.apply([between("a/1", "a/2", different, id="odo2")])
    with pytest.raises(ConflictError):
        s.apply([between("a/1", "a/2", odometry(1, 2)[1], sigma=0.06, id="odo2")])
    assert snapshot(s) == before


# --- stamps ---------------------------------------------------------------------------------------------------


def test_stamps_are_recorded_and_conflicts_rejected():
    s = Session()
    s.apply([prior("a/0", stamp=100.0)])
    s.apply([between("a/0", "a/1", STEP, from_stamp=100.0, to_stamp=100.5)])
    s.apply([between("a/1", "a/2", STEP)])
    assert s.stamp(PoseKey("a", 0)) == 100.0
    assert s.stamp(PoseKey("a", 1)) == 100.5
    assert s.stamp(PoseKey("a", 2)) is None
    assert s.trajectory("a")[2] == [100.0, 100.5, None]
    before = snapshot(s)
    with pytest.raises(InputError) as err:
        s.apply([between("a/1", "a/3", STEP, from_stamp=101.0)])
    assert err.value.field == "factors[0].stamp"
    with pytest.raises(InputError):
        s.apply([prior("a/0", stamp=99.0)])
    assert snapshot(s) == before
    # Repeating a known stamp, or stamping an unstamped pose later, is fine.
    s.apply([between("a/2", "a/3", STEP, from_stamp=102.0, to_stamp=103.0), prior("a/0", stamp=100.0)])
    assert s.stamp(PoseKey("a", 2)) == 102.0 and s.stamp(PoseKey("a", 3)) == 103.0


# --- reads ----------------------------------------------------------------------------------------------------


def test_marginal_covariance_is_spd_and_tiny_under_a_tight_prior():
    s, _ = odometry_session(3)
    cov0 = s.marginal_covariance(PoseKey("a", 0))
    assert cov0.shape == (6, 6)
    np.testing.assert_allclose(cov0, cov0.T, atol=1e-15)
    eig = np.linalg.eigvalsh(cov0)
    assert np.all(eig > 0)
    np.testing.assert_allclose(np.diag(cov0), 1e-6, rtol=1e-3)  # the prior's sigma 1e-3, squared
    cov3 = s.marginal_covariance(PoseKey("a", 3))
    assert np.all(np.linalg.eigvalsh(cov3) > 0)
    # Uncertainty grows along the chain: three 0.05 sigma steps dominate the prior.
    assert np.min(np.diag(cov3)) > 3 * 0.05**2 * 0.99
    with pytest.raises(NotFoundError):
        s.marginal_covariance(PoseKey("a", 4))


# --- loop closures, retraction --------------------------------------------------------------------------------

LOOP_T = gtsam.Pose3(gtsam.Rot3.Rz(0.03), np.array([0.05, -0.04, 0.02]))


def test_default_verifier_accepts_behind_cauchy():
    s, _ = odometry_session(5)
    result = s.apply([loop("a/5", "a/0", LOOP_T, id="lc", source="test", score=0.5)])
    r = result.factors[0]
    assert r.type == "loop_closure" and r.status == "accepted"
    assert "cauchy" in r.reason.lower()
    d = s.decisions[-1]
    assert (d.id, d.from_, d.to, d.source, d.score, d.status) == ("lc", "a/5", "a/0", "test", 0.5, "accepted")
    assert "cauchy" in d.reason.lower()
    record = s.records[r.index]
    assert record.active and record.kernel.name == "cauchy"
    assert isinstance(record.gtsam_factor.noiseModel(), gtsam.noiseModel.Robust)
    # A client's kernel is honoured.
    result = s.apply([loop("a/4", "a/1", LOOP_T, kernel={"name": "huber", "parameter": 2.0})])
    assert "huber" in result.factors[0].reason.lower()
    assert s.records[result.factors[0].index].kernel.parameter == 2.0


def test_retracting_a_loop_closure_restores_the_estimate():
    reference, _ = odometry_session(5)
    s, _ = odometry_session(5)
    result = s.apply([loop("a/5", "a/0", LOOP_T, id="lc")])
    assert s.num_factors == reference.num_factors + 1
    moved = max(np.linalg.norm(pose_of(s, f"a/{i}").localCoordinates(pose_of(reference, f"a/{i}")))
                for i in range(6))
    assert moved > 1e-3  # the closure pulled the trajectory
    out = s.retract("lc")
    assert out.status == "retracted" and out.index == result.factors[0].index
    assert s.num_factors == reference.num_factors
    assert not s.records[out.index].active
    assert_same_estimate(s, reference, 1e-6)
    assert [(d.id, d.status) for d in s.decisions] == [("lc", "accepted"), ("lc", "retracted")]
    # Retracting again is a no-op; an unknown id is not found.
    again = s.retract("lc")
    assert again.duplicate and again.status == "retracted"
    with pytest.raises(NotFoundError):
        s.retract("nope")
    # The session keeps working after the removal.
    s.apply([between("a/5", "a/6", STEP)])
    reference.apply([between("a/5", "a/6", STEP)])
    assert_same_estimate(s, reference, 1e-6)


def test_retracting_the_only_between_to_a_pose_is_refused():
    s, _ = odometry_session(4)
    before = snapshot(s)
    with pytest.raises(ConflictError) as err:
        s.retract("odo4")
    assert "a/4" in str(err.value)
    with pytest.raises(ConflictError):
        s.retract("odo2")  # would orphan a/2..a/4
    with pytest.raises(ConflictError):
        s.retract("p0")  # the only prior
    assert snapshot(s) == before


def test_retracting_a_redundant_between_is_allowed():
    s, poses = odometry_session(3)
    # A second between a/0 -> a/3 (both exist: a plain factor, no verifier).
    s.apply([between("a/0", "a/3", poses[0].between(poses[3]), id="shortcut")])
    assert s.decisions == []
    out = s.retract("odo2")
    assert out.status == "retracted"
    assert s.num_factors == 4
    with pytest.raises(ConflictError):
        s.retract("odo1")  # a/1 now hangs on it alone


# --- refinement -----------------------------------------------------------------------------------------------


def _loopy_session() -> Session:
    s, _ = odometry_session(8, seed=7)
    big = gtsam.Pose3(gtsam.Rot3.Ypr(0.6, 0.3, -0.2), np.array([1.5, -1.0, 0.8]))
    s.apply([loop("a/8", "a/0", big, kernel={"name": "none"}, id="lc1"),
             loop("a/6", "a/2", big.inverse(), kernel={"name": "none"}, id="lc2")])
    return s


def test_refine_lowers_the_error_and_installs():
    s = _loopy_session()
    before = s.error()
    checkpoint = s.checkpoint_id
    result = s.refine()
    assert result.installed
    assert result.final_error <= result.initial_error
    assert result.initial_error == pytest.approx(before, rel=1e-9)
    after = s.error()
    assert after <= before + 1e-9
    assert after == pytest.approx(result.final_error, rel=1e-6, abs=1e-9)
    assert s.checkpoint_id == checkpoint + 1
    # The installed estimate is a local minimum of the graph: LM from it does not move.
    lm = gtsam.LevenbergMarquardtOptimizer(s.graph(), s.estimate(), gtsam.LevenbergMarquardtParams()).optimize()
    assert s.graph().error(lm) == pytest.approx(after, rel=1e-6)
    # Still a working session: new batches, retraction of a checkpointed closure.
    s.apply([between("a/8", "a/9", STEP)])
    s.retract("lc1")
    assert s.num_factors == 1 + 8 + 1 + 1


def test_refine_on_a_converged_session_keeps_the_error():
    s, _ = odometry_session(3)
    before = s.error()
    result = s.refine()
    assert result.final_error <= result.initial_error + 1e-12
    assert s.error() <= before + 1e-12


# --- GTSAM failures -------------------------------------------------------------------------------------------
#
# GTSAM throws RuntimeError on an indeterminate system. The fakes below make ``Session._isam_update`` throw the
# way iSAM2 does on such a system, for updates that carry a chosen factor, so the recovery path is exercised
# deterministically: "under Cholesky only" (a system QR survives) and "always" (nothing solves it).
# Recovery may re-seed iSAM2 (and solve the graph) rather than replay it bit for bit, so estimates are compared
# to a session that never failed within a tolerance; everything else must be identical.

def _near(poses: Sequence[gtsam.Pose3], a: int, b: int, seed: int) -> gtsam.Pose3:
    """A loop-closure measurement T_a_b close to the truth (1-2 cm / 10 mrad off)."""
    noise = gtsam.Pose3.Expmap(np.random.default_rng(seed).normal(scale=0.01, size=6))
    return poses[a].between(poses[b]).compose(noise)


def _failure_session(config: SessionConfig | None = None) -> tuple[Session, list[gtsam.Pose3]]:
    s, poses = odometry_session(5, config=config)
    s.apply([loop("a/5", "a/1", _near(poses, 5, 1, 40), id="lc")])
    return s, poses + [poses[5].compose(STEP)]


def _failing_batch(poses: Sequence[gtsam.Pose3]) -> list:
    return [between("a/5", "a/6", STEP, id="b6"), loop("a/6", "a/0", _near(poses, 6, 0, 41), id="lc6")]


def _reference(with_batch: bool) -> Session:
    s, poses = _failure_session()
    if with_batch:
        s.apply(_failing_batch(poses))
    return s


def _observable(s: Session) -> dict:
    """``snapshot`` without iSAM2 internals (factor slots) and with poses left to a tolerance."""
    est = s.estimate()
    return {
        "num_poses": s.num_poses,
        "num_factors": s.num_factors,
        "robots": list(s.robots),
        "records": [(r.index, r.spec.id, r.spec.type, r.status, r.reason, r.batch, r.active) for r in s.records],
        "decisions": [(d.index, d.id, d.status, d.reason, d.batch) for d in s.decisions],
        "keys": sorted(est.keys()),
        "trajectories": {r: (list(s.trajectory(r)[0]), list(s.trajectory(r)[2])) for r in s.robots},
        "graph_size": s.graph().size(),
    }


def _assert_restored(s: Session, before: dict, before_values: gtsam.Values) -> None:
    """The same factors, poses and records as before; the estimate the same up to a re-solve, no worse a fit."""
    assert _observable(s) == before
    est = s.estimate()
    for k in before_values.keys():
        assert est.atPose3(k).equals(before_values.atPose3(k), 1e-3), gtsam.Symbol(k)
    assert s.error() <= s.graph().error(before_values) * (1 + 1e-6) + 1e-12


def _assert_as_good_as(s: Session, reference: Session) -> None:
    """Same poses as a session that never failed (up to the last iSAM2 step) and no worse a fit."""
    assert_same_estimate(s, reference, 1e-3)
    assert s.error() <= reference.error() * (1 + 1e-6) + 1e-12


def _failing(monkeypatch, s: Session, factor_id: str, only_cholesky: bool) -> list[str]:
    """Make every iSAM2 update that carries factor ``factor_id`` throw (under Cholesky only, if asked)."""
    original = s._isam_update
    failures: list[str] = []

    def update(u, *args):
        factorization = s._isam.params().getFactorization()
        carries = any(r.spec.id == factor_id for r in u.added)
        if carries and (factorization == "CHOLESKY" or not only_cholesky):
            failures.append(factorization)
            raise RuntimeError("Indeterminate linear system detected while working near variable x6")
        return original(u, *args)

    monkeypatch.setattr(s, "_isam_update", update)
    return failures


def test_cholesky_failure_with_fallback_switches_to_qr(monkeypatch):
    s, poses = _failure_session()
    assert s.factorization == "CHOLESKY"
    failures = _failing(monkeypatch, s, "b6", only_cholesky=True)
    result = s.apply(_failing_batch(poses))
    assert failures and set(failures) == {"CHOLESKY"}
    assert s.factorization == "QR"
    assert [r.status for r in result.factors] == ["applied", "accepted"]
    assert result.created == [PoseKey("a", 6)]
    reference = _reference(with_batch=True)
    assert _observable(s)["records"] == _observable(reference)["records"]
    assert s.num_factors == reference.num_factors == s.graph().size()
    _assert_as_good_as(s, reference)
    # QR keeps serving later batches.
    s.apply([between("a/6", "a/7", STEP)])
    assert s.latest_pose("a")[0] == PoseKey("a", 7)
    assert s.num_factors == reference.num_factors + 1


def test_a_session_on_qr_goes_back_to_cholesky_after_cholesky_retry_batches(monkeypatch):
    """A Cholesky failure is local to its linearisation point: a session that fell back to QR re-seeds on Cholesky
    at its estimate after ``cholesky_retry`` batches, and waits twice as long when Cholesky fails there again."""
    s, poses = _failure_session(SessionConfig(cholesky_retry=3))
    reference = _reference(with_batch=True)
    failures = _failing(monkeypatch, s, "b6", only_cholesky=True)
    s.apply(_failing_batch(poses))
    assert s.factorization == "QR"
    tried = [len(failures)]
    for k in range(7, 16):
        if k == 15:
            monkeypatch.undo()  # Cholesky solves the graph again
        for session in (s, reference):
            session.apply([between(f"a/{k - 1}", f"a/{k}", STEP)])
        tried.append(len(failures))
    # the retry 3 batches after the fall fails (Cholesky still throws), the next one waits 6 and succeeds
    first = tried[0]
    assert tried == [first, first, first, first + 1, first + 1, first + 1, first + 1, first + 1, first + 1,
                     first + 1]
    assert s.factorization == "CHOLESKY"
    assert s.num_factors == reference.num_factors == s.graph().size()
    _assert_as_good_as(s, reference)


def test_a_transient_failure_still_applies_the_batch(monkeypatch):
    s, poses = _failure_session()
    original = s._isam_update
    calls = [0]

    def flaky(update, *args):
        calls[0] += 1
        if calls[0] == 1:
            raise RuntimeError("Indeterminate linear system detected while working near variable x6")
        return original(update, *args)

    monkeypatch.setattr(s, "_isam_update", flaky)
    result = s.apply(_failing_batch(poses))
    assert calls[0] >= 2
    assert [r.status for r in result.factors] == ["applied", "accepted"]
    reference = _reference(with_batch=True)
    assert s.num_factors == reference.num_factors == s.graph().size()
    _assert_as_good_as(s, reference)


def test_cholesky_failure_without_fallback_raises_and_restores(monkeypatch):
    s, poses = _failure_session(SessionConfig(qr_fallback=False))
    before, before_values = _observable(s), gtsam.Values(s.estimate())
    failures = _failing(monkeypatch, s, "b6", only_cholesky=True)
    with pytest.raises(OptimizationError) as err:
        s.apply(_failing_batch(poses))
    assert failures and set(failures) == {"CHOLESKY"}  # QR was never tried
    assert "Indeterminate" in str(err.value)
    assert s.factorization == "CHOLESKY"
    assert not s.has_pose(PoseKey("a", 6))
    _assert_restored(s, before, before_values)
    # Later batches are accepted, and the failed batch's ids were not taken.
    monkeypatch.undo()
    result = s.apply(_failing_batch(poses))
    assert [r.duplicate for r in result.factors] == [False, False]
    _assert_as_good_as(s, _reference(with_batch=True))


@pytest.mark.parametrize("qr_fallback", [False, True])
def test_a_batch_nothing_can_solve_raises_and_restores(monkeypatch, qr_fallback):
    s, poses = _failure_session(SessionConfig(qr_fallback=qr_fallback))
    before, before_values = _observable(s), gtsam.Values(s.estimate())
    failures = _failing(monkeypatch, s, "b6", only_cholesky=False)
    with pytest.raises(OptimizationError):
        s.apply(_failing_batch(poses))
    assert ("QR" in failures) == qr_fallback
    _assert_restored(s, before, before_values)
    s.apply([between("a/5", "a/6", STEP, id="other")])
    assert s.latest_pose("a")[0] == PoseKey("a", 6)


def test_gtsam_failure_on_retraction_restores_the_session(monkeypatch):
    s, _ = _failure_session(SessionConfig(qr_fallback=False))
    before, before_values = _observable(s), gtsam.Values(s.estimate())
    original = s._isam_update
    state = {"retracting": True}

    def update(u, *args):
        if state["retracting"] and not any(r.spec.id == "lc" for r in u.added):
            raise RuntimeError("Indeterminate linear system detected while working near variable x5")
        return original(u, *args)

    monkeypatch.setattr(s, "_isam_update", update)
    with pytest.raises(OptimizationError):
        s.retract("lc")
    _assert_restored(s, before, before_values)
    monkeypatch.undo()
    assert s.retract("lc").status == "retracted"
    assert_same_estimate(s, odometry_session(5)[0], 1e-3)


# --- verifier contract ----------------------------------------------------------------------------------------


class _Scripted(Verifier):
    """Decides by source: 'bad' rejected, 'later' pending (accepted at the next review), else accepted."""

    name = "scripted"

    def __init__(self) -> None:
        self.pending: list[Candidate] = []

    def decide(self, candidates: Sequence[Candidate], view: SessionView) -> list[Decision]:
        out = []
        for c in candidates:
            if c.spec.source == "bad":
                out.append(Decision(c, Status.REJECTED, "scripted rejection"))
            elif c.spec.source == "later":
                self.pending.append(c)
                out.append(Decision(c, Status.PENDING, "scripted wait"))
            else:
                out.append(Decision(c, Status.ACCEPTED, "scripted acceptance"))
        return out

    def review(self, view: SessionView) -> list[Decision]:
        ready, self.pending = self.pending, []
        return [Decision(c, Status.ACCEPTED, "scripted late acceptance") for c in ready]


def _root_frontals(isam: gtsam.ISAM2) -> set[int]:
    """The keys of the Bayes tree's root clique (the first clique of ``ISAM2.dot``, labelled by raw key)."""
    label = isam.dot(str).split('[label="', 1)[1].split('"', 1)[0]
    return {int(k) for k in label.split(":")[0].replace(",", " ").split()}


def test_an_update_without_new_poses_keeps_the_newest_poses_at_the_root():
    """A closure accepted at the review enters in an update of its own, between old poses; iSAM2 would make
    them the root of the Bayes tree, and every later batch would re-eliminate the path from the newest poses to
    them (on manhattan this made incremental Cholesky fail 33 times)."""
    s = Session(verifier=_Scripted())
    s.apply([prior("a/0")] + [between(f"a/{i}", f"a/{i + 1}", STEP) for i in range(12)])
    s.apply([loop("a/6", "a/0", LOOP_T, source="later", id="w")])
    assert [d.status for d in s.decisions] == ["pending", "accepted"]
    assert s.flush_review()  # its own update: no batch came to take it
    root = _root_frontals(s._isam)
    assert s.codec.pose(PoseKey("a", 12)) in root
    assert not root & {s.codec.pose(PoseKey("a", 0)), s.codec.pose(PoseKey("a", 6))}


def test_a_rejected_closure_is_logged_but_not_in_the_graph():
    s = Session(verifier=_Scripted())
    s.apply([prior("a/0")] + [between(f"a/{i}", f"a/{i + 1}", STEP) for i in range(3)])
    reference = Session()
    reference.apply([prior("a/0")] + [between(f"a/{i}", f"a/{i + 1}", STEP) for i in range(3)])
    result = s.apply([loop("a/3", "a/0", LOOP_T, source="bad", id="x")])
    assert result.factors[0].status == "rejected" and result.factors[0].reason == "scripted rejection"
    assert s.num_factors == 4
    assert [(d.id, d.status) for d in s.decisions] == [("x", "rejected")]
    assert_same_estimate(s, reference, 1e-12)


def test_a_pending_closure_accepted_at_review_enters_the_graph():
    s = Session(verifier=_Scripted())
    s.apply([prior("a/0")] + [between(f"a/{i}", f"a/{i + 1}", STEP) for i in range(3)])
    s.apply([loop("a/3", "a/0", LOOP_T, source="later", id="w")])
    assert s.num_factors == 5
    assert [d.status for d in s.decisions] == ["pending", "accepted"]


def _late_acceptance(config: SessionConfig | None = None) -> Session:
    """Twelve poses of odometry, then a closure the verifier accepts at the review after its batch."""
    s = Session(config=config, verifier=_Scripted())
    s.apply([prior("a/0")] + [between(f"a/{i}", f"a/{i + 1}", STEP) for i in range(12)])
    s.apply([loop("a/12", "a/0", LOOP_T, source="later", id="w")])
    return s


def test_a_review_enters_with_the_next_batch_that_brings_no_closure():
    """One iSAM2 update instead of two: the journal grows by one entry, which carries the review's closure and
    the batch's odometry; the estimate is the one that applies the review at once, to iSAM2's step."""
    merged, at_once = _late_acceptance(), _late_acceptance(SessionConfig(merge_reviews=False))
    assert merged.review_pending and not at_once.review_pending
    assert [d.status for d in merged.decisions] == ["pending", "accepted"]  # decided and logged at the review
    journal = merged.journal_length
    for s in (merged, at_once):
        s.apply([between("a/12", "a/13", STEP)])
    assert merged.journal_length == journal + 1 and not merged.review_pending
    assert [r.spec.id for r in merged._journal[-1].added] == ["w", None]
    assert merged.num_factors == at_once.num_factors == 15
    assert_same_estimate(merged, at_once, 1e-6)


def test_a_read_applies_a_waiting_review_first():
    """Whoever reads sees the review's closure: the same updates in the same order as applying it at once."""
    merged, at_once = _late_acceptance(), _late_acceptance(SessionConfig(merge_reviews=False))
    assert merged.version == at_once.version  # the version moves at the review, not when iSAM2 takes it
    assert snapshot(merged) == snapshot(at_once)
    assert not merged.review_pending


def test_a_batch_with_a_closure_applies_a_waiting_review_before_its_verifier_reads():
    s = _late_acceptance()
    journal = s.journal_length
    s.apply([between("a/12", "a/13", STEP), loop("a/13", "a/1", LOOP_T, id="now")])
    assert s.journal_length == journal + 2  # the review's update, then the batch's
    assert [r.spec.id for r in s._journal[-2].added] == ["w"]


def test_a_review_waits_on_when_gtsam_fails_on_the_batch_that_carries_it(monkeypatch):
    s = _late_acceptance(SessionConfig(qr_fallback=False))
    failures = _failing(monkeypatch, s, "b13", only_cholesky=False)
    with pytest.raises(OptimizationError):
        s.apply([between("a/12", "a/13", STEP, id="b13")])
    assert failures and s.review_pending and not s.has_pose(PoseKey("a", 13))
    monkeypatch.undo()
    assert s.num_factors == 14 and not s.review_pending  # the read applied it
    assert_same_estimate(s, _late_acceptance(SessionConfig(merge_reviews=False)), 1e-9)


class _Bending(Verifier):
    """Accepts every closure; at the next review retracts those with source 'bends' and asks for a new solve."""

    name = "bending"

    def __init__(self) -> None:
        self.bent: list[Candidate] = []
        self.reason: str | None = None

    def decide(self, candidates: Sequence[Candidate], view: SessionView) -> list[Decision]:
        self.bent += [c for c in candidates if c.spec.source == "bends"]
        return [Decision(c, Status.ACCEPTED, "scripted acceptance") for c in candidates]

    def review(self, view: SessionView) -> list[Decision]:
        if not self.bent:
            return []
        out = [Decision(c, Status.RETRACTED, "scripted retraction") for c in self.bent]
        self.bent, self.reason = [], "scripted: the estimate strains its odometry"
        return out

    def resolve_reason(self) -> str | None:
        reason, self.reason = self.reason, None
        return reason


def _bent_then_retracted(relinearize: bool) -> tuple[float, float]:
    """A closure 1 rad and 2 m off bends 8 poses for 12 batches (iSAM2 relinearises there), then the client
    retracts it: (largest pose error against the odometry alone, the graph's error) right after."""
    reference, truth = odometry_session(8)
    s, _ = odometry_session(8)
    s.verifier = _Scripted()
    if not relinearize:
        s._relinearize = lambda: None
    offset = gtsam.Pose3(gtsam.Rot3.Rz(1.0), np.array([2.0, 0.0, 0.0]))
    s.apply([loop("a/8", "a/0", truth[8].between(truth[0]).compose(offset), sigma=0.01, id="x")])
    for i, T in enumerate(odometry(5, 12), start=9):
        for session in (s, reference):
            session.apply([between(f"a/{i - 1}", f"a/{i}", T)])
    s.retract("x")
    assert [d.status for d in s.decisions] == ["accepted", "retracted"]
    worst = max(np.linalg.norm(pose_of(s, f"a/{i}").localCoordinates(pose_of(reference, f"a/{i}")))
                for i in range(21))
    return float(worst), s.error()


def test_a_retraction_relinearises_where_the_closure_had_bent_the_map():
    """iSAM2 relinearises only every relinearize_skip updates: removing a closure that bent the map for a while
    would leave the estimate one linear step from where the closure had pulled it."""
    worst, error = _bent_then_retracted(relinearize=True)
    assert worst < 1e-4 and error < 1e-8
    worst, error = _bent_then_retracted(relinearize=False)  # what the test guards against
    assert worst > 0.1 and error > 1.0


def test_a_verifier_asking_for_a_new_solve_gets_one_after_its_review(monkeypatch):
    s, truth = odometry_session(8)
    s.verifier = _Bending()
    asked = []
    monkeypatch.setattr(s, "_resolve", lambda reason: asked.append((reason, s.records[-1].status)))
    s.apply([loop("a/8", "a/0", truth[8].between(truth[0]), source="bends", id="x")])
    assert asked == [("scripted: the estimate strains its odometry", "retracted")]  # after the retraction


def test_dead_reckoning_follows_odometry_sent_from_the_newer_pose_to_the_older():
    """w10000's g2o file (and so its stream) states each odometry factor as ``r/i+1 -> r/i``: dead reckoning must
    set ``r/i+1`` from ``r/i``, not ``r/i`` from the estimate of ``r/i+1``."""
    from backend.session import _dead_reckoning

    steps = odometry(2, 6)
    s = Session()
    s.apply([prior("a/0", START)])
    for i, T in enumerate(steps, start=1):
        s.apply([between(f"a/{i}", f"a/{i - 1}", T.inverse())])
    truth = chain(START, steps)
    bent = gtsam.Values(s.estimate())
    for k in bent.keys():
        bent.update(k, bent.atPose3(k).compose(gtsam.Pose3(gtsam.Rot3.Ry(0.4), np.array([-1.0, 0.5, 2.0]))))
    out = _dead_reckoning(s._active_records(), bent)
    first = s.codec.pose(PoseKey.parse("a/0"))
    assert out.atPose3(first).equals(bent.atPose3(first), 1e-12)
    for i in range(1, 7):
        expected = bent.atPose3(first).compose(truth[0].between(truth[i]))
        assert out.atPose3(s.codec.pose(PoseKey.parse(f"a/{i}"))).equals(expected, 1e-9)

def test_a_solve_from_dead_reckoning_is_kept_only_where_it_lowers_the_error():
    reference, _ = odometry_session(8)
    # iSAM2 never relinearises here: seeded at bent values it stays there (as a basin a retraction left)
    s, _ = odometry_session(8, config=SessionConfig(relinearize_threshold=100.0))
    bent = gtsam.Values(s.estimate())
    for k in list(bent.keys())[1:]:
        bent.update(k, bent.atPose3(k).compose(gtsam.Pose3(gtsam.Rot3.Rz(0.7), np.array([0.5, -1.0, 0.2]))))
    s._reseed(s._active_records(), bent)
    assert s.error() > 1.0
    before = s.checkpoint_id
    result = s._resolve("test")
    assert result.installed and s.checkpoint_id == before + 1
    assert s.error() < 1e-9
    assert_same_estimate(s, reference, 1e-6)
    again = s._resolve("asked again")  # the estimate is the solution already: nothing changes
    assert not again.installed and s.checkpoint_id == before + 1
    assert [(r.installed, r.asked_for) for r in s.resolves] == [(True, "test"), (False, "asked again")]


def test_dead_reckoning_composes_each_chain_from_its_first_pose():
    from backend.session import _dead_reckoning

    s, truth = odometry_session(6)
    bent = gtsam.Values(s.estimate())
    for k in bent.keys():
        bent.update(k, bent.atPose3(k).compose(gtsam.Pose3(gtsam.Rot3.Rx(0.5), np.array([1.0, 2.0, 3.0]))))
    out = _dead_reckoning(s._active_records(), bent)
    first = s.codec.pose(PoseKey.parse("a/0"))
    assert out.atPose3(first).equals(bent.atPose3(first), 1e-12)  # the chain's start keeps its value
    for i in range(1, 7):
        expected = bent.atPose3(first).compose(truth[0].between(truth[i]))
        assert out.atPose3(s.codec.pose(PoseKey.parse(f"a/{i}"))).equals(expected, 1e-9)


def test_a_solve_the_last_solves_minimum_says_cannot_gain_enough_is_skipped():
    """A graph whose minimum is not zero (a loop closure 5σ off its odometry): after one solve from dead reckoning,
    another asked for while the error is what that solve reached per factor is skipped; once the estimate is bent
    again, far above it, the solve runs and is kept."""
    s, truth = odometry_session(8, config=SessionConfig(relinearize_threshold=100.0))
    offset = gtsam.Pose3(gtsam.Rot3(), np.array([0.25, 0.0, 0.0]))  # 5 sigma of the closure's 0.05
    s.apply([loop("a/8", "a/0", truth[8].between(truth[0]).compose(offset), id="l0")])

    def bend() -> None:
        bent = gtsam.Values(s.estimate())
        for k in list(bent.keys())[1:]:
            bent.update(k, bent.atPose3(k).compose(gtsam.Pose3(gtsam.Rot3.Rz(0.7), np.array([0.5, -1.0, 0.2]))))
        s._reseed(s._active_records(), bent)

    bend()
    first = s._resolve("bent")
    minimum = s.error()
    assert first.installed and not first.skipped and minimum > 0.5  # the closure's 5σ stay in the minimum
    before = s.checkpoint_id
    again = s._resolve("asked again at the minimum")
    assert again.skipped and not again.installed and s.checkpoint_id == before and s.error() == minimum
    bend()
    assert s.error() > 10 * minimum
    third = s._resolve("bent again")
    assert third.installed and not third.skipped and s.error() == pytest.approx(minimum, rel=1e-6)
