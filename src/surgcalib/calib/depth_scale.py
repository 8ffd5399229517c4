"""A depth scale common to all frames, measured against the metric kinematics, applied where identified.

An instrument imaged at depth ``z`` looks exactly like the same instrument scaled by ``s`` at depth
``s z``: perspective cannot tell size from distance. So where the instrument model's dimensions differ
from the real instrument's (a slimmer wrist, longer jaws, other masks), the poses fitted to the images
are pushed along their viewing rays by a factor common to all frames, ``p_cam ≈ λ · p_true``. The reported
kinematics are metric, so with the rotation ``R`` of the rigid fit held, ``p_cam ≈ λ (R p_base + t)`` measures
``λ`` from the motion along any one axis (a clip that moves along a line suffices).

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


def scale_with_rotation(q: np.ndarray, c: np.ndarray) -> tuple[float, np.ndarray]:
    """``(λ, t)`` minimising ``Σ‖c − λ (q + t)‖²`` for rotated reported pivots ``q = R p`` (R held fixed)."""
    qm, cm = q.mean(0), c.mean(0)
    lam = float(((c - cm) * (q - qm)).sum() / max(((q - qm) ** 2).sum(), 1e-18))
    return lam, cm / lam - qm


def _held_out_gain(q: np.ndarray, c: np.ndarray) -> tuple[float, float]:
    """Held-out decrease (mm²) of ``‖c − prediction‖²`` with the scale against the rigid prediction."""
    gain = []
    for test in np.array_split(np.arange(len(q)), FOLDS):
        train = np.setdiff1d(np.arange(len(q)), test)
        t0 = c[train].mean(0) - q[train].mean(0)
        lam, t = scale_with_rotation(q[train], c[train])
        e0 = ((q[test] + t0 - c[test]) ** 2).sum(1)
        e1 = ((lam * (q[test] + t) - c[test]) ** 2).sum(1)
        gain.append((e0 - e1) * 1e6)
    g = np.concatenate(gain)
    return float(g.mean()), float(g.std(ddof=1) / np.sqrt(len(g)))


def _bootstrap(q: np.ndarray, c: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    blocks = [b for b in np.array_split(np.arange(len(q)), BLOCKS) if len(b)]
    lams = []
    for _ in range(RESAMPLES):
        idx = np.concatenate([blocks[i] for i in rng.integers(0, len(blocks), len(blocks))])
        lams.append(scale_with_rotation(q[idx], c[idx])[0])
    lo, hi = np.percentile(lams, [2.5, 97.5])
    return float(lo), float(hi)


def identify_scale(p: np.ndarray, c: np.ndarray, R: np.ndarray, seed: int = 0) -> DepthScale:
    """The tests of the module docstring on inlier pivots ``p`` (reported, m) and ``c`` (camera, m), in time
    order, with the rotation ``R`` of the rigid fit held fixed (the scale needs motion along one axis only)."""
    n = len(p)
    if n < MIN_FRAMES:
        return DepthScale(reason=f"{n} inlier frames, need {MIN_FRAMES}", n_frames=n)
    q = p @ R.T
    lam = scale_with_rotation(q, c)[0]
    lo, hi = _bootstrap(q, c, np.random.default_rng(seed))
    gain, se = _held_out_gain(q, c)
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
                         context: str = "hand-eye", axes: FrameAxes | None = None) -> tuple[HandEyeFit, DepthScale]:
    """The robust rigid fit, and where a common depth scale is identified, the fit of ``p_cam / λ``.

    The tests run on the inliers of the rigid fit (``p_cam`` rows NaN where a frame has no estimate);
    ``axes`` go to both fits (a depth scale moves points along their rays, not the axes).
    """
    fit0 = fit_hand_eye(p_base, p_cam, candidates=candidates, weights=weights, mad_k=mad_k, context=context,
                        axes=axes)
    inl = fit0.inliers
    est = identify_scale(p_base[inl], p_cam[inl], fit0.T_cam_base[:3, :3], seed)
    if not est.accepted:
        return fit0, est
    fit = fit_hand_eye(p_base, p_cam / est.scale, candidates=candidates, weights=weights, mad_k=mad_k,
                       context=context, axes=axes)
    return fit, est
