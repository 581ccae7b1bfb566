"""benchmarks/imu.py's KITTI set-up: the held-out fixes stay out of the stream and out of the bias-walk choice."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import imu as bench


@pytest.fixture(scope="module")
def setup() -> dict:
    return bench.kitti_setup()


def test_kitti_streams_only_the_used_fixes(setup):
    fixed = sorted(int(f["key"].split("/")[1]) for batch in setup["keyframes"] for f in batch
                   if f["type"] == "position")
    assert fixed == setup["used"] and all(i % 10 == 0 for i in fixed)
    assert not set(fixed) & set(setup["held"])


def test_bias_walk_scale_multiplies_both_densities(setup):
    base = setup["keyframes"][1][0]["params"]
    doubled = bench.kitti_setup(bias_walk_scale=2 * bench.KITTI_BIAS_WALK_SCALE)["keyframes"][1][0]["params"]
    for key in ("accel_bias_random_walk", "gyro_bias_random_walk"):
        assert doubled[key] == pytest.approx(2 * base[key])
    assert doubled["accel_noise_density"] == base["accel_noise_density"]


def test_chosen_bias_walk_maximises_the_evidence():
    """The documented selection: the log-evidence (IMU data and used fixes only) peaks at the chosen factor."""
    rows = bench.bias_walk_evidence([1.0, bench.KITTI_BIAS_WALK_SCALE, 2.0])
    evidence = [r["log_evidence"] for r in rows]
    assert np.argmax(evidence) == 1
    assert evidence[1] == pytest.approx(-624.84, abs=0.5)
