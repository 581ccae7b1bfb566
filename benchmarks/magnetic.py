"""Magnetic front-end on the IPIN 2023 track-3 logs: PDR alone and PDR + DTW loop closures, through a live server.

For one trial it replays each repetition alone (its own session) and the four together (one session, one robot
per repetition, so their maps join), and scores:

- a closure is *true* when the ground-truth positions (POSI, time-interpolated) of its two keyframes are
  within 2 m; precision = true accepted / accepted; recall = keyframes that got a true accepted closure / keyframes
  that could have (an earlier-mapped keyframe within 2 m by ground truth, outside the query's own recent path);
- ``posi_err_*_m``: mean position error at the POSI points (trajectory interpolated in time) after translating
  each run so that its start is at its first POSI point (the anchor prior puts it there already);
- anchoring: every run has a prior at its first POSI point with the AHRS heading, sigmas 1 m and 0.35 rad.

Weinberg K is calibrated per phone model on the *other* trials' logs of that phone (leave-trial-out), and so is
the building's corridor grid for the heading priors (``--grid calibrated``: the directions of the other trials'
POSI legs mod 90°; the three trials walk one building). ``--grid own`` estimates it from each walk's AHRS instead
(biased here by the same disturbances the priors are meant to remove), ``--grid off`` and ``--no-closures`` are
the ablations: PDR + closures, PDR + heading priors.

The scaling check replays a query repetition against a map of 1 log and of 10 logs (every other repetition of
every trial, each its own robot anchored at its first POSI point), and prints the per-query matching time of both.

    .venv/bin/python benchmarks/magnetic.py --trial 01 --json out/magnetic/trial01.json
"""

from __future__ import annotations

import argparse
import logging
import math
import tempfile
import time
from pathlib import Path

import numpy as np
from report import markdown_table, write_json

from backend.catalogue import PROJECT_ROOT, shared_datasets_root
from frontends.base import ServiceLink
from frontends.client import PosegraphClient
from frontends.magnetic import MagneticConfig, MagneticFrontEnd, SignatureMap
from frontends.magnetic.groundtruth import GroundTruth, LocalTangentPlane
from frontends.magnetic.manhattan import dominant_direction
from frontends.magnetic.pdr import calibrate_weinberg, dead_reckon
from frontends.magnetic.reader import SensorLog, read_log
from frontends.replay_http import trajectory_poses
from posegraphd.launcher import running_server

log = logging.getLogger("magnetic")
TRUE_RADIUS_M = 2.0
KEYS = ["trial", "runs", "keyframes", "closures_posted", "closures_accepted", "true_accepted", "false_accepted",
        "precision", "recall", "posi_err_pdr_m", "posi_err_fused_m", "match_ms_p50", "heading_priors"]


def log_path(folder: Path, trial: str, rep: str) -> Path:
    return folder / f"IPIN2023_T3_TrainingTrial{trial}_repetition{rep}.txt"


def all_logs(folder: Path) -> dict[tuple[str, str], SensorLog]:
    return {(t, r): read_log(log_path(folder, t, r)) for t in ("01", "02", "03") for r in ("01", "02", "03", "04")}


def calibrated_ks(logs: dict[tuple[str, str], SensorLog], config: MagneticConfig) -> dict[tuple[str, str], float]:
    """Weinberg K per (phone, trial) from the other trials' walks with that phone (their POSI polyline lengths)."""
    walks = {}
    for name, lg in logs.items():
        gt = GroundTruth.from_posi(lg.posi, LocalTangentPlane(*lg.posi[0, 1:3]))
        walks[name] = (dead_reckon(lg, config.steps, config.heading).feature,
                       float(np.sum(np.linalg.norm(np.diff(gt.xy, axis=0), axis=1))))
    ks = {}
    for device, trial in {(lg.device, t) for (t, _), lg in logs.items()}:
        chosen = [walks[n] for n, lg in logs.items() if n[0] != trial and lg.device == device]
        ks[device, trial] = calibrate_weinberg([f for f, _ in chosen], [d for _, d in chosen])
    return ks


