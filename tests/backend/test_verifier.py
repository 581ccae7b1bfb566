"""The consistency verifier and the outlier injection it is benchmarked with."""

from __future__ import annotations

import dataclasses
import pickle
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from backend.conventions import PoseKey
from backend.io.graphs import Edge, PoseGraph
from backend.replay import wire_pose
from backend.session import Session, SessionConfig
from backend.validation import parse_factors
from backend.verification import Candidate, ConsistencyConfig, ConsistencyVerifier, between_jacobians, kernels
from backend.verification.geometry import PathCovariance
from tests.benchmarks.helpers import load_benchmark

outliers = load_benchmark("outliers")


def _random_pose(rng) -> gtsam.Pose3:
    return gtsam.Pose3.Expmap(rng.normal(size=6) * np.array([1, 1, 1, 3, 3, 3]))


def test_between_jacobians_match_numerical_derivatives():
    rng = np.random.default_rng(7)
    for _ in range(20):
        Ta, Tb = _random_pose(rng), _random_pose(rng)
        z = Ta.between(Tb).compose(gtsam.Pose3.Expmap(rng.normal(size=6) * 0.3))
        e, Ha, Hb = between_jacobians(Ta, Tb, z)
        np.testing.assert_allclose(e, gtsam.BetweenFactorPose3(1, 2, z, gtsam.noiseModel.Unit.Create(6))
                                   .unwhitenedError(_values(Ta, Tb)), atol=1e-9)
        eps = 1e-6
        for H, which in ((Ha, 0), (Hb, 1)):
            numeric = np.zeros((6, 6))
            for k in range(6):
                d = np.zeros(6)
                d[k] = eps
                plus = [Ta, Tb]
                minus = [Ta, Tb]
                plus[which] = plus[which].compose(gtsam.Pose3.Expmap(d))
                minus[which] = minus[which].compose(gtsam.Pose3.Expmap(-d))
                numeric[:, k] = (between_jacobians(*plus, z)[0] - between_jacobians(*minus, z)[0]) / (2 * eps)
            np.testing.assert_allclose(H, numeric, atol=1e-6)


def _values(Ta, Tb):
    v = gtsam.Values()
    v.insert(1, Ta)
    v.insert(2, Tb)
    return v


# ------------------------------------------------------------------------------------- a synthetic square walk
SIGMAS = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05])
INFO = np.diag(1 / SIGMAS**2)


def _truth(n: int) -> list[gtsam.Pose3]:
    """A robot driving laps of a 10 m square, one pose per metre, in the plane."""
    poses = [gtsam.Pose3()]
    for k in range(1, n):
        step = gtsam.Pose3(gtsam.Rot3.Rz(np.pi / 2 if k % 10 == 0 else 0.0), np.array([1.0, 0, 0]))
        poses.append(poses[-1].compose(step))
    return poses


def _graph(n: int = 60, seed: int = 0, noise_scale: float = 0.5) -> PoseGraph:
    """Odometry noise ``noise_scale`` times the stated sigmas; closures are exact."""
    rng = np.random.default_rng(seed)
    truth = _truth(n)
    edges = []
    for k in range(1, n):
        noise = gtsam.Pose3.Expmap(rng.normal(size=6) * SIGMAS * noise_scale)
        edges.append(Edge(k - 1, k, truth[k - 1].between(truth[k]).compose(noise), INFO))
    for k in range(40, n):  # true closures onto the first lap (a lap is 40 poses)
        edges.append(Edge(k - 40, k, truth[k - 40].between(truth[k]), INFO))
    g = PoseGraph("square", planar=False, edges=edges, initial={i: p for i, p in enumerate(truth)},
                  has_vertices=True)
    return g


def _closure(i: int, j: int, z: gtsam.Pose3, fid: str) -> dict:
    return {"type": "loop_closure", "from": f"r/{i}", "to": f"r/{j}", "measured": wire_pose(z),
            "information": INFO.tolist(), "id": fid}


def _run(batches, verifier=None, config: SessionConfig | None = None) -> Session:
    session = Session("t", config, verifier=verifier or ConsistencyVerifier())
    for b in batches:
        session.apply(parse_factors(b.factors))
    return session


def _status(session: Session) -> dict[str, str]:
    return {r.spec.id: r.status for r in session.records if r.candidate is not None}


def _with_extra(graph: PoseGraph, extra: dict[int, list[dict]]):
    batches, _ = outliers.labelled_stream(graph, "random", 0.0, 0)
    for b in batches:
        b.factors.extend(extra.get(b.index, []))
    return batches


def test_gross_false_closure_rejected_true_accepted():
    g = _graph()
    truth = _truth(60)
    false = _closure(5, 45, gtsam.Pose3(gtsam.Rot3.Rz(2.0), np.array([0.3, 0.2, 0])), "false-x")
    status = _status(_run(_with_extra(g, {45: [false]})))
    assert status["false-x"] == "rejected"
    trues = [v for k, v in status.items() if k.startswith("true-")]
    assert trues and all(v == "accepted" for v in trues)
    assert truth  # the walk exists


def test_a_closure_sent_without_a_robust_kernel_is_accepted_as_gaussian():
    """A client may send ``kernel: {"name": "none"}`` (and a verifier may default to it): the reason of an accepted
    closure named its kernel's parameter, which "none" has not, and the review raised a TypeError."""
    g = _graph()
    truth = _truth(60)
    plain = {**_closure(3, 43, truth[3].between(truth[43]), "true-plain"), "kernel": {"name": "none"}}
    for verifier in (ConsistencyVerifier(), ConsistencyVerifier(ConsistencyConfig(default_kernel="none"))):
        session = _run(_with_extra(g, {43: [plain]}), verifier)
        assert _status(session)["true-plain"] == "accepted"
        record = next(r for r in session.records if r.spec.id == "true-plain")
        assert "behind no robust kernel" in record.reason
        assert not isinstance(record.gtsam_factor.noiseModel(), gtsam.noiseModel.Robust)
    assert not any("cauchy" in r.reason for r in session.records if r.candidate is not None)  # the default, none


def test_group_of_consistent_false_closures_refused_together():
    g = _graph()
    truth = _truth(60)
    D = gtsam.Pose3(gtsam.Rot3.Rz(0.8), np.array([3.0, -2.0, 0]))  # stretch 45..59 claimed 3.6 m off
    extra = {}
    for m, j in enumerate(range(45, 57)):
        i = j - 40 + 2  # wrong stretch, consistent among themselves
        z = truth[i].inverse().compose(D).compose(truth[j])
        extra.setdefault(j, []).append(_closure(i, j, z, f"false-g0-{m}"))
    status = _status(_run(_with_extra(g, extra)))
    group = [v for k, v in status.items() if k.startswith("false-")]
    assert len(group) == 12 and all(v == "rejected" for v in group)
    assert all(v == "accepted" for k, v in status.items() if k.startswith("true-"))


def test_accepted_closure_retracted_when_it_stops_fitting():
    g = _graph()
    truth = _truth(60)
    # A subtle false closure that passes a weak gate on its own (0.55 m off, inside the drift of the newest pose's
    # marginal), then is contradicted by the true closures that follow it. Measured: accepted then retracted for
    # offsets 0.5-0.65 m; below, its kernel lets it settle under the retraction gate, above it is never accepted.
    z = truth[8].between(truth[48]).compose(gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.55, 0])))
    session = _run(_with_extra(g, {48: [_closure(8, 48, z, "false-subtle")]}),
                   ConsistencyVerifier(ConsistencyConfig(covariance="newest")))
    history = [d.status for d in session.decisions if d.id == "false-subtle"]
    assert "accepted" in history and "retracted" in history[history.index("accepted"):]
    assert _status(session)["false-subtle"] != "accepted"


def test_subtle_false_closure_rejected_by_the_path_gate():
    """A false closure 0.8 m (16σ) off beside a true one between the same poses. Measured (seed 0): 0.3-0.4 m off
    it is accepted, at 0.45-0.6 m still pending at the end (the true group it contradicts is still provisional)."""
    g = _graph()
    truth = _truth(60)
    z = truth[2].between(truth[42]).compose(gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.8, 0])))
    session = _run(_with_extra(g, {42: [_closure(2, 42, z, "false-subtle")]}))
    assert _status(session)["false-subtle"] == "rejected"
    assert all(v == "accepted" for k, v in _status(session).items() if k.startswith("true-"))


def test_a_strong_candidate_that_lost_its_batch_is_not_accepted_over_the_closures_that_won():
    """A false closure 0.4 m off passes a strong gate (d² 16.4) but is pairwise inconsistent with two true ones of
    its batch, which win. Measured: without the rule it is accepted at the batch's own review, on its strong gate
    alone, and stays accepted."""
    g = _graph()
    truth = _truth(60)
    z = truth[10].between(truth[50]).compose(gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.4, 0])))
    extra = {50: [_closure(11, 50, truth[11].between(truth[50]), "true-x"), _closure(10, 50, z, "false-x")]}
    session = _run(_with_extra(g, extra))
    history = [(d.status, d.reason) for d in session.decisions if d.id == "false-x"]
    assert history[0][0] == "pending" and "inconsistent with a larger consistent set of 2" in history[0][1]
    assert "accepted" not in [status for status, _ in history]
    assert _status(session)["false-x"] == "rejected"
    assert all(v == "accepted" for k, v in _status(session).items() if k.startswith("true-"))


def test_refine_weak_regates_a_weak_gate_with_the_exact_marginal_at_its_first_review(monkeypatch):
    """With ``refine_weak``, a candidate gated weakly at decide (its new pose at its initial value) is gated again
    with iSAM2's exact joint marginal at the review right after, once its poses exist; and only then."""
    decided: dict[int, int] = {}
    calls: dict[int, list[int]] = {}  # candidate -> the reviews it was gated with the exact marginal at
    decide, innovation = ConsistencyVerifier.decide, ConsistencyVerifier.innovation

    def spy_decide(self, candidates, view):
        decided.update({c.index: self._reviews for c in candidates})
        return decide(self, candidates, view)

    def spy_innovation(self, c, view=None, exact=False):
        if exact:
            calls.setdefault(c.index, []).append(self._reviews)
        return innovation(self, c, view, exact)

    monkeypatch.setattr(ConsistencyVerifier, "decide", spy_decide)
    monkeypatch.setattr(ConsistencyVerifier, "innovation", spy_innovation)
    batches, _ = outliers.labelled_stream(_graph(), "random", 0.0, 0)
    for refine in (False, True):
        decided.clear()
        calls.clear()
        verifier = ConsistencyVerifier(ConsistencyConfig(refine_weak=refine))
        session = _run(batches, verifier)
        assert all(v == "accepted" for v in _status(session).values())
        refined = [i for i, e in verifier._entries.items() if e.refined]
        if not refine:
            assert not calls and not refined
            continue
        assert refined and sorted(calls) == sorted(refined)
        assert all(calls[i] == [decided[i] + 1] for i in refined)  # once, at the first review


def test_a_clique_search_takes_at_most_max_pool_pending_candidates(monkeypatch):
    """The pending candidates of a clique search are the ``max_pool`` most recent (the support comes on top), so a
    flood of weakly gated candidates cannot make a review's search grow without bound."""
    pools: list[list[int]] = []
    search = ConsistencyVerifier._max_clique

    def spy(self, indices):
        pools.append(list(indices))
        return search(self, indices)

    monkeypatch.setattr(ConsistencyVerifier, "_max_clique", spy)
    batches, _ = outliers.labelled_stream(_graph(), "local", 3.0, 1)
    _run(batches, ConsistencyVerifier(ConsistencyConfig(max_support=0)))  # pools of pending candidates only
    widest = max(pools, key=len)
    assert len(widest) >= 3
    pools.clear()
    _run(batches, ConsistencyVerifier(ConsistencyConfig(max_support=0, max_pool=2)))
    assert pools and max(len(p) for p in pools) == 2
    assert all(p == sorted(p) for p in pools)  # the most recent, in index order


def test_closures_judged_in_decide_ride_in_their_batch():
    """A closure to the pose its batch creates is accepted in ``decide``: one iSAM2 update per batch."""
    g = _graph()
    session = _run(outliers.labelled_stream(g, "random", 0.0, 0)[0])
    first = {}
    for d in session.decisions:
        first.setdefault(d.id, d.status)
    trues = [v for k, v in first.items() if k.startswith("true-")]
    # The first closures of the first lap are weakly gated (40 poses of odometry) and wait for support.
    assert len(trues) == 20 and sum(v == "accepted" for v in trues) >= 15


def test_path_bound_is_conservative_against_the_joint_marginal():
    """The path bound of the relative covariance is never tighter than iSAM2's exact joint marginal."""
    g = _graph()
    session = _run(outliers.labelled_stream(g, "random", 0.0, 0)[0])
    paths = PathCovariance()
    for r in session.records:
        f = r.gtsam_factor
        if isinstance(f, gtsam.BetweenFactorPose3) and r.active and r.candidate is None:
            R = f.noiseModel().R()
            paths.add(f.keys()[0], f.keys()[1], np.linalg.inv(R.T @ R), session.pose_estimate(f.keys()[1]),
                      f.measured())

    def key(i: int) -> int:
        return session.codec.pose(PoseKey("r", i))

    b = key(59)
    for i in (0, 13, 30, 55):
        a = key(i)
        P = session.joint_marginal_covariance(a, b)
        h = session.pose_estimate(a).between(session.pose_estimate(b))
        J = np.hstack([-h.inverse().AdjointMap(), np.eye(6)])
        exact = J @ P @ J.T
        bound = paths.relative(a, b, session.pose_estimate(b))
        assert np.linalg.eigvals(np.linalg.solve(exact, bound)).real.min() >= 0.99


def test_stacked_pose_algebra_is_gtsams():
    """Stacked poses, adjoints and between-factor errors agree with GTSAM's own, pose by pose, on random SE(3)
    from tiny rotations to rotations near π (where GTSAM's own Logmap takes over)."""
    from backend.verification.geometry import adjoints, between_errors, pose_arrays

    rng = np.random.default_rng(11)
    values = gtsam.Values()
    for scale in (1e-12, 1e-7, 1e-3, 0.3, 1.5, 3.0):
        for _ in range(40):
            values.insert(gtsam.symbol("x", len(values.keys())), gtsam.Pose3.Expmap(
                np.r_[rng.normal(size=3) * scale, rng.normal(size=3) * 10]))
    values.insert(gtsam.symbol("v", 0), np.zeros(3))  # not a pose: left out
    keys, R, t = pose_arrays(values)
    assert len(keys) == 240 and list(keys) == sorted(keys)
    poses = [values.atPose3(int(k)) for k in keys]
    np.testing.assert_array_equal(R, [p.rotation().matrix() for p in poses])
    np.testing.assert_array_equal(t, [p.translation() for p in poses])
    np.testing.assert_allclose(adjoints(R, t), [p.AdjointMap() for p in poses], rtol=0, atol=1e-12)
    a, b = rng.permutation(240), rng.permutation(240)
    z = [poses[i].between(poses[j]).compose(gtsam.Pose3.Expmap(rng.normal(size=6) * s))
         for i, j, s in zip(a, b, np.repeat([1e-9, 1e-4, 0.1, 1.0, 2.0, 3.1], 40), strict=True)]
    Z = np.array([zz.matrix() for zz in z])
    e = between_errors(R[a], t[a], R[b], t[b], Z[:, :3, :3], Z[:, :3, 3])
    want = [gtsam.Pose3.Logmap(zz.between(poses[i].between(poses[j]))) for i, j, zz in zip(a, b, z, strict=True)]
    np.testing.assert_allclose(e, want, rtol=0, atol=1e-8)
    near_pi = gtsam.Pose3(gtsam.Rot3.Rz(np.pi - 1e-6), np.ones(3))  # GTSAM's branch, not the stacked formula
    e = between_errors(np.eye(3)[None], np.zeros((1, 3)), near_pi.rotation().matrix()[None],
                       near_pi.translation()[None], np.eye(3)[None], np.zeros((1, 3)))
    np.testing.assert_allclose(e[0], gtsam.Pose3.Logmap(near_pi), atol=1e-12)


