"""Verifier benchmark: a dataset's stream with injected false loop closures through a verifying session.

    python benchmarks/verifier.py --dataset intel --policy random --outliers 50% --seed 1 --json out/v.json
    python benchmarks/verifier.py --sweep [--dataset intel ...]      # datasets x policies x 10/50/100/500 %
    python benchmarks/verifier.py --dataset my_graph.g2o --policy local-group --outliers 1.0 --decisions out/d.jsonl

``--dataset`` is a catalogue name or a pose-graph file (the formats ``backend.io.graphs.read_graph`` reads; ATE
then against its batch LM solution). ``--decisions FILE`` appends the verifying stream's decision log to FILE, one
JSON object a line (:func:`decision_log`): every decision with its reason, the closure's label and its status at
the end, e.g. the reasons the false closures that stand were accepted for.

``--outliers`` is a fraction (``0.5`` or ``50%``) of the true closures, or an absolute count (``1000``).
Precision and recall are over the closures' statuses at the end of the stream (labels from factor ids, see
``outliers.py``). Both runs (with outliers and the consistency verifier; without outliers and the default
verifier, ``stream_s_no_verifier``) time ``Session.apply`` on parsed specs, each verifying stream right after a
plain one (``--repeat N`` alternates N of each and reports medians; ``time_ratio`` is their ratio), and are
refined once at the end (LM). ``stream_cpu_s``, ``stream_cpu_s_no_verifier`` and ``cpu_ratio`` are the same
for the process's CPU time: on a shared host, other jobs stretch the wall time of the two streams unevenly, so
read ``time_ratio`` beside ``cpu_ratio``. ``time_ratios`` lists each pair's ratio (verifying stream over the plain
one right before it), the spread the median hides: on a quiet host, rows near 2x read 1.97 and 2.16 in two sweeps
(manhattan local-group 100 %). ATE
(SE(3)-aligned, m) is against ground truth where the catalogue has it, else the outlier-free batch LM solution
(then ``ate_outlier_free_m`` is ~1e-4 m, the plain stream's distance to batch LM, and "within 5 %" cannot hold).
``resolve_log`` lists the solves from dead reckoning the verifier asked for: after which batch, its reason (the
strain that prompted it), the graph's error before and at the solution, whether the session kept it, and whether
it skipped it (``Session._resolve``; ``resolves`` counts those run). ``decision_hash`` names the verifying
stream's decision log (:func:`decision_hash`: the same hash, the same decisions), and ``environment`` the packages
and CPU the floats depend on (:func:`environment`): a row with thousands of retractions can decide otherwise on
another machine.
Multi-hypothesis edges (City10000) are benchmarked by ``multi_hypothesis.py``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

import gtsam
import numpy as np
import scipy
from outliers import POLICIES, is_false, is_true, labelled_stream, parse_outliers  # beside this script
from report import markdown_table, write_json  # beside this script (benchmarks/ is not a package)

from backend import catalogue
from backend.conventions import PoseKey
from backend.evaluation import ate
from backend.io.trajectory import Trajectory
from backend.replay import batch_lm, graph_stream
from backend.session import Session
from backend.validation import parse_factors
from backend.verification import ConsistencyConfig, ConsistencyVerifier

SWEEP_FRACTIONS = (0.1, 0.5, 1.0, 5.0)
SWEEP_DATASETS = ("intel", "garage", "manhattan", "sphere2500", "w10000")
_PLAIN_POSES: dict[str, dict[int, gtsam.Pose3]] = {}  # the outlier-free solution, per dataset


def timed_stream(batches, session: Session) -> tuple[float, float]:
    """``(wall, cpu)`` seconds of ``Session.apply`` over the stream. The process's CPU time leaves out what a
    shared host's other jobs take from it. GTSAM's wheel runs the streams on one thread, so alone the two agree
    (intel's plain stream: 3.153 s wall, 3.145 s CPU)."""
    return timed_streams(batches, [session])[0]


def timed_streams(batches, sessions: list[Session]) -> list[tuple[float, float]]:
    """:func:`timed_stream` of each session, the sessions taking each batch in turn (the order reversed every
    batch; ``paired.py --interleave``); each is refined once at the end."""
    specs = [parse_factors(b.factors) for b in batches]
    spent = [[0.0, 0.0] for _ in sessions]
    order = list(range(len(sessions)))
    for spec in specs:
        for i in order:
            start, cpu = time.perf_counter(), time.process_time()
            sessions[i].apply(spec)
            spent[i][0] += time.perf_counter() - start
            spent[i][1] += time.process_time() - cpu
        order.reverse()
    for session in sessions:
        session.refine()
    return [(wall, cpu) for wall, cpu in spent]


def _poses(session: Session, indices: list[int]) -> dict[int, gtsam.Pose3]:
    est = session.estimate()
    return {i: est.atPose3(session.codec.pose(PoseKey("r", i))) for i in indices}


def _ate(poses: dict[int, gtsam.Pose3], reference: dict[int, gtsam.Pose3]) -> float:
    common = [i for i in sorted(poses) if i in reference]
    est = Trajectory.from_matrices(np.array([poses[i].matrix() for i in common]))
    ref = Trajectory.from_matrices(np.array([reference[i].matrix() for i in common]))
    return float(ate(est, ref, align="se3").rmse)


def _reference(name: str, graph) -> dict[int, gtsam.Pose3]:
    truth = catalogue.ground_truth_poses(name) if name in catalogue.entries("posegraph") else None
    if truth:
        return truth
    values = batch_lm(graph).values
    return {i: values.atPose3(gtsam.symbol("x", i)) for i in graph.indices}


def decision_log(session: Session, **fields) -> list[dict]:
    """Every decision of ``session``'s log in order, as ``{**fields, "id", "label", "batch", "status", "final",
    "reason"}``: ``label`` is ``"true"`` or ``"false"`` by the factor id (``outliers.py``), ``final`` the closure's
    status at the end of the stream."""
    final = {r.spec.id: r.status for r in session.records if r.candidate is not None}
    return [{**fields, "id": d.id, "label": "false" if is_false(d.id) else "true" if is_true(d.id) else None,
             "batch": d.batch, "status": d.status, "final": final.get(d.id), "reason": d.reason}
            for d in session.decisions]


def run(name: str, policy: str, outliers: float | int, seed: int = 0,
        config: ConsistencyConfig | None = None, repeat: int = 1, decisions: Path | None = None) -> dict:
    """One row of the table; with ``decisions``, the last verifying stream's :func:`decision_log` is appended
    to that file (JSON lines)."""
    graph = catalogue.load_graph(name)
    reference = _reference(name, graph)
    plain_stream = list(graph_stream(graph))
    batches, info = labelled_stream(graph, policy, outliers, seed)
    plain_runs, runs = [], []  # (wall, cpu) seconds of each stream
    for _ in range(repeat):  # side by side: each verifying stream right after a plain one (a shared machine)
        plain = Session(name)
        plain_runs.append(timed_stream(plain_stream, plain))
        _PLAIN_POSES.setdefault(name, _poses(plain, graph.indices))
        session = Session(name, verifier=ConsistencyVerifier(config))
        runs.append(timed_stream(batches, session))
    (plain_s, plain_cpu_s), (stream_s, stream_cpu_s) = (np.median(r, axis=0).tolist() for r in (plain_runs, runs))
    plain_poses = _PLAIN_POSES[name]
    if decisions is not None:
        decisions.parent.mkdir(parents=True, exist_ok=True)
        with decisions.open("a", encoding="utf-8") as out:
            for row in decision_log(session, dataset=name, policy=policy, outliers=outliers, seed=seed):
                out.write(json.dumps(row, ensure_ascii=False) + "\n")
    closures = [r for r in session.records if r.candidate is not None]
    accepted_true = sum(1 for r in closures if r.status == "accepted" and is_true(r.spec.id))
    accepted_false = sum(1 for r in closures if r.status == "accepted" and is_false(r.spec.id))
    accepted = accepted_true + accepted_false
    return {
        "dataset": name, "policy": policy, "outliers": outliers, "seed": seed,
        "true_closures": info.true_closures, "false_closures": info.false_closures,
        "accepted_true": accepted_true, "accepted_false": accepted_false,
        "precision": accepted_true / accepted if accepted else 1.0,
        "recall": accepted_true / info.true_closures if info.true_closures else 1.0,
        "ate_m": _ate(_poses(session, graph.indices), reference),
        "ate_outlier_free_m": _ate(plain_poses, reference),
        "stream_s": round(stream_s, 3), "stream_s_no_verifier": round(plain_s, 3),
        "time_ratio": round(stream_s / plain_s, 3),
        "stream_cpu_s": round(stream_cpu_s, 3), "stream_cpu_s_no_verifier": round(plain_cpu_s, 3),
        "cpu_ratio": round(stream_cpu_s / plain_cpu_s, 3),
        "time_ratios": [round(v / p, 3) for (p, _), (v, _) in zip(plain_runs, runs, strict=True)],
        "variance_factor": session.verifier.variance_factor,
        "retractions": _retractions(session.decisions),
        "resolves": sum(1 for r in session.resolves if not r.skipped),
        "resolves_kept": sum(1 for r in session.resolves if r.installed),
        "resolves_skipped": sum(1 for r in session.resolves if r.skipped),
        "resolve_log": [{"batch": r.after_batch, "reason": r.asked_for, "error": r.initial_error,
                         "solved_error": r.final_error, "kept": r.installed, "skipped": r.skipped}
                        for r in session.resolves],
        "decision_hash": decision_hash(session),
        "environment": environment(),
    }


def decision_hash(session: Session) -> str:
    """The first 12 hex digits of a SHA-1 over the decision log (each decision's id, status, batch and reason): two
    runs that decide alike, to the printed d², have the same hash."""
    text = "\n".join(f"{d.id}\t{d.status}\t{d.batch}\t{d.reason}" for d in session.decisions)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def environment() -> dict:
    """What a row's floats depend on besides the code: the packages, and the CPU (numpy's OpenBLAS picks its
    kernels by it at run time). Measured: garage local 500 % (seed 1) decided otherwise on an AVX-512 Xeon with
    numpy 2.4.6 than in an older run of the same code (3,616 retractions against 3,851), while intel's and
    manhattan's rows decided alike."""
    blas = np.show_config(mode="dicts").get("Build Dependencies", {}).get("blas", {})
    return {"python": platform.python_version(), "gtsam": metadata.version("gtsam"), "numpy": np.__version__,
            "scipy": scipy.__version__, "blas": f"{blas.get('name', '?')} {blas.get('version', '?')}", "cpu": _cpu()}


def _cpu() -> str:
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    fields: dict[str, str] = {}
    for line in info.splitlines():
        key, sep, value = line.partition(":")
        if not sep and fields:  # the first processor's block ends at a blank line
            break
        if sep:
            fields.setdefault(key.strip(), value.strip())
    flags = set(fields.get("flags", "").split())
    return fields.get("model name", platform.machine()) + (
        ", avx512f" if "avx512f" in flags else ", avx2" if "avx2" in flags else "")


def _retractions(decisions) -> int:
    """Closures taken out of the graph: decisions into ``retracted`` (a retracted closure's new reason is not one)."""
    status: dict[str, str] = {}
    count = 0
    for d in decisions:
        count += d.status == "retracted" and status.get(d.id) != "retracted"
        status[d.id] = d.status
    return count


COLUMNS = ["dataset", "policy", "outliers", "true_closures", "false_closures", "accepted_true", "accepted_false",
           "precision", "recall", "ate_m", "ate_outlier_free_m", "stream_s", "stream_s_no_verifier", "time_ratio",
           "cpu_ratio", "retractions", "resolves"]


def table(rows: list[dict]) -> str:
    return markdown_table(rows, COLUMNS)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", action="append",
                        help="catalogue name or pose-graph file (repeatable with --sweep)")
    parser.add_argument("--policy", choices=POLICIES, default="random")
    parser.add_argument("--outliers", type=parse_outliers, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--sweep", action="store_true")
    parser.add_argument("--decisions", type=Path, help="append every row's decision log here (JSON lines)")
    parser.add_argument("--repeat", type=int, default=1, help="streams of each kind, alternating; medians reported")
    parser.add_argument("--config", type=json.loads, default={},
                        help='ConsistencyConfig overrides as JSON, e.g. \'{"covariance": "newest"}\'')
    args = parser.parse_args(argv)
    config = ConsistencyConfig(**args.config)
    if args.sweep:
        jobs = [(d, p, x) for d in (args.dataset or SWEEP_DATASETS) for p in POLICIES for x in SWEEP_FRACTIONS]
        jobs += [(d, "random", 1000) for d in (args.dataset or SWEEP_DATASETS)]
    else:
        if not args.dataset:
            parser.error("--dataset is required without --sweep")
        jobs = [(args.dataset[0], args.policy, args.outliers)]
    rows = []
    for d, p, x in jobs:
        rows.append(run(d, p, x, args.seed, config, args.repeat, args.decisions))
        print(json.dumps(rows[-1]), flush=True)
    if args.json:
        write_json(args.json, rows[0] if len(rows) == 1 else rows)
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
