"""Subsequence DTW of the recent stretch of signature against the map, in both walking directions.

Cost control, in the order it is applied:

1. **Pose gate** (sub-linear in map length): keyframes sit in a uniform grid hash of their estimated positions;
   only those within ``gate_sigmas`` of the query's position (both positions' uncertainties combined, plus a
   corridor margin) give candidates, at most ``max_keyframes`` of them (the Mahalanobis-nearest). A map that is
   longer but elsewhere costs nothing; one that passes the same place many times costs a bounded amount.
2. **LB_Keogh** (Keogh & Ratanamahatana 2005; multivariate form, a lower bound on DTW with a squared-Euclidean
   inner cost): every candidate window is bounded against the query's envelope, vectorised.
3. **DTW** (``dtaidistance.dtw_ndim.distance_fast``, the C implementation, Sakoe-Chiba band, early abandoning
   at the largest distance that could still matter) only for candidates in increasing-bound order whose bound
   is below the cut-off and below the second best of their traversal.

A candidate is a map window whose far end is a map sample ``j`` (the place the query's last sample, i.e. the
query keyframe, is matched to) and whose length is ``ratio × query`` (step-length errors stretch signatures).
*Forward*: the window ends at ``j``; *reverse*: it starts at ``j`` and is read backwards (the corridor walked the
other way). Windows and query are mean-removed per channel so phones with different hard-iron offsets agree.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
from dtaidistance import dtw_ndim
from scipy.ndimage import maximum_filter1d, minimum_filter1d

from frontends.magnetic.config import MatcherConfig
from frontends.magnetic.signature import Signature

_CELL_M = 5.0


@dataclass
class Track:
    """One robot's part of the map: its signature (revealed up to ``known`` samples) and its keyframes with the
    position estimate and largest position variance (m²) they had when they were made (a conservative gate:
    later closures only shrink the uncertainty)."""

    robot: str
    signature: Signature
    known: int = 0
    kf_s: list[float] = field(default_factory=list)
    kf_index: list[int] = field(default_factory=list)
    kf_xy: list[tuple[float, float]] = field(default_factory=list)
    kf_var: list[float] = field(default_factory=list)
    kf_pdr_xy: list[np.ndarray] = field(default_factory=list)  # dead-reckoned, the walk's own frame (m)
    kf_heading: list[float] = field(default_factory=list)  # dead-reckoned heading (rad)
    kf_yaw: list[float] = field(default_factory=list)  # estimated yaw at creation (rad, world frame)


@dataclass(frozen=True)
class Match:
    """The query keyframe is at sample ``j`` of ``robot``'s signature; ``keyframe`` is the map keyframe nearest
    to it (its position in ``robot``'s keyframe list). ``rms_ut``: DTW distance per sample; ``ratio``: best over
    second best in its traversal; ``length_ratio``: matched window length over the query's."""

    robot: str
    keyframe: int
    j: int
    reverse: bool
    rms_ut: float
    ratio: float
    length_ratio: float


@dataclass
class QueryStats:
    """What one query cost: keyframes through the pose gate, candidate windows, DTW calls, milliseconds
    (NaN when the robot had not yet walked a query's length)."""

    gated_keyframes: int = 0
    candidates: int = 0
    dtw_calls: int = 0
    ms: float = 0.0
    gate_ms: float = 0.0  # of ms: the pose gate alone


def keogh_envelope(query: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Upper and lower envelopes of ``query`` (n, C) over ``|i - k| < window`` (dtaidistance's band)."""
    size = 2 * window - 1
    return (maximum_filter1d(query, size=size, axis=0, mode="nearest"),
            minimum_filter1d(query, size=size, axis=0, mode="nearest"))


def lb_keogh(candidates: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> np.ndarray:
    """LB_Keogh of each of ``candidates`` (K, n, C) against a query envelope: ``sqrt(Σ dist to envelope²)``, a
    lower bound of DTW (square root of the summed squared-Euclidean costs) with the envelope's band."""
    above = np.clip(candidates - upper, 0.0, None)
    below = np.clip(lower - candidates, 0.0, None)
    return np.sqrt(np.sum(above**2 + below**2, axis=(1, 2)))


def _windows(values: np.ndarray, ends: np.ndarray, lengths: np.ndarray, n: int, reverse: bool) -> np.ndarray:
    """(K, n, C) windows of ``values`` linearly resampled to ``n`` samples; row k's last sample is ``ends[k]``
    and it spans ``lengths[k]`` samples backwards (forward) or forwards read backwards (reverse)."""
    u = np.linspace(0.0, 1.0, n)
    span = (lengths - 1)[:, None] * (1.0 - u)[None, :]
    position = ends[:, None] + span if reverse else ends[:, None] - span
    low = np.floor(position).astype(int)
    high = np.minimum(low + 1, len(values) - 1)
    frac = (position - low)[:, :, None]
    return values[low] * (1.0 - frac) + values[high] * frac


def _centred(x: np.ndarray) -> np.ndarray:
    return x - x.mean(axis=-2, keepdims=True)


class SignatureMap:
    """Every robot's signature and keyframes; answers queries of the most recent stretch of one of them."""

    def __init__(self, config: MatcherConfig) -> None:
        self.config = config
        self.tracks: dict[str, Track] = {}
        self._grid: dict[tuple[int, int], list[tuple[str, int]]] = defaultdict(list)
        self._max_var = 0.0
        self._values = np.zeros((0, 0))  # every track's signature, end to end (windows are cut from one array)
        self._offset: dict[str, int] = {}

    def add_track(self, robot: str, signature: Signature) -> Track:
        track = Track(robot, signature)
        self.tracks[robot] = track
        self._offset[robot] = len(self._values)
        values = signature.values
        self._values = values.copy() if not len(self._values) else np.concatenate([self._values, values])
        return track

    def add_keyframe(self, robot: str, index: int, distance_m: float, xy: np.ndarray, var_m2: float,
                     pdr_xy: np.ndarray, heading: float, yaw: float) -> None:
        """Keyframe ``index`` of ``robot`` at ``distance_m`` walked, estimated at ``xy`` with largest position
        variance ``var_m2`` and yaw ``yaw`` (and dead-reckoned at ``pdr_xy``, ``heading``); the signature up to
        it becomes matchable."""
        track = self.tracks[robot]
        track.kf_pdr_xy.append(np.asarray(pdr_xy, dtype=float)[:2].copy())
        track.kf_heading.append(float(heading))
        track.kf_yaw.append(float(yaw))
        track.kf_s.append(float(distance_m))
        track.kf_index.append(int(index))
        track.kf_xy.append((float(xy[0]), float(xy[1])))
        track.kf_var.append(float(var_m2))
        track.known = min(len(track.signature), int(track.signature.index(distance_m)) + 1)
        self._grid[self._cell(xy)].append((robot, len(track.kf_s) - 1))
        self._max_var = max(self._max_var, float(var_m2))

    @staticmethod
    def _cell(xy: np.ndarray) -> tuple[int, int]:
        return int(math.floor(xy[0] / _CELL_M)), int(math.floor(xy[1] / _CELL_M))

    def query_samples(self) -> int:
        return int(round(self.config.query_m / next(iter(self.tracks.values())).signature.spacing_m))

    def query(self, robot: str, distance_m: float, xy: np.ndarray, var_m2: float) -> tuple[list[Match], QueryStats]:
        """The best distinctive matches of ``robot``'s last ``query_m`` metres ending at ``distance_m`` walked,
        for a query keyframe estimated at ``xy`` (m) with largest position variance ``var_m2`` (m²).

        ``stats.ms`` is the search's CPU time on this thread, not wall time: on a shared machine other processes'
        load would otherwise decide whether the map-size scaling looks flat."""
        start = time.thread_time()
        stats = QueryStats()
        cfg = self.config
        track = self.tracks[robot]
        n = self.query_samples()
        end = int(track.signature.index(distance_m))
        if end + 1 < n or end >= len(track.signature):
            stats.ms = math.nan  # not walked far enough for a query: no search, no timing
            return [], stats
        query = _centred(track.signature.values[end - n + 1:end + 1])
        if query[:, 0].std() < cfg.min_query_std_ut:
            stats.ms = 1e3 * (time.thread_time() - start)
            return [], stats
        blocks = self._candidates(robot, distance_m, np.asarray(xy, dtype=float)[:2], var_m2, n, stats)
        if not blocks:
            stats.ms = 1e3 * (time.thread_time() - start)
            return [], stats
        window = max(1, int(round(cfg.band_fraction * n)))
        upper, lower = keogh_envelope(query, window)
        windows = np.concatenate([b[0] for b in blocks])
        meta = np.concatenate([b[1] for b in blocks])  # rows: track id, j, reverse, length ratio
        names = list(self.tracks)
        bounds = lb_keogh(windows, upper, lower)
        stats.candidates = len(bounds)
        matches = self._search(query, windows, meta, bounds, window, n, names, stats)
        stats.ms = 1e3 * (time.thread_time() - start)
        return matches, stats

    def _candidates(self, robot: str, distance_m: float, xy: np.ndarray, var_m2: float, n: int,
                    stats: QueryStats) -> list[tuple[np.ndarray, np.ndarray]]:
        """Candidate windows near the query's position, per track and direction, with their metadata."""
        cfg = self.config
        # The ratio test compares the best with the best outside its neighbourhood (half a query each way):
        # a gate narrower than that, as a well-constrained pose gives, would leave it nothing to compare with.
        floor_m = 0.5 * cfg.query_m + cfg.gate_margin_m
        radius = max(cfg.gate_sigmas * math.sqrt(var_m2 + self._max_var) + cfg.gate_margin_m, floor_m)
        lo = self._cell(xy - radius)
        hi = self._cell(xy + radius)
        if (hi[0] - lo[0] + 1) * (hi[1] - lo[1] + 1) <= len(self._grid):
            cells = [self._grid.get((cx, cy), ()) for cx in range(lo[0], hi[0] + 1) for cy in range(lo[1], hi[1] + 1)]
        else:  # a gate wider than the map: every occupied cell
            cells = list(self._grid.values())
        gate_start = time.thread_time()
        qx, qy = float(xy[0]), float(xy[1])
        inside: list[tuple[float, str, int]] = []
        for cell in cells:
            for name, k in cell:
                track = self.tracks[name]
                if name == robot and track.kf_s[k] > distance_m - cfg.query_m - cfg.self_exclusion_m:
                    continue
                combined = var_m2 + track.kf_var[k]
                limit = max(cfg.gate_sigmas * math.sqrt(combined) + cfg.gate_margin_m, floor_m)
                kx, ky = track.kf_xy[k]
                d2 = (kx - qx) ** 2 + (ky - qy) ** 2
                if d2 <= limit * limit:
                    inside.append((d2 / combined, name, k))
        inside.sort()
        gated: dict[str, list[int]] = defaultdict(list)
        for _, name, k in inside[:cfg.max_keyframes]:
            gated[name].append(k)
        stats.gate_ms = 1e3 * (time.thread_time() - gate_start)
        names = list(self.tracks)
        rows = []  # [track id, local end, global end, length, reverse, ratio]
        for name, kfs in gated.items():
            track = self.tracks[name]
            ratios = np.asarray(cfg.own_length_ratios if name == robot else cfg.length_ratios)
            stats.gated_keyframes += len(kfs)
            last = track.known - 1
            if name == robot:  # the robot's own recent path overlaps the query
                last = int(track.signature.index(distance_m - cfg.query_m - cfg.self_exclusion_m))
            if last < 1:
                continue
            ends = np.tile(self._ends(track, sorted(kfs), last), len(ratios)).astype(float)
            lengths = np.repeat(ratios * n, len(ends) // len(ratios))
            for reverse in (False, True):
                ok = (ends + lengths - 1 <= last) if reverse else (ends - (lengths - 1) >= 0)
                k = int(np.count_nonzero(ok))
                rows.append(np.column_stack([np.full(k, names.index(name)), ends[ok],
                                             ends[ok] + self._offset[name], lengths[ok], np.full(k, reverse),
                                             lengths[ok] / n]))
        blocks = []
        table = np.concatenate(rows) if rows else np.zeros((0, 6))
        for reverse in (False, True):
            part = table[table[:, 4] == reverse]
            if len(part):
                windows = _centred(_windows(self._values, part[:, 2], part[:, 3], n, reverse))
                blocks.append((windows, part[:, [0, 1, 4, 5]]))
        return blocks

    def _ends(self, track: Track, kfs: list[int], last: int) -> np.ndarray:
        """Map samples (every ``end_stride``) nearer to a gated keyframe than to its neighbours, up to ``last``."""
        s = np.asarray(track.kf_s)
        spacing = track.signature.spacing_m
        out = []
        for k in kfs:
            a = 0.5 * (s[k - 1] + s[k]) if k > 0 else s[k]
            b = 0.5 * (s[k] + s[k + 1]) if k + 1 < len(s) else s[k] + 0.5 * (s[k] - s[k - 1] if k else spacing)
            out.append(np.arange(int(np.ceil(a / spacing)), min(int(np.floor(b / spacing)), last) + 1))
        ends = np.unique(np.concatenate(out)) if out else np.zeros(0, dtype=int)
        return ends[:: self.config.end_stride]

    def _search(self, query: np.ndarray, windows: np.ndarray, meta: np.ndarray, bounds: np.ndarray, window: int,
                n: int, names: list[str], stats: QueryStats) -> list[Match]:
        """Exact best and second best per traversal (track, direction) among candidates that can matter."""
        cfg = self.config
        threshold = cfg.max_rms_ut * math.sqrt(n)
        cutoff = threshold / cfg.max_ratio  # a larger distance neither passes nor spoils a ratio test
        neighbourhood = n // 2
        found: dict[tuple[int, int], list[tuple[float, int, float]]] = defaultdict(list)
        second: dict[tuple[int, int], float] = {}
        for c in np.argsort(bounds, kind="stable"):
            if bounds[c] >= cutoff:
                break
            group = (int(meta[c, 0]), int(meta[c, 2]))
            if bounds[c] >= second.get(group, math.inf):
                continue
            d = dtw_ndim.distance_fast(windows[c], query, window=window, max_dist=cutoff, use_pruning=True)
            stats.dtw_calls += 1
            if not math.isfinite(d) or d >= cutoff:
                continue
            found[group].append((d, int(meta[c, 1]), float(meta[c, 3])))
            best = min(found[group])
            rest = [x[0] for x in found[group] if abs(x[1] - best[1]) >= neighbourhood]
            if rest:
                second[group] = min(rest)
        matches = []
        for group, rows in found.items():
            d1, j, ratio = min(rows)
            d2 = second.get(group, cutoff)
            if d1 <= threshold and d1 <= cfg.max_ratio * d2:
                track = self.tracks[names[group[0]]]
                s = np.asarray(track.kf_s)
                kf = int(np.argmin(np.abs(s - j * track.signature.spacing_m)))
                matches.append(Match(track.robot, kf, j, bool(group[1]), d1 / math.sqrt(n), d1 / d2, ratio))
        matches.sort(key=lambda m: m.rms_ut)
        return matches[:cfg.max_closures_per_query]
