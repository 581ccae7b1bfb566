"""Magnetic front-end: reader, ground truth, PDR odometry covariance, LB_Keogh/DTW matching, and a live replay."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import gtsam
import numpy as np
import pytest
from dtaidistance import dtw, dtw_ndim

from frontends.base import FrontEndError, ServiceLink, load_frontend
from frontends.client import PosegraphClient
from frontends.magnetic import MagneticConfig, MagneticFrontEnd, SignatureMap
from frontends.magnetic.config import HeadingConfig, KeyframeConfig, ManhattanConfig, MatcherConfig, StepConfig
from frontends.magnetic.frontend import closure_measurement
from frontends.magnetic.groundtruth import GroundTruth, LocalTangentPlane
from frontends.magnetic.manhattan import dominant_direction, grid_heading, keyframe_yaw_on_grid, straight_steps
from frontends.magnetic.matching import keogh_envelope, lb_keogh
from frontends.magnetic.pdr import Steps, keyframe_steps, relative_motion, wrap_angle
from frontends.magnetic.reader import read_log
from frontends.magnetic.signature import Signature

LOG_TEXT = """% LogFile created by the 'GetSensorData' App for Android.
% Model:                   \tSM-TEST
% Magnetometer data:  \t'MAGN;AppTimestamp(s);SensorTimestamp(s);Mag_X(uT);;Mag_Y(uT);Mag_Z(uT);Accuracy(integer)'
MAGN;0.10;1000.00;1.0;;2.0;3.0;3
ACCE;0.11;1000.01;0.1;0.2;9.8;3
GYRO;0.12;1000.00;0.01;0.02;0.03;3
AHRS;0.13;1000.00;1.0;2.0;3.0;0.0;0.0;0.0;3
WIFI;0.14;1000.02;eduroam;00:11:22;2412;-60
MAGN;0.35;1000.02;1.5;2.5;3.5;3
ACCE;0.16;1000.03;0.3;0.2;9.7;3
GYRO;0.17;1000.01;0.01;0.02;0.03;3
AHRS;0.18;1000.02;1.0;2.0;3.0;0.0;0.0;0.70710678;3
POSI;0.50;1;49.0;11.0;0;100
POSI;1.50;2;49.0001;11.0001;0;100
"""


def test_reader_parses_types_and_moves_sensor_stamps_onto_the_app_clock() -> None:
    log = read_log(Path("mem.txt"), text=LOG_TEXT)
    assert log.device == "SM-TEST"
    np.testing.assert_allclose(log.magn[:, 1:], [[1.0, 2.0, 3.0], [1.5, 2.5, 3.5]])  # ";;" dropped
    # app - sensor: -999.90 and -999.67; the lowest percentile (delivery is never early) wins
    assert log.magn[0, 0] == pytest.approx(0.10, abs=0.01)
    assert np.all(np.diff(log.magn[:, 0]) > 0)
    np.testing.assert_allclose(log.ahrs_quat_wxyz[1, 1:], [0.70710678, 0.0, 0.0, 0.70710678], atol=1e-7)
    np.testing.assert_allclose(log.posi, [[0.5, 49.0, 11.0], [1.5, 49.0001, 11.0001]])
    assert (log.start_s, log.end_s) == (0.5, 1.5)


def test_reader_names_the_bad_line() -> None:
    with pytest.raises(FrontEndError, match=r"mem.txt:2: a ACCE line needs 5 numeric fields"):
        read_log(Path("mem.txt"), text="MAGN;0.1;1.0;1;2;3;0\nACCE;0.1;1.0;1\n")


def test_local_tangent_plane_round_trips_and_has_the_right_scale() -> None:
    plane = LocalTangentPlane(49.4613, 11.1110)
    rng = np.random.default_rng(0)
    en = rng.uniform(-300, 300, size=(50, 2))
    lat, lon = plane.to_geodetic(en)
    np.testing.assert_allclose(plane.to_local(lat, lon), en, atol=1e-9)
    # 1e-3 degree of latitude is 111.2 km / 1000 at 49.5° N (WGS84 meridian arc)
    assert plane.to_local(np.array([49.4623]), np.array([11.1110]))[0, 1] == pytest.approx(111.21, abs=0.05)


def test_ground_truth_interpolates_in_time() -> None:
    gt = GroundTruth(np.array([0.0, 10.0]), np.array([[0.0, 0.0], [10.0, -20.0]]))
    np.testing.assert_allclose(gt.at([2.5, 20.0]), [[2.5, -5.0], [10.0, -20.0]])


def _pose2(xyt: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(xyt[0]), float(xyt[1]), float(xyt[2]))


def _walk(lengths: np.ndarray, headings: np.ndarray, heading_from: float) -> np.ndarray:
    """T_from_to of a walk as [x, y, θ] (the noise-free model relative_motion linearises)."""
    phi = headings - heading_from
    return np.array([np.sum(lengths * np.cos(phi)), np.sum(lengths * np.sin(phi)), wrap_angle(phi[-1])])


def test_relative_motion_is_the_walk_and_composes() -> None:
    rng = np.random.default_rng(1)
    lengths, headings = rng.uniform(0.5, 0.8, 12), np.cumsum(rng.normal(0, 0.3, 12))
    cfg_s, cfg_h = StepConfig(), HeadingConfig()
    whole, _ = relative_motion(lengths, headings, 0.4, cfg_s, cfg_h)
    first, _ = relative_motion(lengths[:5], headings[:5], 0.4, cfg_s, cfg_h)
    second, _ = relative_motion(lengths[5:], headings[5:], headings[4], cfg_s, cfg_h)
    assert _pose2(first).compose(_pose2(second)).equals(_pose2(whole), 1e-12)
    steps = Steps(np.arange(12.0), lengths, lengths, headings)
    xy = steps.positions(np.zeros(2))
    T_world_end = gtsam.Pose2(0, 0, 0.4).compose(_pose2(whole))
    np.testing.assert_allclose([T_world_end.x(), T_world_end.y()], xy[-1], atol=1e-12)


def test_relative_motion_covariance_matches_monte_carlo_in_the_pose2_tangent() -> None:
    """The covariance is GTSAM's right-perturbation tangent at the measurement: compare with sampled noise."""
    rng = np.random.default_rng(2)
    n = 6
    lengths, headings = rng.uniform(0.6, 0.8, n), 0.3 + np.cumsum(rng.normal(0, 0.4, n))
    cfg_s = StepConfig(length_sigma_rel=0.08, length_sigma_m=0.03)
    cfg_h = HeadingConfig(sigma_rad_per_sqrt_m=0.05, step_sigma_rad=0.04, end_sigma_rad=0.03)
    measured, cov = relative_motion(lengths, headings, 0.3, cfg_s, cfg_h)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    T = _pose2(measured)
    samples = []
    for _ in range(8000):
        dl = rng.normal(0, cfg_s.length_sigma_rel * lengths + cfg_s.length_sigma_m)
        walk = np.cumsum(rng.normal(0, cfg_h.sigma_rad_per_sqrt_m * np.sqrt(lengths)))
        white = rng.normal(0, cfg_h.step_sigma_rad, n)
        xyt = _walk(lengths + dl, headings + walk + white, 0.3)
        xyt[2] = wrap_angle(headings[-1] + walk[-1] + rng.normal(0, cfg_h.end_sigma_rad) - 0.3)
        samples.append(gtsam.Pose2.Logmap(T.between(_pose2(xyt))))
    empirical = np.cov(np.asarray(samples).T)
    sd = np.sqrt(np.diag(empirical))
    standard_error = np.sqrt((np.outer(sd, sd) ** 2 + empirical**2) / len(samples))  # of a sample covariance
    assert np.all(np.abs(cov - empirical) <= 4.0 * standard_error + 0.03 * np.abs(empirical))


