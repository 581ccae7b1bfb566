"""Multi-hypothesis edges: GTSAM's ``T1_city10000_04.txt`` through a verifying session.

    python benchmarks/multi_hypothesis.py [--poses 3000] [--json out/mh.json]

The file (GTSAM's ``Hybrid_City10000`` example data) has one edge a line, ``EDGE2 i 1 j 0 m x y θ [x y θ]``
with ``m`` hypotheses; the 200 edges with two hypotheses are odometry ``i -> i+1``. Each ambiguous edge's pose is
created by an uninformative between (identity, σ = 10 m / 3 rad in the plane) and both hypotheses are sent as
competing loop-closure candidates in the same batch; the verifier must keep the one that agrees with
``ISAM2_GT_city10000.txt`` (the reference trajectory, x y θ a line). Noise: the example's sigmas, 1/30 m and
1/100 rad, lifted to Pose3 with 1e-3 on the out-of-plane axes. A hypothesis is "right" when it is the one
closer to the reference relative pose.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gtsam
import numpy as np
from report import write_json  # beside this script

from backend.conventions import PoseKey
from backend.replay import wire_pose
from backend.session import Session
from backend.validation import parse_factors
from backend.verification import ConsistencyConfig, ConsistencyVerifier

DATA = Path(gtsam.__file__).parent / "Data"
SIGMAS = np.array([1e-3, 1e-3, 1 / 100, 1 / 30, 1 / 30, 1e-3])  # rx ry rz tx ty tz
LOOSE = np.array([1e-3, 1e-3, 3.0, 10.0, 10.0, 1e-3])


def _pose(x: float, y: float, theta: float) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Pose2(x, y, theta))


def _info(sigmas: np.ndarray) -> list:
    return np.diag(1 / sigmas**2).tolist()


def load(poses: int) -> tuple[list[tuple[int, int, list[gtsam.Pose3]]], list[gtsam.Pose3]]:
    edges = []
    for line in (DATA / "T1_city10000_04.txt").read_text().split("\n"):
        parts = line.split()
        if not parts:
            continue
        i, j, m = int(parts[1]), int(parts[3]), int(parts[5])
        if max(i, j) >= poses:
            continue
        vals = [float(v) for v in parts[6:6 + 3 * m]]
        edges.append((i, j, [_pose(*vals[3 * k:3 * k + 3]) for k in range(m)]))
    truth = []
    for line in (DATA / "ISAM2_GT_city10000.txt").read_text().split("\n")[:poses]:
        if line.strip():
            truth.append(_pose(*[float(v) for v in line.split()]))
    return edges, truth


def stream(edges, truth) -> tuple[list[list[dict]], dict[str, bool]]:
    """Batches in pose order and, per hypothesis id, whether it is the right one."""
    by_later: dict[int, list] = {}
    for n, (i, j, hyps) in enumerate(edges):
        by_later.setdefault(max(i, j), []).append((n, i, j, hyps))
    right: dict[str, bool] = {}
    batches = [[{"type": "prior", "key": "r/0", "pose": wire_pose(truth[0]), "sigmas": [1e-4] * 6, "id": "prior"}]]
    for k in range(1, len(truth)):
        factors = []
        for n, i, j, hyps in sorted(by_later.get(k, []), key=lambda e: e[1] != k - 1):
            if len(hyps) == 1:
                kind = "between" if i == k - 1 and j == k else "loop_closure"
                factors.append({"type": kind, "from": f"r/{i}", "to": f"r/{j}", "measured": wire_pose(hyps[0]),
                                "information": _info(SIGMAS), "id": f"e{n}"})
                continue
            factors.insert(0, {"type": "between", "from": f"r/{i}", "to": f"r/{j}", "measured":
                               wire_pose(gtsam.Pose3()), "information": _info(LOOSE), "id": f"e{n}-open"})
            ref = truth[i].between(truth[j])
            errs = [np.linalg.norm(gtsam.Pose3.Logmap(ref.between(h))) for h in hyps]
            for h, (z, err) in enumerate(zip(hyps, errs, strict=True)):
                fid = f"e{n}-h{h}"
                right[fid] = err == min(errs)
                factors.append({"type": "loop_closure", "from": f"r/{i}", "to": f"r/{j}", "measured": wire_pose(z),
                                "information": _info(SIGMAS), "id": fid, "source": "multi-hypothesis"})
        batches.append(factors)
    return batches, right


def run(poses: int, config: ConsistencyConfig | None = None) -> dict:
    edges, truth = load(poses)
    batches, right = stream(edges, truth)
    session = Session("city10000", verifier=ConsistencyVerifier(config))
    specs = [parse_factors(b) for b in batches]
    start = time.perf_counter()
    for s in specs:
        session.apply(s)
    seconds = time.perf_counter() - start
    status = {r.spec.id: r.status for r in session.records if r.spec.id in right}
    edges_mh = sorted({fid.rsplit("-", 1)[0] for fid in right})
    kept_right = sum(1 for e in edges_mh if any(status[f] == "accepted" and right[f] for f in right
                                                 if f.startswith(e + "-h")))
    kept_wrong = sum(1 for e in edges_mh if any(status[f] == "accepted" and not right[f] for f in right
                                                 if f.startswith(e + "-h")))
    loops = [r for r in session.records if r.candidate is not None and r.spec.id not in right]
    est = session.estimate()
    err = [np.linalg.norm(est.atPose3(_key(session, k)).translation() - truth[k].translation())
           for k in range(len(truth))]
    return {"poses": len(truth), "ambiguous_edges": len(edges_mh), "kept_right": kept_right,
            "kept_wrong": kept_wrong, "kept_neither": len(edges_mh) - kept_right - kept_wrong,
            "loop_closures": len(loops), "loop_closures_accepted": sum(1 for r in loops if r.status == "accepted"),
            "mean_position_error_m": float(np.mean(err)), "stream_s": round(seconds, 2)}


def _key(session: Session, k: int) -> int:
    return session.codec.pose(PoseKey("r", k))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--poses", type=int, default=10000)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    result = run(args.poses)
    print(json.dumps(result))
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
