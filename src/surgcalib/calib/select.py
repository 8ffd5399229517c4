"""Which estimate to return: the method's own, or the keypoint-only one where it explains held-out frames better.

Render-and-compare can only help where the instrument model, the masks and the keypoints agree with the
images; on a recording where they do not, its poses can be worse than the keypoints alone. So the
pipeline scores the method's estimate of ``T_cam_base`` and the keypoint-only baseline on the same inputs
(per-frame EPnP + Kabsch) the same way, on frames they did not fit:

- K-fold cross-validation over the calibration frames: each candidate's hand-eye fit on the other folds
  predicts the held-out frames' keypoints from the reported kinematics alone (``T · FK(q)``);
- the score of a frame is its reprojection error against the labels or detections of the points that
  follow no labelling convention: the jaw pivot (id 3) and the two tips taken order-free (ids 4, 5); in
  the left image and, where the calibration has the right view's keypoints, in the right image too
  (through the stereo extrinsics), averaged over the views. An estimate off along the left camera's
  viewing ray moves its points little in the left image, so a keypoint-only estimate fitted to those
  very points looks best there; the right camera sees that depth error from a baseline away;
- the method's own estimate is kept unless the other is better on the same frames by more than
  Student's t (at the one-sided level of ``z`` normal standard errors) times the paired difference's
  standard error, a decision rule without a tuned threshold. Neighbouring frames' errors are alike (the
  kinematics' error changes smoothly along the trajectory), so that standard error is taken over the
  folds, blocks of consecutive frames, not over frames: over frames it would count 60 frames of one
  slow sweep as 60 independent draws and take a difference that one stretch of the video shows for a
  significant one.

The kinematic initialisation's own poses are not a candidate: they are fitted to the same keypoints through
the same kinematics as this score, which cannot see depth, so they would always look best on it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm
from scipy.stats import t as student_t

from surgcalib.calib.handeye import FrameAxes, fit_hand_eye
from surgcalib.geometry.camera import project_rigid_np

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


def held_out_predictor(P_ref: np.ndarray, kp: np.ndarray, K: np.ndarray,
                       right: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                       ) -> Callable[[np.ndarray], np.ndarray]:
    """``T_cam_base -> [N]`` per-frame score of a transform (module docstring): :func:`keypoint_error` of the
    reference points ``P_ref [N, 7, 3]`` (the arm's frame) against ``kp [N, 7, 2]`` through ``K``, and with
    ``right = (kp_right, T_right_left, K_right)`` the mean of that and the right image's error (per frame,
    over the views that scored it)."""
    def predict(T: np.ndarray) -> np.ndarray:
        left = keypoint_error(project_rigid_np(T, P_ref, K), kp)
        if right is None:
            return left
        kp_r, T_rl, K_r = right
        e = np.stack([left, keypoint_error(project_rigid_np(T_rl @ T, P_ref, K_r), kp_r)])
        n = np.isfinite(e).sum(axis=0)
        return np.where(n > 0, np.nansum(e, axis=0) / np.maximum(n, 1), np.nan)

    return predict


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


def paired_gain(ref: np.ndarray, e: np.ndarray, blocks: np.ndarray) -> tuple[float, float, int]:
    """``(gain, se, n_blocks)``: how much lower ``e`` is than ``ref`` (px), as the mean over blocks of the
    per-block mean paired difference on the frames both scored, its standard error over those blocks
    (inf with fewer than two), and how many blocks had such a frame."""
    both = np.isfinite(e) & np.isfinite(ref)
    means = np.array([(ref - e)[both & (blocks == b)].mean() for b in np.unique(blocks[both])])
    if len(means) == 0:
        return float("nan"), float("inf"), 0
    se = float(means.std(ddof=1) / np.sqrt(len(means))) if len(means) > 1 else float("inf")
    return float(means.mean()), se, len(means)


def choose(errors: dict[str, np.ndarray], preferred: str, blocks: np.ndarray, z: float = 2.0) -> tuple[str, dict]:
    """The candidate to return and the evidence, from per-frame held-out errors of each candidate.

    ``blocks`` ``[N]``: the block of consecutive frames of each frame (the folds). The preferred candidate
    is kept unless another's paired gain over it (:func:`paired_gain`) exceeds Student's t with
    ``n_blocks - 1`` degrees of freedom at the one-sided level of ``z`` (normal) standard errors; among
    several such, the lowest mean error wins.
    """
    ref = errors[preferred]
    level = float(norm.cdf(z))
    scores, best, best_mean = {}, preferred, None
    for name, e in errors.items():
        gain, se, n_blocks = paired_gain(ref, e, blocks)
        needed = float(student_t.ppf(level, n_blocks - 1)) if n_blocks > 1 else float("inf")
        mean = float(np.nanmean(e)) if np.isfinite(e).any() else float("nan")
        scores[name] = {"mean_px": mean, "median_px": float(np.nanmedian(e)) if np.isfinite(e).any() else None,
                        "frames": int(np.isfinite(e).sum()),
                        "gain_vs_preferred_px": gain if np.isfinite(gain) else None,
                        "gain_se_px": se if np.isfinite(se) else None, "blocks": n_blocks,
                        "needed_se": needed if np.isfinite(needed) else None}
        if name != preferred and gain > needed * se and (best_mean is None or mean < best_mean):
            best, best_mean = name, mean
    if best == preferred:
        others = "; ".join(_gain_words(n, scores[n]) for n in errors if n != preferred) or "no other estimate"
        reason = (f"{preferred}: no other estimate predicts the held-out frames' keypoints significantly better "
                  f"({others})")
    else:
        g = scores[best]
        reason = (f"{best}: predicts the held-out frames' keypoints {g['gain_vs_preferred_px']:.2f} px better "
                  f"than {preferred} (standard error {g['gain_se_px']:.2f} px over {g['blocks']} blocks of "
                  f"frames; needed {g['needed_se']:.2f} of them)")
    rule = f"paired over blocks of consecutive frames, Student's t at the one-sided level of z = {z:g}"
    return best, {"returned": best, "reason": reason, "scores": scores, "rule": rule}


def _gain_words(name: str, g: dict) -> str:
    if g["gain_vs_preferred_px"] is None or g["gain_se_px"] is None:
        return f"{name}: too few blocks of frames to compare"
    gain = g["gain_vs_preferred_px"]
    return (f"{name} {abs(gain):.2f} px {'better' if gain > 0 else 'worse'}, standard error {g['gain_se_px']:.2f} px "
            f"over {g['blocks']} blocks of frames; better by {g['needed_se']:.2f} of them was needed")


def fold_ids(n: int, k: int) -> np.ndarray:
    """``[n]`` contiguous fold ids ``0..k-1`` (contiguous blocks: neighbouring frames are correlated)."""
    return np.minimum((np.arange(n) * k) // max(n, 1), k - 1)
