"""Visual front-end benchmark: place recognition, monocular and stereo VO, the service round trip, speed.

    python benchmarks/visual.py --json out/bench/visual.json

Parts (one JSON object each):
- ``place_recognition``: ``visual/rtabmap_samples`` (84 images, ``samples_GT.bmp``). Every image queries the
  faiss index of the earlier ones (never its last ``exclude_recent`` predecessors, RTAB-Map's short-term
  memory), the best-voted candidates are verified (fundamental matrix, USAC MAGSAC: the camera is unknown) and
  a pair's score is its inlier count (0 if never proposed). Pairs ``j < i - 1`` are scored against the labels
  (the diagonal and immediate neighbours are ignored, as the labels do); PR curve PNG and
  ``recall_at_precision_1``.
- ``mono``: ``visual/kitti_snippets/sequence_{1,2}``, scale from ``poses.txt`` (the user-given source), with
  OpenCV USAC (MAGSAC) and pycolmap LO-RANSAC essential matrices: median per-frame relative-rotation error and
  translation-direction error (degrees), ATE after Sim(3) alignment (``backend.evaluation.ate``) and as % of the
  distance travelled.
- ``stereo``: ``euroc_v101`` (95 pairs), OpenCV USAC PnP vs pycolmap LO-RANSAC PnP: drift = position error of
  the body at the last frame (and the largest over the frames) relative to the first, vs Vicon; median
  reprojection error of the triangulated stereo points (left and right) and of the PnP inliers.
- ``service``: sequence_2 posted by ``VisualFrontEnd`` through a live ``posegraphd serve``; trajectory fetched
  back and scored like the in-process keyframes.
- ``speed``: frames per second of the odometry alone (``cv2.setNumThreads(1)``, faiss on one thread, image
  decoding excluded; ``fps_with_io`` includes it), and with place recognition on.
The machine may be shared: speed figures are as measured.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core: set before numpy/faiss start their pools

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import faiss  # noqa: E402
import matplotlib  # noqa: E402
import numpy as np  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from report import markdown_table, write_json  # noqa: E402

from backend.catalogue import shared_datasets_root  # noqa: E402
from backend.evaluation import ate  # noqa: E402
from backend.io.trajectory import Trajectory  # noqa: E402
from frontends.base import ServiceLink  # noqa: E402
from frontends.client import PosegraphClient  # noqa: E402
from frontends.visual import VisualConfig, VisualFrontEnd  # noqa: E402
from frontends.visual.config import OrbConfig  # noqa: E402
from frontends.visual.datasets import ImageFolder  # noqa: E402
from frontends.visual.features import OrbExtractor  # noqa: E402
from frontends.visual.pipeline import VisualPipeline  # noqa: E402
from frontends.visual.place import PlaceRecognizer  # noqa: E402
from frontends.visual.sequence import open_sequence  # noqa: E402
from posegraphd.launcher import running_server  # noqa: E402

DATA = shared_datasets_root()
KITTI = DATA / "visual" / "kitti_snippets"
EUROC = DATA / "euroc_v101"
RTABMAP = DATA / "visual" / "rtabmap_samples"
OUT = Path(__file__).resolve().parents[1] / "out" / "visual"
ESTIMATORS = ("opencv", "pycolmap")
# 752x480 and a hovering MAV: fewer features and pyramid levels than KITTI's 1241x376 driving needs (measured:
# 800 / 4 levels drifts no more than 1500 / 8 and runs about 1.8x faster).
EUROC_ORB = OrbConfig(n_features=800, n_levels=4)


def one_core() -> None:
    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)


# ----------------------------------------------------------------------------------------------------------
# place recognition
# ----------------------------------------------------------------------------------------------------------


def precision_recall(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision and recall at every distinct positive score threshold (descending), and the thresholds."""
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], labels[order]
    tp, fp = np.cumsum(y), np.cumsum(~y)
    last = np.r_[s[1:] != s[:-1], True] & (s > 0)  # one point per threshold, nothing at score 0
    return tp[last] / np.maximum(tp[last] + fp[last], 1), tp[last] / max(labels.sum(), 1), s[last]


