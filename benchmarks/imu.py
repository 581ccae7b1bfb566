"""IMU benchmark: raw IMU factors streamed through a live ``posegraphd serve``, scored on real data.

    python benchmarks/imu.py --dataset kitti --json out/imu_kitti.json
    python benchmarks/imu.py --dataset euroc --json out/imu_euroc.json

- ``kitti``: the KITTI drive shipped with GTSAM, set up as GTSAM's ``IMUKittiExampleGPS.py`` sets it up: a
  keyframe at every GPS epoch from the second on, raw IMU between consecutive keyframes, every 10th fix a
  position factor (variance 0.07 m²), the first keyframe anchored at its GPS fix with identity rotation (the
  example leaves rotation free: here σ = 10 rad, the wire needs an SPD covariance), zero first velocity with
  σ = 1000 m/s, bias prior σ = 0.1 m/s² / 5e-5 rad/s. The IMU noise figures are the metadata file's times
  ``KITTI_NOISE_SCALES`` (white-noise densities as given, bias random walks from the per-sample bias sigmas as
  ``σ/dt``): four multipliers chosen by two-fold cross-validation among the *used* fixes (``--noise-cv``: every
  other used fix left out in turn and predicted by the rest; the held-out fixes play no part in it).
  The first POST carries the first 2·10+1 keyframes, as the example's first update does. Scored at the fixes not
  used (held out) and at the used ones.
- ``euroc``: V1_01 (200 Hz IMU, Vicon ground truth): keyframes at 5 Hz on ground-truth stamps, the first one
  anchored by a prior from the ground truth (σ 1 cm, 1°) and a velocity prior from ground-truth differences
  (σ 0.1 m/s), 1 Hz position fixes from the ground truth with 5 cm Gaussian noise (seeded), noise densities
  and random walks from ``sensor.yaml`` times ``--noise-scale`` (default 2, see ``EUROC_NOISE_SCALE``).
  Scored without alignment (the prior fixes the frame): ATE (RMSE) and mean orientation error at every keyframe.
  Also the IMU-only dead-reckoning drift over 1, 2, 5 s windows started every 5 s from ground-truth pose and
  velocity (bias: the smoother's estimate at the window start), with the preintegration's own predicted 1-σ
  position error beside it.

Keyframes are batched ``--keyframes-per-post`` to a POST (idle refinement off); ``stream_s`` is the wall time
of all POSTs (the median over ``--repeat`` identical streams, each into a fresh server), ``samples_per_s`` the raw
samples divided by it (ingest, validation, preintegration and the iSAM2 updates included). Figures are of the
iSAM2 estimate after a final ``refine`` (batch LM); the estimate before it is reported as ``*_isam2``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np

from backend import catalogue
from backend import imu as imu_core
from backend.factors.specs import ImuParams
from frontends.client import PosegraphClient
from posegraphd.launcher import running_server

ROBOT = "imu"
EUROC = catalogue.shared_datasets_root() / "euroc_v101"  # POSEGRAPHD_DATASETS, else ../shared/datasets
#: sensor.yaml's figures are the datasheet's, for a sensor at rest; on the flying MAV (vibration, and the
#: midpoint integration) they are optimistic, as VIO systems commonly find. Measured here (seed 0, ATE / mean
#: orientation error): x1 5.39 cm / 1.14 deg, x2 4.41 / 1.09, x3 4.16 / 1.31, x5 4.14 / 1.72, x10 4.49 / 2.11;
#: x2 over seeds 1-3: 4.21-4.52 cm, 0.37-0.71 deg.
EUROC_NOISE_SCALE = 2.0
#: KITTI: multipliers of the metadata's noise figures (its white-noise densities; its per-sample bias sigmas
#: over dt for the random walks). The file's figures, like EuRoC's, are not the errors the IMU makes on the
#: moving car (bumps, vibration, the equivalent-IMU conversion), so they are fitted; those errors are neither
#: white nor a random walk, so the criterion is prediction rather than marginal likelihood: two-fold
#: cross-validation among the *used* fixes (every other one left out in turn, predicted from the IMU and the
#: rest; mean error of the left-out fixes, ``kitti_cv``), minimised by ``--noise-cv``: coordinate descent in
#: steps of 2 and √2 per figure from the earlier evidence choice (metadata densities, both walks 1.4 σ/dt).
#: Measured here (CV mean / max of the 46 left-out used fixes): start 3.464 / 13.37 m; gyroscope noise x22.6
#: 2.926 / 9.30; accelerometer walk x0.354 (1.4 -> 0.495 σ/dt) 2.628; accelerometer noise x5.66 2.617 / 7.45
#: (that direction is nearly flat: x0.25-x5.66 all 2.617-2.628); gyroscope walk: no step improves. The
#: held-out fixes are never read. For comparison, the
#: Laplace log-evidence (``kitti_log_evidence``) rises from -624.8 to -587.0 with this choice, but its own
#: maximum over these figures and the GPS variance (gyroscope noise x28, accelerometer noise x2.8, accelerometer
#: walk x0.18, gyroscope walk -> 0, GPS variance x2.8) predicts the left-out fixes worse (CV mean 3.33 m).
KITTI_NOISE_SCALES = {"accel_noise_density": 2**2.5, "gyro_noise_density": 2**4.5,
                      "accel_bias_random_walk": 1.4 * 2**-1.5, "gyro_bias_random_walk": 1.4}
#: The earlier choice (maximum evidence over one factor on both walks): the starting point of ``--noise-cv``.
KITTI_EVIDENCE_SCALES = {"accel_noise_density": 1.0, "gyro_noise_density": 1.0,
                         "accel_bias_random_walk": 1.4, "gyro_bias_random_walk": 1.4}


def _key(i: int) -> str:
    return f"{ROBOT}/{i}"


def _pose(t, q_wxyz) -> dict:
    return {"t": [float(x) for x in t], "q_wxyz": [float(x) for x in q_wxyz]}


def _window(imu: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """The samples of ``[t0, t1]`` plus the nearest one beyond each end (for the end interpolation)."""
    lo = max(int(np.searchsorted(imu[:, 0], t0, side="right")) - 1, 0)
    hi = min(int(np.searchsorted(imu[:, 0], t1, side="left")), len(imu) - 1)
    return imu[lo:hi + 1]


def _rows(array: np.ndarray) -> list[list[float]]:
    return array.tolist()


# ------------------------------------------------------------------------------------------- kitti
def kitti_setup(skip: int = 10, noise_scales: dict[str, float] | None = None) -> dict:
    """The KITTI stream; ``noise_scales`` (default ``KITTI_NOISE_SCALES``) multiply the metadata's noise figures."""
    scales = {**KITTI_NOISE_SCALES, **(noise_scales or {})}
    meta_file = gtsam.findExampleDataFile("KittiEquivBiasedImu_metadata.txt")
    meta = [float(x) for x in Path(meta_file).read_text().splitlines()[1].split()]
    (_, _, _, _, _, _, acc_sigma, gyro_sigma, integration_sigma, acc_bias_sigma, gyro_bias_sigma, avg_dt) = meta
    raw = np.loadtxt(gtsam.findExampleDataFile("KittiEquivBiasedImu.txt"), skiprows=1)
    imu = np.column_stack((raw[:, 0], raw[:, 2:8]))  # [t, a, w]; the file's dt column is implied by t
    gps = np.loadtxt(gtsam.findExampleDataFile("KittiGps_converted.txt"), delimiter=",", skiprows=1)
    params = {
        "accel_noise_density": float(scales["accel_noise_density"] * acc_sigma),
        "gyro_noise_density": float(scales["gyro_noise_density"] * gyro_sigma),
        "integration_sigma": max(integration_sigma, 1e-8),
        "accel_bias_random_walk": float(scales["accel_bias_random_walk"] * acc_bias_sigma / avg_dt),
        "gyro_bias_random_walk": float(scales["gyro_bias_random_walk"] * gyro_bias_sigma / avg_dt),
        "gravity": [0.0, 0.0, -9.8], "initial_bias": [0.0] * 6,
        "bias_prior_sigmas": [0.1] * 3 + [5e-5] * 3, "max_sample_gap_s": 0.05,
    }
    first = 1
    factors_by_kf: list[list[dict]] = []
    used, held = [], []
    for i in range(first, len(gps)):
        t = float(gps[i, 0])
        if i == first:
            factors_by_kf.append([{"type": "prior", "key": _key(i), "stamp": t,
                                   "pose": _pose(gps[i, 1:4], [1, 0, 0, 0]), "sigmas": [10.0] * 3 + [1.0] * 3}])
            continue
        factor = {"type": "imu", "from": _key(i - 1), "to": _key(i), "to_stamp": t,
                  "samples": _rows(_window(imu, float(gps[i - 1, 0]), t))}
        if i == first + 1:
            factor.update(params=params, from_velocity=[0.0, 0.0, 0.0], from_velocity_sigma=1000.0)
        batch = [factor]
        if i % skip == 0:
            batch.append({"type": "position", "key": _key(i), "position": gps[i, 1:4].tolist(),
                          "covariance": (np.eye(3) * 0.07).tolist()})
            used.append(i)
        else:
            held.append(i)
        factors_by_kf.append(batch)
    return {"keyframes": factors_by_kf, "first_post": 2 * skip + 1, "gps": gps, "used": used, "held": held,
            "imu_samples": sum(len(f["samples"]) for b in factors_by_kf for f in b if f["type"] == "imu")}


