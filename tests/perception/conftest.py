"""Fixtures of the perception tests (helpers in ``perception_helpers.py``)."""

from __future__ import annotations

import pytest
from perception_helpers import TINY, DrawnRecording

from surgcalib.perception.model import ModelConfig


@pytest.fixture
def drawn_recording() -> DrawnRecording:
    return DrawnRecording()


@pytest.fixture
def tiny_config() -> ModelConfig:
    return ModelConfig(**TINY)
