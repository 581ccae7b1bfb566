"""The front-end contract: entry points resolve to FrontEnd subclasses; unknown names fail with the list."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from frontends.base import FrontEndError, available_frontends, load_frontend, pose_wire


def test_unknown_frontend_names_the_registered_ones() -> None:
    with pytest.raises(FrontEndError, match="registered: .*laser2d"):
        load_frontend("no-such-sensor")


def test_registered_names_are_declared() -> None:
    assert {"laser2d", "magnetic", "visual"} <= set(available_frontends())


def test_pose_wire_round_trips() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        T = gtsam.Pose3.Expmap(rng.normal(size=6))
        wire = pose_wire(T)
        back = gtsam.Pose3(gtsam.Rot3.Quaternion(*wire["q_wxyz"]), np.asarray(wire["t"]))
        assert T.equals(back, 1e-12)
