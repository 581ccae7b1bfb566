"""Ingest benchmark: the same factor stream through raw iSAM2 and through a Session, side by side.

    python benchmarks/ingest.py --dataset sphere2500 --json out/sphere2500.json
    python benchmarks/ingest.py --dataset intel --dataset garage      # several, prints a table

One update per pose, in pose order (``backend.replay.graph_stream``). Raw and session run in lockstep: every pose
goes to a minimal loop over ``gtsam.ISAM2`` (GTSAM default parameters, Pose3 factors built the same way, robust
kernels included) and to the session, each timed on its own and in alternating order, so machine noise and cache
warmth hit both alike. Raw uses GTSAM's default Cholesky; if that throws (manhattan), raw is re-run alone with QR
and the JSON says so. ``session_stream_s`` times ``Session.apply`` on validated specs (what the API hands it);
``parse_s`` is the pydantic validation of the wire-format dicts, reported beside it. Errors are the dataset
graph's own Gaussian error; batch LM starts from the file's initial values (chained odometry where it has none).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import gtsam
import numpy as np
from report import markdown_table, write_json  # beside this script (benchmarks/ is not a package)

from backend import catalogue
from backend.conventions import PoseKey
from backend.replay import batch_lm, dataset_graph, graph_stream
from backend.session import Session
from backend.validation import parse_factors
from backend.verification.robust import DEFAULT_PARAMETERS


class RawLoop:
    """The minimal iSAM2 loop a GTSAM user would write: build the Pose3 factors, update, read the new pose."""

    def __init__(self, factorization: str) -> None:
        params = gtsam.ISAM2Params()
        params.setFactorization(factorization)
        self.isam = gtsam.ISAM2(params)
        self.estimates: dict[int, gtsam.Pose3] = {}
        self.kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(DEFAULT_PARAMETERS["cauchy"])

    def factor(self, a: int | None, b: int, T: gtsam.Pose3, info: np.ndarray | None, sigmas: list[float] | None,
               loop: bool) -> gtsam.NonlinearFactor:
        if a is None:
            return gtsam.PriorFactorPose3(b, T, gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=float)))
        noise = gtsam.noiseModel.Gaussian.Information(info)
        if loop:
            noise = gtsam.noiseModel.Robust.Create(self.kernel, noise)
        return gtsam.BetweenFactorPose3(a, b, T, noise)

    def step(self, factors: list[tuple], created: list[tuple[int, int, gtsam.Pose3, bool]]) -> None:
        graph = gtsam.NonlinearFactorGraph()
        for f in factors:
            graph.add(self.factor(*f))
        values = gtsam.Values()
        for new, other, T, forward in created:
            if values.exists(new) or new in self.estimates:  # a prior on a pose this batch (or an earlier one) made
                continue
            base = self.estimates.get(other)
            if base is None:  # the anchor: T is the absolute pose
                values.insert(new, T)
            else:
                values.insert(new, base.compose(T if forward else T.inverse()))
        self.isam.update(graph, values)
        for new, *_ in created:
            self.estimates[new] = self.isam.calculateEstimatePose3(new)


def _raw_inputs(session: Session, batch, specs) -> tuple[list, list]:
    """The raw loop's inputs for one batch: factor ingredients (keys, measurement, information) from the
    graph file, and how each new pose is initialised; keys are the session's so errors compare directly."""
    key = lambda i: session.codec.pose(PoseKey("r", i))  # noqa: E731
    factors = []
    for spec in specs:
        if spec.type == "prior":
            factors.append((None, key(batch.index), spec.T_world_body, None, spec.sigmas, False))
    for spec, edge in zip([s for s in specs if s.type != "prior"], batch.edges, strict=True):
        factors.append((key(edge.i), key(edge.j), edge.T_i_j, edge.information, None, spec.type == "loop_closure"))
    created = []
    for spec in sorted(specs, key=lambda s: s.type == "prior"):  # betweens first: a planarity prior never creates
        if spec.type == "prior":
            created.append((session.codec.pose(PoseKey.parse(spec.key)), None, spec.T_world_body, True))
        elif spec.type == "between":
            a = session.codec.pose(PoseKey.parse(spec.from_))
            b = session.codec.pose(PoseKey.parse(spec.to))
            created.append((a, b, spec.T_from_to, False) if a > b else (b, a, spec.T_from_to, True))
    return factors, created