@pytest.mark.parametrize("radius", [32.0, 0.05])  # bounded searches grown from a radius that reaches all or little
def test_lightest_paths_and_refresh_on_a_random_graph(monkeypatch, radius):
    """Paths weigh what an undirected Dijkstra says they weigh; a refresh re-expresses each factor exactly as
    ``world_covariance`` does on its own."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    from backend.verification import geometry
    from backend.verification.geometry import pose_arrays, world_covariance

    monkeypatch.setattr(geometry, "FIRST_RADIUS", radius)
    rng = np.random.default_rng(3)
    n = 60
    poses = {k: _random_pose(rng) for k in range(n)}
    paths = PathCovariance()
    edges = [(k, k + 1) for k in range(n - 1)] + [tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(40)]
    covs = []
    for u, v in edges:
        A = rng.normal(size=(6, 6))
        covs.append(A @ A.T + 0.1 * np.eye(6))
        paths.add(u, v, covs[-1], poses[v], poses[u].between(poses[v]))
    weight = {}  # a pair of poses is searched along its first factor
    for (u, v), cov in zip(edges, covs, strict=True):
        weight.setdefault((min(u, v), max(u, v)), np.trace(cov) + 1e-12)
    us, vs = zip(*weight, strict=True)
    dist = dijkstra(csr_matrix((list(weight.values()), (us, vs)), shape=(n, n)), directed=False)
    for a, b in rng.choice(n, size=(30, 2)):
        path = paths.path_edges(int(a), int(b))
        assert sum(np.trace(covs[e]) + 1e-12 for e in path) == pytest.approx(dist[a, b], rel=1e-12)
        W = paths.world(int(a), int(b))
        np.testing.assert_allclose(W, sum((paths._C[e] for e in path), np.zeros((6, 6))), rtol=1e-12, atol=1e-12)
        # dead reckoning along the graph's own path: the composition along the same path searched afresh
        h, W_h = paths.measured(int(a), int(b))
        steps = paths._masked_steps(int(a), int(b), (), fresh=True)
        expected = gtsam.Pose3()
        for e, node in steps:
            expected = expected.compose(paths._z[e] if int(paths._u[e]) == node else paths._z[e].inverse())
        assert [e for e, _ in steps] == path or len(path) == len(steps)  # ties aside, the same path
        np.testing.assert_allclose(h.matrix(), expected.matrix(), atol=1e-9)
        np.testing.assert_allclose(W_h, W, rtol=1e-12, atol=1e-12)
    for k in range(n, n + 6):  # fresh poses on the chain, reached along it without a new search
        poses[k] = poses[k - 1].compose(_random_pose(rng))
        paths.add(k - 1, k, np.eye(6), poses[k], poses[k - 1].between(poses[k]))
    for a, b in [(n + 5, 3), (2, n + 4), (n + 5, n + 1), (n + 2, n + 5)]:
        h, _ = paths.measured(a, b)
        np.testing.assert_allclose(h.matrix(), poses[a].between(poses[b]).matrix(), atol=1e-9)
    edges += [(k - 1, k) for k in range(n, n + 6)]
    covs += [np.eye(6)] * 6
    moved = gtsam.Values()
    for k, p in poses.items():
        moved.insert(k, p.compose(_random_pose(rng)))
    paths.refresh(*pose_arrays(moved))
    for e, (_, v) in enumerate(edges):
        np.testing.assert_allclose(paths._C[e], world_covariance(moved.atPose3(v), covs[e]), rtol=1e-12, atol=1e-12)
    chain = {k: k for k in range(n - 1)} | {k: len(edges) - 6 + k - (n - 1) for k in range(n - 1, n + 5)}  # k->k+1
    # (pose 0 is a chain of its own: the first factor creates both of its poses)
    for a, b in [(1, 2), (3, 40), (1, n + 5), (n - 2, n + 3)]:  # the chain's prefix sums follow the refresh
        np.testing.assert_allclose(paths.chain_world(a, b), sum(paths._C[chain[k]] for k in range(a, b)),
                                   rtol=1e-12, atol=1e-12)


def test_odometry_stated_from_the_newer_pose_extends_the_chain_as_if_stated_forwards():
    """w10000's g2o states its odometry ``r/1 -> r/0``: each such factor must extend the chain of the pose it
    reaches (not begin one per pose), with the same chain bound, dead reckoning, strain and error."""
    from backend.verification.geometry import pose_arrays

    rng = np.random.default_rng(5)
    n = 12
    poses = [_random_pose(rng)]
    for _ in range(n - 1):
        poses.append(poses[-1].compose(_random_pose(rng)))
    covs = []
    for _ in range(n - 1):
        A = rng.normal(size=(6, 6))
        covs.append(A @ A.T + 0.1 * np.eye(6))
    forwards, backwards = PathCovariance(), PathCovariance()
    for k in range(1, n):
        z = poses[k - 1].between(poses[k]).compose(gtsam.Pose3.Expmap(0.01 * rng.normal(size=6)))
        forwards.add(k - 1, k, covs[k - 1], poses[k], z)
        Ad = z.AdjointMap()  # the same measurement stated from k to k - 1
        backwards.add(k, k - 1, Ad @ covs[k - 1] @ Ad.T, poses[k - 1], z.inverse())
    # pose 0 is a chain of its own either way: the first factor creates both of its poses
    assert len(backwards._tails) == len(forwards._tails) == 2
    values = gtsam.Values()
    for k, p in enumerate(poses):
        values.insert(k, p)
    for paths in (forwards, backwards):  # world covariances at one estimate (added, each at its own guess)
        paths.refresh(*pose_arrays(values))
    for a, b in [(1, n - 1), (3, 7), (9, 2)]:
        np.testing.assert_allclose(backwards.chain_world(a, b), forwards.chain_world(a, b), rtol=1e-9, atol=1e-12)
        h_b, _ = backwards.chain_measured(a, b)
        h_f, _ = forwards.chain_measured(a, b)
        np.testing.assert_allclose(h_b.matrix(), h_f.matrix(), atol=1e-12)
        assert backwards.chain_apart(a, b) == forwards.chain_apart(a, b) == abs(a - b)
    for paths in (forwards, backwards):
        keys_u, keys_v, _, _ = paths.chain_factors()
        assert keys_u.tolist() == list(range(1, n - 1)) and keys_v.tolist() == list(range(2, n))
    errors = [sum(paths._factor(e).error(values) for e in range(n - 1)) for paths in (forwards, backwards)]
    assert errors[1] == pytest.approx(errors[0], rel=1e-9)


def test_a_graph_without_some_factors_is_reused_only_while_it_keeps_the_same_factors():
    """A masked search reuses the graph it built before when only hidden factors and chain extensions came since
    (a group's new member, the next poses), and finds there what a graph built afresh finds; a factor it would
    see (a closure accepted elsewhere) makes it build a new one."""
    rng = np.random.default_rng(8)
    n = 50
    poses = {k: _random_pose(rng) for k in range(n + 10)}
    paths = PathCovariance()

    def add(u, v):
        A = rng.normal(size=(6, 6))
        return paths.add(u, v, A @ A.T + 0.1 * np.eye(6), poses[v], poses[u].between(poses[v]))

    for k in range(1, n):
        add(k - 1, k)
    closures = [add(*map(int, sorted(rng.choice(n, 2, replace=False)))) for _ in range(15)]
    hidden = closures[:5]
    queries = [tuple(map(int, rng.choice(n, 2, replace=False))) for _ in range(10)]

    def check(hide):
        for a, b in queries + [(n + 3, 4), (7, n + 1), (n + 5, n + 2)]:  # fresh poses too
            got = paths.measured(a, b, hide)
            want = paths._masked_steps(a, b, tuple(sorted(hide)), fresh=True)
            assert [e for e, _ in paths._masked_steps(a, b, tuple(sorted(hide)))] == [e for e, _ in want]
            expected = gtsam.Pose3()
            for e, node in want:
                expected = expected.compose(paths._z[e] if int(paths._u[e]) == node else paths._z[e].inverse())
            np.testing.assert_allclose(got[0].matrix(), expected.matrix(), atol=1e-9)

    paths.measured(*queries[0], hidden)
    built = paths._masked[0]
    hidden.append(add(3, 40))  # a new member of the hidden set
    for k in range(n, n + 6):  # and the next poses
        add(k - 1, k)
    paths.measured(*queries[0], hidden)
    assert paths._masked[0] is built  # the same factors: reused
    check(hidden)
    add(10, 30)  # a factor the search sees
    before = list(paths._masked)
    paths.measured(*queries[0], hidden)
    assert paths._masked[0] not in before
    check(hidden)


def test_a_search_without_some_factors_sees_the_next_factor_between_their_poses():
    """Hiding factors from a search (``_mask``) hides each pair of poses' representative and shows, in its place,
    the pair's first other active factor that is not hidden, as a factor-by-factor walk over the hidden ones
    does; the same in a state saved before the verifier kept which factors share their poses."""
    import pickle

    rng = np.random.default_rng(11)
    n = 40
    poses = {k: _random_pose(rng) for k in range(n)}
    paths = PathCovariance()
    for k in range(1, n):
        paths.add(k - 1, k, np.eye(6), poses[k], poses[k - 1].between(poses[k]))
    for _ in range(120):  # closures, a third of them between poses that have a factor already
        u, v = (sorted(map(int, rng.choice(n, 2, replace=False))) if rng.random() > 0.3 else
                (int(paths._u[e := int(rng.integers(paths._n_edges))]), int(paths._v[e])))
        paths.add(paths._keys[u], paths._keys[v], np.eye(6), poses[v], poses[u].between(poses[v]))
    for e in rng.choice(paths._n_edges, 30, replace=False):
        paths.set_active(int(e), False)

    def walked(hidden):
        on, pair, hide = paths._on[:paths._n_edges].copy(), {}, set(hidden)
        for e in hidden:
            if on[e]:
                on[e] = False
                u, v = int(paths._u[e]), int(paths._v[e])
                other = next((o for o in paths._pair_edges[(min(u, v), max(u, v))]
                              if paths._active[o] and o not in hide), None)
                if other is not None:
                    on[other] = True
                    pair[(u, v)] = pair[(v, u)] = other
        return on, pair

    state = paths.__getstate__()
    del state["_shared"]
    older = PathCovariance.__new__(PathCovariance)
    older.__setstate__(pickle.loads(pickle.dumps(state)))
    assert older._shared == paths._shared and paths._shared
    shown = 0
    for _ in range(50):
        active = [e for e in range(paths._n_edges) if paths._active[e]]
        hidden = tuple(sorted(map(int, rng.choice(active, int(rng.integers(1, 40)), replace=False))))
        want_on, want_pair = walked(hidden)
        shown += bool(want_pair)
        for p in (paths, older):
            on, pair = p._mask(hidden)
            assert np.array_equal(on, want_on) and pair == want_pair
    assert shown  # some hidden representative handed the search another factor


def test_path_graph_is_scipys_csr_of_the_active_factors():
    """The path graph, patched as factors come and go, is bit for bit scipy's COO to CSR conversion of the active
    factors in both directions (so Dijkstra settles nodes, and breaks ties, as it did on that matrix)."""
    from scipy.sparse import csr_matrix

    rng = np.random.default_rng(5)
    n = 80
    poses = {k: _random_pose(rng) for k in range(n)}
    paths = PathCovariance()
    pairs = [(k, k + 1) for k in range(n - 1)]
    for step in range(300):
        if step % 3 == 0 and paths._n_edges > n:  # retract or re-admit a closure, and the others between its poses
            edge = int(rng.integers(n - 1, paths._n_edges))
            u, v = int(paths._u[edge]), int(paths._v[edge])
            for e in [edge] + [e for e in paths._pair_edges[(min(u, v), max(u, v))] if e != edge]:
                paths.set_active(e, bool(rng.integers(2)))
        else:  # a closure, sometimes a second factor between the same two poses
            u, v = pairs[int(rng.integers(len(pairs)))] if step % 7 == 0 else sorted(rng.choice(n, 2, replace=False))
            paths.add(int(u), int(v), np.eye(6) * rng.uniform(0.1, 2), poses[int(v)], gtsam.Pose3())
            pairs.append((u, v))
        if step % 10 == 0:
            for k in range(n - 1):
                if not paths.has_edge(k, k + 1):
                    paths.add(k, k + 1, np.eye(6), poses[k + 1], gtsam.Pose3())
            m = paths._n_edges
            on = paths._on[:m]
            u, v, w = paths._u[:m][on], paths._v[:m][on], paths._w[:m][on]
            want = csr_matrix((np.concatenate((w, w)), (np.concatenate((u, v)), np.concatenate((v, u)))),
                              shape=(len(paths._keys),) * 2)
            got = paths._graph()  # patched in place from the last one, its rows beyond the nodes' empty
            n_nodes = len(paths._keys)
            assert np.all(got.indptr[n_nodes:] == got.nnz)
            for field, size in (("indptr", n_nodes + 1), ("indices", None), ("data", None)):
                assert np.array_equal(getattr(got, field)[:size], getattr(want, field)), field


def test_compiled_walk_measures_the_lightest_path_the_python_walk_steps():
    """``measured`` without some factors (the compiled walk: chains, the lightest path, the composition and the sum)
    equals the steps :meth:`PathCovariance._avoiding` walks, composed in GTSAM, as the graph grows by odometry
    after a masked graph is built (reached along chains), by a pose off every chain (a graph built afresh), and as
    closures come and go; between poses one chain joins (its fresh ends meet) and with no path at all."""
    rng = np.random.default_rng(9)
    n = 60
    poses = {k: _random_pose(rng) for k in range(n + 40)}

    def odometry(u: int, v: int) -> None:
        paths.add(u, v, np.diag(rng.uniform(0.01, 0.1, 6)), poses[v], poses[u].between(poses[v]))

    paths = PathCovariance()
    for k in range(n - 1):
        odometry(k, k + 1)
    closures = []
    for _ in range(25):
        u, v = sorted(int(x) for x in rng.choice(n, 2, replace=False))
        closures.append(paths.add(u, v, np.diag(rng.uniform(0.01, 1, 6)), poses[v], poses[u].between(poses[v])
                                  .compose(gtsam.Pose3.Expmap(rng.normal(size=6) * 0.05))))
    paths.add(200, 201, np.eye(6), poses[1], gtsam.Pose3())  # an island: no path to the rest
    compared = 0
    for step in range(12):
        if step == 4:
            odometry(30, n + 30)  # a new pose off the middle of a chain: a chain of its own
        elif step % 3 == 1:
            last = max(k for k in range(n + 40) if k in paths and k < n + 30)
            odometry(last, last + 1)  # the chain grows: a masked graph built before is kept
        elif step % 3 == 2:
            paths.set_active(closures[int(rng.integers(len(closures)))], bool(rng.integers(2)))
        hidden = [int(e) for e in rng.choice(closures, 8, replace=False)]
        keys = [k for k in range(n + 40) if k in paths] + [200]
        for a, b in rng.choice(keys, (30, 2)).tolist():
            got = paths.measured(a, b, hidden)
            steps = paths._avoiding(a, b, hidden)
            if steps is None:
                assert got is None
                continue
            h = gtsam.Pose3()
            for e, node in steps:
                h = h.compose(paths._z[e] if paths._u[e] == node else paths._z[e].inverse())
            W = paths._C[[e for e, _ in steps]].sum(axis=0) if steps else np.zeros((6, 6))
            assert got is not None
            np.testing.assert_allclose(got[0].matrix(), h.matrix(), atol=1e-9)
            np.testing.assert_allclose(got[1], W, rtol=1e-12, atol=1e-15)
            assert paths.measured_many([(a, b)], hidden)[0][0].equals(got[0], 1e-12)
            compared += 1
    assert compared > 250


def test_variance_factor_window_quantile_is_numpys():
    """σ0²'s sliding-window quantile, kept sorted incrementally, is the very float ``np.quantile`` gives."""
    from backend.verification.consistency import linear_quantile

    rng = np.random.default_rng(4)
    verifier = ConsistencyVerifier(ConsistencyConfig(calibration_window=7))
    for n in range(1, 60):
        values = rng.lognormal(size=n)
        assert linear_quantile(sorted(values), 0.9) == np.quantile(values, 0.9)
        verifier._units.append(float(values[0]))
        for q in (0.9, 0.5):
            verifier._sorted_window = None if q == 0.5 else verifier._sorted_window  # cold and warm caches
            assert verifier._window_quantile(q) == np.quantile(verifier._units[-7:], q)


def test_variance_factor_is_the_quantile_of_the_lowest_cluster_of_innovations():
    """σ0² is the quantile of the lowest cluster of units (below the first 10x gap between two in a row, above the
    20 smallest): on a χ²(6) sample it is the window's quantile; with false closures above 10 % of the window (a 0.9
    quantile's breakdown point) it is the true closures' quantile, not theirs."""
    rng = np.random.default_rng(7)
    q9 = chi2.ppf(0.9, 6)
    verifier = ConsistencyVerifier()
    verifier._units = list(0.01 * rng.chisquare(6, size=500) / q9)
    assert verifier._climb() == verifier._window_quantile(0.9)  # no 10x gap in χ²'s tail
    true_units = 1e-3 * rng.chisquare(6, size=100) / q9
    false_units = rng.uniform(0.1, 2.6, size=60)  # d² within the stated gate, 100-2,600x a true closure's
    verifier = ConsistencyVerifier()
    verifier._units = list(rng.permutation(np.concatenate([true_units, false_units])))
    assert verifier._climb() == pytest.approx(np.quantile(true_units, 0.9), rel=1e-12)
    assert verifier._window_quantile(0.9) > 0.1
    # a cluster at the bottom holds 20 units at least (``calibration_min_samples``)
    verifier._units = list(false_units[:25]) + list(true_units[:20])
    assert verifier._climb() == pytest.approx(np.quantile(true_units[:20], 0.9), rel=1e-12)
    verifier._units = list(false_units[:25]) + list(true_units[:19])
    assert verifier._climb() == verifier._window_quantile(0.9) > 0.1


def test_false_closures_accepted_before_the_first_true_one_do_not_calibrate_the_gate():
    """Odometry 10x more precise than stated (σ0² 0.01); 10 false closures 5 poses long, each 0.3 m and 0.03 rad
    off (alternately left and right), arrive before the first loop closes and pass the stated gate. They are a
    fifth of the accepted closures, above a 0.9 quantile's breakdown point, so the window's quantile keeps σ0² at 1
    and every one stands (measured); σ0² from the lowest cluster is the true closures' and retracts them all (as on
    garage local 500 %, where the first 26 closures accepted were false). σ0² falls 100x or more at once, so every
    closure is tested at the next review and what was rejected meanwhile is judged again: waiting for the next full
    check, true closures met the estimate the false ones bent and 14 of 40 stayed out (measured)."""
    g = _graph(n=80, noise_scale=0.1)
    truth = _truth(80)
    extra = {}
    for n, k in enumerate(range(8, 38, 3)):
        side = 1 if n % 2 == 0 else -1
        offset = gtsam.Pose3(gtsam.Rot3.Rz(0.03 * side), np.array([0.0, 0.3 * side, 0.0]))
        extra[k] = [_closure(k - 5, k, truth[k - 5].between(truth[k]).compose(offset), f"false-{k}")]
    batches = _with_extra(g, extra)
    config = dict(calibration_min_samples=10, full_check_every=10)
    plain = _run(batches, ConsistencyVerifier(ConsistencyConfig(calibration_climb=False, **config)))
    assert plain.verifier.variance_factor == 1.0
    assert [v for k, v in _status(plain).items() if k.startswith("false-")] == ["accepted"] * 10
    climbed = _run(batches, ConsistencyVerifier(ConsistencyConfig(**config)))
    assert climbed.verifier.variance_factor < 0.02
    status = _status(climbed)
    assert [v for k, v in status.items() if k.startswith("false-")] == ["retracted"] * 10
    assert sum(v == "accepted" for k, v in status.items() if k.startswith("true-")) >= 38


def test_same_stream_same_decisions():
    g = _graph()
    batches, _ = outliers.labelled_stream(g, "random", 0.5, 3)
    a = [(d.id, d.status, d.reason) for d in _run(batches).decisions]
    b = [(d.id, d.status, d.reason) for d in _run(batches).decisions]
    assert a == b and a


# ------------------------------------------------------------------------------------------- outlier injection
@pytest.mark.parametrize("policy", outliers.POLICIES)
def test_injection_properties(policy):
    g = _graph(80)
    batches, info = outliers.labelled_stream(g, policy, 0.5, 11)
    assert info.true_closures == 40
    assert info.false_closures == 20
    again, info2 = outliers.labelled_stream(g, policy, 0.5, 11)
    assert [f.id for f in info.false] == [f.id for f in info2.false]
    closures = [(b.index, f) for b in batches for f in b.factors if f["type"] == "loop_closure"]
    assert sum(1 for _, f in closures if f["id"].startswith("true-")) == 40
    falses = [(k, f) for k, f in closures if f["id"].startswith("false-")]
    assert len(falses) == 20
    for k, f in falses:
        i, j = int(f["from"].split("/")[1]), int(f["to"].split("/")[1])
        assert i < j == k  # carried by the batch that adds its later pose
        assert np.allclose(f["information"], INFO)
    if policy.endswith("group"):
        sizes = [len(v) for v in info.groups.values()]
        assert sum(sizes) == 20 and all(10 <= s <= 20 for s in sizes)
        for members in info.groups.values():  # consecutive stretches a+m -> b+m
            assert all(b.i - a.i == 1 and b.j - a.j == 1 for a, b in zip(members, members[1:], strict=False))
    if policy == "local":
        assert all(outliers.LOCAL_GAP[0] <= f.j - f.i <= outliers.LOCAL_GAP[1] for f in info.false)
    assert outliers.labelled_stream(g, policy, 7, 1)[1].false_closures == 7  # absolute count


class _PosesView:
    """A SessionView over fixed poses, with no factors (every gate is as weak as it gets)."""

    def __init__(self, poses: dict[int, gtsam.Pose3]) -> None:
        self.poses = poses

    def pose_estimate(self, key: int) -> gtsam.Pose3:
        return self.poses[key]

    def predicted_pose(self, key: int) -> None:
        return None

    def pose_marginal_covariance(self, key: int) -> np.ndarray:
        return np.eye(6) * 1e6

    def relative_factors(self, start: int = 0) -> tuple[int, list]:
        return start, []


def test_pairwise_test_matches_the_cycle_covariance_by_numerical_derivatives():
    """PCM's d² of two closures: the cycle z_i · T(b_i→b_j) · z_j⁻¹ · T(a_j→a_i), its covariance propagated from
    both measurements' by numerical Jacobians; the compiled test of many pairs equals GTSAM's compositions."""
    import backend.verification.consistency as consistency

    rng = np.random.default_rng(11)
    poses = {k: _random_pose(rng) for k in range(8)}
    ends = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 3), (1, 6), (5, 2)]
    specs = parse_factors([_closure(a, b, gtsam.Pose3(), f"c{m}") for m, (a, b) in enumerate(ends)])
    candidates, covs = [], []
    for m, ((a, b), spec) in enumerate(zip(ends, specs, strict=True)):
        L = np.diag(rng.uniform(0.005, 0.05, 6)) @ np.linalg.qr(rng.normal(size=(6, 6)))[0]
        covs.append(L @ L.T)
        z = poses[a].between(poses[b]).compose(gtsam.Pose3.Expmap(rng.normal(size=6) * 0.01))
        candidates.append(Candidate(m, spec, a, b, z, gtsam.noiseModel.Gaussian.Covariance(covs[-1])))
    verifier = ConsistencyVerifier()
    verifier.decide(candidates, _PosesView(poses))
    pairs = [(i, j) for i in candidates for j in candidates if i.index < j.index]
    compiled = verifier._pairs_d2(pairs)
    np.testing.assert_allclose(compiled, consistency._cycles_d2(*verifier._composed_cycles(pairs)), rtol=1e-11, atol=0)
    for (i, j), d2 in zip(pairs, compiled, strict=True):
        B = poses[i.key_to].between(poses[j.key_to])
        A = poses[j.key_from].between(poses[i.key_from])

        def cycle(d_i, d_j, i=i, j=j, A=A, B=B):
            z_i = i.T_from_to.compose(gtsam.Pose3.Expmap(d_i))
            z_j = j.T_from_to.compose(gtsam.Pose3.Expmap(d_j))
            return gtsam.Pose3.Logmap(z_i.compose(B).compose(z_j.inverse()).compose(A))

        eps, zero = 1e-6, np.zeros(6)
        J_i = np.column_stack([(cycle(eps * u, zero) - cycle(-eps * u, zero)) / (2 * eps) for u in np.eye(6)])
        J_j = np.column_stack([(cycle(zero, eps * u) - cycle(zero, -eps * u)) / (2 * eps) for u in np.eye(6)])
        S = J_i @ covs[i.index] @ J_i.T + J_j @ covs[j.index] @ J_j.T
        e = cycle(zero, zero)
        assert d2 == pytest.approx(float(e @ np.linalg.solve(S, e)), rel=0.05)  # first order in |e| ~ 0.02
        assert d2 == pytest.approx(verifier.pair_consistent(i, j)[1], rel=1e-12)


