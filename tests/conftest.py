"""Fixtures shared by the whole test tree."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def shared_datasets() -> Path:
    """The shared datasets folder (``/work/shared/datasets`` next to the repository, or
    ``$POSEGRAPHD_SHARED_DATASETS``); skips the test when it is absent."""
    override = os.environ.get("POSEGRAPHD_SHARED_DATASETS")
    folder = Path(override) if override else Path(__file__).resolve().parents[2] / "shared" / "datasets"
    if not folder.is_dir():
        pytest.skip(
            f"shared datasets folder {folder} not found (set POSEGRAPHD_SHARED_DATASETS to its location)"
        )
    return folder