def per_query(scores: np.ndarray, truth: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image-level detection (FAB-MAP, DBoW2, RTAB-Map's evaluations): each query's best-scoring pair is its
    detection, correct if labelled; recall is over the queries that have a labelled loop.
    Returns (scores, correct) per query."""
    masked = np.where(pairs, scores, 0.0)
    best = masked.argmax(axis=1)
    rows = np.arange(len(scores))
    return masked[rows, best], truth[rows, best] & (masked[rows, best] > 0)


def _recall_at_p1(precision: np.ndarray, recall: np.ndarray) -> float:
    at_p1 = recall[precision >= 1.0]
    return float(at_p1.max()) if len(at_p1) else 0.0


def place_recognition(config: VisualConfig) -> dict:
    truth = cv2.imread(str(RTABMAP / "samples_GT.bmp"), cv2.IMREAD_GRAYSCALE) > 0
    folder = ImageFolder(RTABMAP, "*.jpg")
    n = len(folder)
    if truth.shape != (n, n):
        raise SystemExit(f"samples_GT.bmp is {truth.shape}, expected ({n}, {n})")
    extract = OrbExtractor(config.orb)
    recognizer = PlaceRecognizer(config.place, config.match, camera=None)
    scores = np.zeros((n, n))
    images = [f.left() for f in folder]
    start = time.perf_counter()
    for i, image in enumerate(images):
        features = extract(image)
        recent = set(range(max(0, i - config.place.exclude_recent), i))
        for v in recognizer.candidates(features, recent):
            if recognizer.accepted(v):
                scores[i, v.keyframe] = v.inliers
        recognizer.add(i, features)
    elapsed = time.perf_counter() - start
    pairs = np.tril(np.ones((n, n), dtype=bool), -2)  # j < i - 1: no diagonal, no immediate neighbour
    p_pairs, r_pairs, _ = precision_recall(scores[pairs], truth[pairs])
    q_scores, q_correct = per_query(scores, truth, pairs)
    has_loop = (truth & pairs).any(axis=1)
    # Per query: a detection is a true positive if correct; recall over the queries that have a loop.
    order = np.argsort(-q_scores, kind="stable")
    detected = q_scores[order] > 0
    tp = np.cumsum(q_correct[order] & detected)
    fp = np.cumsum(~q_correct[order] & detected)
    p_query = (tp / np.maximum(tp + fp, 1))[detected]
    r_query = (tp / max(has_loop.sum(), 1))[detected]
    OUT.mkdir(parents=True, exist_ok=True)
    png = OUT / "place_recognition_pr.png"
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.plot(r_query, p_query, marker=".", label="per query (best candidate)")
    ax.plot(r_pairs, p_pairs, marker=".", label="per labelled pair")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title("rtabmap_samples: ORB + faiss voting + F-matrix check", fontsize=9)
    ax.legend(loc="lower left")
    ax.grid(True)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    at_p1_query, at_p1_pairs = _recall_at_p1(p_query, r_query), _recall_at_p1(p_pairs, r_pairs)
    return {"part": "place_recognition", "images": n, "queries_with_loop": int(has_loop.sum()),
            "positive_pairs": int(truth[pairs].sum()),
            "recall_at_precision_1": at_p1_query, "recall_at_precision_1_pairs": at_p1_pairs,
            "definition": "recall_at_precision_1: per query image (its best verified candidate, correct if "
                          "labelled; recall over queries with a labelled loop); _pairs: every labelled pair "
                          "j < i-1 scored by its inlier count",
            "max_recall_pairs": float(r_pairs.max()) if len(r_pairs) else 0.0,
            "ms_per_query": 1e3 * elapsed / n, "pr_png": str(png), "bar": 0.50,
            "pass": at_p1_query >= 0.50, "pass_pairs": at_p1_pairs >= 0.50}


# ----------------------------------------------------------------------------------------------------------
# odometry scoring
# ----------------------------------------------------------------------------------------------------------


def frame_errors(P: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per consecutive frame pair: relative-rotation error and translation-direction error (degrees)."""
    rot, direction = [], []
    for i in range(len(P) - 1):
        E = np.linalg.inv(P[i]) @ P[i + 1]
        R = np.linalg.inv(G[i]) @ G[i + 1]
        dR = E[:3, :3].T @ R[:3, :3]
        rot.append(np.degrees(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0))))
        a, b = E[:3, 3], R[:3, 3]
        cos = a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-15)
        direction.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return np.asarray(rot), np.asarray(direction)


def run_pipeline(pipeline: VisualPipeline) -> tuple[list, float, float]:
    """All steps, the processing time (s, decoding excluded) and the wall time including decoding."""
    start = time.perf_counter()
    steps = list(pipeline.steps())
    return steps, sum(s.process_s for s in steps), time.perf_counter() - start


def cpu_fps(steps: list) -> float:
    """Frames per CPU-second of the processing thread: what one core sustains, whoever else is running."""
    return len(steps) / sum(s.cpu_s for s in steps)


