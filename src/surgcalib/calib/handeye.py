"""Step 5 of the method: T_cam_base by weighted Kabsch-Umeyama, with a stated outlier rule.

Points: the refined end-effector origins (the jaw pivot, origin of the dVRK tool-tip frame) in the
camera, against the reported ``measured_cp`` origins in the arm's reported frame, so that
``p_cam ≈ T_cam_base · p_base`` (docs/conventions.md).

Frame axes (optional): where the points alone do not fix the rotation (the fit is not
:attr:`HandEyeFit.well_posed`: fewer than 10 inliers, or under 5 mm of spread along a principal axis, as in a
clip whose pivots move along a line, which leaves the rotation about that line free), the axes of every
frame's shaft frame, reported (from the kinematics) and estimated (from the images), join the points in the
rotation fit, ``Σ w ‖R p_base + t − p_cam‖² + Σ_k λ_k Σ w ‖R d_k,base − d_k,cam‖²`` (closed form, one SVD).
Each ``λ_k`` is the ratio of the point residuals' robust scale to that axis' own, re-estimated each
iteration, so every term counts by its own noise: the shaft direction, well seen in the images, weighs more
than the roll about it. Where the points are well posed they are fitted alone: the reported axes carry joint
errors the jaw pivot does not see (the roll joint's offset, play and gain turn the shaft frame about the
shaft), which do not average out over frames and, weighted by their noise, outweigh the points; on the
twin, with exact pivots, adding them made the rotation 0.2-0.6 deg worse on every well-posed arm
(docs/decisions/0011-hand-eye-rotation.md).

Outlier rule (iterated until the inlier set stops changing): a frame is excluded when its residual
exceeds ``median + k · 1.4826 · MAD`` of the current inliers' residuals (a robust 3-sigma for k = 3), or
when it was flagged beforehand (failed PnP, low silhouette IoU). At least 3 inliers and half of the
candidate frames are always kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from surgcalib.errors import DataError, SurgcalibError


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

    axis_weights: tuple[float, ...] = ()
    """``λ_k`` (m² per unit of squared direction difference) of each axis term (empty: points only)."""
    axis_rms_deg: tuple[float, ...] = ()
    """Per axis, the RMS angle (deg) between the mapped reported and the estimated axes over the inliers."""

    @property
    def well_posed(self) -> bool:
        """At least 10 inliers spread over >= 5 mm along every principal axis."""
        return int(self.inliers.sum()) >= 10 and float(self.spread.min()) >= 0.005


LAMBDA_START = 1e-12
"""Starting ``λ_k`` (m²) of the axis terms, before the residuals give their scale."""


class FrameAxes(NamedTuple):
    """Unit axes ``[N, K, 3]`` per frame, in the arm's reported frame and in the camera (NaN: none)."""

    base: np.ndarray
    cam: np.ndarray


def _fit_axes(src, dst, w, d_src, d_dst, lam: np.ndarray) -> np.ndarray:
    """Weighted rigid fit of points plus axes ``[n, K, 3]`` (``λ [K]`` weighs them; NaN axes ignored)."""
    ws = w / w.sum()
    cs, cd = ws @ src, ws @ dst
    H = ((dst - cd) * ws[:, None]).T @ (src - cs)
    for k in range(d_src.shape[1]):
        has = np.isfinite(d_src[:, k]).all(1) & np.isfinite(d_dst[:, k]).all(1)
        H = H + lam[k] * ((d_dst[has, k] * ws[has, None]).T @ d_src[has, k])
    U, _, Vt = np.linalg.svd(H)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cd - R @ cs
    return T


def _fit_points(src, dst, w) -> np.ndarray:
    """Weighted Kabsch of the points alone (the closed form of :func:`_fit_axes` without axis terms).

    Raises:
        SurgcalibError: the points of either side are collinear or coincide (the rotation about their line is free).
    """
    for name, x in (("reported", src), ("estimated", dst)):
        c = x - (w / w.sum()) @ x
        ev = np.linalg.eigvalsh((c * w[:, None]).T @ c)  # ascending
        if ev[1] <= 1e-12 * max(ev[2], np.finfo(float).tiny):
            raise SurgcalibError(f"hand-eye: the {name} points are collinear or coincide; a rotation needs at "
                                 "least 3 non-collinear points with positive weight")
    none = np.zeros((len(src), 0, 3))
    return _fit_axes(src, dst, w, none, none, np.zeros(0))


def _axis_residuals(T: np.ndarray, axes: FrameAxes) -> np.ndarray:
    """``[N, K]`` norm of ``R d_base − d_cam`` (≈ the angle in radians; NaN without both axes)."""
    return np.linalg.norm(axes.base @ T[:3, :3].T - axes.cam, axis=-1)


def _axis_weights(res_p: np.ndarray, res_d: np.ndarray, current: np.ndarray) -> np.ndarray:
    """``λ [K]``: the squared robust scale of the point residuals over that of each axis' residuals."""
    out = current.copy()
    for k in range(res_d.shape[1]):
        d = res_d[np.isfinite(res_d[:, k]), k]
        if len(d) >= 3:
            out[k] = float(np.median(res_p) ** 2 / max(np.median(d) ** 2, 1e-12))
    return out


def _candidates(p_base, p_cam, candidates, weights, context: str) -> tuple[np.ndarray, np.ndarray]:
    """The frames allowed in the fit (finite, flagged in, positive weight) and their weights ``w``."""
    n = len(p_base)
    cand = np.isfinite(p_base).all(1) & np.isfinite(p_cam).all(1)
    if candidates is not None:
        cand &= np.asarray(candidates, dtype=bool)
    w = np.ones(n) if weights is None else np.nan_to_num(np.asarray(weights, dtype=np.float64))
    cand &= w > 0
    if cand.sum() < 3:
        raise DataError(f"{context}: {int(cand.sum())} usable frames, need at least 3 for a rigid fit")
    return cand, w


