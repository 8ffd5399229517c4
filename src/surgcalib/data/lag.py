"""Estimating the video/kinematics lag of one arm from the recording itself.

Lag ``L``: image frame ``n`` pairs with kinematics sample ``n + L`` (``docs/conventions.md``). SurgPose
has such lags of up to ~71 frames (``surgpose-format.md``), and a wrong pairing biases any calibration.

Method (labels, no calibration needed): per image frame, the labelled points whose position in the
measured_cp frame follows from the kinematics alone (forward kinematics of the reported joints and jaw,
Classic PSM + LND, keypoints of ``docs/conventions.md``):

- the shaft dots (ids 1, 7 / 8, 14), the wrist dots (2, 6 / 9, 13) and the jaw-pivot dot (3 / 10);
- the midpoint of the two jaw tips: taking the midpoint of the labelled tips in each image makes it
  immune to swapped tip labels.

For each candidate lag one rigid ``T_cam_ref`` maps the reported points ``cp[n + L] · p_local`` of all
frames onto the left-image labels: a PnP over every frame at once, initialised by Kabsch-Umeyama on the
stereo-triangulated points (or SQPnP without right labels, so one camera suffices), refined by
Levenberg-Marquardt with trimming (points beyond 3x the median residual dropped). Each fit is scored by
the **RMS reprojection residual of its inliers in the left image** (px), which stereo depth noise
(several mm) does not enter. (The median was tried first: with whole-pixel labels it is too coarse to
separate neighbouring lags at low resolution.) The lag with the smallest score wins. ``sharpness`` = best score outside ±3 frames of the
winner / winner's score: near 1 means the curve is flat (no motion, no labels) and the lag is unreliable.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from tqdm import tqdm

from surgcalib.data.recording import ARM_KEYPOINT_IDS, TIP_IDS, Recording
from surgcalib.errors import DataError, SurgcalibError
from surgcalib.geometry.registration import kabsch_umeyama
from surgcalib.geometry.triangulate import triangulate_points
from surgcalib.kinematics import PSM

#: minimum number of frames a candidate lag must pair to be scored
MIN_FRAMES = 12
#: frames around the winner ignored when measuring sharpness
SHARPNESS_WINDOW = 3
#: sharpness above which an estimate is called confident
CONFIDENT_SHARPNESS = 1.5


@dataclass
class LagEstimate:
    """The lag of one arm and its evidence.

    Attributes:
        arm: arm name.
        lag: the estimate (frames): image ``n`` ↔ kinematics ``n + lag``.
        lags: ``[K]`` candidates tried.
        score_px: ``[K]`` inlier RMS left-image residual (px) per candidate (NaN: too few frames paired).
        residual_mm: ``[K]`` median 3D residual (mm) of the fit vs the triangulated points (NaN: no stereo).
        n_pairs: ``[K]`` frames paired per candidate.
        sharpness: best score away from the winner / winner's score (≥ 1; larger = clearer minimum).
        confident: ``sharpness >= CONFIDENT_SHARPNESS``.
        n_frames_observed: frames with the pivot or both tips labelled in the left image.
    """

    arm: str
    lag: int
    lags: np.ndarray
    score_px: np.ndarray
    residual_mm: np.ndarray
    n_pairs: np.ndarray
    sharpness: float
    confident: bool
    n_frames_observed: int

    def to_dict(self) -> dict:
        """JSON-friendly form (stored in the lag file's ``estimate``)."""
        return {"arm": self.arm, "lag": self.lag, "sharpness": self.sharpness, "confident": self.confident,
                "n_frames_observed": self.n_frames_observed, "lags": self.lags.tolist(),
                "score_px": [None if not np.isfinite(s) else float(s) for s in self.score_px],
                "residual_mm": [None if not np.isfinite(s) else float(s) for s in self.residual_mm],
                "n_pairs": self.n_pairs.tolist()}


#: local keypoint indices (0-based, ids 1..7 of an arm) used besides the tip midpoint: shaft dots,
#: wrist dots and the jaw-pivot dot
_POINTS = (0, 1, 2, 5, 6)


def _local_points(joints: np.ndarray, jaw: np.ndarray | None) -> np.ndarray:
    """``[M, 6, 3]`` points of :data:`_POINTS` and the tip midpoint in each sample's tool-tip frame (FK)."""
    q = torch.as_tensor(joints, dtype=torch.float64)
    j = None if jaw is None else torch.as_tensor(np.clip(jaw, 0.0, None), dtype=torch.float64)
    pose = PSM.classic_lnd().forward(q, j)
    kp = pose.keypoints  # [M, 7, 3] relative to the RCM
    pts = torch.cat([kp[:, list(_POINTS)], kp[:, 3:5].mean(dim=1, keepdim=True)], dim=1)
    T_tip_rcm = torch.linalg.inv(pose.T_rcm_tip)
    return (pts @ T_tip_rcm[:, :3, :3].transpose(-1, -2) + T_tip_rcm[:, None, :3, 3]).numpy()


def _observations(recording: Recording, arm: str) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated ``[N, 6, 3]`` points (:data:`_POINTS`, tip midpoint) and left pixels ``[N, 6, 2]`` (NaN = none)."""
    cam = recording.camera
    ids = np.asarray(ARM_KEYPOINT_IDS[arm]) - 1
    tips = np.asarray(TIP_IDS[arm]) - 1
    uv = {}
    for side, kp in (("left", recording.kp_left), ("right", recording.kp_right)):
        uv[side] = np.concatenate([kp[:, ids[list(_POINTS)]], kp[:, tips].mean(axis=1, keepdims=True)], axis=1)
    N, P = recording.n_frames, len(_POINTS) + 1
    obs2d = uv["left"]
    ok = np.isfinite(uv["left"]).all(-1) & np.isfinite(uv["right"]).all(-1)
    X = np.full((N, P, 3), np.nan)
    if ok.any():
        ul = cv2.undistortPoints(uv["left"][ok].reshape(-1, 1, 2), cam.K_left, cam.dist_left, P=cam.K_left)
        ur = cv2.undistortPoints(uv["right"][ok].reshape(-1, 1, 2), cam.K_right, cam.dist_right, P=cam.K_right)
        X[ok] = np.asarray(triangulate_points(cam.P_left, cam.P_right, ul.reshape(-1, 2), ur.reshape(-1, 2)))
    X[~(X[..., 2] > 0)] = np.nan
    return X, obs2d


def _fit(src: np.ndarray, uv: np.ndarray, X: np.ndarray, cam) -> tuple[float, float] | None:
    """Rigid ``T_cam_ref`` from reported points ``src [P, 3]`` to left pixels ``uv [P, 2]``.

    Initialised by Kabsch on the triangulated points ``X [P, 3]`` (NaN where the right label is
    missing) when there are enough, else by SQPnP; refined by Levenberg-Marquardt on the reprojection
    error, once more after dropping points beyond 3x the median residual. Returns (inlier RMS px, median
    mm 3D residual vs ``X``) or None when the fit fails.
    """
    stereo = np.isfinite(X).all(-1)
    K, dist = cam.K_left, cam.dist_left
    try:
        if stereo.sum() >= MIN_FRAMES:
            T = np.asarray(kabsch_umeyama(src[stereo], X[stereo]).T)
            rvec, tvec = cv2.Rodrigues(T[:3, :3])[0], T[:3, 3].reshape(3, 1).copy()
        else:
            ok, rvec, tvec = cv2.solvePnP(src, uv, K, dist, flags=cv2.SOLVEPNP_SQPNP)
            if not ok:
                return None
        keep = np.ones(len(src), bool)
        for _ in range(2):
            ok, rvec, tvec = cv2.solvePnP(src[keep], uv[keep], K, dist, rvec, tvec, useExtrinsicGuess=True,
                                          flags=cv2.SOLVEPNP_ITERATIVE)
            if not ok:
                return None
            proj, _ = cv2.projectPoints(src, rvec, tvec, K, dist)
            err = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)
            keep = err <= 3.0 * np.median(err) + 1e-9
    except (SurgcalibError, cv2.error):
        return None
    R = cv2.Rodrigues(rvec)[0]
    pred = src @ R.T + tvec.reshape(3)
    mm = float(np.median(np.linalg.norm(pred[stereo] - X[stereo], axis=1))) * 1000.0 if stereo.any() else float("nan")
    return float(np.sqrt(np.mean(err[keep] ** 2))), mm


def estimate_lag(recording: Recording, arm: str, max_lag: int = 90, progress: bool = False) -> LagEstimate:
    """Estimate the lag of ``arm`` (module docstring); independent of the lag the recording was loaded with.

    Args:
        recording: any :func:`~surgcalib.data.load_recording` result (its raw kinematics are used).
        arm: ``"PSM1"`` or ``"PSM3"``.
        max_lag: candidates ``-max_lag .. max_lag``.
        progress: show a progress bar over candidates.

    Raises:
        DataError: fewer than :data:`MIN_FRAMES` frames with stereo labels of the pivot and both tips.
    """
    if arm not in recording.arms:
        raise DataError(f"{recording.folder}: arm {arm} not loaded (have {list(recording.arms)})")
    X, obs2d = _observations(recording, arm)
    seen = np.isfinite(obs2d).all(-1)  # [N, 6] labelled in the left image
    n_obs = int(seen.any(-1).sum())
    if n_obs < MIN_FRAMES:
        raise DataError(f"{recording.folder}: {arm}: only {n_obs} frames have the pivot or both tips labelled; "
                        f"the lag needs at least {MIN_FRAMES}")
    cp = recording.raw_cp[arm]
    M = len(cp)
    local = _local_points(recording.raw_joints[arm], recording.raw_jaw[arm])
    P_ref = np.einsum("mij,mkj->mki", cp[:, :3, :3], local) + cp[:, None, :3, 3]  # [M, 6, 3] reported frame
    cam = recording.camera
    lags = np.arange(-int(max_lag), int(max_lag) + 1)
    score = np.full(len(lags), np.nan)
    resid = np.full(len(lags), np.nan)
    n_pairs = np.zeros(len(lags), dtype=int)
    frames = np.arange(recording.n_frames)
    for i, L in enumerate(tqdm(lags, desc=f"lag {arm}", disable=not progress)):
        k = frames + L
        ok = (k >= 0) & (k < M)
        n_idx, k_idx = frames[ok], k[ok]
        sel = seen[n_idx]
        n_pairs[i] = int(sel.any(-1).sum())
        if n_pairs[i] < MIN_FRAMES:
            continue
        fit = _fit(P_ref[k_idx][sel], obs2d[n_idx][sel], X[n_idx][sel], cam)
        if fit is not None:
            score[i], resid[i] = fit
    if not np.isfinite(score).any():
        raise DataError(f"{recording.folder}: {arm}: no candidate lag in ±{max_lag} pairs {MIN_FRAMES} frames")
    best = int(np.nanargmin(score))
    away = np.abs(lags - lags[best]) > SHARPNESS_WINDOW
    others = score[away & np.isfinite(score)]
    sharpness = float(others.min() / max(score[best], 1e-9)) if others.size else 1.0
    return LagEstimate(arm=arm, lag=int(lags[best]), lags=lags, score_px=score, residual_mm=resid, n_pairs=n_pairs,
                       sharpness=sharpness, confident=sharpness >= CONFIDENT_SHARPNESS, n_frames_observed=n_obs)