def calibrated_grid_deg(logs: dict[tuple[str, str], SensorLog], trial: str, min_m: float = 3.0) -> float:
    """The building's corridor grid (deg CCW from East, mod 90) from the *other* trials' reference paths: the
    directions of their POSI legs of at least ``min_m``, weighted by length (the trials share one building)."""
    headings, weights = [], []
    for (t, _), lg in logs.items():
        if t == trial:
            continue
        legs = np.diff(LocalTangentPlane(*lg.posi[0, 1:3]).to_local(lg.posi[:, 1], lg.posi[:, 2]), axis=0)
        length = np.linalg.norm(legs, axis=1)
        headings.extend(np.arctan2(legs[length >= min_m, 1], legs[length >= min_m, 0]))
        weights.extend(length[length >= min_m])
    return math.degrees(dominant_direction(np.asarray(headings), np.asarray(weights)))


def replay(client: PosegraphClient, session: str, runs: list[tuple[str, SensorLog, float]],
           plane: LocalTangentPlane, config: MagneticConfig | None = None) -> tuple[dict, dict]:
    """Replay ``runs`` (robot, log, Weinberg K) into one fresh session; reports and final trajectories."""
    client.create_session(session)
    link = ServiceLink(client, session)
    base = MagneticConfig() if config is None else config.model_copy(deep=True)
    base.anchor.origin_lat_deg, base.anchor.origin_lon_deg = plane.lat0_deg, plane.lon0_deg
    shared = SignatureMap(base.matcher)
    reports = {}
    for robot, lg, k in runs:
        config = base.model_copy(deep=True)
        config.steps.weinberg_k = k
        reports[robot] = MagneticFrontEnd(config, shared).run(lg.path, link, robot)
    client.refine(session)
    robots = client.trajectory(session)["robots"]
    return reports, {r: trajectory_poses(robots[r]) for r in reports}


def score(trial: str, names: list[str], runs: list[tuple[str, SensorLog, float]], reports: dict, fused: dict,
          plane: LocalTangentPlane) -> tuple[dict, dict]:
    gts = {robot: GroundTruth.from_posi(lg.posi, plane) for robot, lg, _ in runs}
    kf_gt = {}
    for robot, report in reports.items():
        for kf in report.extra["keyframes"]:
            kf_gt[f"{robot}/{kf['index']}"] = gts[robot].at(kf["stamp"])[0]
    posted = [c for r in reports.values() for c in r.extra["closures"]]
    for c in posted:
        c["gt_distance_m"] = float(np.linalg.norm(kf_gt[c["from"]] - kf_gt[c["to"]]))
        c["true"] = c["gt_distance_m"] <= TRUE_RADIUS_M
    accepted = [c for c in posted if c["decision"] == "accepted"]
    true_accepted = sum(c["true"] for c in accepted)
    errs_pdr, errs_fused, curves = [], [], {}
    for robot, _, _ in runs:
        kfs = reports[robot].extra["keyframes"]
        stamps = np.array([kf["stamp"] for kf in kfs])
        pdr = np.array([kf["pdr_xy"] for kf in kfs])
        est = np.array([np.asarray(fused[robot][kf["index"]].translation())[:2] for kf in kfs])
        gt = gts[robot]
        for name, xy, errs in (("pdr", pdr, errs_pdr), ("fused", est, errs_fused)):
            xy = xy - xy[0] + gt.xy[0]  # align the start
            at = np.column_stack([np.interp(gt.t, stamps, xy[:, 0]), np.interp(gt.t, stamps, xy[:, 1])])
            errs.extend(np.linalg.norm(at - gt.xy, axis=1))
            curves[(robot, name)] = xy
        curves[(robot, "gt")] = gt.xy
    ms = [m for r in reports.values() for m in r.extra["match_ms"]]
    row = {"trial": trial, "runs": names, "keyframes": sum(r.keyframes for r in reports.values()),
           "closures_posted": len(posted), "closures_accepted": len(accepted), "true_accepted": true_accepted,
           "false_accepted": len(accepted) - true_accepted,
           "precision": true_accepted / len(accepted) if accepted else float("nan"),
           "recall": recall(reports, kf_gt, accepted), "posi_err_pdr_m": float(np.mean(errs_pdr)),
           "posi_err_fused_m": float(np.mean(errs_fused)), "match_ms_p50": float(np.median(ms)) if ms else 0.0,
           "heading_priors": sum(r.extra["heading_priors"] for r in reports.values())}
    return row, curves


