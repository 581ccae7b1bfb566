"""benchmarks/separability.py's oracle: the leave-one-out identity against an actual re-solve, GTSAM's error
convention, and the oracle table's counts, on small synthetic graphs (no shared datasets)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from backend.io.graphs import Edge, PoseGraph, lift_planar_information
from backend.replay import dataset_graph, initial_values
from tests.benchmarks.helpers import load_benchmark

sep = load_benchmark("separability")

SIGMAS = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05])  # rad, m
SIGMAS_XYT = np.array([0.05, 0.05, 0.01])  # m, m, rad
LAP = 40  # poses per lap of the square


def _truth(n: int, planar: bool) -> list[gtsam.Pose3]:
    """Laps of a 10 m square, one pose per metre; climbing 0.1 m and rolling a little per step unless planar."""
    poses = [gtsam.Pose3()]
    for k in range(1, n):
        turn = gtsam.Rot3.Rz(np.pi / 2 if k % 10 == 0 else 0.0)
        wobble = gtsam.Rot3() if planar else gtsam.Rot3.Rx(0.02 * np.sin(k))
        poses.append(poses[-1].compose(gtsam.Pose3(turn.compose(wobble), np.array([1.0, 0, 0 if planar else 0.1]))))
    return poses


def _noise(rng: np.random.Generator, planar: bool, scale: float) -> gtsam.Pose3:
    xi = np.zeros(6)
    if planar:
        xi[[3, 4, 2]] = rng.normal(size=3) * SIGMAS_XYT * scale
    else:
        xi = rng.normal(size=6) * SIGMAS * scale
    return gtsam.Pose3.Expmap(xi)


def _graph(planar: bool = False, n: int = 60, seed: int = 0, scale: float = 1.0, step: int = 3) -> PoseGraph:
    """Noisy odometry and noisy closures onto the first lap (every ``step``-th pose of the second lap), all at
    their stated sigmas times ``scale``."""
    rng = np.random.default_rng(seed)
    truth = _truth(n, planar)
    xyt, six = SIGMAS_XYT * scale, SIGMAS * scale
    info = lift_planar_information(np.diag(1 / xyt**2)) if planar else np.diag(1 / six**2)
    edges = [Edge(k - 1, k, truth[k - 1].between(truth[k]).compose(_noise(rng, planar, scale)), info)
             for k in range(1, n)]
    edges += [Edge(k - LAP, k, truth[k - LAP].between(truth[k]).compose(_noise(rng, planar, scale)), info)
              for k in range(LAP, n, step)]
    return PoseGraph("square", planar=planar, edges=edges, initial=dict(enumerate(truth)), has_vertices=True)


def _converged(graph: PoseGraph):
    """The oracle's posterior with LM run to convergence (tolerances far below the identity's tolerance)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    params.setMaxIterations(200)
    factors = dataset_graph(graph, sep.key)
    values = gtsam.LevenbergMarquardtOptimizer(factors, initial_values(graph, sep.key), params).optimize()
    return sep.Posterior(values, gtsam.Marginals(factors, values), graph.planar)


def _closures(graph: PoseGraph) -> list[Edge]:
    return [e for _, e in sep._true_closures(graph)]


@pytest.mark.parametrize(("planar", "scale", "step"), [(False, 1.0, 3), (True, 1.0, 3), (True, 3.0, 20)])
def test_leave_one_out_identity_matches_removing_the_closure_and_re_solving(planar, scale, step):
    """The last case is a lone closure over a lap of noisy odometry (leverage ≈ 0.99): there ``R − H P Hᵀ`` is a
    small difference, and dropping ``J_r⁻¹(e)`` from ``H`` moves d²_loo 14 % off the re-solve (on manhattan it
    even turns some negative) while the factor's own Jacobian stays within 1.3 % (measured at seed 0)."""
    graph = _graph(planar, scale=scale, step=step)
    closures = _closures(graph)
    assert closures, "the synthetic graph must have loop closures"
    loo = sep.true_loo_d2(_converged(graph), closures)
    for c, d2_loo in zip(closures, loo, strict=True):
        reduced = PoseGraph(graph.name, planar, [e for e in graph.edges if e is not c], graph.initial, True)
        d2_out = sep.false_d2(_converged(reduced), [c])[0]
        assert d2_loo == pytest.approx(d2_out, rel=0.03, abs=1e-3), (c.i, c.j)
    assert np.max(loo) > 1.0  # the check is not vacuous: some closures disagree with the rest measurably


