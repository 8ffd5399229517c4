"""Estimating the video/kinematics lag of one arm from the recording itself.

Lag ``L``: image frame ``n`` pairs with kinematics sample ``n + L`` (``docs/conventions.md``). SurgPose
has such lags of up to ~71 frames (``surgpose-format.md``), and a wrong pairing biases any calibration.

Method (labels, no calibration needed). The arm's keypoints follow from the reported kinematics alone
(forward kinematics of the joints and jaw, Classic PSM + LND, keypoints of ``docs/conventions.md``),
and for each candidate lag one rigid ``T_cam_ref`` maps the reported points ``cp[n + L] · p_local`` of
all paired frames onto the left-image labels (:mod:`surgcalib.data.lag_fit`: convention-free, the dot
and tip pairs unordered; one camera suffices).

The candidates are compared on a fair basis:

- **overlap**: a lag is searched only when it pairs at least ``max(MIN_OVERLAP_FRAMES,
  MIN_OVERLAP_FRACTION · n)`` of the ``n`` labelled frames; a fit of a few frames reaches a small
  residual at any lag, so the range is clamped to these lags (and the estimate says so);
- **score**: the reprojection RMS of the best-fitting ``KEEP_FRACTION`` of the points, with the pose's
  6 degrees of freedom taken out (``sqrt(SSR / (2 n_points - 6))``), on the candidate's own frames;
- **fair comparison**: the leader is then compared with every other candidate on the frames *both*
  pair (each refitted there), its neighbours within ±:data:`SHARPNESS_WINDOW` on the frames all of them
  pair; a candidate that beats the leader there becomes the leader.

``sharpness`` = the smallest ratio ``score(other) / score(winner)`` over the candidates more than
:data:`SHARPNESS_WINDOW` frames away, each on the frames common to both. The estimate is *confident*
only when that ratio clears a threshold that grows as fewer points are compared, the recording has
:data:`MIN_OVERLAP_FRAMES` labelled frames, and the winner is not at an end of the searched range (the
minimum could lie beyond), and the minimum of a parabola through the mean squared residuals of the
winner and its two neighbours lies within :data:`MAX_SUBFRAME_OFFSET` of it (not between two frames);
otherwise ``reason`` says why, and the lag is a best guess not to be applied blindly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from surgcalib.data.lag_fit import Observations, RigidFit, fit_rigid, observations
from surgcalib.data.recording import Recording
from surgcalib.errors import DataError
from surgcalib.kinematics import PSM

#: labelled frames below which there is nothing to estimate
MIN_FRAMES = 12
#: a candidate lag must pair at least this many labelled frames (and a confident estimate needs as many)
MIN_OVERLAP_FRAMES = 30
#: ... and at least this share of the labelled frames
MIN_OVERLAP_FRACTION = 0.6
#: frames around the winner ignored when measuring sharpness
SHARPNESS_WINDOW = 3
#: own-frame score ratio beyond which a candidate is not refitted on the frames it shares with the leader
REFIT_RATIO = 4.0
#: largest sub-frame offset of the minimum from the winner for a confident (exact) lag
MAX_SUBFRAME_OFFSET = 0.2
#: leaders tried by the fair comparison before it settles (a cycle means no lag beats all others)
MAX_LEADS = 4
#: sharpness above which an estimate with many compared points is confident
CONFIDENT_SHARPNESS = 1.5
#: the threshold is ``max(CONFIDENT_SHARPNESS, 1 + SHARPNESS_POINTS / sqrt(points compared))``
SHARPNESS_POINTS = 8.0


@dataclass
class LagEstimate:
    """The lag of one arm and its evidence.

    Attributes:
        arm: arm name.
        lag: the estimate (frames): image ``n`` ↔ kinematics ``n + lag``.
        lags: ``[K]`` candidates ``-max_lag .. max_lag``.
        score_px: ``[K]`` the score (trimmed, 6-dof-corrected RMS left-image residual, px) on each
            candidate's own frames (NaN: not searched, too little overlap, or the fit failed).
        residual_mm: ``[K]`` median 3D residual (mm) of the fit vs the triangulated pivot and tip
            midpoint (NaN: no stereo or not searched).
        n_pairs: ``[K]`` labelled frames each candidate pairs.
        searched: ``(lo, hi)`` the lags searched: those of ``±max_lag`` that pair ``min_overlap`` frames.
        min_overlap: labelled frames a searched lag pairs at least.
        sharpness: smallest score ratio of a candidate away from the winner vs the winner, on their
            common frames (≥ 1 when the winner wins everywhere; larger = clearer minimum).
        threshold: sharpness needed to be confident (grows with fewer compared points).
        offset: sub-frame position of the minimum relative to ``lag`` (parabola through the mean squared
            residuals of ``lag - 1 .. lag + 1``; NaN when undefined).
        confident: whether the estimate can be applied (module docstring).
        reason: why it is not confident ("" when confident).
        n_frames_observed: frames with at least one label of the arm in the left image.
    """

    arm: str
    lag: int
    lags: np.ndarray
    score_px: np.ndarray
    residual_mm: np.ndarray
    n_pairs: np.ndarray
    searched: tuple[int, int]
    min_overlap: int
    sharpness: float
    threshold: float
    offset: float
    confident: bool
    reason: str
    n_frames_observed: int

    @property
    def clamped(self) -> bool:
        """True when the searched range is narrower than ``±max_lag`` (too little overlap beyond it)."""
        return self.searched[0] > self.lags[0] or self.searched[1] < self.lags[-1]

    def to_dict(self) -> dict:
        """JSON-friendly form (stored in the lag file's ``estimate``)."""
        def floats(a):
            return [None if not np.isfinite(s) else float(s) for s in a]
        return {"arm": self.arm, "lag": self.lag, "sharpness": self.sharpness, "offset": floats([self.offset])[0],
                "threshold": floats([self.threshold])[0],
                "confident": self.confident, "reason": self.reason, "searched": list(self.searched),
                "min_overlap": self.min_overlap, "n_frames_observed": self.n_frames_observed,
                "lags": self.lags.tolist(), "score_px": floats(self.score_px),
                "residual_mm": floats(self.residual_mm), "n_pairs": self.n_pairs.tolist()}


def _reported_points(recording: Recording, arm: str) -> np.ndarray:
    """``[M, 7, 3]`` the arm's keypoints of every kinematics sample in the reported frame (FK)."""
    q = torch.as_tensor(recording.raw_joints[arm], dtype=torch.float64)
    jaw = recording.raw_jaw[arm]
    j = None if jaw is None else torch.as_tensor(np.clip(jaw, 0.0, None), dtype=torch.float64)
    pose = PSM.classic_lnd().forward(q, j)
    T_tip_rcm = torch.linalg.inv(pose.T_rcm_tip)
    local = (pose.keypoints @ T_tip_rcm[:, :3, :3].transpose(-1, -2) + T_tip_rcm[:, None, :3, 3]).numpy()
    cp = recording.raw_cp[arm]
    return np.einsum("mij,mkj->mki", cp[:, :3, :3], local) + cp[:, None, :3, 3]


class _Scorer:
    """Fits of candidate lags on chosen image frames, cached by (lag, frames)."""

    def __init__(self, obs: Observations, P_ref: np.ndarray, cam):
        self.obs, self.P_ref, self.cam = obs, P_ref, cam
        self.frames = np.flatnonzero(obs.seen)
        self._cache: dict[tuple, RigidFit | None] = {}

    def paired(self, L: int) -> np.ndarray:
        """Labelled image frames that lag ``L`` pairs with a kinematics sample."""
        k = self.frames + L
        return self.frames[(k >= 0) & (k < len(self.P_ref))]

    def common(self, lags) -> np.ndarray:
        """Labelled image frames that every lag of ``lags`` pairs."""
        lo, hi = min(lags), max(lags)
        k = self.frames
        return k[(k + lo >= 0) & (k + hi < len(self.P_ref))]

    def fit(self, L: int, frames: np.ndarray) -> RigidFit | None:
        """The rigid fit pairing image frames ``frames`` with kinematics samples ``frames + L``."""
        key = (int(L), frames.tobytes())
        if key not in self._cache:
            self._cache[key] = fit_rigid(self.P_ref[frames + L], self.obs.select(frames), self.cam)
        return self._cache[key]

    def score(self, L: int, frames: np.ndarray) -> float:
        """That fit's score (px), NaN when it failed."""
        fit = self.fit(L, frames)
        return float("nan") if fit is None else fit.rms


def _best_neighbour(scorer: _Scorer, lead: int, searched: np.ndarray) -> int:
    """The best of ``lead`` and its searched neighbours within ±SHARPNESS_WINDOW, on their common frames."""
    near = [int(L) for L in searched if abs(L - lead) <= SHARPNESS_WINDOW]
    frames = scorer.common(near)
    if len(frames) < MIN_FRAMES:
        return lead
    scores = np.array([scorer.score(L, frames) for L in near])
    return near[int(np.nanargmin(scores))] if np.isfinite(scores).any() else lead


def _subframe_offset(scorer: _Scorer, lead: int, searched: np.ndarray) -> float:
    """Vertex of the parabola through the mean squared residuals at ``lead - 1, lead, lead + 1`` (on their
    common frames), relative to ``lead``: near 0 for a clear integer lag, near ±0.5 when the minimum lies
    between two frames; NaN when a neighbour is not searched or the curve is not convex there."""
    near = [lead - 1, lead, lead + 1]
    frames = scorer.common(near)
    if not set(near) <= set(searched.tolist()) or len(frames) < MIN_FRAMES:
        return float("nan")
    m_lo, m_0, m_hi = (scorer.score(L, frames) ** 2 for L in near)
    curvature = m_lo - 2.0 * m_0 + m_hi
    return float(0.5 * (m_lo - m_hi) / curvature) if curvature > 0 else float("nan")


def _pairwise(scorer: _Scorer, lead: int, searched: np.ndarray, stage1: dict[int, float]):
    """Ratios ``score(L) / score(lead)`` on the frames both pair, for every searched ``L`` away from
    ``lead``, and the fewest points any comparison used. Pairs sharing fewer than :data:`MIN_FRAMES`
    frames, or whose own-frame scores differ by :data:`REFIT_RATIO` or more, are compared by those."""
    own = scorer.fit(lead, scorer.paired(lead))
    ratios, n_points = {}, math.inf if own is None else own.n_points
    for L in searched:
        L = int(L)
        if abs(L - lead) <= SHARPNESS_WINDOW or not np.isfinite(stage1[L]):
            continue
        frames = scorer.common([lead, L])
        close = stage1[L] < REFIT_RATIO * stage1[lead]
        a = scorer.fit(lead, frames) if close and len(frames) >= MIN_FRAMES else None
        b = scorer.fit(L, frames) if a is not None else None
        if a is not None and b is not None:
            ratios[L] = b.rms / max(a.rms, 1e-9)
            n_points = min(n_points, a.n_points)
        else:
            ratios[L] = stage1[L] / max(stage1[lead], 1e-9)
    return ratios, n_points


def _choose(scorer: _Scorer, searched: np.ndarray, stage1: dict[int, float]):
    """Winner, sharpness and points compared (module docstring: the fair comparison)."""
    lead = min((L for L in stage1 if np.isfinite(stage1[L])), key=stage1.get)
    tried = set()
    for _ in range(MAX_LEADS):
        lead = _best_neighbour(scorer, lead, searched)
        tried.add(lead)
        ratios, n_points = _pairwise(scorer, lead, searched, stage1)
        if not ratios:
            return lead, 1.0, n_points
        other = min(ratios, key=ratios.get)
        if ratios[other] >= 1.0 or other in tried:
            break
        lead = other
    return lead, float(ratios[other]), n_points


def _verdict(lag: int, sharpness: float, threshold: float, offset: float, n_obs: int,
             searched: tuple[int, int]) -> str:
    """Why the estimate is not confident, or ""."""
    if n_obs < MIN_OVERLAP_FRAMES:
        return f"only {n_obs} labelled frames (a confident lag needs {MIN_OVERLAP_FRAMES})"
    if lag in (searched[0], searched[1]) and searched[0] != searched[1]:
        return (f"the best lag is at the end of the searched range {searched[0]:+d}..{searched[1]:+d}: "
                "the minimum may lie beyond")
    if sharpness < threshold:
        return (f"flat curve: the best lag away from {lag:+d} scores only {sharpness:.2f}x worse "
                f"(needs {threshold:.2f}x): too little motion or too few labels")
    if not abs(offset) <= MAX_SUBFRAME_OFFSET:
        return (f"the minimum lies between two frames (sub-frame offset {offset:+.2f} from {lag:+d}, "
                f"at most ±{MAX_SUBFRAME_OFFSET} for an exact lag)")
    return ""


def estimate_lag(recording: Recording, arm: str, max_lag: int = 90, progress: bool = False) -> LagEstimate:
    """Estimate the lag of ``arm`` (module docstring); independent of the lag the recording was loaded with.

    Args:
        recording: any :func:`~surgcalib.data.load_recording` result (its raw kinematics are used).
        arm: ``"PSM1"`` or ``"PSM3"``.
        max_lag: candidates ``-max_lag .. max_lag``, of which only those with enough overlap are searched.
        progress: show a progress bar over candidates.

    Raises:
        DataError: the arm is not loaded, fewer than :data:`MIN_FRAMES` frames have its labels, or no
            candidate lag pairs enough of them.
    """
    if arm not in recording.arms:
        raise DataError(f"{recording.folder}: arm {arm} not loaded (have {list(recording.arms)})")
    obs = observations(recording, arm)
    n_obs = int(obs.seen.sum())
    if n_obs < MIN_FRAMES:
        raise DataError(f"{recording.folder}: {arm}: only {n_obs} frames have labels of the arm; "
                        f"the lag needs at least {MIN_FRAMES}")
    min_overlap = max(MIN_FRAMES if n_obs < MIN_OVERLAP_FRAMES else MIN_OVERLAP_FRAMES,
                      math.ceil(MIN_OVERLAP_FRACTION * n_obs))
    scorer = _Scorer(obs, _reported_points(recording, arm), recording.camera)
    lags = np.arange(-int(max_lag), int(max_lag) + 1)
    n_pairs = np.array([len(scorer.paired(L)) for L in lags])
    searched = lags[n_pairs >= min_overlap]
    if not searched.size:
        raise DataError(f"{recording.folder}: {arm}: no candidate lag in ±{max_lag} pairs {min_overlap} of the "
                        f"{n_obs} labelled frames")
    score, resid = np.full(len(lags), np.nan), np.full(len(lags), np.nan)
    stage1 = {}
    for L in tqdm(searched, desc=f"lag {arm}", disable=not progress):
        fit = scorer.fit(int(L), scorer.paired(L))
        i = int(L - lags[0])
        if fit is not None:
            score[i], resid[i] = fit.rms, fit.residual_mm
        stage1[int(L)] = score[i]
    if not np.isfinite(score).any():
        raise DataError(f"{recording.folder}: {arm}: the rigid fit failed at every searched lag")
    lag, sharpness, n_points = _choose(scorer, searched, stage1)
    threshold = max(CONFIDENT_SHARPNESS, 1.0 + SHARPNESS_POINTS / math.sqrt(n_points)) if math.isfinite(n_points) \
        else math.inf
    rng = (int(searched[0]), int(searched[-1]))
    offset = _subframe_offset(scorer, lag, searched)
    reason = _verdict(lag, sharpness, threshold, offset, n_obs, rng)
    return LagEstimate(arm=arm, lag=int(lag), lags=lags, score_px=score, residual_mm=resid, n_pairs=n_pairs,
                       searched=rng, min_overlap=int(min_overlap), sharpness=float(sharpness),
                       threshold=float(threshold), offset=offset, confident=not reason, reason=reason, n_frames_observed=n_obs)
