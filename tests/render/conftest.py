"""Fixtures of the renderer tests: a fresh random seed per run (printed)."""

from __future__ import annotations

import os
import time

import pytest


@pytest.fixture
def seed() -> int:
    """A new seed every run (``SURGCALIB_TEST_SEED`` to replay one); printed for failing tests."""
    s = int(os.environ.get("SURGCALIB_TEST_SEED", time.time_ns() % 2**31))
    print(f"render test seed: {s} (replay: SURGCALIB_TEST_SEED={s})")
    return s
