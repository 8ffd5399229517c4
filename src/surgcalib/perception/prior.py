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
believed, and a placed tip takes the other's confidence. Where one peak wins for both tips and the
predicted tips are within :attr:`PriorConfig.merge` of each other, the two jaw ends have merged into one
blob of the refiner's heatmap, and the tips are put at that peak minus and plus ``d_q / 2``.

The choice needs no second look at the images: the refiner keeps each arm's strongest peaks
(:class:`TipPeaks`, :func:`peak_candidates`) while it detects, and :func:`apply_prior` chooses from them
afterwards.

The prior is only as good as the calibration: moved by 6 mm, it would pull tips to the wrong peaks.
:func:`align_prior` shifts each arm's predictions onto the detector's own tips in the median, and an arm
uses the prior in a frame only where one of the refiner's own tips lies within :attr:`PriorConfig.gate`
of a predicted tip (:func:`prior_agrees`); elsewhere it keeps the detector's tips.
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
#: the image width that :class:`PriorConfig`'s distances are given for (the twin's, where they were chosen)
PRIOR_REFERENCE_WIDTH = 640


@dataclass(frozen=True)
class PriorConfig:
    """How much the predicted tips are trusted, in px of a :data:`PRIOR_REFERENCE_WIDTH`-wide image
    (:meth:`for_width` gives them for other frames: errors in mm project to pixels in proportion to the
    image size, and so do the refiner's blobs, whose windows span a fixed share of the frame).

    Attributes:
        sigma: expected error (std) of the predicted tips' midpoint.
        sigma_rel: expected error (std) of the vector from one predicted tip to the other.
        place: a tip may be placed from the kinematics where the refiner has no peak for it.
        gate: the prior is used in a window only where one of the refiner's own two tips lies within
            this distance of a predicted tip (:func:`prior_agrees`).
        merge: where one peak is chosen for both tips and the predicted tips are at most this far apart,
            the two tips are taken to have merged into that peak, and are put either side of it, half
            the predicted vector each way (0: never). The refiner's heatmap blobs have a std of 3 window
            px, 4.8 px of a 640x512 frame, and two such blobs show one peak when closer than about two
            and a half stds.
    """

    sigma: float = 15.0
    sigma_rel: float = 8.0
    place: bool = True
    gate: float = 20.0
    merge: float = 12.0

    def __post_init__(self):
        if not (self.sigma > 0 and self.sigma_rel > 0 and self.gate > 0):
            raise ConfigError(f"the tip prior's sigmas and gate must be > 0 px, got {self.sigma}, {self.sigma_rel} "
                              f"and {self.gate}")
        if not self.merge >= 0:
            raise ConfigError(f"the tip prior's merge distance must be >= 0 px, got {self.merge}")

    def for_width(self, width: int) -> PriorConfig:
        """The same distances in px of an image ``width`` px wide."""
        f = width / PRIOR_REFERENCE_WIDTH
        return dataclasses.replace(self, sigma=self.sigma * f, sigma_rel=self.sigma_rel * f, gate=self.gate * f,
                                   merge=self.merge * f)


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


@dataclass
class TipPeaks:
    """What the tip refiner saw of each arm in one frame: what a prior chooses the tips from.

    Attributes:
        own: ``[A, 2, 2]`` per arm the refiner's own two tips (its decode, before a second tip is taken
            near the main network's), NaN for an arm it did not look at.
        candidates: ``[A, C, 3]`` per arm its strongest local maxima of at least
            :data:`PRIOR_MIN_PROBABILITY` as ``(x, y, probability)``, strongest first, sub-pixel
            (:func:`peak_candidates`); rows of NaN where it has fewer than ``C``.

    Positions are in one image's pixels (the refiner's window, or a frame once mapped back).
    """

    own: np.ndarray
    candidates: np.ndarray

    @classmethod
    def empty(cls, *shape: int) -> TipPeaks:
        """All NaN, for ``shape`` = e.g. ``(A,)`` arms or ``(N, A)`` frames and arms."""
        return cls(np.full((*shape, 2, 2), np.nan), np.full((*shape, PRIOR_MAX_CANDIDATES, 3), np.nan))

    def mapped(self, fn) -> TipPeaks:
        """The same with every position ``[..., 2]`` mapped by ``fn`` (e.g. window -> frame px)."""
        cand = self.candidates.copy()
        cand[..., :2] = fn(cand[..., :2])
        return TipPeaks(fn(self.own), cand)


