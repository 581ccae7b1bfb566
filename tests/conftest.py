"""Fixtures shared by the whole test tree."""

from __future__ import annotations

from pathlib import Path

import pytest

from backend.catalogue import shared_datasets_root


@pytest.fixture(scope="session")
def shared_datasets() -> Path:
    """The shared datasets folder, found as the catalogue finds it (``$POSEGRAPHD_DATASETS``, else
    ``../shared/datasets`` beside the project); skips the test when it is absent."""
    folder = shared_datasets_root()
    if not folder.is_dir():
        pytest.skip(f"shared datasets folder {folder} not found (set POSEGRAPHD_DATASETS to its location)")
    return folder