def score_kitti(setup: dict, trajectory: dict) -> dict:
    robot = trajectory["robots"][ROBOT]
    positions = dict(zip(robot["indices"], np.asarray(robot["t"]), strict=True))
    gps = setup["gps"]

    def errors(indices):
        return np.array([np.linalg.norm(positions[i] - gps[i, 1:4]) for i in indices])

    used, held = errors(setup["used"]), errors(setup["held"])
    return {"ate_m": float(used.mean()), "ate_rmse_m": float(np.sqrt((used**2).mean())),
            "heldout_err_mean_m": float(held.mean()), "heldout_err_max_m": float(held.max()),
            "heldout_err_rmse_m": float(np.sqrt((held**2).mean())), "rot_err_deg": None}


def _sigmas_noise(factor: dict) -> gtsam.noiseModel.Base:
    if "covariance" in factor:
        return gtsam.noiseModel.Gaussian.Covariance(np.asarray(factor["covariance"], dtype=float))
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(factor["sigmas"], dtype=float))


def _kitti_solve(setup: dict, drop: frozenset[int] = frozenset()) -> tuple[gtsam.NonlinearFactorGraph,
                                                                         gtsam.Values, float]:
    """``(graph, MAP estimate, Σ log det Σ_imu)`` of ``setup["keyframes"]`` without the position factors of the
    keyframes in ``drop``, solved in-process.

    Built from the streamed factors alone, so the held-out fixes never enter; solved with incremental iSAM2 (QR,
    relinearised to convergence per chunk, as the session settles a batch) and a final Levenberg-Marquardt, as
    the service's ``refine`` ends."""
    from gtsam.symbol_shorthand import B, V, X

    keyframes = setup["keyframes"]
    prior = keyframes[0][0]
    first = int(prior["key"].split("/")[1])
    params = ImuParams(**keyframes[1][0]["params"])
    stamps = {first: float(prior["stamp"])}
    bias0 = imu_core.initial_bias(params)
    nav = gtsam.NavState(gtsam.Pose3(gtsam.Rot3.Quaternion(*prior["pose"]["q_wxyz"]), prior["pose"]["t"]),
                         np.asarray(keyframes[1][0]["from_velocity"], dtype=float))
    bias = bias0
    isam_params = gtsam.ISAM2Params()
    isam_params.setFactorization("QR")
    isam = gtsam.ISAM2(isam_params)
    graph, log_det_imu = gtsam.NonlinearFactorGraph(), 0.0
    chunks = [keyframes[:setup["first_post"]]] + [keyframes[n:n + 50] for n in range(setup["first_post"],
                                                                                     len(keyframes), 50)]
    for chunk in chunks:
        new, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for batch in chunk:
            for f in batch:
                if f["type"] == "prior":
                    pose = nav.pose()
                    new.add(gtsam.PriorFactorPose3(X(first), pose, _sigmas_noise(f)))
                    new.add(gtsam.PriorFactorPoint3(V(first), nav.velocity(), gtsam.noiseModel.Isotropic.Sigma(
                        3, keyframes[1][0]["from_velocity_sigma"])))
                    new.add(gtsam.PriorFactorConstantBias(B(first), bias0, imu_core.bias_prior_noise(params)))
                    values.insert(X(first), pose)
                    values.insert(V(first), nav.velocity())
                    values.insert(B(first), bias)
                elif f["type"] == "imu":
                    a, b = (int(f[k].split("/")[1]) for k in ("from", "to"))
                    stamps[b] = float(f["to_stamp"])
                    acc, gyro, dt = imu_core.resample(np.asarray(f["samples"], dtype=float), stamps[a], stamps[b],
                                                      params)
                    pim = imu_core.preintegrate(params, acc, gyro, dt)
                    log_det_imu += float(np.linalg.slogdet(pim.preintMeasCov())[1])
                    new.add(gtsam.CombinedImuFactor(X(a), V(a), X(b), V(b), B(a), B(b), pim))
                    nav = pim.predict(nav, bias)
                    values.insert(X(b), nav.pose())
                    values.insert(V(b), nav.velocity())
                    values.insert(B(b), bias)
                elif int(f["key"].split("/")[1]) not in drop:
                    key = int(f["key"].split("/")[1])
                    new.add(gtsam.GPSFactor(X(key), np.asarray(f["position"], dtype=float), _sigmas_noise(f)))
        graph.push_back(new)
        isam.update(new, values)
        for _ in range(10):
            if isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None, None, None,
                           True).getVariablesRelinearized() == 0:
                break
        estimate = isam.calculateEstimate()
        last = max(stamps)
        nav = gtsam.NavState(estimate.atPose3(X(last)), estimate.atPoint3(V(last)))
        bias = estimate.atConstantBias(B(last))
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(100)
    lm.setRelativeErrorTol(1e-7)
    lm.setLinearSolverType("MULTIFRONTAL_QR")
    estimate = gtsam.LevenbergMarquardtOptimizer(graph, isam.calculateEstimate(), lm).optimize()
    return graph, estimate, log_det_imu