def test_compiled_cycles_are_gtsams():
    """The compiled pairwise test agrees with GTSAM's compositions pair by pair, on random SE(3) from tiny
    rotations to a few radians, and leaves cycles near a half turn (GTSAM's other branch) to GTSAM."""
    import backend.verification.consistency as consistency

    rng = np.random.default_rng(12)
    T, Z, R, ends, want, half_turns = [], [], [], [], [], []
    for scale in (1e-12, 1e-6, 0.1, 1.0, 3.0):
        for _ in range(30):
            a_i, b_i, a_j, b_j = (gtsam.Pose3.Expmap(np.r_[rng.normal(size=3) * scale, rng.normal(size=3) * 10])
                                  for _ in range(4))
            z_i = a_i.between(b_i).compose(gtsam.Pose3.Expmap(rng.normal(size=6) * scale))
            z_j = a_j.between(b_j)
            covs = []
            for _ in range(2):
                L = np.diag(rng.uniform(0.01, 1.0, 6)) @ np.linalg.qr(rng.normal(size=(6, 6)))[0]
                covs.append(L @ L.T)
            row = len(T)
            T += [p.matrix() for p in (a_i, b_i, a_j, b_j)]
            Z += [z_i.matrix(), z_j.matrix()]
            R += covs
            ends += [(row, row + 1), (row + 2, row + 3)]
            A = a_j.between(a_i)
            tail = b_i.between(b_j).compose(z_j.inverse()).compose(A)
            e = gtsam.Pose3.Logmap(z_i.compose(tail))
            half_turns.append(bool(np.trace(z_i.compose(tail).rotation().matrix()) + 1 < kernels.NEAR_PI))
            S = consistency._cycles_cov(tail.inverse().AdjointMap()[None], A.inverse().compose(z_j).AdjointMap()[None],
                                        covs[0][None], covs[1][None])[0]
            want.append(float(e @ np.linalg.solve(S, e)))
    flip = gtsam.Pose3(gtsam.Rot3.Rz(np.pi - 1e-6), np.ones(3))  # a cycle a half turn short of identity
    row = len(T)
    T += [np.eye(4)] * 4
    Z += [flip.matrix(), np.eye(4)]
    R += [np.eye(6)] * 2
    ends += [(row, row + 1), (row + 2, row + 3)]
    pairs = np.arange(0, len(Z), 2)
    d2, near_pi = kernels.pairs_d2(np.array(T), np.array(Z), np.array(R), np.array(ends, dtype=np.int64), pairs,
                                   pairs + 1)
    assert near_pi.tolist() == half_turns + [True]
    covered = ~near_pi
    np.testing.assert_allclose(d2[covered], np.array(want)[covered[:-1]], rtol=1e-9, atol=1e-12)


def test_group_closures_are_mutually_consistent():
    g = _graph(80)
    ref = g.initial
    _, info = outliers.labelled_stream(g, "random-group", 20, 5, reference=ref)
    f = info.false
    # cycle z_0 · (b_0 -> b_k) · z_k⁻¹ · (a_k -> a_0) is identity up to the injected noise
    for k in range(1, len(f)):
        cycle = (f[0].T_i_j.compose(ref[f[0].j].between(ref[f[k].j])).compose(f[k].T_i_j.inverse())
                 .compose(ref[f[k].i].between(ref[f[0].i])))
        assert np.linalg.norm(gtsam.Pose3.Logmap(cycle)) < 0.5


def test_config_thresholds_are_chi2_quantiles():
    v = ConsistencyVerifier(ConsistencyConfig(gate_probability=0.99))
    assert v.gate == pytest.approx(16.81, abs=0.01)


