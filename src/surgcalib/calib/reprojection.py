"""Per-frame reprojection error of an arm's kinematics under a ``T_cam_base``, and its distribution.

The one measure that ``calibrate`` records as a calibration's own band (``calibration.json``
``arms.<ARM>.reprojection``) and that ``surgcalib check`` measures on a new recording, so the two are
comparable: per image frame, the reported pose and jaw angle give the two jaw tips
(:func:`~surgcalib.kinematics.tips.predict_tips`), ``T_cam_base`` maps them into the left camera, the
recording's camera projects them, and each observed tip (labels or detections, working pixels) is matched
to a predicted one order-free (the tip ids of another labeller or detector may be swapped). The frame's
error is the mean over its observed tips (px at the working size). The tips are what a detector finds on
an unmarked instrument; a frame with neither tip observed, without paired kinematics, or with a tip
behind the camera has no error (NaN).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from surgcalib.data.surgpose import TIP_IDS
from surgcalib.kinematics.tips import predict_tips

#: quantiles a band records (``p50``, ``p75``, ``p90``, ``p95``)
BAND_QUANTILES = (50, 75, 90, 95)


def _project(X: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """``[..., 3]`` camera points -> ``[..., 2]`` pixels with OpenCV's model."""
    import cv2

    flat = X.reshape(-1, 3).astype(np.float64)
    d = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    uv, _ = cv2.projectPoints(flat, np.zeros(3), np.zeros(3), np.asarray(K, np.float64), d)
    return uv.reshape(*X.shape[:-1], 2)


def tip_reprojection_px(T_cam_base: np.ndarray, cp: np.ndarray, jaw: np.ndarray | None, valid: np.ndarray,
                        tips_uv: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """``[N]`` per-frame error (px) of the predicted tips against the observed ones (module docstring).

    Args:
        T_cam_base: ``[4, 4]`` reported frame -> left camera (m).
        cp: ``[N, 4, 4]`` reported measured_cp (NaN where unpaired); jaw: ``[N]`` or None (closed).
        valid: ``[N]`` kinematics paired.
        tips_uv: ``[N, 2, 2]`` observed tips (working px, NaN missing), in the camera ``K``/``dist`` sees.
    """
    pred = predict_tips(np.asarray(T_cam_base, np.float64), np.nan_to_num(cp), jaw)
    ok = np.asarray(valid, bool) & (pred[..., 2] > 1e-6).all(axis=1)
    seen = np.isfinite(tips_uv).all(axis=-1)
    out = np.full(len(cp), np.nan)
    frames = np.flatnonzero(ok & seen.any(axis=1))
    if not frames.size:
        return out
    uv = _project(pred[frames], K, dist)
    obs = tips_uv[frames]
    # distance of observed tip a to predicted tip b: [F, 2 (observed), 2 (predicted)]
    d = np.linalg.norm(obs[:, :, None] - uv[:, None], axis=-1)
    s = seen[frames]
    same = np.where(s[:, 0], d[:, 0, 0], 0) + np.where(s[:, 1], d[:, 1, 1], 0)
    swap = np.where(s[:, 0], d[:, 0, 1], 0) + np.where(s[:, 1], d[:, 1, 0], 0)
    both = s.all(axis=1)
    one = np.where(s[:, 0], d[:, 0].min(axis=1), d[:, 1].min(axis=1))
    out[frames] = np.where(both, np.minimum(same, swap) / 2.0, one)
    return out


def arm_tips_uv(keypoints: np.ndarray, arm: str) -> np.ndarray:
    """``[N, 2, 2]`` the jaw tips of ``arm`` from ``[N, 14, 2]`` keypoints (index = id - 1)."""
    return np.asarray(keypoints)[:, np.asarray(TIP_IDS[arm]) - 1]


def recording_reprojection_px(recording, arm: str, T_cam_base: np.ndarray,
                              keypoints: np.ndarray | None = None) -> np.ndarray:
    """``[N]`` per-frame error of ``arm`` of a loaded recording (``keypoints`` default: its left labels)."""
    kp = recording.kp_left if keypoints is None else keypoints
    cam = recording.camera
    return tip_reprojection_px(T_cam_base, recording.cp[arm], recording.jaw[arm], recording.valid[arm],
                               arm_tips_uv(kp, arm), cam.K_left, cam.dist_left)


def band(errors_px: np.ndarray, size: tuple[int, int], frames: np.ndarray | None = None) -> dict[str, Any]:
    """The distribution of per-frame errors: ``calibration.json`` ``arms.<ARM>.reprojection``.

    Keys: ``measure`` (what the numbers are), ``size`` ``[W, H]`` (the working size the pixels are at),
    ``n_frames`` (frames with an error), ``mean_px``, ``p50_px``, ``p75_px``, ``p90_px``, ``p95_px``
    (None without any frame).
    """
    e = np.asarray(errors_px, np.float64)
    if frames is not None:
        e = e[np.asarray(frames)]
    e = e[np.isfinite(e)]
    out: dict[str, Any] = {"measure": "per-frame mean jaw-tip reprojection error (px) of the kinematics "
                                      "under T_cam_base, observed tips matched order-free",
                           "size": [int(size[0]), int(size[1])], "n_frames": int(e.size),
                           "mean_px": float(e.mean()) if e.size else None}
    for q in BAND_QUANTILES:
        out[f"p{q}_px"] = float(np.percentile(e, q)) if e.size else None
    return out


def calibration_band(recording, arm: str, T_cam_base: np.ndarray, frames: np.ndarray,
                     keypoints: np.ndarray | None = None) -> dict[str, Any]:
    """:func:`band` of ``arm`` on the calibration's own ``frames`` (the frames it tried), with the
    keypoints it used (``None``: the recording's labels) and the lag the recording was loaded with."""
    e = recording_reprojection_px(recording, arm, T_cam_base, keypoints)
    out = band(e, recording.size, frames)
    out["lag"] = int(recording.lag[arm])
    return out
