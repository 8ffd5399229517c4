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


# ---------------------------------------------------------------------------------------------------
# digital twin (owned by data.synth): small SurgPose-format recordings with ground truth
TWIN_SIZE = (320, 256)
TWIN_FRAMES = 24


@pytest.fixture(scope="session")
def twin_recording(tmp_path_factory) -> Path:
    """Root of a twin recording: videos 000000 and 000001, 24 frames at 320x256, realistic noise, seed 0.

    Ground truth is in ``<root>/<video>/ground_truth.json`` (see ``surgcalib.data.synth.writer``).
    """
    from surgcalib.data.synth import write_twin

    root = tmp_path_factory.mktemp("twin_realistic")
    write_twin(root, videos=[0, 1], frames=TWIN_FRAMES, size=TWIN_SIZE, seed=0, noise="realistic", progress=False,
               threads=1)
    return root


@pytest.fixture(scope="session")
def unlabelled_psm2_twin(tmp_path_factory) -> tuple[Path, Path]:
    """``(root, labels)``: a PSM1 + PSM2 twin (30 frames at 320x256, kinematics and labels, no images) whose
    folder has no keypoint files; its left labels sit beside it as ``labels``, to be read as detections."""
    import shutil

    from surgcalib.data.synth import write_twin

    root = tmp_path_factory.mktemp("psm2_unlabelled")
    write_twin(root, videos=[0], frames=30, size=(320, 256), seed=2, arms=("PSM1", "PSM2"), fps=6.0,
               images=False, progress=False, threads=1)
    labels = root / "labels_left.yaml"
    shutil.move(root / "000000" / "keypoints_left.yaml", labels)
    (root / "000000" / "keypoints_right.yaml").unlink()
    return root, labels


@pytest.fixture(scope="session")
def twin_recording_clean(tmp_path_factory) -> Path:
    """As :func:`twin_recording` but with no kinematic error (``noise="none"``): reported = true joints."""
    from surgcalib.data.synth import write_twin

    root = tmp_path_factory.mktemp("twin_clean")
    write_twin(root, videos=[0, 1], frames=TWIN_FRAMES, size=TWIN_SIZE, seed=0, noise="none", progress=False,
               threads=1)
    return root
