"""The dataset catalogue (``datasets/catalogue.toml``): short names for the data posegraphd replays.

Files are read where they live: in the gtsam wheel (``gtsam:``) or the shared datasets folder (``shared:``,
``POSEGRAPHD_DATASETS`` or ``../shared/datasets`` beside the project). Nothing is copied or downloaded.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import gtsam
import numpy as np

from backend.errors import DatasetUnavailableError, NotFoundError
from backend.io.graphs import PoseGraph, planar_pose, read_graph

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def catalogue_path() -> Path:
    return Path(os.environ.get("POSEGRAPHD_CATALOGUE", PROJECT_ROOT / "datasets" / "catalogue.toml"))


def shared_datasets_root() -> Path:
    """The shared datasets folder: ``POSEGRAPHD_DATASETS``, else ``../shared/datasets`` beside the project."""
    env = os.environ.get("POSEGRAPHD_DATASETS")
    return Path(env) if env else PROJECT_ROOT.parent / "shared" / "datasets"


def resolve(reference: str) -> Path:
    """The local path of a ``gtsam:`` or ``shared:`` reference (or a plain path); raises if it is absent."""
    scheme, _, rest = reference.partition(":")
    if scheme == "gtsam":
        try:
            return Path(gtsam.findExampleDataFile(rest))
        except RuntimeError:
            raise DatasetUnavailableError(f"the gtsam wheel does not ship {rest!r}") from None
    path = shared_datasets_root() / rest if scheme == "shared" else Path(reference)
    if not path.exists():
        raise DatasetUnavailableError(
            f"{path} is not on this machine (set POSEGRAPHD_DATASETS to the shared datasets folder)")
    return path


@dataclass(frozen=True)
class DatasetEntry:
    name: str
    kind: str
    path: str
    format: str
    description: str = ""
    ground_truth: str | None = None
    ground_truth_format: str | None = None

    def local_path(self) -> Path:
        return resolve(self.path)

    def available(self) -> bool:
        try:
            self.local_path()
            return True
        except DatasetUnavailableError:
            return False


@lru_cache(maxsize=1)
def _entries() -> dict[str, DatasetEntry]:
    with open(catalogue_path(), "rb") as f:
        raw = tomllib.load(f)
    return {name: DatasetEntry(name=name, **fields) for name, fields in raw.items()}


def entries(kind: str | None = None) -> dict[str, DatasetEntry]:
    return {n: e for n, e in _entries().items() if kind is None or e.kind == kind}


def entry(name: str) -> DatasetEntry:
    found = _entries().get(name)
    if found is None:
        raise NotFoundError(f"unknown dataset {name!r}; the catalogue has: {', '.join(sorted(_entries()))}")
    return found


def load_graph(name_or_path: str) -> PoseGraph:
    """A pose graph by catalogue name, or from a file path."""
    if name_or_path in _entries():
        e = entry(name_or_path)
        return read_graph(e.local_path(), name=e.name)
    if not Path(name_or_path).is_file():
        names = ", ".join(sorted(entries("posegraph")))
        raise NotFoundError(f"{name_or_path!r} is neither a catalogue dataset ({names}) nor a pose-graph file")
    return read_graph(name_or_path)


def ground_truth_poses(name: str) -> dict[int, gtsam.Pose3] | None:
    """Ground-truth ``T_world_body`` per pose index for a catalogue pose graph, or None if it has none."""
    e = entry(name)
    if e.ground_truth is None or e.kind != "posegraph":
        return None
    path = resolve(e.ground_truth)
    if e.ground_truth_format == "planar_nodes":
        rows = np.loadtxt(path, ndmin=2)
        return {i: planar_pose(*row[:3]) for i, row in enumerate(rows)}
    if e.ground_truth_format == "graph":
        return read_graph(path).initial
    return None
