"""A constant correction of the reported insertion q3, estimated only where the data identify it.

A constant insertion error is not rigid (a spherical warp about the RCM): a rigid hand-eye fit alone
leaves it in the poses it predicts. :func:`fit_insertion` fits ``T`` and a correction ``d`` with
``p_cam ≈ T · (p_base + d · u)`` (``u``: :func:`insertion_directions`). A free ``d`` also absorbs
part of any error it does not model (joint offsets of q1/q2, a depth bias of the per-frame poses), so
it is accepted only when two relative, statistical tests agree that the data identify it:

- cross-validation over blocks of consecutive frames: ``T`` and ``d`` fitted on the other blocks must
  lower the held-out squared residuals of the rigid fit by more than twice the standard error of that
  mean improvement;
- the 95 % interval of ``d`` from the curvature of the cost (residual variance from the fit itself)
  must be narrow: its half-width at most half of ``|d|`` (so it excludes 0);
- the estimates of the blocks fitted on their own must agree with one constant ``d`` (a chi-square
  test of their spread against their own standard errors): an error that ``d`` only partly absorbs
  gives different values in different parts of the workspace.

Otherwise ``d`` is 0 and the rigid fit is returned; :class:`InsertionEstimate` holds the evidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats
from scipy.optimize import minimize_scalar

from surgcalib.calib.handeye import HandEyeFit, fit_hand_eye
from surgcalib.calib.reported import fk, valid_frames
from surgcalib.geometry.registration import kabsch_umeyama

FOLDS = 5
"""Blocks of consecutive inlier frames of the cross-validation and of the consistency test."""
MIN_FRAMES = 10
"""Fewer inlier frames than this: no correction."""
MAX_MM = 30.0
"""Bound of the search for ``d`` (mm); a minimum at the bound is not a determined one."""
POINT_MM = 1.0
"""Floor of the point noise (mm) that scales the prior of ``d`` against the residuals."""
_CONSISTENCY_P = 0.01
"""The block estimates disagree when the chi-square test of their spread has p below this."""


@dataclass
class InsertionEstimate:
    """The insertion correction and the evidence for it.

    Attributes:
        offset_m: the correction added to the reported q3 (m); 0 unless ``accepted``.
        accepted: the tests identified it.
        reason: why it was accepted or not, in words.
        estimate_m: the fitted ``d`` before the tests (m; 0 when it could not be fitted).
        ci_m: ``(lo, hi)`` 95 % interval of ``d`` from the curvature of the cost (m).
        cv_gain_m2: mean held-out decrease of the squared residual (m²) with ``d`` against the rigid fit;
            ``cv_se_m2``: its standard error.
        fold_m: ``[FOLDS]`` the estimate of each block on its own (m); ``consistency_p``: the p-value of
            their agreement with one constant.
        n_frames: inlier frames of the rigid fit the tests used.
    """

    offset_m: float = 0.0
    accepted: bool = False
    reason: str = "not estimated"
    estimate_m: float = 0.0
    ci_m: tuple[float, float] = (np.nan, np.nan)
    cv_gain_m2: float = np.nan
    cv_se_m2: float = np.nan
    fold_m: tuple[float, ...] = ()
    consistency_p: float = np.nan
    n_frames: int = 0


def corrected_kinematics(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None,
                         dq3: float) -> tuple[np.ndarray, np.ndarray]:
    """``(cp', joints')`` with ``dq3`` (m) added to the insertion q3, the reported RCM frame held fixed."""
    cp = np.asarray(cp, dtype=np.float64)
    joints = np.asarray(joints, dtype=np.float64).copy()
    if dq3 == 0:
        return cp, joints
    ok = valid_frames(cp, joints)
    out = cp.copy()
    if ok.any():
        j = None if jaw is None else np.asarray(jaw)[ok]
        q2 = joints[ok]
        q2[:, 2] += dq3
        out[ok] = cp[ok] @ fk(psm, joints[ok], j)[0] @ np.linalg.inv(fk(psm, q2, j)[0])
        joints[ok] = q2
    return out, joints


def insertion_directions(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None = None,
                         h: float = 1e-3) -> np.ndarray:
    """``[N, 3]`` derivative of the reported jaw-pivot position (arm's reported frame) w.r.t. q3.

    The reported RCM frame ``cp_n · T_tip_rcm(q_n)`` is held fixed and q3 moved by ``h``: a unit
    vector along the shaft (the insertion axis), NaN where the kinematics are not finite.
    """
    cp = np.asarray(cp, dtype=np.float64)
    joints = np.asarray(joints, dtype=np.float64)
    cp_h, _ = corrected_kinematics(psm, cp, joints, jaw, h)
    out = (cp_h[:, :3, 3] - cp[:, :3, 3]) / h
    out[~valid_frames(cp, joints)] = np.nan
    return out


def _residuals(p: np.ndarray, u: np.ndarray, c: np.ndarray, d: float) -> np.ndarray:
    return np.asarray(kabsch_umeyama(p + d * u, c).residuals)


def _fit_d(p: np.ndarray, u: np.ndarray, c: np.ndarray, sigma: float, prior_mm: float) -> float | None:
    """``d`` minimising ``Σ‖T(p + d u) − c‖² / σ² + d² / prior²`` (None: the minimum is at the bound)."""
    def cost(d: float) -> float:
        return float((_residuals(p, u, c, d) ** 2).sum() / sigma ** 2 + d ** 2 / (prior_mm * 1e-3) ** 2)

    res = minimize_scalar(cost, bounds=(-MAX_MM * 1e-3, MAX_MM * 1e-3), method="bounded",
                          options={"xatol": 1e-6})
    d = float(res.x)
    return None if abs(d) > 0.98 * MAX_MM * 1e-3 else d


def _curvature_sd(p: np.ndarray, u: np.ndarray, c: np.ndarray, d: float, h: float = 1e-4) -> float:
    """Standard deviation of ``d`` from the curvature of ``Σ r²`` at ``d`` (variance from the residuals)."""
    f = lambda x: float((_residuals(p, u, c, x) ** 2).sum())  # noqa: E731
    curv = (f(d + h) - 2 * f(d) + f(d - h)) / h ** 2
    var_r = f(d) / max(3 * len(p) - 7, 1)
    return float(np.sqrt(2 * var_r / curv)) if curv > 0 else np.inf


def _blocks(n: int) -> list[np.ndarray]:
    return [b for b in np.array_split(np.arange(n), FOLDS) if len(b)]


def _held_out_r2(p, u, c, train, test, d: float) -> np.ndarray:
    """Squared residuals on ``test`` of ``T`` fitted on ``train``, both with the correction ``d``."""
    T = np.asarray(kabsch_umeyama(p[train] + d * u[train], c[train]).T)
    return (((p[test] + d * u[test]) @ T[:3, :3].T + T[:3, 3] - c[test]) ** 2).sum(1)


def _cross_validate(p, u, c, sigma, prior_mm) -> tuple[float, float]:
    """Mean and standard error of the held-out decrease of ``‖r‖²`` with ``d`` against the rigid fit."""
    gain = []
    for test in _blocks(len(p)):
        train = np.setdiff1d(np.arange(len(p)), test)
        d = _fit_d(p[train], u[train], c[train], sigma, prior_mm) or 0.0
        gain.append(_held_out_r2(p, u, c, train, test, 0.0) - _held_out_r2(p, u, c, train, test, d))
    g = np.concatenate(gain)
    return float(g.mean()), float(g.std(ddof=1) / np.sqrt(len(g)))


def _consistency(p, u, c) -> tuple[tuple[float, ...], float]:
    """Each block's own ``d`` (no prior) and the p-value of their agreement with one constant."""
    est, var = [], []
    for b in _blocks(len(p)):
        d = _fit_d(p[b], u[b], c[b], 1.0, 1e6)
        sd = np.inf if d is None or len(b) < 4 else _curvature_sd(p[b], u[b], c[b], d)
        if np.isfinite(sd) and sd > 0:
            est.append(d)
            var.append(sd ** 2)
    if len(est) < 2:
        return tuple(est), np.nan
    est_a, w = np.asarray(est), 1.0 / np.asarray(var)
    mean = float((w * est_a).sum() / w.sum())
    chi2 = float((w * (est_a - mean) ** 2).sum())
    return tuple(est), float(stats.chi2.sf(chi2, len(est) - 1))


def _identify(p, u, c, sigma, prior_mm) -> InsertionEstimate:
    """The tests of the module docstring on the inlier frames ``p, u, c`` (time order)."""
    n = len(p)
    if n < MIN_FRAMES:
        return InsertionEstimate(reason=f"{n} inlier frames, need {MIN_FRAMES}", n_frames=n)
    d = _fit_d(p, u, c, sigma, prior_mm)
    if d is None:
        return InsertionEstimate(reason=f"no minimum within ±{MAX_MM:g} mm", n_frames=n)
    half = 1.96 * _curvature_sd(p, u, c, d)
    gain, se = _cross_validate(p, u, c, sigma, prior_mm)
    folds, p_cons = _consistency(p, u, c)
    ev = dict(estimate_m=d, ci_m=(d - half, d + half), cv_gain_m2=gain, cv_se_m2=se, fold_m=folds,
              consistency_p=p_cons, n_frames=n)
    fails = []
    if not gain > 2 * se:
        fails.append("it does not lower the held-out residuals by more than 2 standard errors")
    if not half <= 0.5 * abs(d):
        fails.append(f"its 95 % interval ±{half * 1e3:.2f} mm is wide against |d| = {abs(d) * 1e3:.2f} mm")
    if not p_cons >= _CONSISTENCY_P:
        fails.append(f"the blocks' estimates {[round(v * 1e3, 2) for v in folds]} mm disagree "
                     f"(p = {p_cons:.2g})")
    if fails:
        return InsertionEstimate(reason="not identified: " + "; ".join(fails), **ev)
    return InsertionEstimate(offset_m=d, accepted=True, reason=f"identified: {d * 1e3:+.2f} mm, 95 % interval "
                             f"±{half * 1e3:.2f} mm, held-out gain {gain / se:.1f} standard errors", **ev)


def fit_insertion(p_base: np.ndarray, u: np.ndarray, p_cam: np.ndarray, candidates: np.ndarray | None = None,
                  mad_k: float = 3.0, prior_mm: float = 10.0,
                  context: str = "hand-eye") -> tuple[HandEyeFit, InsertionEstimate]:
    """Rigid ``T`` and, where identified, a constant insertion correction ``d``: ``p_cam ≈ T · (p_base + d · u)``.

    ``d`` minimises the Kabsch cost of the corrected points over the inliers of the robust rigid fit,
    ``Σ‖T(p + d u) − c‖² / σ² + d² / prior_mm²`` with ``σ = max(POINT_MM, RMS of the rigid fit)``; the
    tests of the module docstring decide whether it is used. The returned fit is the robust
    :func:`~surgcalib.calib.handeye.fit_hand_eye` of the corrected points (of the reported ones when
    ``d`` is not accepted).

    Args:
        p_base: ``[N, 3]`` reported jaw pivots; ``u``: ``[N, 3]`` their derivative w.r.t. q3
            (:func:`insertion_directions`); ``p_cam``: ``[N, 3]`` estimated pivots in the camera (m).
        candidates, mad_k, context: as :func:`~surgcalib.calib.handeye.fit_hand_eye`.
    """
    p_base = np.asarray(p_base, dtype=np.float64)
    u = np.nan_to_num(np.asarray(u, dtype=np.float64))
    p_cam = np.asarray(p_cam, dtype=np.float64)
    fit0 = fit_hand_eye(p_base, p_cam, candidates=candidates, mad_k=mad_k, context=context)
    inl = fit0.inliers
    sigma = max(POINT_MM * 1e-3, fit0.rms)
    est = _identify(p_base[inl], u[inl], p_cam[inl], sigma, prior_mm)
    if not est.accepted:
        return fit0, est
    d = est.offset_m
    return fit_hand_eye(p_base + d * u, p_cam, candidates=candidates, mad_k=mad_k, context=context), est
