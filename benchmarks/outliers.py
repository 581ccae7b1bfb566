"""Outlier injection: a pose graph's time-ordered factor stream with labelled false loop closures added.

    stream, info = labelled_stream(graph, policy="random-group", outliers=0.5, seed=1)

The four policies of Sünderhauf & Protzel (2012, "Switchable constraints for robust pose graph SLAM"):
- ``random``: each false closure joins two poses drawn uniformly from the whole trajectory;
- ``local``: the earlier pose lies ``LOCAL_GAP`` (5..20) poses before the later one;
- ``random-group`` / ``local-group``: groups of 10..20 false closures between two stretches of trajectory,
  ``a+m -> b+m``, mutually consistent: every one says stretch B sits at the same wrong rigid offset from
  stretch A (so any cycle through two of them and the odometry between their ends closes).

A false measurement claims what a place recogniser's false positive claims: "these two poses are the same
place", i.e. a relative pose within ``CLAIM_RADIUS`` m (uniform per axis, in the plane for planar graphs) and a
uniformly random heading (a random rotation in 3D), plus noise drawn from its covariance. Its covariance is that
of a true loop closure chosen at random, so covariance never tells false from true. Groups draw the first
closure's claim that way and derive the others, noise-free, from the reference solution (batch LM of the
outlier-free graph) so the group is exactly consistent with the odometry.

Labels are in factor ids: ``true-e<n>`` for the graph's loop closures, ``false-<m>`` (``false-g<g>-<m>`` in a
group) for injected ones; odometry is ``odo-e<n>``. Each false closure rides in the batch that adds its later
pose, like every true one. This module is a benchmark tool (tests load it by path); it never prints.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field

import gtsam
import numpy as np

from backend.io.graphs import Edge, PoseGraph
from backend.replay import StreamBatch, batch_lm, graph_stream, wire_pose

POLICIES = ("random", "local", "random-group", "local-group")
GROUP_SIZE = (10, 20)
LOCAL_GAP = (5, 20)
#: How far apart (m per axis) a false closure claims its two poses are: "the same place".
CLAIM_RADIUS = 1.0
TRUE_PREFIX, FALSE_PREFIX, ODOMETRY_PREFIX = "true-", "false-", "odo-"


@dataclass(frozen=True)
class FalseClosure:
    i: int  # earlier pose
    j: int  # later pose
    T_i_j: gtsam.Pose3
    information: np.ndarray
    id: str
    group: int | None = None


@dataclass
class InjectionInfo:
    policy: str
    true_closures: int
    false: list[FalseClosure] = field(default_factory=list)

    @property
    def false_closures(self) -> int:
        return len(self.false)

    @property
    def groups(self) -> dict[int, list[FalseClosure]]:
        out: dict[int, list[FalseClosure]] = {}
        for f in self.false:
            if f.group is not None:
                out.setdefault(f.group, []).append(f)
        return out


def is_true(factor_id: str | None) -> bool:
    return factor_id is not None and factor_id.startswith(TRUE_PREFIX)


def is_false(factor_id: str | None) -> bool:
    return factor_id is not None and factor_id.startswith(FALSE_PREFIX)


def outlier_count(outliers: float | int, true_closures: int) -> int:
    """How many false closures: an ``int`` is an absolute count, a ``float`` a fraction of the true closures
    (0.1 = 10 %, 5.0 = 500 %)."""
    if outliers < 0:
        raise ValueError(f"outliers must be ≥ 0, got {outliers}")
    if isinstance(outliers, int):
        return outliers
    return int(round(outliers * true_closures))


def parse_outliers(text: str) -> float | int:
    """CLI form: ``50%`` or ``0.5`` is a fraction, ``1000`` an absolute count."""
    text = text.strip()
    if text.endswith("%"):
        return float(text[:-1]) / 100
    return int(text) if text.isdigit() else float(text)


def add_stream_arguments(parser: argparse.ArgumentParser, outliers: float = 0.1, seed: int = 1,
                         dataset: str = "catalogue name or pose-graph file") -> None:
    """A labelled stream's ``--dataset``, ``--policy``, ``--outliers`` (:func:`parse_outliers`) and ``--seed``, as
    the benchmark scripts take them, with their defaults."""
    parser.add_argument("--dataset", required=True, help=dataset)
    parser.add_argument("--policy", choices=POLICIES, default="random")
    parser.add_argument("--outliers", type=parse_outliers, default=outliers)
    parser.add_argument("--seed", type=int, default=seed)


def _random_rotation(rng: np.random.Generator, planar: bool) -> gtsam.Rot3:
    if planar:
        return gtsam.Rot3.Rz(rng.uniform(-math.pi, math.pi))
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return gtsam.Rot3.Quaternion(*q)


def _claim(rng: np.random.Generator, planar: bool) -> gtsam.Pose3:
    t = rng.uniform(-CLAIM_RADIUS, CLAIM_RADIUS, size=3)
    if planar:
        t[2] = 0.0
    return gtsam.Pose3(_random_rotation(rng, planar), t)


def _noise(rng: np.random.Generator, information: np.ndarray, planar: bool) -> gtsam.Pose3:
    """A sample of the measurement noise (planar graphs: in-plane axes rz, tx, ty only, as their true edges)."""
    cov = np.linalg.inv(information)
    axes = [2, 3, 4] if planar else list(range(6))
    xi = np.zeros(6)
    xi[axes] = rng.multivariate_normal(np.zeros(len(axes)), cov[np.ix_(axes, axes)])
    return gtsam.Pose3.Expmap(xi)


def _group_sizes(total: int, rng: np.random.Generator) -> list[int]:
    """Sizes in 10..20 summing to ``total`` (one smaller group if total < 10)."""
    if total <= GROUP_SIZE[1]:
        return [total] if total else []
    n = math.ceil(total / GROUP_SIZE[1])
    sizes = [total // n] * n
    for k in rng.choice(n, size=total - sum(sizes), replace=False):
        sizes[k] += 1
    return sizes


def inject(graph: PoseGraph, policy: str, outliers: float, seed: int,
           reference: dict[int, gtsam.Pose3] | None = None) -> InjectionInfo:
    """The false closures for ``graph`` (see module docstring); ``reference`` defaults to batch LM."""
    if policy not in POLICIES:
        raise ValueError(f"unknown outlier policy {policy!r}; choose one of {', '.join(POLICIES)}")
    closures = _true_closures(graph)
    info = InjectionInfo(policy, len(closures))
    count = outlier_count(outliers, len(closures))
    if count == 0:
        return info
    rng = np.random.default_rng(seed)
    infos = [e.information for _, e in closures] or [graph.edges[0].information]
    indices = graph.indices
    n = len(indices)
    if policy in ("random", "local"):
        for m in range(count):
            if policy == "random":
                a, b = sorted(rng.choice(n, size=2, replace=False))
            else:
                gap = int(rng.integers(LOCAL_GAP[0], LOCAL_GAP[1] + 1))
                b = int(rng.integers(min(gap, n - 1), n))
                a = b - min(gap, b)
            information = infos[int(rng.integers(len(infos)))]
            z = _claim(rng, graph.planar).compose(_noise(rng, information, graph.planar))
            info.false.append(FalseClosure(indices[a], indices[b], z, information, f"{FALSE_PREFIX}{m}"))
        return info
    if reference is None:
        values = batch_lm(graph).values
        reference = {i: values.atPose3(gtsam.symbol("x", i)) for i in indices}
    m = 0
    for g, size in enumerate(_group_sizes(count, rng)):
        size = min(size, n // 2)
        if policy == "random-group":
            a0 = int(rng.integers(0, n - 2 * size + 1))
            b0 = int(rng.integers(a0 + size, n - size + 1))
        else:
            gap = int(rng.integers(size, size + LOCAL_GAP[1] + 1))
            b0 = int(rng.integers(min(gap, n - size), n - size + 1))
            a0 = max(0, b0 - gap)
        information = infos[int(rng.integers(len(infos)))]
        Xa0, Xb0 = reference[indices[a0]], reference[indices[b0]]
        # The wrong rigid offset D (world frame) that moves stretch B onto the claimed place near stretch A.
        D = Xa0.compose(_claim(rng, graph.planar)).compose(Xb0.inverse())
        for k in range(size):
            i, j = indices[a0 + k], indices[b0 + k]
            # Noise-free: the group is exactly consistent with the reference, the hardest case for a verifier (noise
            # drawn from a pessimistic stated covariance would make it inconsistent to a calibrated test).
            z = reference[i].inverse().compose(D).compose(reference[j])
            info.false.append(FalseClosure(i, j, z, information, f"{FALSE_PREFIX}g{g}-{m}", g))
            m += 1
    return info


def _true_closures(graph: PoseGraph) -> list[tuple[int, Edge]]:
    """The edges ``graph_stream`` sends as loop closures, with their edge numbers."""
    out = []
    for batch in graph_stream(graph, with_ids=True):
        for factor, edge in zip([f for f in batch.factors if f["type"] != "prior"], batch.edges, strict=True):
            if factor["type"] == "loop_closure":
                out.append((int(factor["id"][1:]), edge))
    return out


def labelled_stream(graph: PoseGraph, policy: str = "random", outliers: float = 0.0, seed: int = 0,
                    robot: str = "r", reference: dict[int, gtsam.Pose3] | None = None,
                    ) -> tuple[list[StreamBatch], InjectionInfo]:
    """``graph_stream(graph)`` with relabelled ids and the injected false closures in their later pose's batch
    (after that batch's own factors)."""
    info = inject(graph, policy, outliers, seed, reference)
    by_later: dict[int, list[FalseClosure]] = {}
    for f in info.false:
        by_later.setdefault(f.j, []).append(f)
    batches = []
    for batch in graph_stream(graph, robot):
        factors = []
        for factor in batch.factors:
            factor = dict(factor)
            if factor["type"] == "between":
                factor["id"] = ODOMETRY_PREFIX + factor["id"]
            elif factor["type"] == "loop_closure":
                factor["id"] = TRUE_PREFIX + factor["id"]
            factors.append(factor)
        edges = list(batch.edges)
        for f in by_later.get(batch.index, []):
            factors.append({
                "type": "loop_closure", "from": f"{robot}/{f.i}", "to": f"{robot}/{f.j}",
                "measured": wire_pose(f.T_i_j), "information": f.information.tolist(), "id": f.id,
                "source": "injected",
            })
            edges.append(Edge(f.i, f.j, f.T_i_j, f.information))
        batches.append(StreamBatch(batch.index, factors, edges))
    return batches, info