def test_relative_motion_covariance_grows_with_distance() -> None:
    cfg_s, cfg_h = StepConfig(), HeadingConfig()
    sizes = [np.trace(relative_motion(np.full(k, 0.7), np.zeros(k), 0.0, cfg_s, cfg_h)[1]) for k in (1, 4, 16)]
    assert sizes[0] < sizes[1] < sizes[2]


def test_keyframes_every_n_steps_end_on_the_last_step() -> None:
    steps = Steps(np.arange(9.0), np.ones(9), np.full(9, 0.5), np.zeros(9))
    np.testing.assert_array_equal(keyframe_steps(steps, KeyframeConfig(every_steps=4, every_m=100)), [3, 7, 8])
    np.testing.assert_array_equal(keyframe_steps(steps, KeyframeConfig(every_steps=10, every_m=1.0)),
                                  [1, 3, 5, 7, 8])


def test_lb_keogh_bounds_dtw_and_agrees_with_dtaidistance() -> None:
    rng = np.random.default_rng(3)
    n, window = 40, 4
    query = np.cumsum(rng.normal(size=(n, 3)), axis=0)
    candidates = np.cumsum(rng.normal(size=(30, n, 3)), axis=1)
    upper, lower = keogh_envelope(query, window)
    bounds = lb_keogh(candidates, upper, lower)
    for c, bound in zip(candidates, bounds, strict=True):
        assert bound <= dtw_ndim.distance(c, query, window=window) + 1e-9
        assert bound <= dtw_ndim.distance_fast(c, query, window=window) + 1e-9
    one = lb_keogh(candidates[:, :, :1], *keogh_envelope(query[:, :1], window))
    theirs = [dtw.lb_keogh(c[:, 0].copy(), query[:, 0].copy(), window=window) for c in candidates]
    np.testing.assert_allclose(one, theirs, rtol=1e-9)


