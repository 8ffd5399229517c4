"""A constant correction of the reported insertion q3, estimated only where the data identify it.

A constant insertion error is not rigid (a spherical warp about the RCM): a rigid hand-eye fit alone
leaves it in the poses it predicts. :func:`fit_insertion` fits ``T`` and a correction ``d`` with
``p_cam ≈ T · (p_base + d · u)`` (``u``: :func:`insertion_directions`). A free ``d`` also absorbs
errors it does not model: a gain error of the q1/q2 readings moves every pivot sideways in proportion
to its distance from the RCM, which is, to first order, what a change of insertion does. So ``d`` is
accepted only when the data identify it:

- cross-validation over blocks of consecutive frames: ``T`` and ``d`` fitted on the other blocks must
  lower the held-out squared residuals of the rigid fit by more than twice the standard error of that
  mean decrease;
- with the confounders (:func:`confounder_directions`: the displacements of a q1 or q2 gain error)
  fitted beside it, ``d`` must lie at least ``MIN_Z`` of its standard deviations from 0 (from the
  Jacobian of the fit, residual variance from the fit itself: its 95 % interval, ±1.96 σ, is then at
  most 2/3 of ``|d|``), and that interval must contain the estimate made without them.

Otherwise ``d`` is 0 and the rigid fit is returned; :class:`InsertionEstimate` holds the evidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares, minimize_scalar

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
MIN_Z = 3.0
"""``d``, fitted beside the confounders, must be at least this many of its standard deviations from 0."""


@dataclass
class InsertionEstimate:
    """The insertion correction and the evidence for it.

    Attributes:
        offset_m: the correction added to the reported q3 (m); 0 unless ``accepted``.
        accepted: the tests identified it.
        reason: why it was accepted or not, in words.
        estimate_m: the fitted ``d`` before the tests (m; 0 when it could not be fitted).
        joint_estimate_m: ``d`` fitted with the confounders beside it (m); ``ci_m``: its 95 % interval.
        cv_gain_m2: mean held-out decrease of the squared residual (m²) with ``d`` against the rigid fit;
            ``cv_se_m2``: its standard error.
        n_frames: inlier frames of the rigid fit the tests used.
    """

    offset_m: float = 0.0
    accepted: bool = False
    reason: str = "not estimated"
    estimate_m: float = 0.0
    joint_estimate_m: float = np.nan
    ci_m: tuple[float, float] = (np.nan, np.nan)
    cv_gain_m2: float = np.nan
    cv_se_m2: float = np.nan
    n_frames: int = 0


def _shifted(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None, joint: int,
             delta: float) -> tuple[np.ndarray, np.ndarray]:
    """``(cp', joints')`` with ``delta`` added to joint ``joint`` (0-based), the reported RCM frame held fixed."""
    cp = np.asarray(cp, dtype=np.float64)
    joints = np.asarray(joints, dtype=np.float64).copy()
    if delta == 0:
        return cp, joints
    ok = valid_frames(cp, joints)
    out = cp.copy()
    if ok.any():
        j = None if jaw is None else np.asarray(jaw)[ok]
        q2 = joints[ok]
        q2[:, joint] += delta
        out[ok] = cp[ok] @ fk(psm, joints[ok], j)[0] @ np.linalg.inv(fk(psm, q2, j)[0])
        joints[ok] = q2
    return out, joints


def corrected_kinematics(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None,
                         dq3: float) -> tuple[np.ndarray, np.ndarray]:
    """``(cp', joints')`` with ``dq3`` (m) added to the insertion q3, the reported RCM frame held fixed."""
    return _shifted(psm, cp, joints, jaw, 2, dq3)


def _direction(psm, cp, joints, jaw, joint: int, h: float) -> np.ndarray:
    cp = np.asarray(cp, dtype=np.float64)
    joints = np.asarray(joints, dtype=np.float64)
    out = (_shifted(psm, cp, joints, jaw, joint, h)[0][:, :3, 3] - cp[:, :3, 3]) / h
    out[~valid_frames(cp, joints)] = np.nan
    return out


def insertion_directions(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None = None,
                         h: float = 1e-3) -> np.ndarray:
    """``[N, 3]`` derivative of the reported jaw-pivot position (arm's reported frame) w.r.t. q3.

    The reported RCM frame ``cp_n · T_tip_rcm(q_n)`` is held fixed and q3 moved by ``h``: a unit
    vector along the shaft (the insertion axis), NaN where the kinematics are not finite.
    """
    return _direction(psm, cp, joints, jaw, 2, h)


def confounder_directions(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None = None,
                          h: float = 1e-4) -> np.ndarray:
    """``[N, 2, 3]`` displacement of the reported jaw pivots per unit gain error of the q1 and q2 readings
    (``q_j · ∂p/∂q_j``, the RCM frame held fixed); a constant offset of q1 or q2 is nearly rigid and needs none."""
    joints = np.asarray(joints, dtype=np.float64)
    return np.stack([joints[:, j, None] * _direction(psm, cp, joints, jaw, j, h) for j in (0, 1)], axis=1)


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


def _profile_fit(p: np.ndarray, D: np.ndarray, c: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x`` minimising ``Σ‖T(p + Σ_k x_k D_k) − c‖²`` over ``x`` and the rigid ``T`` (Kabsch inside), and
    the standard deviations of ``x`` (residual variance from the fit, Jacobian of the profiled residuals).

    Args:
        D: ``[N, K, 3]`` displacement per unit of each parameter.
    """
    def resid(x):
        q = p + np.einsum("k,nkj->nj", x, D)
        T = np.asarray(kabsch_umeyama(q, c).T)
        return (q @ T[:3, :3].T + T[:3, 3] - c).ravel()

    sol = least_squares(resid, x0, x_scale=1e-3, diff_step=1e-4)
    dof = max(sol.fun.size - 6 - len(x0), 1)
    cov = np.linalg.pinv(sol.jac.T @ sol.jac) * (sol.fun ** 2).sum() / dof
    return sol.x, np.sqrt(np.clip(np.diag(cov), 0, None))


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


def _identify(p, u, W, c, sigma, prior_mm) -> InsertionEstimate:
    """The tests of the module docstring on the inlier frames ``p, u, W, c`` (time order)."""
    n = len(p)
    if n < MIN_FRAMES:
        return InsertionEstimate(reason=f"{n} inlier frames, need {MIN_FRAMES}", n_frames=n)
    d = _fit_d(p, u, c, sigma, prior_mm)
    if d is None:
        return InsertionEstimate(reason=f"no minimum within ±{MAX_MM:g} mm", n_frames=n)
    scale = np.sqrt((W ** 2).sum(-1).mean(0))  # [K] the confounders in metres of displacement
    D = np.concatenate([u[:, None], W / np.where(scale > 0, scale, 1.0)[None, :, None]], axis=1)
    x, sd = _profile_fit(p, D, c, np.r_[d, np.zeros(W.shape[1])])
    half = 1.96 * float(sd[0])
    gain, se = _cross_validate(p, u, c, sigma, prior_mm)
    ev = dict(estimate_m=d, joint_estimate_m=float(x[0]), ci_m=(x[0] - half, x[0] + half), cv_gain_m2=gain,
              cv_se_m2=se, n_frames=n)
    fails = []
    if not gain > 2 * se:
        fails.append("it does not lower the held-out residuals by more than 2 standard errors")
    if not abs(x[0]) >= MIN_Z * sd[0]:
        fails.append(f"with the q1/q2 gain errors fitted beside it, d = {x[0] * 1e3:+.2f} ± {half * 1e3:.2f} mm "
                     f"is {abs(x[0]) / sd[0]:.1f} < {MIN_Z:g} standard deviations from 0")
    elif not abs(d - x[0]) <= half:
        fails.append(f"its estimate {d * 1e3:+.2f} mm is outside {x[0] * 1e3:+.2f} ± {half * 1e3:.2f} mm, the "
                     "interval with the q1/q2 gain errors fitted beside it")
    if fails:
        return InsertionEstimate(reason="not identified: " + "; ".join(fails), **ev)
    return InsertionEstimate(offset_m=d, accepted=True, reason=f"identified: {d * 1e3:+.2f} mm, 95 % interval "
                             f"±{half * 1e3:.2f} mm, held-out gain {gain / se:.1f} standard errors", **ev)


def fit_insertion(p_base: np.ndarray, u: np.ndarray, p_cam: np.ndarray, confounders: np.ndarray | None = None,
                  candidates: np.ndarray | None = None, mad_k: float = 3.0, prior_mm: float = 10.0,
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
        confounders: ``[N, K, 3]`` displacements of errors that ``d`` must not absorb
            (:func:`confounder_directions`); None: none.
        candidates, mad_k, context: as :func:`~surgcalib.calib.handeye.fit_hand_eye`.
    """
    p_base = np.asarray(p_base, dtype=np.float64)
    u = np.nan_to_num(np.asarray(u, dtype=np.float64))
    p_cam = np.asarray(p_cam, dtype=np.float64)
    fit0 = fit_hand_eye(p_base, p_cam, candidates=candidates, mad_k=mad_k, context=context)
    inl = fit0.inliers
    sigma = max(POINT_MM * 1e-3, fit0.rms)
    W = np.zeros((len(p_base), 0, 3)) if confounders is None else np.nan_to_num(np.asarray(confounders, float))
    est = _identify(p_base[inl], u[inl], W[inl], p_cam[inl], sigma, prior_mm)
    if not est.accepted:
        return fit0, est
    d = est.offset_m
    return fit_hand_eye(p_base + d * u, p_cam, candidates=candidates, mad_k=mad_k, context=context), est
