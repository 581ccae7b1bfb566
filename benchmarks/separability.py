"""Separability oracle: how well could any per-candidate χ² test tell the verifier benchmark's false closures from true?

    python benchmarks/separability.py --dataset manhattan --policy local --outliers 500% --seed 1 --json out/s.json

The false closures are the ones ``benchmarks/verifier.py`` streams for the same arguments (``outliers.inject``).
The oracle knows the exact posterior of the outlier-free graph (batch LM and its marginals) and tests every
candidate alone against it, in the graph's own stated covariances (uncalibrated). If even this test cannot keep
a share r of the true closures while admitting no false one, no verifier that judges candidates one at a time can
reach precision 1.0 at recall r; the oracle therefore says which rows of the verifier's bar are reachable at all.

- A false closure is not in the graph, so its test is the honest prediction test: ``e = Log(T_i_j⁻¹ X_i⁻¹ X_j)``
  (GTSAM's ``BetweenFactor`` error), ``S = H P Hᵀ + R`` with ``P`` the 12x12 joint marginal of ``(X_i, X_j)``,
  ``H`` the factor's Jacobian for right perturbations and ``R`` the closure's stated covariance; ``d² = eᵀS⁻¹e``.
- A true closure is in the posterior; its leave-one-out d² follows without re-solving from the linear-Gaussian
  identity ``d²_loo = e_inᵀ (R − H P_in Hᵀ)⁻¹ e_in`` (in-posterior residual and its covariance), which equals the
  prediction d² of the graph without that closure. A closure that carries the whole information along its
  direction (leverage ≈ 1, ``R − H P_in Hᵀ`` not positive definite) cannot be checked at all: inf. ``H`` must be
  the factor's own Jacobian, the one ``P_in`` was built from: on manhattan 10 % of the true closures leave under
  6e-5 of their stated variance in the residual, and with ``J_r⁻¹(e)`` dropped from ``H`` the difference turns
  indefinite for 861 of 1954 (with it, d²_loo matches a re-solve without the closure within 0.1 %).
- Planar graphs (2D lifted to SE(3), out-of-plane residuals exactly zero) are tested on the 3 in-plane axes
  ``[rz, tx, ty]`` of GTSAM's tangent order ``[rx, ry, rz, tx, ty, tz]``, others on all 6.

The report: true d²_loo quantiles, the smallest false d², and per recall target r the oracle gate τ (the
r-quantile of the true d²_loo) with the false closures it admits (d² ≤ τ); plus the largest recall with no false
closure admitted (the share of true d²_loo strictly below the smallest false d²). JSON writes inf as null.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np
from outliers import FalseClosure, _true_closures, add_stream_arguments, inject  # beside this script
from report import markdown_table, write_json  # beside this script (benchmarks/ is not a package)

from backend import catalogue
from backend.io.graphs import Edge, PoseGraph
from backend.replay import batch_lm, dataset_graph
from backend.verification.consistency import between_jacobians

#: Recall targets of the oracle table: the verifier's bar (0.90, 0.95) and the tail beyond it.
RECALLS = (0.90, 0.95, 0.99, 0.999, 1.0)
#: Quantiles of the true closures' d²_loo that the report lists (1.0 is the largest).
QUANTILES = (0.5, 0.9, 0.95, 0.99, 0.999, 1.0)
#: The in-plane axes (rz, tx, ty) of GTSAM's Pose3 tangent order [rx, ry, rz, tx, ty, tz].
PLANAR_AXES = (2, 3, 4)
#: Least share of a true closure's stated variance (smallest eigenvalue of ``R^-1/2 (R − H P_in Hᵀ) R^-1/2``,
#: that is 1 − leverage) left in its residual for a leave-one-out test; below it d²_loo is reported as inf.
MIN_RESIDUAL_SHARE = 1e-9
#: How many of the smallest false d² the report lists.
SMALLEST_FALSE = 10


def key(i: int) -> int:
    return gtsam.symbol("x", i)


@dataclass(frozen=True)
class Posterior:
    """The outlier-free graph's batch LM solution and its marginals, on keys :func:`key`."""

    values: gtsam.Values
    marginals: gtsam.Marginals
    planar: bool

    @property
    def axes(self) -> list[int]:
        """The tangent axes a test reads (see module docstring)."""
        return list(PLANAR_AXES) if self.planar else list(range(6))

    def pose(self, i: int) -> gtsam.Pose3:
        return self.values.atPose3(key(i))

    def pair_covariance(self, i: int, j: int) -> np.ndarray:
        """12x12 joint marginal covariance of ``(X_i, X_j)``, in that order (GTSAM returns sorted keys, so the
        blocks are assembled by key rather than read from ``fullMatrix``)."""
        ki, kj = key(i), key(j)
        joint = self.marginals.jointMarginalCovariance(gtsam.KeyVector([ki, kj]))
        return np.block([[joint.at(ki, ki), joint.at(ki, kj)], [joint.at(kj, ki), joint.at(kj, kj)]])