def _field(rng: np.random.Generator, n: int) -> np.ndarray:
    """A smooth random three-channel 'corridor field' (µT)."""
    kernel = np.exp(-0.5 * (np.arange(-12, 13) / 4.0) ** 2)
    raw = rng.normal(0, 2.0, size=(n + 24, 3))
    return 30.0 + np.column_stack([np.convolve(raw[:, c], kernel, mode="valid") for c in range(3)])


def _straight(values: np.ndarray, spacing: float, heading: float, origin: np.ndarray) -> Signature:
    s = np.arange(len(values)) * spacing
    xy = origin + s[:, None] * np.array([math.cos(heading), math.sin(heading)])
    return Signature(spacing, values, xy - origin, np.full(len(values), heading))


def _map_with(values: np.ndarray, config: MatcherConfig, spacing: float = 0.25,
              origin: tuple[float, float] = (0.0, 0.0)) -> SignatureMap:
    """A map holding one straight walk east along ``values`` from ``origin``, a keyframe every metre."""
    origin = np.asarray(origin, dtype=float)
    smap = SignatureMap(config)
    sig = _straight(values, spacing, 0.0, origin)
    smap.add_track("map", sig)
    for k, d in enumerate(np.arange(0.0, (len(values) - 1) * spacing, 1.0)):
        smap.add_keyframe("map", k, d, origin + np.array([d, 0.0]), 0.25, sig.xy[int(d / spacing)], 0.0, 0.0)
    return smap


@pytest.mark.parametrize("reverse", [False, True])
def test_matcher_finds_a_stretched_noisy_walk_in_either_direction(reverse: bool) -> None:
    rng = np.random.default_rng(4)
    field = _field(rng, 400)  # 100 m at 0.25 m
    config = MatcherConfig(query_m=12.0, min_query_std_ut=0.5)
    smap = _map_with(field, config)
    # the query walks map samples 150..230 (37.5 m .. 57.5 m), 8 % shorter steps, other phone offset, noise
    part = field[150:231]
    if reverse:
        part = part[::-1]
    src = np.linspace(0, len(part) - 1, int(len(part) * 1.08))
    walked = np.column_stack([np.interp(src, np.arange(len(part)), part[:, c]) for c in range(3)])
    walked = walked + 3.0 + rng.normal(0, 0.3, walked.shape)
    sig = _straight(walked, 0.25, math.pi if reverse else 0.0, np.zeros(2))
    smap.add_track("q", sig)
    end_m = (len(walked) - 1) * 0.25
    end_on_map = 150 if reverse else 230
    matches, stats = smap.query("q", end_m, np.array([end_on_map * 0.25 + 1.0, 0.5]), 4.0)
    assert matches and matches[0].robot == "map" and matches[0].reverse is reverse
    assert abs(matches[0].j - end_on_map) <= 3  # 0.75 m
    assert stats.dtw_calls < stats.candidates  # LB_Keogh pruned some
    measured = closure_measurement(smap.tracks["map"], matches[0])
    assert measured[2] == pytest.approx(math.pi if reverse else 0.0, abs=1e-9) or reverse and \
        measured[2] == pytest.approx(-math.pi, abs=1e-9)
    kf = smap.tracks["map"].kf_pdr_xy[matches[0].keyframe]
    assert measured[0] == pytest.approx(matches[0].j * 0.25 - kf[0], abs=1e-9)


