"""The jaw tips of the Large Needle Driver from the dVRK's reported pose and jaw angle (numpy).

``tip_local(j) = (0, ±L sin(j/2), L cos(j/2))`` in the measured_cp (tool-tip) frame, with ``L`` =
:data:`~surgcalib.kinematics.keypoints.JAW_LENGTH` and the jaw opening ``j`` clamped at 0: the model
the paper's evaluation protocol predicts tips with (:mod:`surgcalib.eval.tips`), and the kinematic tip
prior of detection (:mod:`surgcalib.perception.prior`). Frames and units: ``docs/conventions.md``.
"""

from __future__ import annotations

import numpy as np

from surgcalib.kinematics.keypoints import JAW_LENGTH


def tips_local(jaw: np.ndarray | None, n: int) -> np.ndarray:
    """``[n, 2, 3]`` jaw tips (left, right) in the measured_cp frame (m); ``jaw`` ``[n]`` or None (closed)."""
    j = np.zeros(n) if jaw is None else np.clip(np.nan_to_num(np.asarray(jaw, dtype=np.float64)), 0.0, None)
    s, c = JAW_LENGTH * np.sin(j / 2), JAW_LENGTH * np.cos(j / 2)
    out = np.zeros((n, 2, 3))
    out[:, 0, 1], out[:, 1, 1] = s, -s
    out[:, :, 2] = c[:, None]
    return out


def predict_tips(T_cam_base: np.ndarray, cp: np.ndarray, jaw: np.ndarray | None) -> np.ndarray:
    """``[n, 2, 3]`` predicted tips in the camera from reported ``cp [n, 4, 4]`` and jaw ``[n]`` (m)."""
    T = T_cam_base[None] @ cp
    local = tips_local(jaw, len(cp))
    return np.einsum("nij,nkj->nki", T[:, :3, :3], local) + T[:, None, :3, 3]
