"""Shared fixtures: the real motion capture in ../shared/data/motions (skip when absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING

MOTIONS = Path(os.environ.get("RACON_TEST_MOTIONS", Path(__file__).resolve().parents[2] / "shared" / "data" / "motions"))

CUDA = pytest.mark.skipif(not wp.is_cuda_available(), reason="no CUDA device")
DEVICES = [pytest.param("cpu"), pytest.param("cuda:0", marks=CUDA)]


def motion_file(rel: str) -> Path:
    path = MOTIONS / rel
    if not path.is_file():
        pytest.skip(f"real motion data not found at {path} (set RACON_TEST_MOTIONS to the shared motions folder)")
    return path


@pytest.fixture(scope="session")
def motions_dir() -> Path:
    if not MOTIONS.is_dir():
        pytest.skip(f"real motion data not found at {MOTIONS} (set RACON_TEST_MOTIONS)")
    return MOTIONS