def posterior(graph: PoseGraph) -> Posterior:
    """Batch LM on ``graph`` (the replay's anchor prior, no robust kernels) and the marginals at its solution."""
    values = batch_lm(graph, key).values
    return Posterior(values, gtsam.Marginals(dataset_graph(graph, key), values), graph.planar)


def between_error(T_w_i: gtsam.Pose3, T_w_j: gtsam.Pose3, T_i_j: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
    """``(e, H)``: GTSAM's ``BetweenFactorPose3`` error ``e = Log(T_i_j⁻¹ · T_w_i⁻¹ T_w_j)`` and its 6x12 Jacobian
    ``[∂e/∂X_i, ∂e/∂X_j]`` for right perturbations ``X ← X·Exp(δ)``: with ``h = T_w_i⁻¹ T_w_j``, ``∂h/∂X_i =
    -Ad(h⁻¹)`` and ``∂h/∂X_j = I``, times ``J_r⁻¹(e)`` (the derivative of Log, the identity at ``e = 0``), exactly
    as GTSAM linearises the factor, so large false residuals are weighed as the factor itself would weigh them."""
    e, H_i, H_j = between_jacobians(T_w_i, T_w_j, T_i_j)
    return e, np.hstack([H_i, H_j])


def _linearised(post: Posterior, closures: Sequence[Edge | FalseClosure]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per closure, on the test's axes: residual ``e`` (n, k), predicted covariance ``H P Hᵀ`` (n, k, k) and the
    stated covariance ``R`` (n, k, k). The joint marginals are the cost; the algebra is batched."""
    n = len(closures)
    e, H, P = np.zeros((n, 6)), np.zeros((n, 6, 12)), np.zeros((n, 12, 12))
    for m, c in enumerate(closures):
        e[m], H[m] = between_error(post.pose(c.i), post.pose(c.j), c.T_i_j)
        P[m] = post.pair_covariance(c.i, c.j)
    R = np.linalg.inv(np.array([c.information for c in closures]).reshape(n, 6, 6))
    ax = post.axes
    HPH = np.einsum("nab,nbc,ndc->nad", H, P, H)
    return e[:, ax], HPH[:, ax][:, :, ax], R[:, ax][:, :, ax]


def _mahalanobis(e: np.ndarray, S: np.ndarray) -> np.ndarray:
    """``eᵀ S⁻¹ e`` per row of ``e`` (n, k) and ``S`` (n, k, k)."""
    if len(e) == 0:
        return np.zeros(0)
    return np.einsum("na,na->n", e, np.linalg.solve(S, e[:, :, None])[:, :, 0])


def false_d2(post: Posterior, closures: Sequence[FalseClosure]) -> np.ndarray:
    """Prediction d² of closures that are not in ``post``'s graph: ``eᵀ (H P Hᵀ + R)⁻¹ e``, dof = len(axes)."""
    e, HPH, R = _linearised(post, closures)
    return _mahalanobis(e, HPH + R)


def residual_share(HPH: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of ``R^-1/2 (R − H P Hᵀ) R^-1/2`` per closure: 1 − its largest leverage; ≈ 0 when the
    closure alone determines some direction of the posterior, so that its residual there is forced to zero."""
    if len(R) == 0:
        return np.zeros(0)
    L_inv = np.linalg.inv(np.linalg.cholesky(R))
    W = L_inv @ (R - HPH) @ np.swapaxes(L_inv, 1, 2)
    return np.linalg.eigvalsh(0.5 * (W + np.swapaxes(W, 1, 2)))[:, 0]


def true_loo_d2(post: Posterior, closures: Sequence[Edge]) -> np.ndarray:
    """Leave-one-out d² of closures that are in ``post``'s graph: ``e_inᵀ (R − H P_in Hᵀ)⁻¹ e_in``, which equals
    the prediction d² after removing the closure and re-solving (to first order). inf where the residual share
    is below :data:`MIN_RESIDUAL_SHARE` (see :func:`residual_share`)."""
    e, HPH, R = _linearised(post, closures)
    d2 = np.full(len(e), math.inf)
    ok = residual_share(HPH, R) > MIN_RESIDUAL_SHARE
    d2[ok] = _mahalanobis(e[ok], (R - HPH)[ok])
    return d2


def quantile(values: np.ndarray, q: float) -> float:
    """The q-quantile with numpy's default linear interpolation, inf where it reaches an inf (numpy gives nan)."""
    x = np.sort(np.asarray(values, dtype=float))
    if len(x) == 0:
        return math.nan
    pos = q * (len(x) - 1)
    lo, hi = math.floor(pos), math.ceil(pos)
    if lo == hi:
        return float(x[lo])
    if math.isinf(x[hi]):
        return math.inf
    return float(x[lo] + (x[hi] - x[lo]) * (pos - lo))


def oracle_table(true_d2: np.ndarray, false_d2: np.ndarray, recalls: Sequence[float] = RECALLS) -> list[dict]:
    """Per recall target r: the gate τ = r-quantile of ``true_d2``, the true closures it keeps (d² ≤ τ), the false
    closures it admits (d² ≤ τ) and the resulting precision."""
    true_d2, false_d2 = np.asarray(true_d2), np.asarray(false_d2)
    rows = []
    for r in recalls:
        tau = quantile(true_d2, r)
        kept, admitted = int(np.sum(true_d2 <= tau)), int(np.sum(false_d2 <= tau))
        rows.append({"recall": r, "tau": tau, "true_kept": kept, "false_admitted": admitted,
                     "precision": kept / (kept + admitted) if kept + admitted else 1.0})
    return rows


def zero_false_recall(true_d2: np.ndarray, false_d2: np.ndarray) -> float:
    """The largest recall of an oracle gate that admits no false closure: the share of true d² strictly below
    the smallest false d² (1.0 without false closures)."""
    true_d2 = np.asarray(true_d2)
    if len(true_d2) == 0:
        return 1.0
    floor = float(np.min(false_d2)) if len(false_d2) else math.inf
    return float(np.mean(true_d2 < floor))


def run(name: str, policy: str, outliers: float | int, seed: int = 0) -> dict:
    """The oracle report (see module docstring) for catalogue dataset ``name`` and one outlier policy."""
    graph = catalogue.load_graph(name)
    start = time.perf_counter()
    post = posterior(graph)
    reference = {i: post.pose(i) for i in graph.indices}  # what inject would solve for itself: the same batch LM
    false = inject(graph, policy, outliers, seed, reference).false
    true_edges = [e for _, e in _true_closures(graph)]
    d2_true, d2_false = true_loo_d2(post, true_edges), false_d2(post, false)
    smallest = np.argsort(d2_false)[:SMALLEST_FALSE]
    return {
        "dataset": name, "policy": policy, "outliers": outliers, "seed": seed,
        "true_closures": len(true_edges), "false_closures": len(false), "dof": len(post.axes),
        "true_leverage_inf": int(np.sum(np.isinf(d2_true))),
        "true_d2_loo_quantiles": {f"{q:g}": quantile(d2_true, q) for q in QUANTILES},
        "smallest_false_d2": [{"id": false[k].id, "i": false[k].i, "j": false[k].j, "d2": float(d2_false[k])}
                              for k in smallest],
        "oracle": oracle_table(d2_true, d2_false),
        "zero_false_recall": zero_false_recall(d2_true, d2_false),
        "seconds": round(time.perf_counter() - start, 1),
    }


def _json_safe(value: object) -> object:
    """``value`` with non-finite floats as None: strict JSON has no inf."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


def _summary(result: dict) -> str:
    quantiles = ", ".join(f"{float(q) * 100:g} % {v:.4g}" for q, v in result["true_d2_loo_quantiles"].items())
    smallest = ", ".join(f"{s['d2']:.4g}" for s in result["smallest_false_d2"])
    return "\n".join([
        f"{result['dataset']} {result['policy']} {result['outliers']} seed {result['seed']}: "
        f"{result['true_closures']} true, {result['false_closures']} false closures, dof {result['dof']}, "
        f"{result['true_leverage_inf']} true with leverage ≈ 1 (inf), {result['seconds']} s",
        f"true d²_loo quantiles: {quantiles}",
        f"smallest false d²: {smallest}",
        f"largest recall with no false admitted: {result['zero_false_recall']:.4g}",
        markdown_table(result["oracle"], ["recall", "tau", "true_kept", "false_admitted", "precision"]),
    ])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_stream_arguments(parser, outliers=0.5, seed=0, dataset="catalogue name")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    result = run(args.dataset, args.policy, args.outliers, args.seed)
    print(_summary(result))
    if args.json:
        write_json(args.json, _json_safe(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