def _point_residuals(T: np.ndarray, p_base, p_cam, cand: np.ndarray) -> np.ndarray:
    """``[N]`` distance of each candidate's mapped reported origin to its estimated one (NaN elsewhere)."""
    res = np.full(len(p_base), np.nan)
    res[cand] = np.linalg.norm(p_base[cand] @ T[:3, :3].T + T[:3, 3] - p_cam[cand], axis=1)
    return res


def inlier_rule(res: np.ndarray, inl: np.ndarray, cand: np.ndarray, mad_k: float) -> tuple[np.ndarray, float]:
    """The next inlier set of the robust fit and its threshold, from the per-frame residuals ``res``
    (``[N]``), the current inliers ``inl`` and the candidates ``cand`` (``[N]`` bool): the candidates within
    ``median + mad_k · 1.4826 · MAD`` of the inliers' residuals, and at least the best half of them."""
    r_in = res[inl]
    med = np.median(r_in)
    mad = np.median(np.abs(r_in - med))
    thr = med + mad_k * 1.4826 * max(mad, 1e-9)
    new = cand & (res <= thr)
    floor = max(3, (int(cand.sum()) + 1) // 2)
    if new.sum() < floor:
        keep = np.argsort(np.where(cand, res, np.inf))[:floor]
        new = np.zeros(len(res), bool)
        new[keep] = True
        thr = float(res[keep].max())
    return new, float(thr)


def _summary(T, res, inl, w, thr, it, p_base, lam, axes: FrameAxes | None) -> HandEyeFit:
    """The :class:`HandEyeFit` of a final transform: RMS, spread of the inliers, per-axis RMS angles."""
    rms = float(np.sqrt(np.average(res[inl] ** 2, weights=w[inl])))
    centred = p_base[inl] - p_base[inl].mean(0)
    spread = np.linalg.svd(centred, compute_uv=False) / np.sqrt(max(int(inl.sum()) - 1, 1))
    axis_rms: tuple[float, ...] = ()
    if axes is not None:
        r_d = _axis_residuals(T, axes)[inl]
        axis_rms = tuple(float(v) for v in np.degrees(np.sqrt(np.nanmean(r_d ** 2, axis=0))))
    return HandEyeFit(T, res, inl, rms, float(thr), it, spread, tuple(float(v) for v in lam), axis_rms)


def _robust_fit(p_base, p_cam, cand, w, mad_k: float, max_iters: int, axes: FrameAxes | None) -> HandEyeFit:
    """The iterated outlier rule of the module docstring over the candidate frames, with or without axes."""
    inl = cand.copy()
    # with axes, the first fit weighs a direction's radian as a micrometre: enough to fix a degenerate set
    thr = np.inf
    lam = np.zeros(0) if axes is None else np.full(axes.base.shape[1], LAMBDA_START)

    def fit(sel: np.ndarray) -> np.ndarray:
        if axes is None:
            return _fit_points(p_base[sel], p_cam[sel], w[sel])
        return _fit_axes(p_base[sel], p_cam[sel], w[sel], axes.base[sel], axes.cam[sel], lam)

    it = 0
    for it in range(1, max_iters + 1):
        T = fit(inl)
        res = _point_residuals(T, p_base, p_cam, cand)
        lam_new = lam if axes is None else _axis_weights(res[inl], _axis_residuals(T, axes)[inl], lam)
        new, thr = inlier_rule(res, inl, cand, mad_k)
        if np.array_equal(new, inl) and np.all(np.abs(lam_new - lam) <= 1e-3 * np.maximum(lam, 1e-12)):
            break
        inl, lam = new, lam_new
    T = fit(inl)
    res = _point_residuals(T, p_base, p_cam, cand)
    return _summary(T, res, inl, w, thr, it, p_base, lam, axes)


def fit_hand_eye(p_base: np.ndarray, p_cam: np.ndarray, candidates: np.ndarray | None = None,
                 weights: np.ndarray | None = None, mad_k: float = 3.0, max_iters: int = 20,
                 context: str = "hand-eye", axes: FrameAxes | None = None) -> HandEyeFit:
    """Robust weighted rigid fit ``p_cam ≈ T_cam_base · p_base``.

    Args:
        p_base: ``[N, 3]`` reported end-effector origins (m); ``p_cam``: ``[N, 3]`` estimated ones.
        candidates: ``[N]`` bool, frames allowed in the fit (default: all finite ones).
        weights: ``[N]`` non-negative weights w_n (default 1).
        mad_k: the k of the residual rule ``median + k · 1.4826 · MAD``.
        axes: the frames' axes, fitted with the points where the points alone are not well posed (module
            docstring), or None. The result's ``axis_weights`` is empty when they were not used.
    """
    p_base = np.asarray(p_base, dtype=np.float64)
    p_cam = np.asarray(p_cam, dtype=np.float64)
    cand, w = _candidates(p_base, p_cam, candidates, weights, context)
    if axes is None:
        return _robust_fit(p_base, p_cam, cand, w, mad_k, max_iters, None)
    try:
        points = _robust_fit(p_base, p_cam, cand, w, mad_k, max_iters, None)
    except SurgcalibError:  # collinear or coincident points: only the axes can fix the rotation
        points = None
    if points is not None and points.well_posed:
        return points
    return _robust_fit(p_base, p_cam, cand, w, mad_k, max_iters, axes)