def mono(config: VisualConfig, name: str, estimator: str) -> dict:
    sequence = open_sequence(KITTI / name)
    cfg = config.model_copy(update={"mode": "mono", "loop_closures": False,
                                    "mono": config.mono.model_copy(update={"estimator": estimator})})
    steps, process_s, wall_s = run_pipeline(VisualPipeline(sequence, cfg))
    P = np.stack([s.T_world_body.matrix() for s in steps])
    G = sequence.ground_truth.matrices()[[s.estimate.index for s in steps]]  # lost frames are skipped
    rot, direction = frame_errors(P, G)
    distance = float(np.sum(np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1)))
    result = ate(Trajectory.from_matrices(P), Trajectory.from_matrices(G), align="sim3")
    ate_pct = 100.0 * result.rmse / distance
    return {"part": "mono", "sequence": name, "estimator": estimator, "frames": len(steps),
            "lost_frames": len(sequence.frames) - len(steps),
            "keyframes": sum(s.estimate.keyframe for s in steps),
            "median_rotation_error_deg": float(np.median(rot)), "max_rotation_error_deg": float(rot.max()),
            "median_direction_error_deg": float(np.median(direction)),
            "max_direction_error_deg": float(direction.max()),
            "ate_sim3_rmse_m": float(result.rmse), "distance_m": distance, "ate_pct_of_distance": ate_pct,
            "median_inliers": float(np.median([s.estimate.inliers for s in steps[1:]])),
            "fps": len(steps) / process_s, "fps_cpu": cpu_fps(steps), "fps_with_io": len(steps) / wall_s,
            "pass": bool(np.median(rot) <= 0.2 and np.median(direction) <= 3.0 and ate_pct <= 1.0)}


def stereo(config: VisualConfig, estimator: str) -> dict:
    sequence = open_sequence(EUROC)
    if sequence.ground_truth is None:
        raise SystemExit(f"{EUROC}: no ground truth within 5 ms of the camera stamps")
    cfg = config.model_copy(update={"mode": "stereo", "loop_closures": False, "orb": EUROC_ORB,
                                    "stereo": config.stereo.model_copy(update={"estimator": estimator})})
    steps, process_s, wall_s = run_pipeline(VisualPipeline(sequence, cfg))
    P = np.stack([s.T_world_body.matrix() for s in steps])  # world = first body pose
    G = sequence.ground_truth.matrices()[[s.estimate.index for s in steps]]
    G = np.linalg.inv(G[0]) @ G
    errors = np.linalg.norm(P[:, :3, 3] - G[:, :3, 3], axis=1)
    path = float(np.sum(np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1)))
    stereo_px = [s.estimate.stats["stereo_reprojection_px"] for s in steps]
    pnp_px = [s.estimate.stats["pnp_reprojection_px"] for s in steps[1:]]
    covariances = [s.estimate.covariance for s in steps if s.estimate.covariance is not None]
    sigmas = np.sqrt(np.median([np.diag(c) for c in covariances], axis=0)) if covariances else np.full(6, np.nan)
    return {"part": "stereo", "sequence": "euroc_v101", "estimator": estimator, "frames": len(steps),
            "lost_frames": len(sequence.frames) - len(steps),
            "keyframes": sum(s.estimate.keyframe for s in steps),
            "drift_end_m": float(errors[-1]), "drift_max_m": float(errors.max()),
            "ground_truth_path_m": path, "ground_truth_net_motion_m": float(np.linalg.norm(G[-1, :3, 3])),
            "median_stereo_reprojection_px": float(np.median(stereo_px)),
            "median_pnp_reprojection_px": float(np.median(pnp_px)),
            "median_stereo_points": float(np.median([s.estimate.stats["stereo_points"] for s in steps])),
            "baseline_m": sequence.rig.baseline_m,
            "median_between_sigmas_rad_m": [float(x) for x in sigmas],
            "fps": len(steps) / process_s, "fps_cpu": cpu_fps(steps), "fps_with_io": len(steps) / wall_s,
            "pass": bool(errors[-1] <= 0.02)}


# ----------------------------------------------------------------------------------------------------------
# through the service
# ----------------------------------------------------------------------------------------------------------


def service(config: VisualConfig, name: str = "sequence_2") -> dict:
    cfg = config.model_copy(update={"mode": "mono", "loop_closures": False})
    sequence = open_sequence(KITTI / name)
    steps, _, _ = run_pipeline(VisualPipeline(sequence, cfg))
    local = {s.estimate.index: s.T_world_body for s in steps if s.estimate.keyframe}
    with tempfile.TemporaryDirectory() as tmp, running_server(Path(tmp), "--in-memory") as server:
        with PosegraphClient(server.url) as client:
            client.create_session("visual", exist_ok=True)
            link = ServiceLink(client, "visual", max_batch=10)
            start = time.perf_counter()
            report = VisualFrontEnd(cfg).run(KITTI / name, link, "cam")
            posted_s = time.perf_counter() - start
            served = link.trajectory("cam")
    keys = sorted(local)
    if sorted(served) != keys:
        raise SystemExit(f"server holds keyframes {sorted(served)[:5]}..., in-process {keys[:5]}...")
    reference = Trajectory.from_matrices(sequence.ground_truth.matrices()[keys])
    local_ate = ate(Trajectory.from_matrices(np.stack([local[k].matrix() for k in keys])), reference, align="sim3")
    served_ate = ate(Trajectory.from_matrices(np.stack([served[k].matrix() for k in keys])), reference,
                     align="sim3")
    gap = max(np.linalg.norm(local[k].translation() - served[k].translation()) for k in keys)
    return {"part": "service", "sequence": name, "keyframes": len(keys), "factors_posted": report.keyframes,
            "ate_sim3_in_process_m": float(local_ate.rmse), "ate_sim3_served_m": float(served_ate.rmse),
            "max_position_gap_m": float(gap), "wall_s": posted_s,
            "pass": bool(abs(served_ate.rmse - local_ate.rmse) <= 1e-3)}


