"""The Freiburg relation metric (Kümmerle et al., "On measuring the accuracy of SLAM algorithms", 2009).

A relations file has one line per pair: ``t1 t2 x y z roll pitch yaw``, the reference ``T_1_2`` between the
robot's poses at stamps ``t1`` and ``t2`` (s, m, rad). The error of an estimate is, over the pairs,
``E = δ_ref⁻¹ · (T_w_1⁻¹ · T_w_2)``: its translation norm (m) and the absolute angle (deg), whose means and
standard deviations are reported."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from frontends.base import FrontEndError
from frontends.laser import se2


@dataclass(frozen=True)
class RelationErrors:
    pairs: int
    missing: int
    trans_err_mean_m: float
    trans_err_std_m: float
    rot_err_mean_deg: float
    rot_err_std_deg: float
    trans: np.ndarray
    rot_deg: np.ndarray


def read_relations(path: Path | str) -> np.ndarray:
    """``(N, 5)``: ``t1, t2, x, y, yaw`` of each relation (planar: z, roll and pitch are zero in these files)."""
    try:
        data = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as exc:
        raise FrontEndError(f"expected a relations file of 8 numbers per line (t1 t2 x y z roll pitch yaw): "
                            f"{exc}") from exc
    if data.shape[1] != 8:
        raise FrontEndError(f"expected 8 numbers per relation line (t1 t2 x y z roll pitch yaw), got "
                            f"{data.shape[1]}")
    return data[:, [0, 1, 2, 3, 7]]


def relation_errors(relations: np.ndarray, poses_by_stamp: dict[float, np.ndarray],
                    tolerance_s: float = 1e-3) -> RelationErrors:
    """Score planar poses ``(x, y, theta)`` keyed by stamp against ``relations``; a stamp matches the nearest
    pose stamp within ``tolerance_s``. Pairs with an unmatched stamp are counted as ``missing``."""
    stamps = np.array(sorted(poses_by_stamp))
    if stamps.size == 0:
        raise FrontEndError("expected poses to score, got none")
    poses = np.array([poses_by_stamp[s] for s in stamps])

    def lookup(t: float) -> np.ndarray | None:
        i = int(np.clip(np.searchsorted(stamps, t), 1, len(stamps) - 1)) if len(stamps) > 1 else 0
        j = min((i - 1, i), key=lambda k: abs(stamps[k] - t)) if len(stamps) > 1 else 0
        return poses[j] if abs(stamps[j] - t) <= tolerance_s else None

    trans, rot, missing = [], [], 0
    for t1, t2, x, y, yaw in relations:
        a, b = lookup(t1), lookup(t2)
        if a is None or b is None:
            missing += 1
            continue
        E = se2.between(np.array([x, y, yaw]), se2.between(a, b))
        trans.append(math.hypot(E[0], E[1]))
        rot.append(abs(math.degrees(E[2])))
    if not trans:
        raise FrontEndError("no relation matched the estimate's stamps (expected stamps of the same log)")
    t, r = np.array(trans), np.array(rot)
    return RelationErrors(len(t), missing, float(t.mean()), float(t.std()), float(r.mean()), float(r.std()), t, r)
