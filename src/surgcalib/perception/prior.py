"""A kinematic prior for the jaw tips: where a calibration and the robot's kinematics put them.

Once an arm is calibrated (for instance from a first pass of detections), its jaw tips can be predicted
in every frame from the recording's reported kinematics alone: ``T_cam_base · measured_cp ·
tip_local(jaw)`` (:mod:`surgcalib.kinematics.tips`, the evaluation's model), projected with the left camera.
On the twin the predicted tips' midpoint is about 7 px off (median, 640x512: the calibration's and the
kinematics' errors), too much to be a detection. The vector from one predicted tip to the other is
much better (about 3 px median), since most of those errors move both tips alike. So the prior tells
where the second tip is once the first is found: where one jaw points at the camera, the refiner's
peaks can all lie on the other jaw's end.

:func:`choose_tips` scores each pair of the refiner's local maxima of at least
:data:`PRIOR_MIN_PROBABILITY` (one per predicted tip, possibly one peak for both, as for closed jaws)
by ``log p_i + log p_j - |m - m_q|² / (2 σ²) - |d - d_q|² / (2 σ_rel²)`` (:class:`PriorConfig`), with ``m`` the pair's
midpoint and ``d`` the vector between them (``m_q``, ``d_q`` the prior's). A tip may also be placed from
the kinematics, at the other tip plus or minus ``d_q``, as if a peak of :data:`PLACED_PROBABILITY` were
there. A tip's confidence is its peak's probability or, where higher, the other tip's times
``exp(-|d - d_q|² / (2 σ_rel²))``: a weak peak just where the other tip and the kinematics put it is
believed, and a placed tip takes the other's confidence.

The prior is only as good as the calibration: moved by 6 mm, it would pull tips to the wrong peaks.
:func:`align_prior` shifts each arm's predictions onto the detector's own tips in the median (the
detector runs once without them first), and a window uses the prior only where one of the refiner's own
tips lies within :attr:`PriorConfig.gate` of a predicted tip (:func:`prior_agrees`); elsewhere it is
decoded as without a calibration.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from surgcalib.errors import ConfigError
from surgcalib.geometry.camera import project_points
from surgcalib.kinematics.tips import predict_tips
from surgcalib.perception.layout import ARMS

#: a refiner peak below this probability is not a candidate for a tip
PRIOR_MIN_PROBABILITY = 0.02
#: at most this many of the strongest peaks are candidates
PRIOR_MAX_CANDIDATES = 8
#: the probability a tip placed from the kinematics counts with
PLACED_PROBABILITY = 0.05
#: an arm's prior is shifted only when this many frames have both of its tips detected
ALIGN_MIN_FRAMES = 10


@dataclass(frozen=True)
class PriorConfig:
    """How much the predicted tips are trusted (px of the images they are given in).

    Attributes:
        sigma: expected error (std) of the predicted tips' midpoint.
        sigma_rel: expected error (std) of the vector from one predicted tip to the other.
        place: a tip may be placed from the kinematics where the refiner has no peak for it.
        gate: the prior is used in a window only where one of the refiner's own two tips lies within
            this distance of a predicted tip (:func:`prior_agrees`).
    """

    sigma: float = 15.0
    sigma_rel: float = 8.0
    place: bool = True
    gate: float = 20.0

    def __post_init__(self):
        if not (self.sigma > 0 and self.sigma_rel > 0 and self.gate > 0):
            raise ConfigError(f"the tip prior's sigmas and gate must be > 0 px, got {self.sigma}, {self.sigma_rel} "
                              f"and {self.gate}")

    def scaled(self, factor: float) -> PriorConfig:
        """The same in pixels ``factor`` times smaller (e.g. window px per image px)."""
        return dataclasses.replace(self, sigma=self.sigma * factor, sigma_rel=self.sigma_rel * factor,
                                   gate=self.gate * factor)


def kinematic_tips(recording, transforms: dict[str, np.ndarray], arms: Iterable[str] = ARMS) -> np.ndarray:
    """Per frame and arm the two jaw tips that ``transforms`` and the recording's kinematics predict.

    Args:
        recording: a :class:`~surgcalib.data.Recording` (its camera, ``cp``, ``jaw`` and ``valid``);
            the tips are in its images' pixels, with its camera's distortion.
        transforms: arm -> ``T_cam_base [4, 4]`` (a calibration's, in the recording's left camera).
        arms: the arms in the detector's order.

    Returns:
        ``[N, A, 2, 2]`` pixels; NaN for an arm without a transform, for frames without kinematics and
        for tips behind the camera.
    """
    arms = list(arms)
    out = np.full((recording.n_frames, len(arms), 2, 2), np.nan)
    cam = recording.camera
    for a, arm in enumerate(arms):
        if arm not in transforms or arm not in recording.cp:
            continue
        X = predict_tips(np.asarray(transforms[arm], np.float64), np.nan_to_num(recording.cp[arm]), recording.jaw[arm])
        ok = np.asarray(recording.valid[arm], bool) & (X[..., 2] > 1e-6).all(1)
        if ok.any():
            out[ok, a] = project_points(X[ok], cam.K_left, cam.dist_left)
    return out


def choose_tips(prob: np.ndarray, peaks: np.ndarray, off: np.ndarray, prior: np.ndarray,
                config: PriorConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """The two tips of one refiner window given their predicted positions (module docstring).

    Args:
        prob: ``[S, S]`` the refiner's tip probability (stride 1).
        peaks: ``[S, S]`` bool, its local maxima.
        off: ``[2, S, S]`` its sub-pixel offsets (window px, clamped).
        prior: ``[2, 2]`` the predicted tips (window px).
        config: the prior's trust, in window px (:meth:`PriorConfig.scaled`).

    Returns:
        (tips ``[2, 2]`` window px in the order of ``prior``, their confidences ``[2]``), or None where
        the window has no candidate peak.
    """
    ys, xs = np.nonzero(peaks & (prob >= PRIOR_MIN_PROBABILITY))
    if len(ys) == 0:
        return None
    p = prob[ys, xs].astype(np.float64)
    keep = np.argsort(-p, kind="stable")[:PRIOR_MAX_CANDIDATES]
    ys, xs, p = ys[keep], xs[keep], p[keep]
    cand = np.stack([xs + off[0, ys, xs], ys + off[1, ys, xs]], 1).astype(np.float64)  # [C, 2]
    q = np.asarray(prior, np.float64)
    dq = q[1] - q[0]
    # every pair (first tip from candidate i, second from j), then each candidate with a placed partner
    first = np.concatenate([np.repeat(cand, len(cand), 0), cand, cand - dq])
    second = np.concatenate([np.tile(cand, (len(cand), 1)), cand + dq, cand])
    conf_first = np.concatenate([np.repeat(p, len(p)), p, p])
    conf_second = np.concatenate([np.tile(p, len(p)), p, p])
    log_p = np.log(conf_first) + np.log(conf_second)
    log_p[len(p) ** 2:] = np.log(np.concatenate([p, p])) + np.log(PLACED_PROBABILITY)
    if not config.place:
        log_p[len(p) ** 2:] = -np.inf
    mid = (first + second) / 2 - q.mean(0)
    rel = (second - first) - dq
    fit = (rel ** 2).sum(1) / (2 * config.sigma_rel ** 2)
    score = log_p - (mid ** 2).sum(1) / (2 * config.sigma ** 2) - fit
    k = int(np.argmax(score))
    # a tip where the other tip and the predicted vector say it is counts with the other's confidence, less
    # the vector's misfit (a placed tip, with none, takes the other's)
    vouch = np.exp(-fit[k])
    conf = np.array([max(conf_first[k], conf_second[k] * vouch), max(conf_second[k], conf_first[k] * vouch)])
    return np.stack([first[k], second[k]]), conf


def prior_agrees(tips: np.ndarray, prior: np.ndarray, config: PriorConfig) -> bool:
    """Whether a window's own tips ``[2, 2]`` (the refiner's, without the prior) and the predicted ones
    ``[2, 2]`` agree enough to use the prior: one of the tips within ``config.gate`` of one of the
    predicted tips. Where one jaw is mistaken for the other, the other tip is still found; where the
    calibration is off by several millimetres, no tip is near its prediction and the prior would
    mislead."""
    d = np.linalg.norm(np.asarray(tips, np.float64)[:, None] - np.asarray(prior, np.float64)[None], axis=-1)
    return bool(d.min() <= config.gate)


def align_prior(prior: np.ndarray, tips: np.ndarray, confidence: np.ndarray, threshold: float) -> np.ndarray:
    """Per arm the 2D shift that brings the predicted tips onto the detected ones, in the median.

    A calibration a few millimetres off moves the predicted tips of a video by a near-constant offset
    in the image. Per arm and frame with both tips detected (``confidence >= threshold``) and predicted,
    the detected tip nearest to a predicted tip gives one displacement; the shift is their median
    (zero where fewer than :data:`ALIGN_MIN_FRAMES` frames have one).

    Args:
        prior: ``[N, A, 2, 2]`` predicted tips (px, NaN = none).
        tips: ``[N, A, 2, 2]`` the detector's own tips, without the prior.
        confidence: ``[N, A, 2]`` their confidences.
        threshold: the detection threshold.

    Returns:
        ``[A, 2]`` the shift (px) to add to each arm's predicted tips.
    """
    out = np.zeros((prior.shape[1], 2))
    for a in range(prior.shape[1]):
        q, t = prior[:, a], tips[:, a]
        ok = np.isfinite(q).all((1, 2)) & np.isfinite(t).all((1, 2)) & (confidence[:, a] >= threshold).all(1)
        if ok.sum() < ALIGN_MIN_FRAMES:
            continue
        d = t[ok][:, :, None] - q[ok][:, None]  # [n, own tip, predicted tip, 2]
        flat = d.reshape(len(d), 4, 2)
        nearest = np.linalg.norm(flat, axis=-1).argmin(1)
        out[a] = np.median(flat[np.arange(len(flat)), nearest], 0)
    return out
