"""benchmarks/imu.py's KITTI set-up: the held-out fixes stay out of the stream and out of the noise choice."""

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


def test_noise_scales_multiply_the_metadata_figures(setup):
    base = setup["keyframes"][1][0]["params"]
    doubled = {k: 2 * v for k, v in bench.KITTI_NOISE_SCALES.items()}
    params = bench.kitti_setup(noise_scales=doubled)["keyframes"][1][0]["params"]
    for key in bench.KITTI_NOISE_SCALES:
        assert params[key] == pytest.approx(2 * base[key])
    assert params["integration_sigma"] == base["integration_sigma"]


def test_cross_validation_never_reads_the_held_out_fixes(setup):
    """The CV score is the same when every held-out fix is replaced by NaN."""
    blind = {**setup, "gps": setup["gps"].copy()}
    blind["gps"][setup["held"], 1:] = np.nan
    assert bench.kitti_cv(blind) == bench.kitti_cv(setup)


def test_chosen_noise_scales_minimise_the_cross_validation(setup):
    """The documented selection: no √2 step of one multiplier lowers the CV mean of the left-out used fixes."""
    chosen = bench.kitti_cv(setup)["cv_mean_m"]
    assert chosen == pytest.approx(2.6168, abs=0.005)
    for name, value in bench.KITTI_NOISE_SCALES.items():
        for factor in (2**0.5, 2**-0.5):
            neighbour = bench.kitti_cv(bench.kitti_setup(noise_scales={name: value * factor}))["cv_mean_m"]
            assert neighbour > chosen - 1e-4, (name, factor, neighbour)