def kitti_log_evidence(setup: dict) -> dict:
    """Laplace-approximated log marginal likelihood of the IMU data and the used fixes under ``setup``'s IMU
    parameters, up to a constant that does not depend on them: ``-E(x*) - ½ Σ log det Σ_imu - ½ log det(JᵀJ)``
    at the maximum a posteriori ``x*`` (``E``: the graph's error, ``J``: its whitened Jacobian there)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spl

    graph, estimate, log_det_imu = _kitti_solve(setup)
    triplets = graph.linearize(estimate).sparseJacobian_()  # 1-based (row, column, value); last column is b
    J = sp.csc_matrix((triplets[2], (triplets[0].astype(int) - 1, triplets[1].astype(int) - 1)))[:, :-1]
    lu = spl.splu((J.T @ J).tocsc(), permc_spec="COLAMD")
    log_det_info = float(np.sum(np.log(np.abs(lu.U.diagonal()))))
    error = float(graph.error(estimate))
    return {"log_evidence": -error - 0.5 * log_det_imu - 0.5 * log_det_info, "error": error}


def kitti_cv(setup: dict) -> dict:
    """Two-fold cross-validation among the used fixes: the even-numbered used fixes are left out and predicted by
    the IMU and the odd-numbered ones, then the other way round; the errors are those of the left-out fixes.

    Reads the GPS file only at the used fixes (the held-out ones play no part)."""
    from gtsam.symbol_shorthand import X

    used = list(setup["used"])
    errors = []
    for fold in (used[0::2], used[1::2]):
        _, estimate, _ = _kitti_solve(setup, drop=frozenset(fold))
        errors += [float(np.linalg.norm(estimate.atPose3(X(i)).translation() - setup["gps"][i, 1:4])) for i in fold]
    e = np.asarray(errors)
    return {"cv_mean_m": float(e.mean()), "cv_max_m": float(e.max()), "left_out": len(e)}


def noise_cv_search(start: dict[str, float] | None = None, steps: tuple[float, ...] = (1.0, 0.5),
                    log=None) -> dict:
    """Coordinate descent of ``kitti_cv``'s mean over the four noise multipliers, in log2 steps of ``steps``
    from ``start`` (default ``KITTI_EVIDENCE_SCALES``): along each figure in turn, move while the CV mean
    improves; sweep again until a sweep moves nothing. Returns the path and the minimum."""
    names = ("gyro_noise_density", "accel_noise_density", "accel_bias_random_walk", "gyro_bias_random_walk")
    x = {k: float(np.log2(v)) for k, v in (start or KITTI_EVIDENCE_SCALES).items()}
    cache: dict[tuple, dict] = {}

    def cv_at(point: dict[str, float]) -> dict:
        key = tuple(round(point[k], 6) for k in names)
        if key not in cache:
            cache[key] = kitti_cv(kitti_setup(noise_scales={k: 2.0**v for k, v in point.items()}))
        return cache[key]

    best = cv_at(x)
    path = [{"scales": {k: 2.0**v for k, v in x.items()}, **best}]
    for _ in range(10):
        moved = False
        for name in names:
            for step in steps:
                improved = True
                while improved:
                    improved = False
                    for sign in (+1.0, -1.0):
                        trial = {**x, name: x[name] + sign * step}
                        row = cv_at(trial)
                        if row["cv_mean_m"] < best["cv_mean_m"] - 1e-4:
                            x, best, improved, moved = trial, row, True, True
                            path.append({"scales": {k: 2.0**v for k, v in x.items()}, **best})
                            if log is not None:
                                log(path[-1])
                            break
        if not moved:
            break
    return {"path": path, "best": path[-1], "evaluations": len(cache)}


# ------------------------------------------------------------------------------------------- euroc
def _euroc_truth() -> tuple[np.ndarray, np.ndarray]:
    data = np.loadtxt(EUROC / "mav0" / "imu0" / "data.csv", delimiter=",", comments="#")
    imu = np.column_stack((data[:, 0] * 1e-9, data[:, 4:7], data[:, 1:4]))  # [t, a, w]
    gt = np.loadtxt(EUROC / "V101_groundtruth_tum.txt", comments="#")
    return imu, gt


def _gt_velocity(gt: np.ndarray, k: int) -> np.ndarray:
    a, b = max(k - 1, 0), min(k + 1, len(gt) - 1)
    return (gt[b, 1:4] - gt[a, 1:4]) / (gt[b, 0] - gt[a, 0])


def _gt_pose(row: np.ndarray) -> gtsam.Pose3:
    qx, qy, qz, qw = row[4:8]
    return gtsam.Pose3(gtsam.Rot3.Quaternion(qw, qx, qy, qz), row[1:4])


EUROC_PARAMS = {"accel_noise_density": 2.0e-3, "gyro_noise_density": 1.6968e-4,
                "accel_bias_random_walk": 3.0e-3, "gyro_bias_random_walk": 1.9393e-5,
                "integration_sigma": 1e-6, "gravity": [0.0, 0.0, -9.81], "initial_bias": [0.0] * 6,
                "bias_prior_sigmas": [0.5] * 3 + [0.1] * 3, "max_sample_gap_s": 0.05}


def scaled_noise(params: dict, scale: float) -> dict:
    """IMU parameters with the four noise figures multiplied by ``scale`` (datasheet figures are often optimistic:
    compare the dead-reckoning drift with the drift they predict)."""
    keys = ("accel_noise_density", "gyro_noise_density", "accel_bias_random_walk", "gyro_bias_random_walk")
    return {k: (v * scale if k in keys else v) for k, v in params.items()}


def euroc_setup(seed: int = 0, keyframe_hz: float = 5.0, fix_hz: float = 1.0, noise_scale: float = 1.0) -> dict:
    imu, gt = _euroc_truth()
    rng = np.random.default_rng(seed)
    step = int(round(20.0 / keyframe_hz))
    start = int(np.searchsorted(gt[:, 0], imu[0, 0] + 0.01))
    end = int(np.searchsorted(gt[:, 0], imu[-1, 0] - 0.01))
    kf_rows = list(range(start, end, step))
    fix_every = int(round(keyframe_hz / fix_hz))
    factors_by_kf: list[list[dict]] = []
    for n, k in enumerate(kf_rows):
        t = float(gt[k, 0])
        if n == 0:
            qx, qy, qz, qw = gt[k, 4:8]
            factors_by_kf.append([{"type": "prior", "key": _key(0), "stamp": t, "pose": _pose(gt[k, 1:4],
                                   [qw, qx, qy, qz]), "sigmas": [float(np.radians(1.0))] * 3 + [0.01] * 3}])
            continue
        factor = {"type": "imu", "from": _key(n - 1), "to": _key(n), "to_stamp": t,
                  "samples": _rows(_window(imu, float(gt[kf_rows[n - 1], 0]), t))}
        if n == 1:
            factor.update(params=scaled_noise(EUROC_PARAMS, noise_scale),
                          from_velocity=_gt_velocity(gt, kf_rows[0]).tolist(),
                          from_velocity_sigma=0.1)
        batch = [factor]
        if n % fix_every == 0:
            noisy = gt[k, 1:4] + rng.normal(0.0, 0.05, 3)
            batch.append({"type": "position", "key": _key(n), "position": noisy.tolist(), "sigmas": [0.05] * 3})
        factors_by_kf.append(batch)
    return {"keyframes": factors_by_kf, "first_post": int(keyframe_hz) + 1, "gt": gt, "imu": imu,
            "imu_params": scaled_noise(EUROC_PARAMS, noise_scale),
            "kf_rows": kf_rows,
            "imu_samples": sum(len(f["samples"]) for b in factors_by_kf for f in b if f["type"] == "imu")}


def _rotation_errors_deg(trajectory_robot: dict, gt: np.ndarray, rows: list[int]) -> np.ndarray:
    out = []
    for q, k in zip(trajectory_robot["q_wxyz"], rows, strict=True):
        est = gtsam.Rot3.Quaternion(*q)
        out.append(np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(est.between(_gt_pose(gt[k]).rotation())))))
    return np.array(out)


def score_euroc(setup: dict, trajectory: dict) -> dict:
    robot = trajectory["robots"][ROBOT]
    gt, rows = setup["gt"], setup["kf_rows"]
    est = np.asarray(robot["t"])
    err = np.linalg.norm(est - gt[rows, 1:4], axis=1)
    rot = _rotation_errors_deg(robot, gt, rows)
    return {"ate_m": float(np.sqrt((err**2).mean())), "ate_max_m": float(err.max()),
            "heldout_err_mean_m": None, "heldout_err_max_m": None,
            "rot_err_deg": float(rot.mean()), "rot_err_max_deg": float(rot.max())}


def dead_reckoning(setup: dict, trajectory: dict, windows=(1.0, 2.0, 5.0), every_s: float = 5.0) -> dict:
    """Position and rotation drift of IMU-only prediction from ground-truth states, per window length."""
    imu, gt, rows = setup["imu"], setup["gt"], setup["kf_rows"]
    biases = np.asarray([b if b is not None else [np.nan] * 6 for b in trajectory["robots"][ROBOT]["bias"]])
    kf_t = gt[rows, 0]
    noise = setup["imu_params"]
    p = ImuParams(**noise)
    out = {}
    for w in windows:
        drift, rot, predicted = [], [], []
        for t0 in np.arange(gt[0, 0] + 1.0, gt[-1, 0] - w - 0.5, every_s):
            k0 = int(np.searchsorted(gt[:, 0], t0))
            k1 = int(np.searchsorted(gt[:, 0], gt[k0, 0] + w))
            ta, tb = float(gt[k0, 0]), float(gt[k1, 0])
            b = biases[min(int(np.searchsorted(kf_t, ta)), len(biases) - 1)]
            acc, gyro, dt = imu_core.resample(_window(imu, ta, tb), ta, tb, p)
            params = ImuParams(**{**noise, "initial_bias": b.tolist()})
            pim = imu_core.preintegrate(params, acc, gyro, dt)
            state = gtsam.NavState(_gt_pose(gt[k0]), _gt_velocity(gt, k0))
            nav = pim.predict(state, imu_core.initial_bias(params))
            truth = _gt_pose(gt[k1])
            drift.append(float(np.linalg.norm(nav.pose().translation() - truth.translation())))
            rot.append(float(np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(nav.pose().rotation().between(
                truth.rotation()))))))
            predicted.append(float(np.sqrt(np.trace(pim.preintMeasCov()[3:6, 3:6]))))
        out[f"{w:g}s"] = {"windows": len(drift), "pos_drift_mean_m": float(np.mean(drift)),
                          "pos_drift_max_m": float(np.max(drift)), "rot_drift_mean_deg": float(np.mean(rot)),
                          "predicted_pos_sigma_m": float(np.mean(predicted))}
    return out


# ------------------------------------------------------------------------------------------- stream
def stream_http(keyframes: list[list[dict]], first_post: int, per_post: int) -> tuple[dict, dict, dict]:
    """POST the keyframes' factors through a live server; ``(trajectory before refine, after refine, timing)``."""
    posts = [sum(keyframes[:first_post], [])]
    for n in range(first_post, len(keyframes), per_post):
        posts.append(sum(keyframes[n:n + per_post], []))
    with tempfile.TemporaryDirectory(prefix="posegraphd-imu-") as tmp, \
            running_server(Path(tmp) / "data", "--idle-refine-s", "0") as server, \
            PosegraphClient(server.url, timeout=300) as client:
        client.create_session("imu")
        post_ms = []
        start = time.perf_counter()
        for factors in posts:
            t0 = time.perf_counter()
            client.post_factors("imu", factors)
            post_ms.append((time.perf_counter() - t0) * 1e3)
        stream_s = time.perf_counter() - start
        incremental = client.trajectory("imu")
        refined = client.refine("imu")
        final = client.trajectory("imu")
        info = client.session("imu")
    return incremental, final, {"stream_s": stream_s, "posts": len(posts), "post_p50_ms": float(np.median(post_ms)),
                                "post_max_ms": float(np.max(post_ms)), "refine": refined,
                                "factorization": info.get("factorization")}


