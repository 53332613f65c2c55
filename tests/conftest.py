"""Shared fixtures: the real reference data beside the repository (skipped when absent)."""
from __future__ import annotations

from pathlib import Path

import pytest

from dslam.data.reference import shared_data_dir


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (or ``$DSLAM_SHARED_DATA``); skips the test when it is not there."""
    path = shared_data_dir()
    if path is None:
        pytest.skip("reference data ../shared/data not found (set DSLAM_SHARED_DATA to point at it)")
    return path