def test_pose_gate_keeps_far_maps_out_of_the_search() -> None:
    rng = np.random.default_rng(5)
    field = _field(rng, 400)
    config = MatcherConfig(query_m=12.0, min_query_std_ut=0.5)
    smap = _map_with(field, config, origin=(500.0, 0.0))  # same field, 500 m away
    sig = _straight(field[150:231], 0.25, 0.0, np.zeros(2))
    smap.add_track("q", sig)
    matches, stats = smap.query("q", 80 * 0.25, np.array([57.5, 0.0]), 4.0)
    assert matches == [] and stats.gated_keyframes == 0 and stats.candidates == 0


def test_gate_reaches_past_the_ratio_tests_neighbourhood_however_certain_the_pose() -> None:
    rng = np.random.default_rng(6)
    field = _field(rng, 400)
    config = MatcherConfig(query_m=12.0, min_query_std_ut=0.5)
    smap = _map_with(field, config)  # keyframes every metre along x, variance 0.25 m²
    smap.add_track("q", _straight(field[150:231], 0.25, 0.0, np.zeros(2)))
    _, stats = smap.query("q", 80 * 0.25, np.array([57.5, 0.0]), 1e-6)
    # 3σ + margin is 3.5 m (7 keyframes); half a query (6 m) + the 2 m margin: x = 50 .. 65 m
    assert stats.gated_keyframes == 16


def test_own_path_is_matched_unstretched_other_walks_at_every_length_ratio() -> None:
    rng = np.random.default_rng(7)
    field = _field(rng, 400)
    config = MatcherConfig(query_m=12.0, min_query_std_ut=0.5, self_exclusion_m=0.0)
    smap = _map_with(field, config)
    loop = np.concatenate([field, field[:120]])  # the robot walks the map's path, then its first 30 m again
    smap.add_track("q", _straight(loop, 0.25, 0.0, np.zeros(2)))
    for k, d in enumerate(np.arange(0.0, (len(loop) - 1) * 0.25, 1.0)):
        smap.add_keyframe("q", k, d, np.array([d % 100.0, 0.0]), 0.25, np.array([d, 0.0]), 0.0, 0.0)
    matches, _ = smap.query("q", (len(loop) - 1) * 0.25, np.array([29.75, 0.0]), 4.0)
    ratios = {m.robot: m.length_ratio for m in matches}
    assert ratios["q"] == 1.0 and "map" in ratios


def test_dominant_direction_folds_the_four_corridor_directions() -> None:
    rng = np.random.default_rng(8)
    grid = math.radians(20.0)
    headings = grid + rng.integers(0, 4, 400) * 0.5 * math.pi + rng.normal(0, 0.05, 400)
    assert math.degrees(dominant_direction(headings)) == pytest.approx(20.0, abs=0.5)
    # a heading's weight counts: a long diagonal walk beside short grid steps pulls the estimate toward it
    skewed = dominant_direction(np.array([grid, grid + math.radians(30.0)]), np.array([1.0, 3.0]))
    assert math.degrees(grid) < math.degrees(skewed) < 50.0
    with pytest.raises(FrontEndError, match="no dominant direction"):
        dominant_direction(np.array([0.0, math.radians(45.0)]))