def test_between_error_is_gtsams_between_factor_error_and_jacobian():
    rng = np.random.default_rng(3)
    for _ in range(20):
        T_w_i, T_w_j, T_i_j = (gtsam.Pose3.Expmap(rng.normal(size=6) * np.array([1, 1, 1, 3, 3, 3]))
                               for _ in range(3))
        values = gtsam.Values()
        values.insert(1, T_w_i)
        values.insert(2, T_w_j)
        factor = gtsam.BetweenFactorPose3(1, 2, T_i_j, gtsam.noiseModel.Unit.Create(6))
        e, H = sep.between_error(T_w_i, T_w_j, T_i_j)
        np.testing.assert_allclose(e, factor.unwhitenedError(values), atol=1e-9)
        A, b = factor.linearize(values).jacobian()  # unit noise: the unwhitened Jacobian [H_i H_j] and b = -e
        np.testing.assert_allclose(H, A, atol=1e-9)
        np.testing.assert_allclose(b, -e, atol=1e-9)


def test_a_grossly_false_closure_reads_far_above_every_true_one_and_is_counted():
    graph = _graph()
    post = _converged(graph)
    info = graph.edges[0].information
    gross = sep.FalseClosure(5, 50, gtsam.Pose3(gtsam.Rot3.Rz(2.0), np.array([3.0, -2.0, 1.0])), info, "false-0")
    exact = sep.FalseClosure(12, 30, post.pose(12).between(post.pose(30)), info, "false-1")  # agrees exactly
    true_d2 = sep.true_loo_d2(post, _closures(graph))
    d2 = sep.false_d2(post, [gross, exact])
    assert d2[0] > 100 * np.max(true_d2)
    assert d2[1] == pytest.approx(0.0, abs=1e-12)
    for row in sep.oracle_table(true_d2, d2):
        assert row["false_admitted"] == 1 and row["true_kept"] >= row["recall"] * len(true_d2) - 1
    assert sep.oracle_table(true_d2, d2[:1])[-1]["false_admitted"] == 0  # the gross one alone: never admitted
    assert sep.zero_false_recall(true_d2, d2) == 0.0
    assert sep.zero_false_recall(true_d2, d2[:1]) == 1.0


def test_oracle_table_gates_at_the_true_quantiles():
    true_d2 = np.arange(1.0, 11.0)  # 1..10
    rows = {r["recall"]: r for r in sep.oracle_table(true_d2, np.array([2.5, 9.5, 100.0]), recalls=(0.9, 1.0))}
    assert rows[0.9]["tau"] == pytest.approx(9.1) and rows[0.9]["true_kept"] == 9
    assert rows[0.9]["false_admitted"] == 1 and rows[0.9]["precision"] == pytest.approx(0.9)
    assert rows[1.0]["tau"] == 10.0 and rows[1.0]["false_admitted"] == 2
    assert sep.zero_false_recall(true_d2, np.array([2.5, 100.0])) == pytest.approx(0.2)


def test_a_closure_with_leverage_near_one_reads_inf():
    """A closure far tighter than the odometry it closes over holds the whole posterior along its direction."""
    graph = _graph()
    k = next(n for n, e in enumerate(graph.edges) if e.i != e.j - 1)
    tight = graph.edges[k]
    graph.edges[k] = Edge(tight.i, tight.j, tight.T_i_j, tight.information * 1e14)
    d2 = sep.true_loo_d2(_converged(graph), _closures(graph))
    assert np.isinf(d2).sum() == 1
    assert sep.quantile(d2, 1.0) == np.inf and np.isfinite(sep.quantile(d2, 0.5))