# ------------------------------------------------------------------------- configuration, state, calibration
def test_session_config_chooses_the_verifier_and_a_checkpoint_restores_it_exactly():
    from backend.session import SessionConfig

    g = _graph()
    truth = _truth(60)
    extra = {45: [_closure(5, 45, gtsam.Pose3(gtsam.Rot3.Rz(2.0), np.array([0.3, 0.2, 0])), "false-x")],
             50: [_closure(8, 50, truth[8].between(truth[50]).compose(gtsam.Pose3(gtsam.Rot3(), [0, 0.4, 0])),
                           "false-y")]}
    batches = _with_extra(g, extra)
    config = SessionConfig(verifier={"name": "consistency"})
    whole = Session("t", config)
    assert isinstance(whole.verifier, ConsistencyVerifier)
    restored = Session("t", config)
    for k, b in enumerate(batches):
        for s in (whole, restored):
            s.apply(parse_factors(b.factors))
        if k == 47:  # mid-stream, with pending candidates (not yet calibrated: 20 closures in all)
            whole.checkpoint()
            # saved as the worker saves it: pickled once the seed is in place, before the review that follows
            # (from_state runs that review again)
            saved: list[bytes] = []
            restored.checkpoint(on_installed=lambda s=restored, out=saved: out.append(pickle.dumps(s.export_state())))
            restored = Session.from_state(pickle.loads(saved[0]))
            assert restored.verifier.variance_factor == whole.verifier.variance_factor
            assert restored.verifier._reviews == whole.verifier._reviews
    assert [d[:-1] for d in map(_astuple, whole.decisions)] == [d[:-1] for d in map(_astuple, restored.decisions)]
    assert _status(whole) == _status(restored)
    for i in (0, 30, 59):
        key = whole.codec.pose(PoseKey("r", i))
        assert whole.pose_estimate(key).equals(restored.pose_estimate(key), 1e-9)


def _astuple(d) -> tuple:
    from dataclasses import astuple

    return astuple(d)


def test_variance_factor_calibrates_a_pessimistic_graph():
    """Odometry and closures 10x more precise than stated (variance factor 0.01): the calibrated gate refuses a
    false closure 0.25 m off that the stated covariances cannot tell from drift."""
    g = _graph(noise_scale=0.1)
    truth = _truth(60)
    z = truth[15].between(truth[55]).compose(gtsam.Pose3(gtsam.Rot3.Rz(0.02), np.array([0.0, 0.25, 0])))
    batches = _with_extra(g, {55: [_closure(15, 55, z, "false-near")]})
    calibrated = _run(batches, ConsistencyVerifier(ConsistencyConfig(calibration_min_samples=10)))
    assert [d.status for d in calibrated.decisions if d.id == "false-near"] == ["rejected"]
    assert 0.001 <= calibrated.verifier.variance_factor <= 0.05
    assert _status(calibrated)["false-near"] == "rejected"
    assert all(v == "accepted" for k, v in _status(calibrated).items() if k.startswith("true-"))
    stated = _run(batches, ConsistencyVerifier(ConsistencyConfig(calibration_min_samples=10, calibrate=False)))
    assert stated.verifier.variance_factor == 1.0
    assert _status(stated)["false-near"] == "accepted"


def test_groups_confirmed_before_the_variance_factor_settles_are_judged_again():
    """sphere2500 (GTSAM's file), local-group 100 %, its first 900 poses, σ0² measured on the estimate: false
    groups near the start are confirmed while σ0² rests on 20 closures and reads near 1; once it rests on 100
    (0.14) they no longer fit the measurements without them and are retracted (27 closures, measured). Judged
    only at confirmation, 25 of them stayed (measured on the first 700 poses, before a closure that lost to a
    rival had to wait while the rival stands; since, no false group is confirmed early there). With σ0² measured
    without the provisional groups (the default) no false group is confirmed early on this stream."""
    from backend import catalogue

    graph = catalogue.load_graph("sphere2500")
    batches, _ = outliers.labelled_stream(graph, "local-group", 1.0, 1)
    # Without the new solves a strained estimate asks for, the time-outs judged again or second sets: they change
    # which groups stand early on this stream (with the time-outs judged again, or second sets, none is confirmed
    # early).
    # Nor with confirmed groups calibrating σ0²: the early false groups' members would join its samples.
    config = ConsistencyConfig(calibrate_without_groups=False, resolve_strained=False, timeout_regates=0,
                               second_set=0, calibrate_confirmed=False)
    session = _run(batches[:900], ConsistencyVerifier(config))
    late = [d for d in session.decisions if "once σ0² settled" in d.reason]
    assert late and all(outliers.is_false(d.id) and d.status == "retracted" for d in late)
    assert session.verifier.settled and not session.verifier._early
    status = _status(session)
    assert not [k for k, v in status.items() if outliers.is_false(k) and v == "accepted"]
    trues = [v for k, v in status.items() if outliers.is_true(k)]
    assert sum(v == "accepted" for v in trues) >= 0.95 * len(trues)


def test_closures_the_gate_rejected_while_the_variance_factor_read_lower_are_judged_again(shared_datasets,
                                                                                           monkeypatch):
    """intel (shared intel.g2o), random 10 %, seed 1, at the strict gate (``clean_odds=0``): σ0² is a quantile
    estimate that rises from 0.0155 to 0.0176 as closures arrive. True closures the gate rejected at d²/σ0²
    28.1-30.7 (> 27.9) are judged again once their d² over the risen σ0² would pass, and accepted on a fresh gate
    (measured: 3); without that they stay rejected."""
    from backend import catalogue

    graph = catalogue.load_graph("intel")
    batches, _ = outliers.labelled_stream(graph, "random", 0.1, 1)
    strict = ConsistencyConfig(clean_odds=0)
    session = _run(batches, ConsistencyVerifier(strict))
    status = _status(session)
    gated_out = {d.id for d in session.decisions
                 if d.status == "rejected" and "against the current estimate" in d.reason}
    again = sorted(k for k in gated_out if status[k] == "accepted")
    assert len(again) >= 2 and all(outliers.is_true(k) for k in again)
    assert not [k for k, v in status.items() if outliers.is_false(k) and v == "accepted"]
    monkeypatch.setattr(ConsistencyVerifier, "_regate_rejected", lambda self: None)
    without = _status(_run(batches, ConsistencyVerifier(strict)))
    assert [without[k] for k in again] == ["rejected"] * len(again)


def _turned_away_then_judged_again(policy: str, fraction: float, poses: int, ids: list[str], status: str,
                                   reason: str, dataset: str = "garage", off: dict | None = None,
                                   clean: bool = True, on: dict | None = None,
                                   session: SessionConfig | None = None) -> None:
    """``dataset`` (seed 1), its first ``poses``: the true closures ``ids`` were turned away (``status``, a reason
    holding ``reason``) and are accepted at the end, with no false closure standing (unless ``clean`` is False: none
    that does not stand without the rule); without the rule (the config ``off``, by default ``moved_factor=0``: no
    :meth:`ConsistencyVerifier._regate_moved`) they stay turned away. ``on``: the config with the rule; ``session``:
    the session's."""
    from backend import catalogue

    batches, _ = outliers.labelled_stream(catalogue.load_graph(dataset), policy, fraction, 1)
    config = session
    session = _run(batches[:poses], ConsistencyVerifier(ConsistencyConfig(**(on or {}))), config)
    turned = {d.id for d in session.decisions if d.status == status and reason in d.reason}
    assert set(ids) <= turned and all(outliers.is_true(k) for k in ids)
    after = _status(session)
    assert [after[k] for k in ids] == ["accepted"] * len(ids)
    without = _status(_run(batches[:poses], ConsistencyVerifier(ConsistencyConfig(**(off or {"moved_factor": 0}))),
                           config))
    assert [without[k] for k in ids] == [status] * len(ids)
    standing = {k for k, v in after.items() if outliers.is_false(k) and v == "accepted"}
    assert standing <= {k for k, v in without.items() if outliers.is_false(k) and v == "accepted"}
    assert not (clean and standing)


def test_closures_rejected_against_an_estimate_that_later_moved_to_them_are_judged_again(shared_datasets):
    """garage (shared parking-garage.g2o), random 10 %, first 620 poses: the three true closures 473..475 -> 591
    (the only ones to it) fail their gates against the dead-reckoned estimate of pose 591 (d²/σ0² 248-1,043). The
    closures that follow correct it, they fit it 8 reviews later, and the full check at review 600 judges them again:
    accepted on fresh gates. Without that they stay rejected to the end of the stream (ATE 0.69 mm against the
    outlier-free 0.30). Run with ``informed_support=0``: on the path where a clique on long legs alone admits no
    candidate whose gate is no evidence, the three are accepted at review 592 on gates of their own."""
    _turned_away_then_judged_again("random", 0.1, 620, ["true-e796", "true-e797", "true-e798"], "rejected",
                                   "against the current estimate", on={"informed_support": 0},
                                   off={"moved_factor": 0, "informed_support": 0})


def test_true_closures_refuted_with_a_false_group_are_judged_again_once_the_estimate_fits_them(shared_datasets):
    """garage (shared parking-garage.g2o), local 100 %, first 650 poses: four true closures 396..398 -> 448/449
    joined a group of 9 with five false ones (cliques that share a member) and were retracted with it at review
    592. They fit the estimate without the group: judged again as new candidates, accepted at review 595. (On this
    path five false closures accepted at reviews 393-546 stand until the fit check retracts them at 601.) Without
    that they stay retracted to the end of the stream (ATE 5.6 mm against the outlier-free 0.30). Run with
    ``timeout_regates=0`` and ``second_set=0``: with candidates judged again after their time-outs the stream takes
    another path, where these four are accepted in a consistent set of 11 and no false closure stands at pose 650
    (and another with second sets), and with each review in an update of its own (``merge_reviews=False``): on
    the path where reviews ride with the next batch, the four are accepted at reviews 449-450 and stay), and with
    ``informed_support=0`` (with it, three of the four are accepted at reviews 468-496, the fourth times out)."""
    _turned_away_then_judged_again("local", 1.0, 650, ["true-e561", "true-e562", "true-e563", "true-e565"],
                                   "retracted", "group of 9 is refuted",
                                   on={"timeout_regates": 0, "second_set": 0, "informed_support": 0},
                                   off={"moved_factor": 0, "second_set": 0, "informed_support": 0},
                                   session=SessionConfig(merge_reviews=False))


def test_candidates_that_waited_in_vain_for_a_consistent_set_are_judged_again_together_once_they_fit(
        shared_datasets):
    """manhattan (shared), local 500 %, first 1,252 poses: six true closures from poses 842-903 to 987-1153 pass
    weak gates (prediction/measurement variance 135-1,626). They arrived over 166 reviews and each was rejected
    after its 50 for want of a consistent set of 3 (the largest, 7-15, without it). Once later closures had
    corrected the estimate they fitted it: the full check at review 1,250 judges them again together, and they are
    accepted at the next review, in a consistent set of 21. Without that (``timeout_regates=0``) they stay
    rejected. (Five false closures stand at pose 1,252 either way, four of them to the end of the stream: this
    row's precision fails.)"""
    # second sets accept them before they time out; with confirmed groups calibrating σ0² the stream takes another
    # path
    _turned_away_then_judged_again("local", 5.0, 1252, ["true-e3902", "true-e3941", "true-e3942", "true-e3948",
                                                        "true-e3974", "true-e3977"], "rejected", "no consistent set",
                                   dataset="manhattan", clean=False,
                                   off={"timeout_regates": 0, "second_set": 0, "calibrate_confirmed": False},
                                   on={"second_set": 0, "calibrate_confirmed": False})


def test_a_candidate_judged_again_after_a_time_out_needs_a_consistent_set_of_candidates_not_of_supports(
        shared_datasets):
    """garage (shared), random-group 500 %, first 350 poses: the false closure 168->217 timed out at review 265 and
    fitted the estimate at a later full check. A candidate that fits the estimate passes the pairwise test
    with every support (the test reads the estimate), so at review 347 it sat in a consistent set of 16 with 15
    supports: enough for a new candidate. Judged again after a time-out, it needs 3 candidates in its set, and stays
    out. Measured on the full row without that condition: it was accepted at review 347 (and retracted at 348), and
    on the path that followed a false closure 981->1509 stood to the end of the stream (ATE 8.3 m)."""
    from backend import catalogue

    batches, _ = outliers.labelled_stream(catalogue.load_graph("garage"), "random-group", 5.0, 1)
    # with second sets the stream takes another course: 168->217 is accepted in a clique at review 233 and
    # retracted at 234, without a time-out, and so it is at 230-231 on the path where a clique on long legs alone
    # admits no candidate whose gate is no evidence; the path traced applies each review in an update of its own
    session = _run(batches[:350], ConsistencyVerifier(ConsistencyConfig(second_set=0, informed_support=0)),
                   SessionConfig(merge_reviews=False))
    history = [(d.batch, d.status, d.reason) for d in session.decisions if d.id == "false-g403-8057"]
    assert any(status == "rejected" and "no consistent set" in why for _, status, why in history)
    again = [(batch, why) for batch, status, why in history if status == "pending" and "after a time-out" in why]
    assert again and "(largest now 16, 1 of them candidates" in again[-1][1]
    assert "accepted" not in {status for _, status, _ in history}


def test_a_clean_stream_is_gated_at_the_clean_quantiles_and_keeps_the_tails_of_its_true_closures(shared_datasets):
    """intel (shared intel.g2o), random 10 %, seed 1: 3 of its 785 true closures read d²/σ0² 32-63 at the end
    against the strict gate's 27.9 (real closures' tails are heavier than χ²'s), and the strict verifier misses
    them (measured: 2 gate rejections and 1 retraction; ATE 5.2 mm against the outlier-free 0.11). Few new
    candidates fail their first gate (78 false in 863), so with ``clean_odds`` 0.25 (the default) the stream is clean,
    and every true closure stands."""
    from backend import catalogue

    graph = catalogue.load_graph("intel")
    batches, _ = outliers.labelled_stream(graph, "random", 0.1, 1)
    verifier = ConsistencyVerifier(ConsistencyConfig(clean_odds=0.25))
    counted_unsettled = []
    count = verifier._count_first_gate

    def record(failed: bool, tail: int) -> None:  # σ0² from fewer closures may be blind (garage random 500 %)
        counted_unsettled.append(not verifier.settled)
        count(failed, tail)

    verifier._count_first_gate = record
    clean = _run(batches, verifier)
    assert len(counted_unsettled) >= 200 and not any(counted_unsettled)
    assert clean.verifier.clean and clean.verifier.gate == pytest.approx(63.2, abs=0.05)
    assert any("χ²(6, 0.99999999999)=63.2" in d.reason for d in clean.decisions if d.status == "accepted")
    strict = _run(batches, ConsistencyVerifier(ConsistencyConfig(clean_odds=0)))
    assert not strict.verifier.clean and strict.verifier.gate == pytest.approx(27.86, abs=0.01)
    for session, missed in ((clean, 0), (strict, 3)):
        status = _status(session)
        assert not [k for k, v in status.items() if outliers.is_false(k) and v == "accepted"]
        assert sum(v != "accepted" for k, v in status.items() if outliers.is_true(k)) == missed


