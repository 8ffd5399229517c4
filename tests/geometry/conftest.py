"""Fixtures for the geometry tests: a SurgPose-like camera and seeded generators."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

# Left camera of one SurgPose session (docs/surgpose-format.md), 1400x986 raw images.
SURGPOSE_K = np.array([[1811.91, 0.0, 588.56], [0.0, 1809.64, 477.40], [0.0, 0.0, 1.0]])
SURGPOSE_DIST = np.array([-0.2517, 0.5034, -0.00214, -0.00435, -0.2460])
SURGPOSE_SIZE = (1400, 986)


@pytest.fixture
def cam():
    """The SurgPose-like camera as numpy arrays: ``cam.K``, ``cam.dist``, ``cam.size`` (W, H)."""
    return SimpleNamespace(K=SURGPOSE_K.copy(), dist=SURGPOSE_DIST.copy(), size=SURGPOSE_SIZE)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


@pytest.fixture
def points_in_view(rng):
    """``f(n, half_fov=0.35, depth=(0.05, 0.25))``: camera-frame points with ``|X/Z|, |Y/Z| <= half_fov``."""

    def make(n: int, half_fov: float = 0.35, depth=(0.05, 0.25)) -> np.ndarray:
        z = rng.uniform(*depth, size=n)
        xy = rng.uniform(-half_fov, half_fov, size=(n, 2)) * z[:, None]
        return np.concatenate([xy, z[:, None]], axis=1)

    return make
