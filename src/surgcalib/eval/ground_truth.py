"""The twin's ``ground_truth.json``, reduced to what evaluation needs.

Written by :mod:`surgcalib.data.synth` (real SurgPose has none). Per arm, per **image** frame: the true
pose of the tool-tip frame in the left camera (``frames.T_cam_tip``) and the true keypoints in the left
camera (``frames.keypoints_cam``, local ids 1..7, tips at 4 and 5); the true ``T_cam_base``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surgcalib.data.recording import Recording
from surgcalib.errors import DataError
from surgcalib.io import read_json

GROUND_TRUTH_NAME = "ground_truth.json"


@dataclass(frozen=True)
class Truth:
    """True geometry of one recording, indexed like its image frames (``[N, ...]``, metres, left camera).

    Attributes:
        ee: arm -> ``[N, 3]`` true end-effector (tool-tip frame) origin.
        tips: arm -> ``[N, 2, 3]`` true jaw tips (left, right).
        T_cam_base: arm -> ``[4, 4]`` the twin's nominal hand-eye transform (if written).
    """

    ee: dict[str, np.ndarray]
    tips: dict[str, np.ndarray]
    T_cam_base: dict[str, np.ndarray]


def load_truth(recording: Recording) -> Truth | None:
    """The truth of ``recording`` or ``None`` when its folder has no ``ground_truth.json``.

    Raises:
        DataError: the file exists but lacks an arm of the recording or has the wrong frame count.
    """
    path = recording.folder / GROUND_TRUTH_NAME
    if not path.is_file():
        return None
    obj = read_json(path, "ground truth")
    ee, tips, T = {}, {}, {}
    n = recording.n_frames
    for arm in recording.arms:
        entry = obj.get("arms", {}).get(arm)
        if not isinstance(entry, dict) or "frames" not in entry:
            raise DataError(f"{path}: no per-frame truth for {arm}")
        frames = entry["frames"]
        T_cam_tip = np.asarray(frames["T_cam_tip"], dtype=np.float64)
        kp = np.asarray(frames["keypoints_cam"], dtype=np.float64)
        if len(T_cam_tip) < n or len(kp) < n or T_cam_tip.shape[1:] != (4, 4) or kp.shape[1:] != (7, 3):
            raise DataError(f"{path}: {arm}: expected T_cam_tip [>= {n}, 4, 4] and keypoints_cam [>= {n}, 7, 3], "
                            f"got {list(T_cam_tip.shape)} and {list(kp.shape)}")
        ee[arm] = T_cam_tip[:n, :3, 3]
        tips[arm] = kp[:n, 3:5]
        if "T_cam_base" in entry:
            T[arm] = np.asarray(entry["T_cam_base"], dtype=np.float64)
    return Truth(ee, tips, T)
