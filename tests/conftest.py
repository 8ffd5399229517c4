"""Shared test fixtures. Sections are owned by the subpackage named in their comment."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

# Keep each xdist worker to one thread: CI has 2 cores and runs 2 workers.
torch.set_num_threads(1)
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The read-only ../shared folder beside the clone (dVRK configs, golden files, meshes)."""
    if not SHARED.is_dir():
        pytest.skip(f"../shared not found at {SHARED}")
    return SHARED