def recall(reports: dict, kf_gt: dict, accepted: list[dict]) -> float:
    """Keyframes with a true accepted closure / keyframes with an earlier-mapped keyframe within 2 m (ground
    truth), other robots' or their own more than the matcher's query + exclusion length back."""
    cfg = MagneticConfig().matcher
    done = {c["to"] for c in accepted if c["true"]}
    earlier: list[tuple[str, np.ndarray, float]] = []
    possible = hit = 0
    for robot, report in reports.items():
        own: list[tuple[np.ndarray, float]] = []
        walked = 0.0
        previous = None
        for kf in report.extra["keyframes"]:
            k = f"{robot}/{kf['index']}"
            xy = kf_gt[k]
            walked += 0.0 if previous is None else float(np.linalg.norm(np.subtract(kf["pdr_xy"], previous)))
            previous = kf["pdr_xy"]
            near_other = any(np.linalg.norm(p - xy) <= TRUE_RADIUS_M for _, p, _ in earlier)
            near_own = any(np.linalg.norm(p - xy) <= TRUE_RADIUS_M and walked - w > cfg.query_m + cfg.self_exclusion_m
                           for p, w in own)
            if walked >= cfg.query_m and (near_other or near_own):
                possible += 1
                hit += k in done
            own.append((xy, walked))
        earlier.extend((robot, p, w) for p, w in own)
    return hit / possible if possible else float("nan")