def test_a_contaminated_stream_whose_near_misses_are_tails_is_gated_at_the_clean_quantiles(shared_datasets):
    """intel, random 100 %, seed 1: about one new candidate in two fails its first gate, so the stream is never
    clean. But its strong first gates just beyond the clean gate (the shoulder) are fewer than those between the
    strict and the clean gate (the band: true closures' tails), so the tails open the clean quantiles, and every
    true closure stands (measured: the tails open with 3 in the band and none in the shoulder, 475 first gates
    in, and the stream ends with 10 and 1). Without the tail measure (``tail_odds`` 0) the stream is
    judged exactly as with the clean quantiles turned off, and 3 true closures are lost."""
    from backend import catalogue

    graph = catalogue.load_graph("intel")
    batches, _ = outliers.labelled_stream(graph, "random", 1.0, 1)
    results = {}
    for name, config in (("tails", ConsistencyConfig()), ("no tails", ConsistencyConfig(tail_odds=0)),
                         ("strict", ConsistencyConfig(clean_odds=0))):
        verifier = ConsistencyVerifier(config)
        modes = []
        set_mode = verifier._set_mode

        def record(verifier=verifier, set_mode=set_mode, modes=modes) -> None:
            set_mode()
            modes.append((verifier.clean, verifier.tail_clean, verifier.gate))
        verifier._set_mode = record
        results[name] = (_run(batches, verifier), modes)
    session, modes = results["tails"]
    assert not any(clean for clean, _, _ in modes)
    assert any(tails for _, tails, _ in modes) and modes[-1][1]
    assert all(gate == pytest.approx(63.2, abs=0.05) for _, tails, gate in modes if tails)
    band, shoulder = session.verifier._tail_counts[1:]
    assert band >= 3 and shoulder <= band
    session, modes = results["no tails"]
    assert modes and {gate for _, _, gate in modes} == {session.verifier.strict_gate}
    strict = results["strict"][0]
    assert [(d.id, d.status, d.reason) for d in session.decisions] == [
        (d.id, d.status, d.reason) for d in strict.decisions]
    for session, missed in ((results["tails"][0], 0), (strict, 3)):
        status = _status(session)
        assert not [k for k, v in status.items() if outliers.is_false(k) and v == "accepted"]
        assert sum(v != "accepted" for k, v in status.items() if outliers.is_true(k)) == missed


def test_the_tails_open_the_clean_quantiles_only_while_the_shoulder_is_no_fuller_than_the_band():
    """False claims spread over a wide range of d², so where they reach the gate they fill the shoulder (d²/σ0²
    beyond the clean gate, up to ``tail_shoulder`` clean gates) as much as the band: measured on manhattan local
    500 % (seed 1), 2 false and 1 true strong first gates in the band against 12 false in the shoulder. Weak gates
    are not counted (any claim passes a weak gate), nor the first gates beyond the shoulder."""
    verifier = ConsistencyVerifier()
    clean_gate = float(chi2.ppf(verifier.config.clean_gate_probability, 6))
    entry = SimpleNamespace(R=np.eye(6))
    strong, weak = np.eye(6) * 2.0, np.eye(6) * 30.0  # prediction/measurement variance 1 and 29
    assert verifier._tail_of(entry, strong, 20.0, float("inf")) == 0  # passes the strict gate
    assert verifier._tail_of(entry, strong, 40.0, float("inf")) == 1
    assert verifier._tail_of(entry, weak, 40.0, float("inf")) == 0
    assert verifier._tail_of(entry, strong, 2 * clean_gate, float("inf")) == 2
    assert verifier._tail_of(entry, strong, 17 * clean_gate, float("inf")) == 0
    for tail in [0] * 300 + [1] * 3 + [2] * 3:
        verifier._count_first_gate(True, tail)
    verifier._set_mode()
    assert verifier.tail_clean and not verifier.clean and verifier.gate == pytest.approx(clean_gate)
    verifier._count_first_gate(True, 2)
    verifier._set_mode()
    assert not verifier.tail_clean and verifier.gate == verifier.strict_gate
    few = ConsistencyVerifier()
    for tail in [0] * 300 + [1] * 2:
        few._count_first_gate(True, tail)
    assert not few.tail_clean  # tail_min: 3 in the band at least
    window = ConsistencyVerifier(ConsistencyConfig(contamination_window=250))
    for tail in [1] * 3 + [0] * 250:
        window._count_first_gate(True, tail)
    assert window._tail_counts == [250, 0, 0] and not window.tail_clean
    state = window.export_state()
    del state["_tails"]  # a checkpoint from before the tail measure
    restored = ConsistencyVerifier(ConsistencyConfig(contamination_window=250))
    restored.restore_state(state)
    assert len(restored._tails) == len(restored._first_gates) and restored._tail_counts == [250, 0, 0]


def test_a_checkpoint_of_pair_verdicts_restores_them_as_they_were():
    """Checkpoints before the clean quantiles cached a pair's verdict, not its d²: a restored verdict is kept."""
    verifier = ConsistencyVerifier()
    state = verifier.export_state()
    state["_pairs"] = {(1, 2): True, (3, 4): False, (5, 6): 12.5}
    verifier.restore_state(state)
    assert verifier._pair_ok(2, 1) and not verifier._pair_ok(3, 4) and verifier._pair_ok(5, 6)
    assert not verifier._pair_ok(7, 8)
    assert "_pairs" not in verifier.__dict__  # held as rows from then on
    stricter = ConsistencyVerifier()
    stricter.restore_state({**state, "strict_gate": 10.0})  # an older checkpoint's d² is judged at its strict gate
    assert not stricter._pair_ok(5, 6) and stricter._pair_ok(1, 2)


def test_the_pairwise_test_stays_strict_while_the_stream_is_clean():
    """Weakly gated candidates rest on the pairwise test alone: w10000 random 10 % (seed 1) let 41 false ones into
    cliques under the clean quantile, and lost ATE 1.3 -> 70.8 mm (measured)."""
    verifier = ConsistencyVerifier(ConsistencyConfig(clean_odds=0.25))
    verifier.gate = float(chi2.ppf(verifier.config.clean_gate_probability, 6))  # what a clean stream gates at
    state = verifier.export_state()
    state["_pairs"] = {(1, 2): 40.0, (3, 4): 20.0}
    verifier.restore_state(state)
    assert verifier.gate > 40.0 > verifier.strict_gate > 20.0
    assert not verifier._pair_ok(1, 2) and verifier._pair_ok(3, 4)


def _clean_verifier() -> ConsistencyVerifier:
    """A verifier whose stream reads clean (300 first gates passed once σ0² settled): at the clean quantiles."""
    verifier = ConsistencyVerifier(ConsistencyConfig(clean_odds=0.25))
    verifier._first_gates, verifier._failed_first = [False] * 300, 0
    verifier._set_mode()
    assert verifier.clean and verifier.gate == pytest.approx(63.2, abs=0.05) and verifier.strict_gate < 28
    return verifier


def test_a_clean_stream_gates_strong_candidates_at_the_clean_quantile_and_weak_ones_at_the_strict(monkeypatch):
    """A weakly gated candidate is decided by mutual support, and false groups pass their first gates behind weak
    gates, so the stream's contamination measure cannot see them (w10000 local-group 100 %, seed 1: 158 false
    closures against 149 with every test clean). A strong gate at d²/σ0² 40 passes a clean stream's gate (63.2); a
    weak one at 40 fails, at 20 it waits for support."""
    rng = np.random.default_rng(3)
    poses = {k: _random_pose(rng) for k in range(6)}
    ends = [(0, 1), (2, 3), (4, 5)]
    specs = parse_factors([_closure(a, b, poses[a].between(poses[b]), f"c{m}") for m, (a, b) in enumerate(ends)])
    candidates = [Candidate(m, spec, a, b, poses[a].between(poses[b]), gtsam.noiseModel.Isotropic.Sigma(6, 0.1))
                  for m, ((a, b), spec) in enumerate(zip(ends, specs, strict=True))]
    d2 = {0: 40.0, 1: 40.0, 2: 20.0}
    ratio = {0: 2.0, 1: 20.0, 2: 20.0}  # prediction/measurement variance: 0 strong, 1 and 2 weak

    def innovation(self, c, view=None, exact=False):
        self._entries[c.index].raw_d2 = d2[c.index] * self.variance_factor
        return np.zeros(6), np.eye(6), d2[c.index]

    monkeypatch.setattr(ConsistencyVerifier, "innovation", innovation)
    monkeypatch.setattr(ConsistencyVerifier, "_ratio", lambda self, entry, S: ratio[entry.candidate.index])
    verifier = _clean_verifier()
    decisions = {d.candidate.index: d for d in verifier.decide(candidates, _PosesView(poses))}
    assert [decisions[i].status for i in range(3)] == ["accepted", "rejected", "pending"]
    assert "χ²(6, 0.99999999999)=63.2" in decisions[0].reason
    assert "χ²(6, 0.9999)=27.9" in decisions[1].reason and "≤ 27.9 but a weak gate" in decisions[2].reason
    strict = ConsistencyVerifier(ConsistencyConfig(clean_odds=0))
    assert [d.status for d in strict.decide(candidates, _PosesView(poses))] == ["rejected", "rejected", "pending"]


def test_a_clean_stream_fit_checks_a_provisional_member_with_a_widened_kernel_at_the_strict_quantile(monkeypatch):
    """Behind a kernel widened to its innovation, a closure accepted on mutual support pulls the map to itself
    until it fits: w10000 random 10 % (seed 1, clean mode), a false member 614→1957 at k=122 read residual² 43.3,
    stood under the clean quantile (73.0) and 5,914 closures were retracted. At 43.3 it is retracted (38.3); a
    member at the default k=5, a closure accepted on its own gate, and a client's kernel keep the clean quantile
    (intel's true member 346→1375 at k=5)."""
    from backend.factors.specs import RobustKernel
    from backend.verification.base import Status
    from backend.verification.consistency import _Entry

    z = gtsam.Pose3()
    plain, client = parse_factors([_closure(0, 1, z, "plain"),
                                   {**_closure(0, 1, z, "client"), "kernel": {"name": "cauchy", "parameter": 122.0}}])
    verifier = _clean_verifier()

    def accepted(index, spec, group, k):
        candidate = Candidate(index, spec, 0, 1, z, gtsam.noiseModel.Isotropic.Sigma(6, 0.1))
        entry = _Entry(candidate, np.eye(6), np.eye(6), Status.ACCEPTED, -1, group=group,
                       kernel=RobustKernel(name="cauchy", parameter=k))
        verifier._entries[index] = entry
        return entry

    cases = [accepted(0, plain, 3, 122.0), accepted(1, plain, 3, 5.0), accepted(2, plain, None, 122.0),
             accepted(3, client, 3, 122.0)]
    assert [round(verifier._fit_gate(e), 1) for e in cases] == [38.3, 73.0, 73.0, 73.0]
    monkeypatch.setattr(ConsistencyVerifier, "_residuals2", lambda self, entries: np.full(len(entries), 43.3))
    retracted = verifier._fit_check(full=True)
    assert [d.candidate.index for d in retracted] == [0] and "(widened kernel)" in retracted[0].reason
    assert [e.status for e in cases] == ["retracted", "accepted", "accepted", "accepted"]
    strict = ConsistencyVerifier(ConsistencyConfig(clean_odds=0))
    assert {round(strict._fit_gate(e), 1) for e in cases} == {38.3}


@pytest.mark.parametrize("ratio", [2.0, 50.0])
def test_a_closure_that_lost_to_a_standing_rival_is_not_accepted_by_a_clique(monkeypatch, ratio):
    """A candidate that lost the pairwise test to a closure of its batch waits while that closure stands, whatever
    its gate (strong or weak) and whatever clique it is in: the pool holds only the most recent supports, so the
    rival need not be in it (measured on manhattan local 100 % with 5 supports: a false closure 2954->2964, 0.58
    m off, was accepted in a set of 5 without its rival). Once the rival is retracted, the clique decides."""
    from backend.verification.base import Status
    from backend.verification.consistency import _Entry

    z = gtsam.Pose3()
    spec = parse_factors([_closure(0, 1, z, "c")])[0]
    verifier = ConsistencyVerifier()
    for index in range(4):
        candidate = Candidate(index, spec, 0, 1, z, gtsam.noiseModel.Isotropic.Sigma(6, 0.1))
        verifier._entries[index] = _Entry(candidate, np.eye(6), np.eye(6), Status.PENDING, 0, reviews=1)
    entry, rival = verifier._entries[0], verifier._entries[1]
    entry.gated, entry.rivals, rival.status = (verifier._paths.version, 1.0, ratio), (1,), Status.ACCEPTED
    monkeypatch.setattr(ConsistencyVerifier, "_max_clique", lambda self, pool: ([0, 2, 3], False))
    accepted = []
    monkeypatch.setattr(ConsistencyVerifier, "_accept", lambda self, e, why: accepted.append(e.candidate.index))
    verifier._pending = [0]
    verifier._judge_pending()
    assert accepted == [] and verifier._pending == [0]
    assert "inconsistent with 1 closure(s) that won over it" in entry.reason
    rival.status = Status.RETRACTED
    verifier._judge_pending()
    assert accepted == [0]


def _pool_verifier(config: ConsistencyConfig, n: int, pending: int) -> ConsistencyVerifier:
    """A verifier holding ``n`` candidates 0 -> 1 with an identity measurement: the first ``pending`` of them pending
    behind a weak gate that passed, the others accepted (the supports of a clique search)."""
    from backend.verification.base import Status
    from backend.verification.consistency import _Entry

    z = gtsam.Pose3()
    spec = parse_factors([_closure(0, 1, z, "c")])[0]
    verifier = ConsistencyVerifier(config)
    for index in range(n):
        candidate = Candidate(index, spec, 0, 1, z, gtsam.noiseModel.Isotropic.Sigma(6, 0.1))
        verifier._entries[index] = _Entry(candidate, np.eye(6), np.eye(6),
                                          Status.PENDING if index < pending else Status.ACCEPTED, 0, reviews=1)
        if index < pending:
            verifier._entries[index].gated = (verifier._paths.version, 1.0, 50.0)
    verifier._accepted = list(range(pending, n))
    return verifier


@pytest.mark.parametrize(("agree", "share", "accepted"), [(4, 0.8, True), (3, 0.8, False), (4, 0.0, False),
                                                          (2, 0.4, True), (1, 0.2, False)])
def test_a_candidate_outside_the_maximum_clique_joins_the_members_it_agrees_with(monkeypatch, agree, share,
                                                                                    accepted):
    """``support_share``: the maximum clique over the pool is often the accepted closures that support it, so a
    weakly gated candidate that one of them refuses is left out of it; it joins the members it agrees with when
    they are ``support_share`` of the clique, and ``min_support - 1`` at least. Its group is the one of a member
    it joins. Off (0) by default, nothing joins."""
    verifier = _pool_verifier(ConsistencyConfig(support_share=share), 6, pending=1)
    verifier._groups[7] = (0, [1])
    verifier._entries[1].group = 7
    verifier._pair_rows[0] = ({1, 2, 3, 4, 5}, set(range(1, 1 + agree)))
    monkeypatch.setattr(ConsistencyVerifier, "_max_clique", lambda self, pool: ([1, 2, 3, 4, 5], False))
    joined = []
    monkeypatch.setattr(ConsistencyVerifier, "_accept", lambda self, e, why: joined.append((e.group, why)))
    verifier._pending = [0]
    verifier._judge_pending()
    assert bool(joined) == accepted and verifier._pending == ([] if accepted else [0])
    if accepted:
        assert joined == [(7, joined[0][1])] and f"agrees with {agree} of the maximum clique of 5" in joined[0][1]
    assert ConsistencyConfig().support_share == 0