def peak_candidates(prob: np.ndarray, peaks: np.ndarray, off: np.ndarray) -> np.ndarray:
    """``[PRIOR_MAX_CANDIDATES, 3]`` the strongest local maxima ``(x, y, p)`` of one stride-1 heatmap
    ``prob [S, S]`` (``peaks``: its local maxima; ``off [2, S, S]``: sub-pixel offsets) of at least
    :data:`PRIOR_MIN_PROBABILITY`, strongest first, NaN rows for the missing ones."""
    out = np.full((PRIOR_MAX_CANDIDATES, 3), np.nan)
    ys, xs = np.nonzero(peaks & (prob >= PRIOR_MIN_PROBABILITY))
    p = prob[ys, xs].astype(np.float64)
    keep = np.argsort(-p, kind="stable")[:PRIOR_MAX_CANDIDATES]
    ys, xs = ys[keep], xs[keep]
    out[:len(keep)] = np.stack([xs + off[0, ys, xs], ys + off[1, ys, xs], p[keep]], 1)
    return out


def choose_tips(candidates: np.ndarray, prior: np.ndarray, config: PriorConfig
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """The two tips of one arm given their predicted positions (module docstring).

    Args:
        candidates: ``[C, 3]`` the refiner's peaks ``(x, y, p)`` (:func:`peak_candidates`; NaN rows skipped).
        prior: ``[2, 2]`` the predicted tips, in the same pixels.
        config: the prior's trust, in those pixels (:meth:`PriorConfig.for_width`).

    Returns:
        (tips ``[2, 2]`` in the order of ``prior``, their confidences ``[2]``), or None where there is
        no candidate.
    """
    c = np.asarray(candidates, np.float64)
    c = c[np.isfinite(c).all(1)]
    if len(c) == 0:
        return None
    cand, p = c[:, :2], c[:, 2]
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
    if k < len(p) ** 2 and k // len(p) == k % len(p) and np.linalg.norm(dq) <= config.merge:
        # one peak for both tips a few px apart: they merged into it, either side of it
        return np.stack([first[k] - dq / 2, second[k] + dq / 2]), np.array([conf_first[k], conf_second[k]])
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


def apply_prior(tips: np.ndarray, confidence: np.ndarray, peaks: TipPeaks, prior: np.ndarray,
                config: PriorConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tips of a run of frames chosen again with their predicted positions.

    Per frame and arm with a prior (both predicted tips finite) and with refiner peaks whose own tips
    agree with it (:func:`prior_agrees`), the tips become :func:`choose_tips`'s, in the prior's order;
    elsewhere they stay the detector's.

    Args:
        tips: ``[N, A, 2, 2]`` the detector's tips (px).
        confidence: ``[N, A, 2]`` their confidences.
        peaks: the refiner's peaks of those frames (``own [N, A, 2, 2]``, ``candidates [N, A, C, 3]``), in
            the same pixels.
        prior: ``[N, A, 2, 2]`` the predicted tips (NaN = none), e.g. :func:`kinematic_tips` shifted by
            :func:`align_prior`.
        config: the prior's trust, in those pixels.

    Returns:
        (tips, confidence, ``used [N, A]``: where the prior chose them), new arrays.
    """
    tips, confidence = np.array(tips, np.float64), np.array(confidence, np.float64)
    used = np.zeros(tips.shape[:2], bool)
    has = np.isfinite(prior).all((2, 3)) & np.isfinite(peaks.own).all((2, 3))
    for n, a in zip(*np.nonzero(has)):
        if not prior_agrees(peaks.own[n, a], prior[n, a], config):
            continue
        got = choose_tips(peaks.candidates[n, a], prior[n, a], config)
        if got is not None:
            tips[n, a], confidence[n, a] = got
            used[n, a] = True
    return tips, confidence, used
