"""Which estimate to return: the method's own, or the keypoint-only one where it explains held-out frames better.

Render-and-compare can only help where the instrument model, the masks and the keypoints agree with the
images; on a recording where they do not, its poses can be worse than the keypoints alone. So the
pipeline scores the method's estimate of ``T_cam_base`` and the keypoint-only baseline on the same inputs
(per-frame EPnP + Kabsch) the same way, on frames they did not fit:

- K-fold cross-validation over the calibration frames: each candidate's hand-eye fit on the other folds
  predicts the held-out frames' keypoints from the reported kinematics alone (``T · FK(q)``);
- the score of a frame is its reprojection error against the labels or detections of the points that
  follow no labelling convention: the jaw pivot (id 3) and the two tips taken order-free (ids 4, 5);
- the method's own estimate is kept unless the other is better on the same frames by more than
  ``z`` standard errors of the paired difference (a decision rule without a tuned threshold).

The kinematic initialisation's own poses are not a candidate: they are fitted to the same keypoints through
the same kinematics as this score, which cannot see depth, so they would always look best on it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from surgcalib.calib.handeye import FrameAxes, fit_hand_eye

#: Keypoint indices (0-based within an arm's 1..7) scored on held-out frames: the pivot, then the tips.
PIVOT, TIPS = 2, (3, 4)


@dataclass
class Candidate:
    """One estimate: per-frame pivots (and shaft-frame axes ``[N, 3, 3]``) in the camera, and how the hand-eye
    fit treats them."""

    name: str
    p_cam: np.ndarray
    candidates: np.ndarray
    weights: np.ndarray | None = None
    axes_cam: np.ndarray | None = None

    def axes(self, axes_base: np.ndarray | None) -> FrameAxes | None:
        """The frame axes of the fit (None without both the reported and the estimated ones)."""
        return None if axes_base is None or self.axes_cam is None else FrameAxes(axes_base, self.axes_cam)


def keypoint_error(proj: np.ndarray, kp: np.ndarray) -> np.ndarray:
    """``[N]`` mean pixel error of the pivot and the order-free tips (NaN where none is labelled).

    Args:
        proj: ``[N, 7, 2]`` predicted keypoints; kp: ``[N, 7, 2]`` labels or detections (NaN = missing).
    """
    piv = np.linalg.norm(proj[:, PIVOT] - kp[:, PIVOT], axis=-1)
    t = list(TIPS)
    d = np.linalg.norm(proj[:, t, None] - kp[:, None, t], axis=-1)  # [N, predicted tip, labelled tip]
    keep = d[:, [0, 1], [0, 1]].sum(1)
    swap = d[:, [0, 1], [1, 0]].sum(1)
    both = np.isfinite(kp[:, t]).all(-1).all(-1)
    # both tips labelled: the better of the two orders; one labelled: its distance to the nearer tip
    paired = np.where((keep <= swap)[:, None], d[:, [0, 1], [0, 1]], d[:, [0, 1], [1, 0]])
    single = np.fmin(d[:, 0], d[:, 1])
    tips = np.where(both[:, None], paired, single)
    err = np.concatenate([piv[:, None], tips], axis=1)
    n = np.isfinite(err).sum(1)
    return np.where(n > 0, np.nansum(err, axis=1) / np.maximum(n, 1), np.nan)


def cross_validated_errors(cand: Candidate, p_base: np.ndarray, predict: Callable[[np.ndarray], np.ndarray],
                           folds: np.ndarray, mad_k: float, axes_base: np.ndarray | None = None) -> np.ndarray:
    """``[N]`` held-out keypoint error of every frame under the fit of the other folds (NaN: not scored).

    ``predict(T_cam_base) -> [N]`` is the per-frame error of a transform; ``folds`` ``[N]`` the fold of
    each frame; ``axes_base`` ``[N, 3, 3]`` the reported shaft-frame axes (used with the candidate's own).
    """
    out = np.full(len(p_base), np.nan)
    for f in np.unique(folds):
        train = cand.candidates & (folds != f)
        if int((train & np.isfinite(cand.p_cam).all(1)).sum()) < 3:
            continue
        fit = fit_hand_eye(p_base, cand.p_cam, candidates=train, weights=cand.weights, mad_k=mad_k,
                           context=f"{cand.name} cross-validation", axes=cand.axes(axes_base))
        held = folds == f
        out[held] = predict(fit.T_cam_base)[held]
    return out


def choose(errors: dict[str, np.ndarray], preferred: str, z: float = 2.0) -> tuple[str, dict]:
    """The candidate to return and the evidence, from per-frame held-out errors of each candidate.

    The preferred candidate is kept unless another's mean error is lower on the frames both scored by
    more than ``z`` standard errors of the paired differences; among several such, the lowest mean wins.
    """
    ref = errors[preferred]
    scores, best, best_mean = {}, preferred, None
    for name, e in errors.items():
        both = np.isfinite(e) & np.isfinite(ref)
        d = ref[both] - e[both]
        n = int(both.sum())
        se = float(d.std(ddof=1) / np.sqrt(n)) if n > 1 else float("inf")
        mean = float(np.nanmean(e)) if np.isfinite(e).any() else float("nan")
        scores[name] = {"mean_px": mean, "median_px": float(np.nanmedian(e)) if np.isfinite(e).any() else None,
                        "frames": int(np.isfinite(e).sum()),
                        "gain_vs_preferred_px": float(d.mean()) if n else None,
                        "gain_se_px": se if np.isfinite(se) else None}
        if name != preferred and n > 1 and d.mean() > z * se and (best_mean is None or mean < best_mean):
            best, best_mean = name, mean
    if best == preferred:
        others = ", ".join(n for n in errors if n != preferred) or "no other estimate"
        reason = (f"{preferred}: {others} does not predict the held-out frames' keypoints better by more than "
                  f"{z:g} standard errors")
    else:
        g = scores[best]
        reason = (f"{best}: predicts the held-out frames' keypoints {g['gain_vs_preferred_px']:.2f} px better "
                  f"than {preferred} (standard error {g['gain_se_px']:.2f} px over {g['frames']} frames)")
    return best, {"returned": best, "reason": reason, "scores": scores, "rule": f"paired, z = {z:g}"}


def fold_ids(n: int, k: int) -> np.ndarray:
    """``[n]`` contiguous fold ids ``0..k-1`` (contiguous blocks: neighbouring frames are correlated)."""
    return np.minimum((np.arange(n) * k) // max(n, 1), k - 1)