# ----------------------------------------------------------------------------------------------------------
# speed
# ----------------------------------------------------------------------------------------------------------


def speed(config: VisualConfig, mono_rows: list[dict], stereo_rows: list[dict]) -> dict:
    """The default estimators' slowest sequence, wall and CPU; and mono with place recognition on."""
    cfg = config.model_copy(update={"mode": "mono", "loop_closures": True})
    steps, process_s, _ = run_pipeline(VisualPipeline(open_sequence(KITTI / "sequence_2"), cfg))
    mono_default = [r for r in mono_rows if r["estimator"] == config.mono.estimator]
    stereo_default = [r for r in stereo_rows if r["estimator"] == config.stereo.estimator]
    mono_cpu = float(min(r["fps_cpu"] for r in mono_default))
    stereo_cpu = float(min(r["fps_cpu"] for r in stereo_default))
    return {"part": "speed", "threads": 1, "load_average_1min": os.getloadavg()[0], "cores": os.cpu_count(),
            "mono_kitti_fps": float(min(r["fps"] for r in mono_default)), "mono_kitti_fps_cpu": mono_cpu,
            "stereo_euroc_fps": float(min(r["fps"] for r in stereo_default)), "stereo_euroc_fps_cpu": stereo_cpu,
            "mono_kitti_fps_with_place_recognition": len(steps) / process_s,
            "mono_kitti_fps_cpu_with_place_recognition": cpu_fps(steps),
            "loop_candidates_passed_verification": sum(len(s.loops) for s in steps),
            "bar_mono": 15.0, "bar_stereo": 30.0,
            "pass": bool(mono_cpu >= 15.0 and stereo_cpu >= 30.0)}


def group_parts(results: list[dict], config: VisualConfig) -> dict:
    """One JSON object per part; parts measured per sequence/estimator hold their ``rows`` and pass only if
    the default estimator's rows do."""
    out: dict = {"config": config.model_dump(), "euroc_orb": EUROC_ORB.model_dump()}
    for row in results:
        part = row["part"]
        if part in ("mono", "stereo"):
            group = out.setdefault(part, {"rows": []})
            group["rows"].append(row)
            default = config.mono.estimator if part == "mono" else config.stereo.estimator
            group["default_estimator"] = default
            group["pass"] = all(r["pass"] for r in group["rows"] if r["estimator"] == default)
        else:
            out[part] = row
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="write one JSON object per part to this file")
    parser.add_argument("--parts", default="place,mono,stereo,service,speed",
                        help="comma-separated subset of place,mono,stereo,service,speed")
    args = parser.parse_args()
    one_core()
    parts = set(args.parts.split(","))
    config = VisualConfig()
    results: list[dict] = []
    mono_rows: list[dict] = []
    stereo_rows: list[dict] = []
    if "place" in parts:
        results.append(place_recognition(config))
    if "mono" in parts or "speed" in parts:
        mono_rows = [mono(config, name, e) for name in ("sequence_1", "sequence_2") for e in ESTIMATORS]
        results += mono_rows if "mono" in parts else []
    if "stereo" in parts or "speed" in parts:
        stereo_rows = [stereo(config, e) for e in ESTIMATORS]
        results += stereo_rows if "stereo" in parts else []
    if "service" in parts:
        results.append(service(config))
    if "speed" in parts:
        results.append(speed(config, mono_rows, stereo_rows))
    for part in ("place_recognition", "mono", "stereo", "service", "speed"):
        rows = [r for r in results if r["part"] == part]
        if rows:
            skip = ("part", "definition", "pr_png")
            columns = [c for c in rows[0] if not isinstance(rows[0][c], list | dict) and c not in skip]
            print(f"\n## {part}\n" + markdown_table(rows, columns))
    if args.json:
        write_json(args.json, group_parts(results, config), indent=1)


if __name__ == "__main__":
    main()