@pytest.mark.parametrize("informative, second_set, conflicts, calibrated, pair_d2, accepted", [
    (False, 2, False, True, 10.0, True), (True, 2, False, True, 10.0, False), (False, 0, False, True, 10.0, False),
    (False, 3, False, True, 10.0, False), (False, 2, True, True, 10.0, False), (False, 2, False, False, 10.0, False),
    (False, 2, False, True, 20.0, False)])
def test_weak_candidates_outside_the_maximum_clique_are_accepted_as_a_second_consistent_set(
        monkeypatch, informative, second_set, conflicts, calibrated, pair_d2, accepted):
    """``second_set``: two weakly gated candidates that agree with each other but not with one of the supports
    (the maximum clique) are accepted together, in one new group, unless that conflict is informative (short
    legs), the set is smaller than ``second_set``, one of them passed its gate only without the groups it
    contradicts (it must win a consistent set of ``min_support``), σ0² is not known yet, or their agreement fails
    over σ0² (:meth:`_agree`; here 0.5: d² 20 reads 40 > 27.9)."""
    verifier = _pool_verifier(ConsistencyConfig(second_set=second_set), 7, pending=2)
    verifier._entries[1].conflicts = conflicts
    verifier._units = [1.0] * (verifier.config.calibration_min_samples if calibrated else 0)
    verifier.variance_factor = 0.5
    monkeypatch.setattr(ConsistencyVerifier, "_agree", lambda self, cands: pair_d2 / verifier.variance_factor
                        <= verifier.strict_gate)
    supports = {2, 3, 4, 5, 6}
    verifier._pair_rows[0] = ({1} | supports, {1, 3, 4, 5, 6})  # 0 fails with the support 2
    verifier._pair_rows[1] = ({0} | supports, {0} | supports)
    monkeypatch.setattr(ConsistencyVerifier, "_max_clique",
                        lambda self, pool: (sorted(supports) if 2 in pool else list(pool), False))
    monkeypatch.setattr(ConsistencyVerifier, "_informative", lambda self, i, j: informative)
    joined = []
    monkeypatch.setattr(ConsistencyVerifier, "_accept", lambda self, e, why: joined.append((e.group, why)))
    verifier._pending = [0, 1]
    verifier._judge_pending()
    assert len(joined) == (2 if accepted else 0) and verifier._pending == ([] if accepted else [0, 1])
    if accepted:
        assert joined[0][0] == joined[1][0] is not None
        assert all("in a second consistent set of 2, in no informative conflict with the maximum clique of 5"
                   in why for _, why in joined)


def test_a_pairwise_test_is_informative_when_the_ends_lie_close_along_the_odometry():
    """``_informative``: each end of one closure within ``informative_span`` poses of an end of the other along one
    chain of odometry, in either orientation."""
    verifier = ConsistencyVerifier(ConsistencyConfig(informative_span=50))
    rng = np.random.default_rng(2)
    poses = [gtsam.Pose3()]
    for k in range(1, 120):
        poses.append(poses[-1].compose(_random_pose(rng)))
        verifier._paths.add(k - 1, k, np.eye(6), poses[k], poses[k - 1].between(poses[k]))

    def closure(a: int, b: int) -> Candidate:
        spec = parse_factors([_closure(a, b, gtsam.Pose3(), "c")])[0]
        return Candidate(0, spec, a, b, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.1))

    assert verifier._informative(closure(10, 60), closure(12, 58))
    assert verifier._informative(closure(10, 100), closure(98, 12))  # stated the other way round
    assert verifier._informative(closure(10, 100), closure(60, 110))  # 50 and 10 poses apart
    assert not verifier._informative(closure(10, 100), closure(61, 110))  # 51
    assert not verifier._informative(closure(10, 60), closure(80, 95))
    assert not verifier._informative(closure(10, 60), closure(12, 200))  # 200 is not in the graph


def test_a_second_set_agrees_over_the_variance_factor_with_the_odometry_of_its_legs(monkeypatch):
    """``_agree``: two closures of one loop, each 0.05 m and 0.01 rad off the truth (stated 0.01 m), agree when
    the cycle's legs (two odometry steps, 0.1 m each) are in its covariance, and not without them; a claim 2 m
    off does not; nor do they when σ0² says the stated covariances are 1,000 times too large; a leg off every
    chain fails."""
    from backend.verification.base import Status
    from backend.verification.consistency import _Entry

    rng = np.random.default_rng(4)
    poses = {0: gtsam.Pose3()}
    verifier = ConsistencyVerifier()
    for k in range(1, 40):
        step = gtsam.Pose3(gtsam.Rot3.Yaw(0.1), gtsam.Point3(1.0, 0.0, 0.0))
        poses[k] = poses[k - 1].compose(step)
        verifier._paths.add(k - 1, k, np.diag([1e-4] * 3 + [1e-2] * 3), poses[k], step)
    verifier._view = _PosesView(poses)

    def closure(index: int, a: int, b: int, offset: float = 0.0) -> Candidate:
        noise = np.r_[0.01 * rng.normal(size=3), 0.05 * rng.normal(size=3) + [offset, 0, 0]]
        z = poses[a].between(poses[b]).compose(gtsam.Pose3.Expmap(noise))
        spec = parse_factors([_closure(a, b, z, f"c{index}")])[0]
        model = gtsam.noiseModel.Diagonal.Sigmas(np.r_[[0.01] * 3, [0.01] * 3])  # stated 5x too tight in t
        candidate = Candidate(index, spec, a, b, z, model)
        R = np.diag(np.r_[[1e-4] * 3, [1e-4] * 3])
        verifier._entries[index] = _Entry(candidate, R, np.linalg.inv(R), Status.PENDING, 0)
        return candidate

    i, j, far = closure(0, 5, 30), closure(1, 7, 32), closure(2, 7, 32, offset=2.0)
    assert verifier._agree([i, j])
    assert not verifier._agree([i, far])
    legs = verifier._paths.chain_world
    monkeypatch.setattr(verifier._paths, "chain_world", lambda a, b: 0 * legs(a, b))
    assert not verifier._agree([i, j])  # the legs' odometry is what lets them agree
    monkeypatch.setattr(verifier._paths, "chain_world", legs)
    verifier.variance_factor = 1e-3
    assert not verifier._agree([i, j])
    verifier.variance_factor = 1.0
    poses[1000] = poses[32]  # a pose no chain holds
    assert not verifier._agree([i, closure(3, 7, 1000)])


def test_what_a_weak_gate_rejected_is_judged_again_only_at_the_strict_quantile():
    """σ0² rising (or the stream turning clean) re-opens gate rejections whose d² would pass today's gate, but only
    the strict gate for those a weak gate rejected: measured on w10000 local-group 100 % (seed 1), 7 false
    candidates rejected at d²/σ0² 34-57 and judged again at the clean gate passed fresh weak gates and joined a
    clique of 45 (158 false closures at the end against 149)."""
    from backend.verification.base import Status
    from backend.verification.consistency import _Entry

    verifier = _clean_verifier()
    verifier.variance_factor = 0.01
    for index, weak in ((0, False), (1, True)):  # both rejected at d²/σ0² 40: above 27.9, within 63.2
        entry = _Entry(None, np.eye(6), np.eye(6), Status.REJECTED, 0)
        entry.raw_d2, entry.weak = 40.0 * verifier.variance_factor, weak
        verifier._entries[index] = entry
        verifier._gate_rejected.add(index)
    verifier._regate_rejected()
    assert verifier._pending == [0] and verifier._gate_rejected == {1}


def test_a_clean_stream_judges_provisional_groups_at_the_strict_quantile(monkeypatch):
    """Groups are judged by mutual support against the measurements without them, which the contamination measure
    cannot see either: a group whose median reads d²/σ0² 40 is refuted in a clean stream too (gate 63.2)."""
    monkeypatch.setattr(ConsistencyVerifier, "_group_d2", lambda self, live, hidden: 40.0)
    verifier = _clean_verifier()
    verifier._groups = {1: (0, [])}
    verifier._check_groups(full=False)
    assert not verifier._groups


def test_closures_that_lean_on_a_group_through_its_dependents_are_hidden_when_it_is_judged_again():
    """sphere2500 (GTSAM's file), local-group 500 %, its first 250 poses: a false group between poses 5-23 and
    28-50 joined a true group before σ0² settled; false closures of the same claim were accepted on strong gates
    that leaned on the group, some only through each other. Kept in the measurements the group's members were
    judged against once σ0² settled, they made all 19 false members fit, and all stood (measured, with 174 of
    the 200 true closures accepted; 16 false closures at the end of the stream). Hidden, the group fails there
    and is retracted with its true members, which are judged again."""
    from backend import catalogue

    graph = catalogue.load_graph("sphere2500")
    batches, _ = outliers.labelled_stream(graph, "local-group", 5.0, 1)
    session = _run(batches[:250])
    late = [d for d in session.decisions if "once σ0² settled" in d.reason]
    assert any(outliers.is_false(d.id) and d.status == "retracted" for d in late)
    status = _status(session)
    assert not [k for k, v in status.items() if outliers.is_false(k) and v == "accepted"]
    trues = [v for k, v in status.items() if outliers.is_true(k)]
    assert sum(v == "accepted" for v in trues) >= 0.9 * len(trues)


def test_the_variance_factor_is_measured_without_the_provisional_groups(shared_datasets):
    """garage (shared parking-garage.g2o), local-group 50 %, first 700 poses: false groups are accepted
    from pose 71 on, before any true closure, and bend the map. Measured on that estimate, the true closures that
    follow set σ0² to 0.24 (garage's is 1e-3) and 72 false closures stand; measured against the odometry and the
    confirmed closures, σ0² is 1e-3 and every false group is refuted."""
    from backend import catalogue

    graph = catalogue.load_graph("garage")
    batches, _ = outliers.labelled_stream(graph, "local-group", 0.5, 1)
    session = _run(batches[:700])
    status = _status(session)
    assert not [k for k, v in status.items() if outliers.is_false(k) and v == "accepted"]
    assert session.verifier.variance_factor < 0.01
    trues = [v for k, v in status.items() if outliers.is_true(k)]
    assert sum(v == "accepted" for v in trues) >= 0.85 * len(trues)


def test_false_closures_carried_by_a_true_group_are_refuted_on_their_own(shared_datasets):
    """garage (shared parking-garage.g2o), local-group 10 %, first 760 poses: before σ0² is known (it settles
    at 1e-3) the uncalibrated pairwise test lets true closures join false groups (24 true and 20 false in one);
    the group's median d² is a true one's and fits, while each false one, on its own, fails against the
    measurements without the groups (620-820 once σ0² settles). Judged only by the median, 25 false closures of
    two groups stay (measured)."""
    from backend import catalogue

    graph = catalogue.load_graph("garage")
    batches, _ = outliers.labelled_stream(graph, "local-group", 0.1, 1)
    session = _run(batches[:760])
    status = _status(session)
    assert not [k for k, v in status.items() if outliers.is_false(k) and v == "accepted"]
    strays = [d for d in session.decisions if "while its group of" in d.reason]
    assert strays and all(outliers.is_false(d.id) and d.status == "retracted" for d in strays)
    trues = [v for k, v in status.items() if outliers.is_true(k)]
    assert sum(v == "accepted" for v in trues) >= 0.95 * len(trues)


def test_a_confirmed_group_is_reopened_and_refuted_when_a_later_group_fits_only_without_it(shared_datasets):
    """garage (shared parking-garage.g2o), random-group 100 %, first 1,420 poses: a false group between poses
    120-139 and 950-969 (20-29 m off) passes every check of its time and is confirmed; at pose 1,407 a group of
    true closures from poses 87-109 to 1390-1411 fails against the measurements with it, fits without it, and
    re-opens it. Re-opened, each member must pass the gate on its own, and the 20 false ones are refuted.
    Without the appeal the 20 stay, and all 74 true closures of that loop are refused (measured)."""
    from backend import catalogue

    graph = catalogue.load_graph("garage")
    batches, _ = outliers.labelled_stream(graph, "random-group", 1.0, 1)
    session = _run(batches[:1420])
    status = _status(session)
    assert not [k for k, v in status.items() if outliers.is_false(k) and v == "accepted"]
    reopened = {d.id for d in session.decisions if "re-opened by a later group" in d.reason}
    assert reopened and all(i.startswith("false-g40-") and status[i] == "retracted" for i in reopened)


def _odometry_laps_with_a_false_group(n: int) -> tuple[PoseGraph, list[gtsam.Pose3], dict[int, list[dict]]]:
    """``n`` poses of the square walk with odometry alone, and a false group (5..9 -> 45..49, 1.4 m aside, ids
    ``false-g0-45..49``) that fits the weak dead reckoning of a lap: ``(graph, truth, {pose: [closure]})``."""
    g = _graph(n)
    odometry = PoseGraph("square", planar=False, edges=[e for e in g.edges if e.j == e.i + 1], initial=g.initial,
                         has_vertices=True)
    truth = _truth(n)
    D = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 1.4, 0]))
    extra = {j: [_closure(j - 40, j, truth[j - 40].inverse().compose(D).compose(truth[j]), f"false-g0-{j}")]
             for j in range(45, 50)}
    return odometry, truth, extra


def _late_loop_against_a_confirmed_false_group(contest: bool, late: range = range(50, 65)) -> Session:
    """Three laps of the square walk with odometry alone; a false group (5..9 -> 45..49, 1.4 m aside) fits the
    weak dead reckoning of a lap: 3 members in a consistent set at d² 24-26 ≤ 27.9, then 2 dependents on strong
    gates through them. It is confirmed at the full check of review 100. At pose 105 a front-end reports the true
    closures ``j - 40 -> j`` for ``late`` (by default 10..24 -> 50..64) late: their lightest path runs through the
    group, so the estimate it bent refuses most of them (d² 30-179)."""
    odometry, truth, extra = _odometry_laps_with_a_false_group(155)
    extra[105] = [_closure(j - 40, j, truth[j - 40].between(truth[j]), f"true-late-{j}") for j in late]
    # calibrate=False: five closures would not calibrate σ0², and a group is confirmed only once it is
    config = ConsistencyConfig(contest_confirmed=contest, confirm_after=5, calibrate=False)
    return _run(_with_extra(odometry, extra), ConsistencyVerifier(config))


def test_a_confirmed_false_group_is_refuted_by_a_larger_later_loop_that_fits_only_without_it():
    """With ``contest_confirmed`` the late closures the estimate refuses wait to compete with the confirmed group
    (they fit the measurements without it, d² 2-3); 10 of them form a consistent set, more than the group's 3
    members, and are accepted; the group is then refuted by the measurements without it and all 15 stand. Without
    the rule the group stands and 7 of the 15 are rejected (measured)."""
    session = _late_loop_against_a_confirmed_false_group(contest=True)
    status = _status(session)
    contests = {d.id for d in session.decisions if "confirmed ones included" in d.reason}
    assert contests and all(k.startswith("true-late-") for k in contests)
    assert not [k for k, v in status.items() if k.startswith("false-") and v == "accepted"]
    assert [v for k, v in status.items() if k.startswith("true-late-")] == ["accepted"] * 15
    without = _status(_late_loop_against_a_confirmed_false_group(contest=False))
    assert [v for k, v in without.items() if k.startswith("false-")] == ["accepted"] * 5
    assert sum(v != "accepted" for k, v in without.items() if k.startswith("true-late-")) >= 5