def plot(curves: dict, robots: list[str], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(robots), figsize=(4.2 * len(robots), 4.6), squeeze=False)
    for ax, robot in zip(axes[0], robots, strict=True):
        gt = curves[(robot, "gt")]
        ax.plot(gt[:, 0], gt[:, 1], "k--", lw=0.8, alpha=0.5)
        ax.scatter(gt[:, 0], gt[:, 1], c="k", s=22, zorder=3, label="ground truth (POSI)")
        ax.plot(*curves[(robot, "pdr")].T, color="tab:orange", lw=1.2, label="PDR only")
        ax.plot(*curves[(robot, "fused")].T, color="tab:blue", lw=1.4, label="fused (PDR + magnetic closures)")
        ax.set_title(robot)
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("north (m)")
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def scaling(client: PosegraphClient, logs: dict, trial: str, plane: LocalTangentPlane, ks: dict,
            config: MagneticConfig) -> list[dict]:
    """Per-query matching time of one repetition against a 1-log and a 10-log map."""
    query = (trial, "02")
    others = [k for k in logs if k != query]
    small = [(trial, "01")]
    large = [(trial, "01")] + [k for k in others if k != (trial, "01")][:9]
    rows = []
    for name, maps in (("1x", small), ("10x", large)):
        runs = [(f"m{t}{r}", logs[(t, r)], ks[logs[(t, r)].device, t]) for t, r in maps]
        runs.append(("query", logs[query], ks[logs[query].device, trial]))
        reports, _ = replay(client, f"scaling-{trial}-{name}", runs, plane, config)
        q = reports["query"].extra
        stats = np.array(q["query_stats"])
        rows.append({"map": name, "map_logs": len(maps), "map_m": sum(reports[r].extra["distance_m"]
                                                                     for r, _, _ in runs[:-1]),
                     "queries": len(q["match_ms"]), "match_ms_p50": float(np.median(q["match_ms"])),
                     "match_ms_mean": float(np.mean(q["match_ms"])),
                     "gated_kf_mean": float(stats[:, 0].mean()), "candidates_mean": float(stats[:, 1].mean()),
                     "dtw_calls_mean": float(stats[:, 2].mean()), "gate_ms_p50": float(np.median(stats[:, 3]))})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trial", choices=["01", "02", "03"], default="01")
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--out", type=Path, default=PROJECT_ROOT / "out" / "magnetic", help="PNG folder")
    parser.add_argument("--no-scaling", action="store_true", help="skip the 1x / 10x map timing")
    parser.add_argument("--grid", choices=["calibrated", "own", "off"], default="calibrated",
                        help="heading priors toward the corridor grid: calibrated on the other trials' POSI legs "
                        "(leave-trial-out), estimated from each walk's own AHRS, or none")
    parser.add_argument("--no-closures", action="store_true", help="post no loop closures (ablation)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    folder = shared_datasets_root() / "magnetic" / "ipin2023_t3"
    start = time.perf_counter()
    logs = all_logs(folder)
    config = MagneticConfig()
    ks = calibrated_ks(logs, config)
    config.manhattan.enabled = args.grid != "off"
    if args.grid == "calibrated":
        config.manhattan.dominant_deg = calibrated_grid_deg(logs, args.trial)
    config.matcher.enabled = not args.no_closures
    log.info("logs read and K calibrated in %.1f s", time.perf_counter() - start)
    reps = ["01", "02", "03", "04"]
    plane = LocalTangentPlane(*logs[(args.trial, "01")].posi[0, 1:3])
    args.out.mkdir(parents=True, exist_ok=True)
    rows, scale_rows = [], []
    with tempfile.TemporaryDirectory() as tmp, running_server(Path(tmp), "--in-memory") as server:
        client = PosegraphClient(server.url, timeout=120.0)
        scenarios = [[r] for r in reps] + [reps]
        for names in scenarios:
            runs = [(f"rep{r}", logs[(args.trial, r)], ks[logs[(args.trial, r)].device, args.trial]) for r in names]
            reports, fused = replay(client, f"trial{args.trial}-{'-'.join(names)}", runs, plane, config)
            row, curves = score(args.trial, names, runs, reports, fused, plane)
            log.info("%s replayed and scored at %.1f s", names, time.perf_counter() - start)
            rows.append(row)
            if len(names) == len(reps):
                png = args.out / f"trial{args.trial}.png"
                plot(curves, [r for r, _, _ in runs], png, f"IPIN 2023 T3 trial {args.trial}: four repetitions, "
                     f"one session (fused err {row['posi_err_fused_m']:.2f} m, PDR {row['posi_err_pdr_m']:.2f} m)")
        if not args.no_scaling:
            scale_rows = scaling(client, logs, args.trial, plane, ks, config)
        client.close()
    table = [{**r, "runs": "+".join(r["runs"])} for r in rows]
    print(markdown_table(table, KEYS))
    print(f"heading priors: {args.grid}" + (f", grid {config.manhattan.dominant_deg:.1f} deg (leave-trial-out)"
                                             if args.grid == "calibrated" else "")
          + ("; no loop closures" if args.no_closures else ""))
    print("Weinberg K (leave-trial-out): " + ", ".join(f"{d} {t}: {k:.3f}" for (d, t), k in sorted(ks.items())
                                                      if t == args.trial))
    if scale_rows:
        print(markdown_table(scale_rows, list(scale_rows[0])))
        print(f"10x / 1x per-query matching time (p50): "
              f"{scale_rows[1]['match_ms_p50'] / scale_rows[0]['match_ms_p50']:.2f}")
    print(f"plot: {args.out / f'trial{args.trial}.png'}")
    if args.json:
        write_json(args.json, rows)
        if scale_rows:
            write_json(args.json.with_name(args.json.stem + "_scaling.json"), scale_rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
