"""The visual plug-in end to end: a KITTI-style folder posted through a live server, a revisit closing a loop."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from frontends.base import FrontEndError, ServiceLink, load_frontend
from frontends.client import PosegraphClient
from frontends.visual import VisualConfig, VisualFrontEnd
from frontends.visual.config import PlaceConfig
from frontends.visual.frontend import between_factor
from frontends.visual.pipeline import VisualPipeline
from frontends.visual.sequence import open_sequence
from posegraphd.launcher import running_server

FRAMES = (0, 1, 2, 3, 1)  # drives 3 m, then shows frame 1 again: a revisit


def _revisit_folder(kitti: Path, tmp: Path) -> Path:
    """A KITTI-style folder of symlinks (nothing copied) whose last frame revisits frame 1."""
    root = tmp / "revisit"
    (root / "image_l").mkdir(parents=True)
    poses = (kitti / "poses.txt").read_text().splitlines()
    for i, src in enumerate(FRAMES):
        (root / "image_l" / f"{i:06d}.png").symlink_to(kitti / "image_l" / f"{src:06d}.png")
    (root / "poses.txt").write_text("\n".join(poses[src] for src in FRAMES) + "\n")
    (root / "calib.txt").symlink_to(kitti / "calib.txt")
    return root


def test_entry_point_is_the_visual_front_end() -> None:
    assert load_frontend("visual") is VisualFrontEnd


def test_unknown_layout_is_refused(tmp_path) -> None:
    with pytest.raises(FrontEndError, match="EuRoC folder .* or a KITTI-style folder"):
        open_sequence(tmp_path)


def test_run_through_a_live_server_posts_odometry_and_a_loop(shared_datasets, tmp_path) -> None:
    root = _revisit_folder(shared_datasets / "visual" / "kitti_snippets" / "sequence_1", tmp_path)
    config = VisualConfig(place=PlaceConfig(exclude_recent=2))
    steps = list(VisualPipeline(open_sequence(root), config).steps())
    local = {s.estimate.index: s.T_world_body for s in steps if s.estimate.keyframe}
    factors = [between_factor("cam", s, {k: 0.1 * k for k in local}) for s in steps
               if s.estimate.T_prev_this is not None]
    assert len({str(np.round(f["covariance"], 12)) for f in factors}) == len(factors)  # none constant
    with running_server(tmp_path / "server", "--in-memory") as server, PosegraphClient(server.url) as client:
        client.create_session("vis", exist_ok=True)
        link = ServiceLink(client, "vis", max_batch=4)
        report = VisualFrontEnd(config).run(root, link, "cam")
        served = link.trajectory("cam")
        decisions = client.loop_closures("vis")["decisions"]
    assert report.measurements == len(FRAMES) and sorted(served) == sorted(local)
    assert report.loop_closures_posted >= 1
    assert decisions and all(d.get("source", "visual") == "visual" for d in decisions)
    posted = [s for s in steps if s.loops]
    assert posted[-1].estimate.index == len(FRAMES) - 1
    assert {loop.old for loop in posted[-1].loops} <= {0, 1}  # 1 is the same view: skipped, no parallax
    # Odometry reaches the server unchanged; a loop closure may only pull the revisit a little.
    for k in sorted(local)[:-1]:
        assert np.linalg.norm(served[k].translation() - local[k].translation()) < 0.2
    truth = open_sequence(root).camera_ground_truth().positions_xyz
    assert np.linalg.norm(served[len(FRAMES) - 1].translation() - truth[-1]) < 0.5