def test_a_contest_with_a_confirmed_group_needs_more_candidates_than_the_group_has_members():
    """The same late loop with 3 closures (10..12 -> 50..52): they wait to compete with the group and form a
    consistent set of ``min_support``, but 3 do not outnumber its 3 members, so they time out and the group stands.
    With 4 (measured) they are accepted and the group is refuted."""
    session = _late_loop_against_a_confirmed_false_group(contest=True, late=range(50, 53))
    status = _status(session)
    assert any("confirmed ones included" in d.reason for d in session.decisions)
    assert [v for k, v in status.items() if k.startswith("false-")] == ["accepted"] * 5
    late = [d for d in session.decisions if d.id.startswith("true-late-") and d.status == "rejected"]
    assert {d.id for d in late} == {f"true-late-{j}" for j in range(50, 53)}
    assert all("with more than 3 candidates (the live members of the confirmed group" in d.reason for d in late)
    assert not [k for k, v in status.items() if k.startswith("true-late-") and v == "accepted"]


def _group_refuted_after_the_fit_check_took_a_member(monkeypatch, old: bool) -> Session:
    """Two laps of the square walk with odometry alone and a false group (5..9 -> 45..49, 1.4 m aside) that fits
    the weak dead reckoning: provisional (never confirmed, ``confirm_after`` 1,000). The fit check is made to
    retract the member 5->45 at review 51, and the group is made to fail its test at the full check of review 100;
    the other members still hold their bend there. ``old``: a refuted group's members the fit check had retracted
    are not refuted with it (the rule before)."""
    def fit_gate(self, entry):
        return -1.0 if self._reviews == 51 and entry.candidate.spec.id == "false-g0-45" else real_gate(self, entry)

    def group_d2(self, live, hidden):
        return 1e6 if self._reviews == 100 else real_d2(self, live, hidden)

    real_gate, real_d2 = ConsistencyVerifier._fit_gate, ConsistencyVerifier._group_d2
    monkeypatch.setattr(ConsistencyVerifier, "_fit_gate", fit_gate)
    monkeypatch.setattr(ConsistencyVerifier, "_group_d2", group_d2)
    if old:
        monkeypatch.setattr(ConsistencyVerifier, "_fitted_out", lambda self, indices: [])
    odometry, _, extra = _odometry_laps_with_a_false_group(110)
    config = ConsistencyConfig(confirm_after=1000, calibrate=False)
    return _run(_with_extra(odometry, extra)[:102], ConsistencyVerifier(config))


def test_members_the_fit_check_retracted_are_refuted_with_their_group(monkeypatch):
    """A refuted group's claim falls for all its members: the one the fit check took out earlier is not re-admitted
    at the full check that refutes the group, against the estimate its group-mates bent (it fits there: residual²
    5.7, and it stands to the end under the rule before). Nor are the group's live members judged again as new
    candidates in that review: against the same estimate they were accepted again at the next review (measured).
    On odometry alone the bend costs nothing, so the two closures that leaned on the group stand either way.
    Measured on w10000 random-group 100 % with ``contest_confirmed`` (seed 1): 10 members of a false group the
    fit check had retracted were re-admitted at the full check that refuted its other 4 (residual² 3-20)."""
    session = _group_refuted_after_the_fit_check_took_a_member(monkeypatch, old=False)
    member = [d for d in session.decisions if d.id == "false-g0-45"]
    assert [d.status for d in member][-2:] == ["retracted", "retracted"]
    assert "retracted by the fit check, then its group of 2 is refuted" in member[-1].reason
    assert not [d for d in member if "re-admitted" in d.reason]
    status = _status(session)
    assert [status[f"false-g0-{j}"] for j in (45, 46, 47)] == ["retracted"] * 3
    assert not [d for d in session.decisions if d.id in ("false-g0-46", "false-g0-47") and d.batch > 100]
    monkeypatch.undo()
    before = _group_refuted_after_the_fit_check_took_a_member(monkeypatch, old=True)
    assert [d for d in before.decisions if d.id == "false-g0-45" and "re-admitted: fits the estimate again" in d.reason]


def test_an_estimate_refuted_groups_left_in_another_basin_is_solved_again(shared_datasets):
    """garage (shared parking-garage.g2o), local 100 %, first 700 poses: false groups refuted at pose 591
    leave the estimate bent where iSAM2 and a solve from it stay (without the new solve, graph error 3.63 at pose
    700 against 0.105 for a solve from dead reckoning; odometry factors strained to 80 calibrated residual²; 529
    true closures later fail the gate against the bent estimate). The strain makes the verifier ask for a solve
    from dead reckoning, which the session keeps: its estimate is then where that solve ends (measured)."""
    from backend import catalogue
    from backend.session import _dead_reckoning

    graph = catalogue.load_graph("garage")
    batches, _ = outliers.labelled_stream(graph, "local", 1.0, 1)
    session = _run(batches[:700])
    start = _dead_reckoning(session._active_records(), session.estimate())
    solved = gtsam.LevenbergMarquardtOptimizer(session.graph(), start).optimize()
    assert session.error() <= 1.01 * session.graph().error(solved)


def test_least_squares_growth_of_one_closure_is_its_mahalanobis_distance_against_the_exact_marginal():
    """Adding one closure to a graph (odometry and true closures) raises its least-squares minimum by the
    closure's d² against GTSAM's exact joint marginal of its poses (to first order: a closure a few σ off); a
    closure left out is left out of the solve."""
    g = _graph()
    X = gtsam.symbol("x", 0)
    paths, graph, values = PathCovariance(), gtsam.NonlinearFactorGraph(), gtsam.Values()
    for i, pose in g.initial.items():
        values.insert(X + i, pose)
    graph.add(gtsam.PriorFactorPose3(X, g.initial[0], gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    for e in g.edges:
        paths.add(X + e.i, X + e.j, np.linalg.inv(e.information), g.initial[e.j], e.T_i_j)
        graph.add(gtsam.BetweenFactorPose3(X + e.i, X + e.j, e.T_i_j, gtsam.noiseModel.Gaussian.Information(
            e.information)))
    solved = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    base = paths.least_squares(values)
    assert base[0] == pytest.approx(graph.error(solved), rel=1e-6)
    a, b = X + 10, X + 35
    P = gtsam.Marginals(graph, solved).jointMarginalCovariance(gtsam.KeyVector([a, b])).fullMatrix()
    T_a, T_b = solved.atPose3(a), solved.atPose3(b)
    R_z = np.diag([1e-4, 1e-4, 1e-4, 1e-3, 1e-3, 1e-3])
    for scale in (0.1, 0.3):
        z = T_a.between(T_b).compose(gtsam.Pose3.Expmap(scale * np.array([0.02, -0.01, 0.03, 0.2, -0.1, 0.15])))
        edge = paths.add(a, b, R_z, T_b, z)
        e, Ha, Hb = between_jacobians(T_a, T_b, z)
        H = np.hstack([Ha, Hb])
        d2 = float(e @ np.linalg.solve(H @ P @ H.T + R_z, e))
        assert 2 * (paths.least_squares(values)[0] - base[0]) == pytest.approx(d2, rel=0.05)
        assert paths.least_squares(values, [edge])[0] == pytest.approx(base[0], rel=1e-6)
        paths.set_active(edge, False)


def test_clusters_join_closures_whose_ends_both_lie_near_each_others():
    """One cluster per claim that a stretch of trajectory meets another: both ends within ``gap`` keys."""
    from backend.verification.consistency import _clusters

    def entry(i: int, j: int):
        key = gtsam.symbol("x", 0)
        candidate = Candidate(index=i * 1000 + j, key_from=key + j, key_to=key + i, T_from_to=gtsam.Pose3(),
                              noise_model=gtsam.noiseModel.Isotropic.Sigma(6, 0.1), spec=None)
        return type("E", (), {"candidate": candidate})()

    stretch = [entry(30 + k, 1 + k) for k in range(0, 6, 2)]  # every other pose: within a gap of 2
    other = [entry(200 + k, 100 + k) for k in range(2)]
    lone = [entry(200, 1)]
    clusters = _clusters(stretch + other + lone, 2)
    assert sorted(len(c) for c in clusters) == [1, 2, 3]
    assert sorted(len(c) for c in _clusters(stretch, 1)) == [1, 1, 1]


def test_the_batch_test_refutes_false_groups_that_fit_closure_by_closure(shared_datasets):
    """manhattan (shared), local-group 500 %, its first 2,300 poses: false groups at one rigid offset 23-39 poses
    on fit the odometry closure by closure (d²/σ0² 16-27) and are confirmed; 39 false closures stand at pose 2,300
    (measured). With the batch test over σ0² (``batch_check``, ``batch_calibrate=False``) clusters of them raise the
    least-squares minimum beyond their quantile and are refuted: 7 stand, and more true closures are accepted
    (measured: 32 of the 33 closures it refuted were false; 1,194 against 1,171 of 1,246 true ones accepted)."""
    from backend import catalogue

    graph = catalogue.load_graph("manhattan")
    batches, _ = outliers.labelled_stream(graph, "local-group", 5.0, 1)
    # measured without second sets (with them, 36 of the 41 closures it refutes are false)
    session = _run(batches[:2300], ConsistencyVerifier(ConsistencyConfig(batch_check=True, batch_calibrate=False,
                                                                         second_set=0)))
    refuted = [d for d in session.decisions if "refuted by the batch test" in d.reason]
    assert len(refuted) >= 30 and sum(outliers.is_false(d.id) for d in refuted) >= 0.9 * len(refuted)
    status = _status(session)
    assert sum(outliers.is_false(k) and v == "accepted" for k, v in status.items()) <= 10
    trues = [v for k, v in status.items() if outliers.is_true(k)]
    assert sum(v == "accepted" for v in trues) >= 0.95 * len(trues)


def _reference_max_clique(pairs: dict, indices: list[int], test, gate: float) -> list[int]:
    """The clique search as first written (lists and one dict lookup per pair): the first largest clique in pool
    order, testing the pairs the cache does not hold in that order."""
    n = len(indices)
    for p in range(n):
        for q in range(p + 1, n):
            if (indices[p], indices[q]) not in pairs:
                pairs[(indices[p], indices[q])] = 0.0 if test(indices[p], indices[q]) <= gate else np.inf
    adj = [{q for q in range(n) if q != p and pairs[(indices[min(p, q)], indices[max(p, q)])] <= gate}
           for p in range(n)]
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


def test_the_clique_search_is_the_first_largest_clique_in_pool_order(monkeypatch):
    """The clique search by bit sets over cached rows of pairs finds the clique, and tests and caches the pairs,
    that the search over lists and per-pair lookups did: random pair verdicts, pools in any order (a pair met
    reversed is tested again, as the cache is keyed in the order a search meets it), repeated candidates, and
    pairs restored from an old checkpoint as d² (judged against the strict gate)."""
    rng = np.random.default_rng(11)
    d2 = {(i, j): float(rng.choice([1.0, 100.0], p=[0.7, 0.3])) for i in range(40) for j in range(40)}
    monkeypatch.setattr(ConsistencyVerifier, "_pairs_d2",
                        lambda self, pairs: np.array([d2[(i.index, j.index)] for i, j in pairs]))
    verifier = ConsistencyVerifier()
    old = {(int(i), int(j)): float(rng.choice([5.0, 50.0])) for i, j in rng.integers(0, 40, (60, 2))}
    state = verifier.export_state()
    state["_pairs"], state["_rows"] = dict(old), None  # as a609a8d's checkpoints held them
    verifier.restore_state(state)
    assert "_pairs" not in verifier.__dict__ and "_rows" not in verifier.__dict__
    verifier._entries = {i: SimpleNamespace(candidate=SimpleNamespace(index=i)) for i in range(40)}
    reference = dict(old)
    for _ in range(60):
        pool = [int(i) for i in rng.choice(40, int(rng.integers(1, 25)))]  # with repeats, in any order
        want = _reference_max_clique(reference, pool, lambda i, j: d2[(i, j)], verifier.strict_gate)
        assert verifier._max_clique(pool) == (want, False)
        rows: dict[int, tuple[set[int], set[int]]] = {}
        for (a, b), v in reference.items():
            row = rows.setdefault(a, (set(), set()))
            row[0].add(b)
            if v <= verifier.strict_gate:
                row[1].add(b)
        assert verifier._pair_rows == rows
        assert all(verifier._pair_ok(b, a) == (reference.get((b, a), reference.get((a, b), np.inf))
                                               <= verifier.strict_gate) for a, b in reference)


@pytest.mark.parametrize("budget", [1, 5, 40, 10**9])
def test_a_clique_search_out_of_budget_returns_a_clique_found_greedily_in_pool_order(monkeypatch, budget):
    """A dense pool's clique search is exponential: ``clique_budget`` nodes bound it, and out of budget it returns
    the largest clique it found, completing the branch it cut greedily in pool order (so never less than the
    greedy clique of the pool). Within budget it is the first largest clique in pool order, and says whether it
    was cut."""
    rng = np.random.default_rng(5)
    n = 60
    verdict = {(i, j): bool(rng.random() < 0.8) for i in range(n) for j in range(i + 1, n)}
    monkeypatch.setattr(ConsistencyVerifier, "_pairs_d2", lambda self, pairs: np.array(
        [0.0 if verdict[(min(i.index, j.index), max(i.index, j.index))] else np.inf for i, j in pairs]))
    verifier = ConsistencyVerifier(ConsistencyConfig(clique_budget=budget))
    verifier._entries = {i: SimpleNamespace(candidate=SimpleNamespace(index=i)) for i in range(n)}
    pool = [int(i) for i in rng.permutation(n)]
    found, cut = verifier._max_clique(pool)
    assert all(verdict[(min(a, b), max(a, b))] for k, a in enumerate(found) for b in found[k + 1:])
    greedy: list[int] = []
    for i in pool:
        if all(verdict[(min(i, j), max(i, j))] for j in greedy):
            greedy.append(i)
    exact = _reference_max_clique({}, pool, lambda i, j: 0.0 if verdict[(min(i, j), max(i, j))] else np.inf,
                                  verifier.strict_gate)
    assert len(greedy) <= len(found) <= len(exact)
    assert cut == (budget < 10**9)
    if budget == 1:
        assert found == greedy
    if not cut:
        assert found == exact


def test_peeled_colour_classes_partition_the_options_into_independent_sets_with_descending_tops():
    """The colouring bound's classes: each is an independent set holding the highest position left, so the tops
    descend, and no clique among the options from a position on has more vertices than the classes whose top is
    at or above it (checked against brute force on a small random graph). Bit sets of two 64-bit words."""
    rng = np.random.default_rng(3)
    n, offset = 14, 60  # positions 60..73 straddle the words
    adj = [0] * n
    for i in range(n):
        for j in range(i + 1, n):
            if rng.random() < 0.6:
                adj[i] |= 1 << j
                adj[j] |= 1 << i

    def words(bits: int) -> np.ndarray:
        return np.array([(bits << offset) >> (64 * w) & 0xFFFFFFFFFFFFFFFF for w in range(2)], dtype=np.uint64)

    def value(w: np.ndarray) -> int:
        return (int(w[0]) | int(w[1]) << 64) >> offset

    adjacency = np.zeros((offset + n, 2), dtype=np.uint64)
    for v in range(n):
        adjacency[offset + v] = words(adj[v])
    left, tops, members = words((1 << n) - 1), [], []
    while value(left):
        before = value(left)
        top = kernels._peel(left, adjacency) - offset
        cls = before & ~value(left)
        assert top == before.bit_length() - 1 and cls >> top & 1
        assert all(not (adj[v] & cls) for v in range(n) if cls >> v & 1)  # independent
        tops.append(top)
        members.append(cls)
    assert tops == sorted(tops, reverse=True) and sum(c.bit_count() for c in members) == n
    cliques = [m for m in range(1, 1 << n) if all(m & ~(1 << v) & ~adj[v] == 0 for v in range(n) if m >> v & 1)]
    for v in range(n):
        largest = max((m >> v << v).bit_count() for m in cliques if m >> v << v == m)
        assert largest <= sum(t >= v for t in tops)


def _branch_and_bound(adj: list[int], n: int, budget: int) -> tuple[list[int], int]:
    """The clique search :func:`kernels.max_clique` compiles, in Python (bit sets as ints): its visiting order,
    its colouring bound and its cut at ``budget`` nodes. Returns ``(clique, nodes visited)``."""
    best: list[int] = []
    nodes = 0

    def peel(left: int) -> tuple[int, int]:
        top, q = left.bit_length() - 1, left
        while q:
            v = q.bit_length() - 1
            q = (q & ~adj[v]) ^ (1 << v)
            left ^= 1 << v
        return top, left

    def expand(clique: list[int], options: int) -> None:
        nonlocal best, nodes
        nodes += 1
        if nodes > budget:
            while nodes == budget + 1 and options:
                v = (options & -options).bit_length() - 1
                clique, options = clique + [v], options & adj[v]
            best = clique if len(clique) > len(best) else best
            return
        if len(clique) + options.bit_count() <= len(best):
            return
        if not options:
            best = clique
            return
        tops: list[int] = []
        left = options
        while options:
            need = max(len(best) - len(clique), 0)
            while len(tops) <= need and left:
                top, left = peel(left)
                tops.append(top)
            v = (options & -options).bit_length() - 1
            if options.bit_count() <= need or len(tops) <= need or tops[need] < v:
                return
            options &= options - 1
            expand(clique + [v], options & adj[v])

    expand([], (1 << n) - 1)
    return best, nodes


@pytest.mark.parametrize("n", [0, 1, 5, 40, 64, 65, 130, 271])
def test_the_compiled_clique_search_visits_the_nodes_the_branch_and_bound_visits(n):
    """Node for node: the same clique and the same count of nodes visited, within budget and cut by it, from
    sparse to dense pools and across the 64-bit words of its bit sets (a pool holds up to 256 + 15)."""
    rng = np.random.default_rng(n)
    for density in (0.1, 0.5, 0.9, 0.97):
        adj = [0] * n
        for p in range(n):
            for q in range(p + 1, n):
                if rng.random() < density:
                    adj[p] |= 1 << q
                    adj[q] |= 1 << p
        bits = kernels.bit_rows(adj, n)
        for budget in (1, 3, 200, 20_000):
            found, visited = kernels.max_clique(bits, n, budget)
            assert (found.tolist(), visited) == _branch_and_bound(adj, n, budget)


def test_a_strict_gate_rejection_computes_its_gate_power_only_when_a_clean_gate_asks_for_it(monkeypatch):
    """At the strict quantiles a gate rejection's reason names the strict gate at any gate power, so the power (an
    eigenvalue problem) waits until σ0² or a clean stream could turn the rejection: then a strong gate is judged
    again at the clean gate and a weak one only at the strict."""
    import math

    # the candidates below have no poses: a rejection's residual at the estimate (for _regate_moved) is not tested
    monkeypatch.setattr(ConsistencyVerifier, "_residual2", lambda self, entry, calibrated=True: 0.0)

    from backend.verification.base import Status
    from backend.verification.consistency import _Entry

    verifier = ConsistencyVerifier(ConsistencyConfig(clean_odds=0.25))
    assert verifier.gate == verifier.strict_gate
    verifier.variance_factor = 0.5
    R = np.eye(6) * 0.01
    for index, times in ((0, 2.0), (1, 21.0)):  # S = times·R: prediction/measurement variance 1 and 20
        spec = SimpleNamespace(from_="r/0", to=f"r/{index + 1}", source="test", score=None)
        entry = _Entry(SimpleNamespace(index=index, spec=spec), R, np.linalg.inv(R), Status.PENDING, 0)
        entry.raw_d2 = 20.0  # d²/σ0² = 40: beyond the strict gate, within the clean one
        verifier._entries[index] = entry
        verifier._reject(entry, 40.0, math.inf, unknown=times * R)
        assert entry.weak is None and entry.first_S is not None and "27.9" in entry.reason
    assert verifier._gate_rejected == {0, 1}
    verifier._first_gates, verifier._failed_first = [False] * 300, 0
    verifier._set_mode()
    assert verifier.clean and verifier.gate > 40.0
    verifier._regate_rejected()
    assert verifier._pending == [0] and verifier._gate_rejected == {1}
    assert [verifier._entries[i].weak for i in (0, 1)] == [False, True]
    assert all(verifier._entries[i].first_S is None for i in (0, 1))


def test_stacked_residuals_are_each_closures_own_whatever_order_and_rows_they_were_stacked_in():
    """A full check's residuals come from rows stacked as closures first meet one (``_Measures``): in any order,
    with repeats and closures added between checks, each is the closure's own whitened residual²."""
    from backend.verification.geometry import pose_arrays

    session = _run(outliers.labelled_stream(_graph(), "random", 0.5, 3)[0])
    verifier = session.verifier
    verifier._begin(session)
    verifier._stacked = pose_arrays(session.estimate())
    entries = list(verifier._entries.values())
    assert len(entries) > 20
    rng = np.random.default_rng(0)
    for picks in (entries[:5], [entries[7]] * 3 + entries[:9], list(rng.permutation(entries)), entries[::-1]):
        np.testing.assert_allclose(verifier._residuals2(list(picks)),
                                   [verifier._residual2(e) for e in picks], rtol=1e-9, atol=1e-12)
    assert verifier.export_state()["_measures"] is None  # a cache: not in a checkpoint


def test_measure_rows_hold_each_candidates_own_ends_measurement_and_information_past_growth():
    from backend.verification.consistency import _Measures

    rng = np.random.default_rng(1)

    def entry(index):
        cand = SimpleNamespace(index=index, key_from=10 * index, key_to=10 * index + 1 + int(rng.integers(5)))
        return SimpleNamespace(candidate=cand, Z=rng.normal(size=(4, 4)), info=rng.normal(size=(6, 6)))

    measures, every = _Measures(), []
    for size in (3, 250, 1, 700):  # past the first 256 rows and a doubling
        every += [entry(len(every) + k) for k in range(size)]
        picks = [every[int(k)] for k in rng.integers(len(every), size=2 * size)]
        at = measures.rows(picks)
        assert at.dtype == np.int64 and len(at) == len(picks)
        for e, row in zip(picks, at.tolist(), strict=True):
            assert tuple(measures.ends[row]) == (e.candidate.key_from, e.candidate.key_to)
            assert np.array_equal(measures.Z[row], e.Z) and np.array_equal(measures.info[row], e.info)
    first = measures.rows(every[:10])
    assert np.array_equal(measures.rows(every[:10]), first)  # a candidate keeps its row


@pytest.mark.parametrize("cut", [False, True])
def test_a_batch_whose_clique_search_was_cut_says_so_in_its_reasons(monkeypatch, cut):
    """The strong candidates of one batch are judged by the same bounded clique search as a review's pool; when it
    was cut, the reasons of the closures it accepted and of those it left pending say so."""
    search = ConsistencyVerifier._max_clique
    monkeypatch.setattr(ConsistencyVerifier, "_max_clique",
                        lambda self, indices: (search(self, indices)[0], cut))
    truth = _truth(60)
    z = truth[10].between(truth[50]).compose(gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.4, 0])))
    extra = {50: [_closure(11, 50, truth[11].between(truth[50]), "true-x"), _closure(10, 50, z, "false-x")]}
    session = _run(_with_extra(_graph(), extra))
    said: dict[str, str] = {}
    for d in session.decisions:  # their batch's decisions: the first of each
        if d.id in ("true-x", "false-x"):
            said.setdefault(d.id, d.reason)
    assert "consistent with 1 other(s) of its batch" in said["true-x"]
    assert "inconsistent with a larger consistent set of 2" in said["false-x"]
    text = f"the search cut at {ConsistencyConfig().clique_budget:,} nodes"
    assert all((text in reason) == cut for reason in said.values())