def run(name: str, refine: bool = True, raw_budget_s: float | None = None) -> dict:
    graph = catalogue.load_graph(name)
    stream = list(graph_stream(graph))
    session = Session(name)
    raw = RawLoop("CHOLESKY")
    raw_failed_at = None
    raw_inputs = []
    raw_s = session_s = parse_s = 0.0
    update_ms = []
    for n, batch in enumerate(stream):
        start = time.perf_counter()
        specs = parse_factors(batch.factors)
        parse_s += time.perf_counter() - start
        factors, created = _raw_inputs(session, batch, specs)
        created = [(k, None if o is None or k == o else o, T, fwd) for k, o, T, fwd in created]
        raw_inputs.append((factors, created))
        # Alternate who goes first, so neither side profits from caches the other warmed.
        for side in (("session", "raw") if n % 2 == 0 else ("raw", "session")):
            start = time.perf_counter()
            if side == "session":
                session.apply(specs)
                elapsed = time.perf_counter() - start
                session_s += elapsed
                update_ms.append(elapsed * 1e3)
            elif raw_failed_at is None:
                try:
                    raw.step(factors, created)
                except RuntimeError:
                    raw_failed_at = batch.index
                raw_s += time.perf_counter() - start
    raw_factorization = "CHOLESKY"
    if raw_failed_at is not None:
        raw_factorization = f"QR (CHOLESKY threw at pose {raw_failed_at}; QR re-run alone, not in lockstep)"
        raw = RawLoop("QR")
        start = time.perf_counter()
        for done, (factors, created) in enumerate(raw_inputs, start=1):
            raw.step(factors, created)
            if raw_budget_s is not None and time.perf_counter() - start > raw_budget_s:
                raw_factorization += f"; stopped after {done} of {len(raw_inputs)} poses (--raw-budget-s)"
                break
        raw_s = time.perf_counter() - start

    key = lambda i: session.codec.pose(PoseKey("r", i))  # noqa: E731
    reference = dataset_graph(graph, key)
    stream_error = reference.error(session.estimate())
    raw_estimate = raw.isam.calculateEstimate()
    complete = all(raw_estimate.exists(key(i)) for i in graph.indices)
    raw_error = reference.error(raw_estimate) if complete else None  # a budget-stopped raw run has no full estimate
    refine_s = 0.0
    if refine:
        start = time.perf_counter()
        session.refine()
        refine_s = time.perf_counter() - start
    final_error = reference.error(session.estimate())
    lm = batch_lm(graph)
    return {
        "dataset": name,
        "poses": len(graph),
        "factors": len(graph.edges) + 1,
        "raw_stream_s": round(raw_s, 3),
        "session_stream_s": round(session_s, 3),
        "stream_ratio": round(session_s / raw_s, 4),
        "parse_s": round(parse_s, 3),
        "stream_ratio_with_parse": round((session_s + parse_s) / raw_s, 4),
        "refine_s": round(refine_s, 3),
        "final_error": final_error,
        "batch_lm_error": lm.error,
        "error_ratio": round(final_error / lm.error, 6),
        "p50_update_ms": round(float(np.percentile(update_ms, 50)), 3),
        "p99_update_ms": round(float(np.percentile(update_ms, 99)), 3),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "stream_error": stream_error,
        "raw_stream_error": raw_error,
        "batch_lm_s": round(lm.seconds, 3),
        "raw_factorization": raw_factorization,
        "session_factorization": session.factorization,
        "loop_closure_kernel": session.verifier.name + " (cauchy k=5 unless the factor names one)",
    }


COLUMNS = ["dataset", "poses", "factors", "raw_stream_s", "session_stream_s", "stream_ratio", "refine_s",
           "final_error", "batch_lm_error", "error_ratio", "p50_update_ms", "p99_update_ms", "peak_rss_mb"]
HTTP_COLUMNS = ["dataset", "session_stream_s", "http_stream_s", "http_ratio", "http_p50_ms", "http_p99_ms",
                "get_trajectory_ms", "restart_s"]


def table(rows: list[dict], columns: list[str] = COLUMNS) -> str:
    return markdown_table(rows, columns)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", action="append", required=True, help="catalogue name (repeatable)")
    parser.add_argument("--json", type=Path, help="write the result (a list if several datasets)")
    parser.add_argument("--http", action="store_true", help="also stream through a live `posegraphd serve`")
    parser.add_argument("--no-refine", action="store_true")
    parser.add_argument("--raw-budget-s", type=float, help="stop raw's QR re-run after this long: raw_stream_s is "
                        "then a lower bound for the whole stream and stream_ratio an upper bound")
    args = parser.parse_args(argv)
    rows = []
    for name in args.dataset:
        row = run(name, refine=not args.no_refine, raw_budget_s=args.raw_budget_s)
        if args.http:
            from ingest_http import run_http  # beside this script (benchmarks/ is not a package)

            row.update(run_http(name, row))
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        write_json(args.json, rows[0] if len(rows) == 1 else rows)
    print(table(rows))
    if args.http:
        print(table(rows, HTTP_COLUMNS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
