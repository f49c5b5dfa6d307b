"""Shared fixtures. Real KITTI material lives in ../shared/data (never copied into the repo)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("AVO_XAI_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real-data folder; a missing folder fails (never skips) the tests that need it."""
    if not (SHARED_DATA / "kitti_mini").is_dir():
        pytest.fail(f"real test data not found at {SHARED_DATA}; set AVO_XAI_SHARED_DATA")
    return SHARED_DATA


@pytest.fixture(scope="session")
def kitti_mini(shared_data: Path) -> Path:
    return shared_data / "kitti_mini"