@pytest.mark.parametrize(("informative", "need", "ratio", "share", "accepted"), [
    (0, 1, 2e4, 0.0, False), (1, 1, 2e4, 0.0, True), (1, 2, 2e4, 0.0, False), (2, 2, 2e4, 0.0, True),
    (0, 0, 2e4, 0.0, True), (0, 1, 500.0, 0.0, True), (0, 1, 2e4, 0.8, False)])
def test_a_clique_on_long_legs_alone_does_not_admit_a_candidate_whose_gate_is_no_evidence(
        monkeypatch, informative, need, ratio, share, accepted):
    """``informed_support``: a candidate gated weaker than ``informed_ratio`` (here 10³) that the maximum clique
    holds is accepted only when that many other members close their cycle with it on short legs
    (:meth:`_informative`); else it waits, and its reason says why. A gate within the ratio is admitted by the
    clique as before, and agreeing with ``support_share`` of the clique does not stand in for the short legs.
    (Garage random 50 %, seed 1: a false closure gated at ratio 20,633 was accepted in a clique of 23 whose
    members shared only its near end, and folded the map.)"""
    from backend.verification.base import Status

    verifier = _pool_verifier(ConsistencyConfig(informed_support=need, informed_ratio=1e3, support_share=share),
                              6, pending=1)
    verifier._entries[0].gated = (verifier._paths.version, 1.0, ratio)
    clique = [0, 1, 2, 3, 4, 5]
    verifier._pair_rows[0] = (set(clique[1:]), set(clique[1:]))
    monkeypatch.setattr(ConsistencyVerifier, "_max_clique", lambda self, pool: (clique, False))
    for j in clique[1:]:  # every candidate is 0 -> 1: tell them apart by their index
        verifier._entries[j].candidate = dataclasses.replace(verifier._entries[j].candidate, index=j)
    short = set(clique[1:1 + informative])
    monkeypatch.setattr(ConsistencyVerifier, "_informative", lambda self, i, j: i.index in short or j.index in short)
    joined = []
    monkeypatch.setattr(ConsistencyVerifier, "_accept", lambda self, e, why: joined.append(why))
    verifier._pending = [0]
    verifier._judge_pending()
    assert bool(joined) == accepted and verifier._pending == ([] if accepted else [0])
    if not accepted:  # a candidate waiting again is not logged again: its reason is
        entry = verifier._entries[0]
        assert entry.status is Status.PENDING
        assert f"(largest now 6, in which fewer than {need} share short legs with it)" in entry.reason
    assert ConsistencyConfig().informed_support == 1 and ConsistencyConfig().informed_ratio == 1e3


def test_a_false_closure_that_shares_only_its_near_end_with_its_clique_waits(shared_datasets):
    """garage (shared), random 50 %, first 1,500 poses: ``false-1185`` (r/1279 -> r/1489) passes a gate of
    prediction/measurement variance 20,633 and sits in a maximum clique of 23 with true closures of its batch,
    none of them within ``informative_span`` poses of its far end. Without ``informed_support`` (checked with
    ``ConsistencyConfig(informed_support=0)``, not run here: another 14 s) it is accepted at review 1,490 and
    stands (it folded the map: ATE 3.07 m at the end of the stream, against 0.30 mm); with it, it waits, and no
    false closure stands."""
    from backend import catalogue

    batches, _ = outliers.labelled_stream(catalogue.load_graph("garage"), "random", 0.5, 1)
    on = _run(batches[:1500])
    history = [(d.batch, d.status, d.reason) for d in on.decisions if d.id == "false-1185"]
    assert history and "accepted" not in {status for _, status, _ in history}
    entry = next(e for e in on.verifier._entries.values() if e.candidate.spec.id == "false-1185")
    assert entry.reason.endswith("in which fewer than 1 share short legs with it)")  # not logged again
    assert not [k for k, v in _status(on).items() if outliers.is_false(k) and v == "accepted"]


@pytest.mark.parametrize("on", [True, False])
def test_a_confirmed_group_calibrates_the_variance_factor_with_its_members(monkeypatch, on):
    """``calibrate_confirmed``: when a provisional group is confirmed, each live member's d² against the
    measurements without the provisional groups (its own hidden too) joins σ0²'s samples, uncalibrated and over
    χ²'s quantile as an accepted closure's; a member without such a path adds none. Off: the group calibrates
    nothing, as while it was provisional."""
    from backend.verification.base import Status

    config = ConsistencyConfig(calibrate_confirmed=on, confirm_after=1)
    verifier = _pool_verifier(config, 5, pending=1)  # 1..4 accepted
    verifier._entries[4].status = Status.RETRACTED  # not live: measured for nothing
    for i in (1, 2, 3, 4):
        verifier._entries[i].group = 7
    verifier._groups = {7: (0, [1, 2, 3, 4])}
    verifier._reviews = 10
    verifier._units = [0.5] * config.calibration_min_samples
    verifier.variance_factor = 0.5
    seen = []

    def cycles_d2(self, entries, without):
        seen.append(([e.candidate.index for e in entries], list(without)))
        return [4.0, None, 8.0][:len(entries)]

    monkeypatch.setattr(ConsistencyVerifier, "_group_d2", lambda self, live, hidden: 1.0)
    monkeypatch.setattr(ConsistencyVerifier, "_strays", lambda self, members, hidden, strict=False: {})
    monkeypatch.setattr(ConsistencyVerifier, "_provisional_edges", lambda self: [11, 12, 13])
    monkeypatch.setattr(ConsistencyVerifier, "_cycles_d2", cycles_d2)
    verifier._check_groups(full=True)
    assert 7 in verifier._confirmed and not verifier._groups
    q = chi2.ppf(config.calibration_quantile, 6)
    added = verifier._units[config.calibration_min_samples:]
    if on:
        assert seen == [([1, 2, 3], [11, 12, 13])]
        assert added == pytest.approx([4.0 * 0.5 / q, 8.0 * 0.5 / q])
    else:
        assert seen == [] and added == []
    assert ConsistencyConfig().calibrate_confirmed