def test_straight_steps_are_causal_and_broken_by_turns_and_pauses() -> None:
    t = np.arange(30) * 0.5
    t[22:] += 3.0  # a 3.5 s pause before step 22
    heading = np.where(np.arange(30) < 10, 0.0, 0.5 * math.pi)  # a quarter turn at step 10
    mask = straight_steps(heading, t, window_steps=4, tol_rad=math.radians(10.0), max_gap_s=1.0)
    assert not mask[:3].any()  # fewer than 4 steps walked
    assert mask[3:10].all() and not mask[10:13].any() and mask[13:22].all()  # the turn, then straight again
    assert not mask[22:25].any() and mask[25:].all()  # a pause may hide a turn on the spot
    late = heading.copy()
    late[20:] += 1.0  # changing the future leaves the past alone
    assert np.array_equal(straight_steps(late, t, 4, math.radians(10.0), 1.0)[:20], mask[:20])


def test_grid_heading_snaps_only_near_a_grid_direction() -> None:
    grid, near = math.radians(20.0), math.radians(15.0)
    assert grid_heading(math.radians(31.0), grid, near) == pytest.approx(grid)
    assert grid_heading(math.radians(100.0), grid, near) == pytest.approx(math.radians(110.0))
    assert grid_heading(math.radians(-165.0), grid, near) == pytest.approx(math.radians(-160.0))
    assert grid_heading(math.radians(195.0), grid, near) == pytest.approx(math.radians(-160.0))  # wraps
    assert grid_heading(math.radians(45.0), grid, near) is None  # a diagonal corridor


def test_keyframe_yaw_on_grid_turns_the_stretch_not_the_keyframe_onto_the_grid() -> None:
    grid, near = math.radians(20.0), math.radians(15.0)
    # the stretch runs at 30° in the estimate but the keyframe's last step swayed 6° left of it
    stretch = np.radians([-4.0, -6.0, -5.0, 1.0]) + 1.0  # dead-reckoned: any frame, only offsets count
    yaw = math.radians(30.0) - float(np.angle(np.mean(np.exp(1j * (stretch - stretch[-1])))))
    target = keyframe_yaw_on_grid(yaw, stretch, grid, near)
    assert target is not None and target - yaw == pytest.approx(math.radians(-10.0))
    assert keyframe_yaw_on_grid(yaw + math.radians(25.0), stretch, grid, near) is None


def test_plugin_is_registered() -> None:
    assert load_frontend("magnetic") is MagneticFrontEnd


def test_replay_of_a_real_log_through_a_live_server(shared_datasets: Path) -> None:
    """One repetition: odometry for every keyframe, its own return leg closing on the outbound leg."""
    from posegraphd.launcher import running_server

    # trial 02: one corridor out and back (trial 01's rep 01 alone gets no closure once heading priors move
    # its estimate; its return leg matches only 12 % stretched)
    source = shared_datasets / "magnetic" / "ipin2023_t3" / "IPIN2023_T3_TrainingTrial02_repetition01.txt"
    if not source.is_file():
        pytest.skip(f"{source} not found")
    with tempfile.TemporaryDirectory() as tmp, running_server(Path(tmp), "--in-memory") as server:
        with PosegraphClient(server.url) as client:
            client.create_session("mag")
            link = ServiceLink(client, "mag")
            config = MagneticConfig(keyframes=KeyframeConfig(every_steps=4, every_m=3.0),
                                    manhattan=ManhattanConfig(enabled=True, dominant_deg=20.0))
            report = MagneticFrontEnd(config).run(source, link, "walker")
            poses = link.trajectory("walker")
    assert report.keyframes == len(poses) > 30
    assert report.loop_closures_posted >= 1
    assert report.extra["dominant_deg"] == pytest.approx(20.0) and report.extra["heading_priors"] > 0
    log = read_log(source)
    gt = GroundTruth.from_posi(log.posi, LocalTangentPlane(*log.posi[0, 1:3]))
    stamps = {kf["index"]: kf["stamp"] for kf in report.extra["keyframes"]}
    for c in report.extra["closures"]:
        a, b = (gt.at(stamps[int(k.rsplit("/", 1)[1])])[0] for k in (c["from"], c["to"]))
        assert np.linalg.norm(a - b) < 2.0, c
