"""Scan-matching benchmark: a Freiburg CARMEN log replayed by the laser front-end through a live service.

    python benchmarks/scan_matching.py --dataset aces --json out/bench/scan_matching_aces.json
    python benchmarks/scan_matching.py --dataset intel --json out/bench/scan_matching_intel.json

The front-end (PL-ICP odometry against a local map, keyframes, correlative branch-and-bound loop closures)
posts to a ``posegraphd serve`` started on loopback (in memory, idle refinement off: the replay asks for a
``refine`` at the end instead; with the default idle refinement a POST stalled for over 60 s mid-ACES on
2026-12-14). ACES is scored with the Freiburg relations (Kümmerle et al. 2009: the relative pose error over
the given pairs, matched to scans by timestamp; every scan's pose is its optimised keyframe
composed with the scan's match to that keyframe). Intel has no relations: the map PNG is written for a look.

``scans_per_s`` is the matcher alone (every scan's PL-ICP against the local map and the local map's upkeep,
one thread); ``wall_s`` the whole replay (reading the log, matching, loop-closure search, every request,
the final refinement); ``log_duration_s`` the log's first to last scan.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from report import markdown_table, write_json

from backend.catalogue import entry, resolve
from frontends.client import PosegraphClient
from frontends.laser.relations import read_relations, relation_errors
from frontends.laser.replay import replay_log
from posegraphd.launcher import running_server

DATASETS = {"aces": "aces", "intel": "intel_laser"}


def run(dataset: str, out: Path) -> tuple[dict, object]:
    e = entry(DATASETS[dataset])
    with tempfile.TemporaryDirectory() as tmp, \
            running_server(Path(tmp), "--in-memory", "--idle-refine-s", "0") as server, \
            PosegraphClient(server.url, timeout=120.0) as client:
        replay = replay_log(e.local_path(), client, dataset, "r", out=out / dataset)
    report = replay.report
    row = {"dataset": dataset, "scans": report.extra["scans"], "keyframes": report.keyframes,
           "loop_closures_posted": report.loop_closures_posted,
           "loop_closures_accepted": report.loop_closures_accepted,
           "trans_err_mean_m": None, "trans_err_std_m": None, "rot_err_mean_deg": None, "rot_err_std_deg": None,
           "wall_s": report.wall_s + replay.refine_s, "log_duration_s": report.extra["log_duration_s"],
           "scans_per_s": report.extra["scans"] / report.extra["matcher_s"]}
    if e.ground_truth:
        errors = relation_errors(read_relations(resolve(e.ground_truth)), replay.run.scan_poses())
        row.update(trans_err_mean_m=errors.trans_err_mean_m, trans_err_std_m=errors.trans_err_std_m,
                   rot_err_mean_deg=errors.rot_err_mean_deg, rot_err_std_deg=errors.rot_err_std_deg)
    return row, replay


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", choices=sorted(DATASETS), default="aces")
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--out", type=Path, default=Path("out/laser"), help="folder for the map PNGs")
    args = parser.parse_args()
    row, replay = run(args.dataset, args.out)
    columns = list(row)
    print(markdown_table([{k: ("-" if v is None else v) for k, v in row.items()}], columns))
    print(f"map: {replay.map_png}; loop-closure search {replay.report.extra['loop_search_s']:.1f} s, "
          f"refine {replay.refine_s:.1f} s, ICP failures {replay.report.extra['icp_failures']}")
    if args.json:
        write_json(args.json, row)


if __name__ == "__main__":
    main()
