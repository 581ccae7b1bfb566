"""Loading benchmarks/ scripts in tests: the folder is not a package, and its scripts import their neighbours by
bare name (``from outliers import ...``), so each is registered in ``sys.modules`` under that name, neighbours
included."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import gtsam
import numpy as np

from backend.io.graphs import Edge, write_g2o

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def load_benchmark(name: str):
    """The module ``benchmarks/<name>.py``, loaded once. Its top-level imports of neighbours find them as running
    it from benchmarks/ does (the folder is on ``sys.path`` while it loads, not after)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    sys.path.insert(0, str(BENCHMARKS))
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(BENCHMARKS))
    return module


SIGMAS = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05])  # rad, m
LAP = 20  # poses per lap of the square


def square_g2o(path: Path, laps: int = 3, seed: int = 0) -> None:
    """Laps of a 5 m square (one pose a metre, noisy odometry) with a closure from every other pose of a lap to
    the pose a lap before: ``LAP`` poses a lap, 20 true closures in 3 laps."""
    rng = np.random.default_rng(seed)
    poses = [gtsam.Pose3()]
    for k in range(1, laps * LAP):
        turn = gtsam.Rot3.Rz(np.pi / 2 if k % 5 == 0 else 0.0)
        poses.append(poses[-1].compose(gtsam.Pose3(turn, np.array([1.0, 0.0, 0.0]))))
    info = np.diag(1 / SIGMAS**2)

    def edge(i: int, j: int) -> Edge:
        return Edge(i, j, poses[i].between(poses[j]).compose(gtsam.Pose3.Expmap(rng.normal(size=6) * SIGMAS)), info)

    edges = [edge(k - 1, k) for k in range(1, len(poses))]
    edges += [edge(k - LAP, k) for k in range(LAP, len(poses), 2)]
    write_g2o(dict(enumerate(poses)), edges, path)
