"""Step 5 of the method: T_cam_base by weighted Kabsch-Umeyama, with a stated outlier rule.

Points: the refined end-effector origins (the jaw pivot, origin of the dVRK tool-tip frame) in the
camera, against the reported ``measured_cp`` origins in the arm's reported frame, so that
``p_cam ≈ T_cam_base · p_base`` (docs/conventions.md).

Outlier rule (iterated until the inlier set stops changing): a frame is excluded when its residual
exceeds ``median + k · 1.4826 · MAD`` of the current inliers' residuals (a robust 3-sigma for k = 3), or
when it was flagged beforehand (failed PnP, low silhouette IoU). At least 3 inliers and half of the
candidate frames are always kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from surgcalib.errors import DataError
from surgcalib.geometry.registration import kabsch_umeyama


@dataclass
class HandEyeFit:
    """Result of :func:`fit_hand_eye`.

    Attributes:
        T_cam_base: ``[4, 4]`` (m).
        residuals: ``[N]`` distance (m) of every frame's mapped reported origin to its refined one
            (NaN for frames that were not candidates).
        inliers: ``[N]`` frames used in the final fit.
        rms: RMS residual (m) over the inliers.
        threshold: the final residual cut-off (m).
        iterations: outlier-rejection rounds.
        spread: ``[3]`` standard deviations (m) of the inlier reported positions along their principal
            axes: a small last value means the rotation about that axis is poorly determined.
    """

    T_cam_base: np.ndarray
    residuals: np.ndarray
    inliers: np.ndarray
    rms: float
    threshold: float
    iterations: int
    spread: np.ndarray

    @property
    def well_posed(self) -> bool:
        """At least 10 inliers spread over >= 5 mm along every principal axis."""
        return int(self.inliers.sum()) >= 10 and float(self.spread.min()) >= 0.005


def _fit(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    fit = kabsch_umeyama(torch.as_tensor(src), torch.as_tensor(dst), weights=torch.as_tensor(w))
    return np.asarray(fit.T, dtype=np.float64)


def fit_hand_eye(p_base: np.ndarray, p_cam: np.ndarray, candidates: np.ndarray | None = None,
                 weights: np.ndarray | None = None, mad_k: float = 3.0, max_iters: int = 20,
                 context: str = "hand-eye") -> HandEyeFit:
    """Robust weighted rigid fit ``p_cam ≈ T_cam_base · p_base``.

    Args:
        p_base: ``[N, 3]`` reported end-effector origins (m); ``p_cam``: ``[N, 3]`` estimated ones.
        candidates: ``[N]`` bool, frames allowed in the fit (default: all finite ones).
        weights: ``[N]`` non-negative weights w_n (default 1).
        mad_k: the k of the residual rule ``median + k · 1.4826 · MAD``.
    """
    p_base = np.asarray(p_base, dtype=np.float64)
    p_cam = np.asarray(p_cam, dtype=np.float64)
    n = len(p_base)
    cand = np.isfinite(p_base).all(1) & np.isfinite(p_cam).all(1)
    if candidates is not None:
        cand &= np.asarray(candidates, dtype=bool)
    w = np.ones(n) if weights is None else np.nan_to_num(np.asarray(weights, dtype=np.float64))
    cand &= w > 0
    if cand.sum() < 3:
        raise DataError(f"{context}: {int(cand.sum())} usable frames, need at least 3 for a rigid fit")
    inl = cand.copy()
    thr = np.inf
    it = 0
    for it in range(1, max_iters + 1):
        T = _fit(p_base[inl], p_cam[inl], w[inl])
        res = np.full(n, np.nan)
        mapped = p_base[cand] @ T[:3, :3].T + T[:3, 3]
        res[cand] = np.linalg.norm(mapped - p_cam[cand], axis=1)
        r_in = res[inl]
        med = np.median(r_in)
        mad = np.median(np.abs(r_in - med))
        thr = med + mad_k * 1.4826 * max(mad, 1e-9)
        new = cand & (res <= thr)
        if new.sum() < max(3, (cand.sum() + 1) // 2):
            keep = np.argsort(np.where(cand, res, np.inf))[: max(3, (cand.sum() + 1) // 2)]
            new = np.zeros(n, bool)
            new[keep] = True
            thr = float(res[keep].max())
        if np.array_equal(new, inl):
            break
        inl = new
    T = _fit(p_base[inl], p_cam[inl], w[inl])
    res = np.full(n, np.nan)
    res[cand] = np.linalg.norm(p_base[cand] @ T[:3, :3].T + T[:3, 3] - p_cam[cand], axis=1)
    rms = float(np.sqrt(np.average(res[inl] ** 2, weights=w[inl])))
    centred = p_base[inl] - p_base[inl].mean(0)
    spread = np.linalg.svd(centred, compute_uv=False) / np.sqrt(max(int(inl.sum()) - 1, 1))
    return HandEyeFit(T, res, inl, rms, float(thr), it, spread)