def run(dataset: str, per_post: int, seed: int, noise_scale: float = 1.0, repeat: int = 3) -> dict:
    setup = kitti_setup() if dataset == "kitti" else euroc_setup(seed, noise_scale=noise_scale)
    score = score_kitti if dataset == "kitti" else score_euroc
    incremental, final, timing = stream_http(setup["keyframes"], setup["first_post"], per_post)
    # A stream lasts well under a second, so one run is at the mercy of whatever else the machine does: the
    # figure is the median over `repeat` identical streams into fresh servers (all of them are reported).
    streams_s = [timing["stream_s"]]
    for _ in range(repeat - 1):
        streams_s.append(stream_http(setup["keyframes"], setup["first_post"], per_post)[2]["stream_s"])
    stream_s = float(np.median(streams_s))
    row = {"dataset": dataset, "keyframes": len(setup["keyframes"]), "imu_samples": setup["imu_samples"]}
    row.update(score(setup, final))
    row.update({"stream_s": round(stream_s, 3), "samples_per_s": round(setup["imu_samples"] / stream_s, 1),
                "through_http": True, "streams_s": [round(x, 3) for x in streams_s]})
    row.update({f"{k}_isam2": v for k, v in score(setup, incremental).items() if v is not None})
    row.update({"posts": timing["posts"], "keyframes_per_post": per_post,
                "post_p50_ms": round(timing["post_p50_ms"], 2),
                "post_max_ms": round(timing["post_max_ms"], 2), "factorization": timing["factorization"],
                "refine_installed": timing["refine"].get("installed")})
    if dataset == "euroc":
        row["seed"] = seed
        row["dead_reckoning"] = dead_reckoning(setup, final)
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", choices=("kitti", "euroc"), required=True)
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--keyframes-per-post", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0, help="euroc: seed of the position-fix noise")
    parser.add_argument("--repeat", type=int, default=3, help="streams timed; samples_per_s uses their median")
    parser.add_argument("--noise-scale", type=float, default=EUROC_NOISE_SCALE,
                        help="euroc: multiply sensor.yaml's noise densities and random walks by this")
    parser.add_argument("--noise-cv", action="store_true",
                        help="kitti: search the noise multipliers by cross-validation among the used fixes and print "
                             "the path instead of a run (in-process; the held-out fixes are not used)")
    args = parser.parse_args(argv)
    if args.noise_cv:
        if args.dataset != "kitti":
            parser.error("--noise-cv applies to --dataset kitti")
        result = noise_cv_search(log=lambda row: sys.stderr.write(json.dumps(row) + "\n"))
        for end in ("start", "best"):
            row = result["path"][0] if end == "start" else result["best"]
            row["log_evidence"] = kitti_log_evidence(kitti_setup(noise_scales=row["scales"]))["log_evidence"]
        _emit(result, args.json)
        return 0
    row = run(args.dataset, args.keyframes_per_post, args.seed, args.noise_scale, args.repeat)
    if args.dataset == "euroc":
        row["noise_scale"] = args.noise_scale
    _emit(row, args.json)
    return 0


def _emit(result: dict, path: Path | None) -> None:
    """Print ``result`` as JSON, and write it to ``path`` if given."""
    text = json.dumps(result, indent=2)
    sys.stdout.write(text + "\n")
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
