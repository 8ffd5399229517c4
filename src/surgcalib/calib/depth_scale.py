"""A depth scale common to all frames, measured against the metric kinematics, applied where identified.

An instrument imaged at depth ``z`` looks exactly like the same instrument scaled by ``s`` at depth
``s z``: perspective cannot tell size from distance. So where the instrument model's dimensions differ
from the real instrument's (a slimmer wrist, longer jaws, other masks), the poses fitted to the images
are pushed along their viewing rays by a factor common to all frames, ``p_cam ≈ λ · p_true``. The reported
kinematics are metric, so with the rotation ``R`` of the rigid fit held, ``p_cam ≈ λ (R p_base + t)``
measures ``λ`` from the pivots' motion. A gain error of the q1/q2 readings and an insertion offset can move
the pivots the same way, so their displacements are fitted beside ``λ`` and its interval includes what they
leave undetermined. It is not estimated on a fit that is not well posed (:attr:`HandEyeFit.well_posed`:
5 mm of motion along every axis): with less, the kinematics' pose-dependent errors (about 1 mm at the tip)
are as large as the motion.

``λ`` is used only where the data identify it, by the same three kinds of test as the insertion correction
(:mod:`surgcalib.calib.insertion`): its block-bootstrap interval puts it at least 3 standard deviations from
1, and it lowers the held-out residuals of a K-fold cross-validation by more than two standard
errors. Then ``T_cam_base`` is the robust rigid fit of the reported pivots onto ``p_cam / λ``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surgcalib.calib.handeye import FrameAxes, HandEyeFit, fit_hand_eye

#: Cross-validation folds and bootstrap blocks (contiguous: neighbouring frames are correlated).
FOLDS = 5
BLOCKS = 10
#: Bootstrap resamples of the interval.
RESAMPLES = 200
#: Standard deviations by which λ must differ from 1 (as the insertion correction's ``d`` from 0).
SIGMAS = 3.0
#: Fewest inlier frames on which a scale is estimated.
MIN_FRAMES = 15


@dataclass
class DepthScale:
    """The depth scale and the evidence for it.

    Attributes:
        scale: ``λ`` applied (1 unless ``accepted``): the estimated pivots are ``λ`` times too far.
        accepted: the tests identified it; ``reason``: why or why not, in words.
        estimate: ``λ`` of the similarity fit on the rigid fit's inliers (before the tests).
        ci: 95 % block-bootstrap interval of ``λ``.
        cv_gain_mm2, cv_se_mm2: mean held-out decrease of the squared residual with ``λ`` and its standard error.
        n_frames: inlier frames of the rigid fit the tests used.
    """

    scale: float = 1.0
    accepted: bool = False
    reason: str = "not estimated"
    estimate: float = 1.0
    ci: tuple[float, float] = (np.nan, np.nan)
    cv_gain_mm2: float = np.nan
    cv_se_mm2: float = np.nan
    n_frames: int = 0

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {"scale": self.scale, "accepted": self.accepted, "reason": self.reason, "estimate": self.estimate,
                "ci": list(self.ci), "cv_gain_mm2": self.cv_gain_mm2, "cv_se_mm2": self.cv_se_mm2,
                "frames": self.n_frames}


def _design(q: np.ndarray, v: np.ndarray | None, scaled: bool) -> np.ndarray:
    """Rows ``[3n, k]`` of ``c = λ q + Σ_j a_j v_j + b``: the scale column (if ``scaled``), one column per
    confounder direction ``v [n, K, 3]`` (camera frame), and the translation."""
    n = len(q)
    cols = [q.reshape(-1, 1)] if scaled else []
    if v is not None:
        cols += [v[:, k].reshape(-1, 1) for k in range(v.shape[1])]
    cols.append(np.tile(np.eye(3), (n, 1)))
    return np.concatenate(cols, axis=1)


def _solve(q: np.ndarray, c: np.ndarray, v: np.ndarray | None, scaled: bool) -> np.ndarray:
    """Least-squares coefficients of :func:`_design` (the first one is λ when ``scaled``)."""
    A = _design(q, v, scaled)
    rhs = (c - (0.0 if scaled else q)).reshape(-1)
    return np.linalg.lstsq(A, rhs, rcond=None)[0]


def _predict(q: np.ndarray, v: np.ndarray | None, x: np.ndarray, scaled: bool) -> np.ndarray:
    return (_design(q, v, scaled) @ x).reshape(-1, 3) + (0.0 if scaled else q)


def scale_with_rotation(q: np.ndarray, c: np.ndarray, v: np.ndarray | None = None) -> float:
    """``λ`` of ``c ≈ λ q + Σ_j a_j v_j + b`` for rotated reported pivots ``q = R p`` (R held fixed), with the
    displacements ``v`` of the kinematic errors that can mimic a scale fitted beside it."""
    return float(_solve(q, c, v, True)[0])


def _held_out_gain(q: np.ndarray, c: np.ndarray, v: np.ndarray | None) -> tuple[float, float]:
    """Held-out decrease (mm²) of ``‖c − prediction‖²`` with the scale against the same model without it."""
    gain = []
    for test in np.array_split(np.arange(len(q)), FOLDS):
        train = np.setdiff1d(np.arange(len(q)), test)
        vt, vs = (None, None) if v is None else (v[train], v[test])
        e0 = ((_predict(q[test], vs, _solve(q[train], c[train], vt, False), False) - c[test]) ** 2).sum(1)
        e1 = ((_predict(q[test], vs, _solve(q[train], c[train], vt, True), True) - c[test]) ** 2).sum(1)
        gain.append((e0 - e1) * 1e6)
    g = np.concatenate(gain)
    return float(g.mean()), float(g.std(ddof=1) / np.sqrt(len(g)))


def _bootstrap(q: np.ndarray, c: np.ndarray, v: np.ndarray | None, rng: np.random.Generator) -> tuple[float, float]:
    blocks = [b for b in np.array_split(np.arange(len(q)), BLOCKS) if len(b)]
    lams = []
    for _ in range(RESAMPLES):
        idx = np.concatenate([blocks[i] for i in rng.integers(0, len(blocks), len(blocks))])
        lams.append(scale_with_rotation(q[idx], c[idx], None if v is None else v[idx]))
    lo, hi = np.percentile(lams, [2.5, 97.5])
    return float(lo), float(hi)


def identify_scale(p: np.ndarray, c: np.ndarray, R: np.ndarray, seed: int = 0,
                   confounders: np.ndarray | None = None) -> DepthScale:
    """The tests of the module docstring on inlier pivots ``p`` (reported, m) and ``c`` (camera, m), in time
    order, with the rotation ``R`` of the rigid fit held fixed (the scale needs motion along one axis only).

    ``confounders`` ``[n, K, 3]`` (reported frame): displacements of the pivots per unit of a kinematic error
    that can look like a scale (a gain error of the q1/q2 readings, an insertion offset); they are fitted
    beside ``λ``, so ``λ`` is identified only as far as the data tell it from them.
    """
    n = len(p)
    if n < MIN_FRAMES:
        return DepthScale(reason=f"{n} inlier frames, need {MIN_FRAMES}", n_frames=n)
    q = p @ R.T
    v = None if confounders is None else confounders @ R.T
    lam = scale_with_rotation(q, c, v)
    lo, hi = _bootstrap(q, c, v, np.random.default_rng(seed))
    gain, se = _held_out_gain(q, c, v)
    ev = dict(estimate=lam, ci=(lo, hi), cv_gain_mm2=gain, cv_se_mm2=se, n_frames=n)
    fails = []
    if lo <= 1.0 <= hi:
        fails.append(f"its 95 % interval [{lo:.4f}, {hi:.4f}] contains 1")
    elif not (hi - lo) / 2 <= (1.96 / SIGMAS) * abs(lam - 1.0):
        fails.append(f"|λ - 1| = {abs(lam - 1):.4f} is less than {SIGMAS:g} standard deviations "
                     f"(95 % interval [{lo:.4f}, {hi:.4f}])")
    if not gain > 2 * se:
        fails.append("it does not lower the held-out residuals by more than 2 standard errors")
    if fails:
        return DepthScale(reason="not identified: " + "; ".join(fails), **ev)
    return DepthScale(scale=lam, accepted=True, reason=f"identified: λ = {lam:.4f} (95 % [{lo:.4f}, {hi:.4f}]), "
                      f"held-out gain {gain / se:.1f} standard errors", **ev)


def fit_with_depth_scale(p_base: np.ndarray, p_cam: np.ndarray, candidates: np.ndarray | None = None,
                         weights: np.ndarray | None = None, mad_k: float = 3.0, seed: int = 0,
                         context: str = "hand-eye", axes: FrameAxes | None = None,
                         confounders: np.ndarray | None = None) -> tuple[HandEyeFit, DepthScale]:
    """The robust rigid fit, and where a common depth scale is identified, the fit of ``p_cam / λ``.

    The tests run on the inliers of the rigid fit (``p_cam`` rows NaN where a frame has no estimate);
    ``axes`` go to both fits (a depth scale moves points along their rays, not the axes); ``confounders``
    ``[N, K, 3]`` as :func:`identify_scale`.
    """
    fit0 = fit_hand_eye(p_base, p_cam, candidates=candidates, weights=weights, mad_k=mad_k, context=context,
                        axes=axes)
    inl = fit0.inliers
    if not fit0.well_posed:
        return fit0, DepthScale(reason="not estimated: the pivots span "
                                f"{', '.join(f'{v * 1e3:.1f}' for v in fit0.spread)} mm along their principal "
                                "axes; below 5 mm on one the kinematics' own non-rigid error is as large as "
                                "the motion that would show a scale", n_frames=int(inl.sum()))
    est = identify_scale(p_base[inl], p_cam[inl], fit0.T_cam_base[:3, :3], seed,
                         None if confounders is None else np.nan_to_num(confounders[inl]))
    if not est.accepted:
        return fit0, est
    fit = fit_hand_eye(p_base, p_cam / est.scale, candidates=candidates, weights=weights, mad_k=mad_k,
                       context=context, axes=axes)
    return fit, est
