"""Estimating the video/kinematics lag of one arm from the recording itself.

Lag ``L``: image frame ``n`` pairs with kinematics sample ``n + L`` (``docs/conventions.md``). SurgPose
has such lags of up to ~71 frames (``surgpose-format.md``), and a wrong pairing biases any calibration.

Method (labels, no calibration needed). The arm's keypoints follow from the reported kinematics alone
(forward kinematics of the joints and jaw, Classic PSM + LND, keypoints of ``docs/conventions.md``),
and for each candidate lag one rigid ``T_cam_ref`` maps the reported points ``cp[n + L] · p_local`` of
all paired frames onto the left-image labels (:mod:`surgcalib.data.lag_fit`: convention-free, the dot
and tip pairs unordered; one camera suffices).

- **overlap**: a lag is searched only when it pairs at least ``max(MIN_OVERLAP_FRAMES,
  MIN_OVERLAP_FRACTION · n)`` of the ``n`` labelled frames; a fit of a few frames reaches a small
  residual at any lag, so the range is clamped to these lags (and the estimate says so);
- **score**: the reprojection RMS of the best-fitting ``KEEP_FRACTION`` of the points, with the pose's
  6 degrees of freedom taken out (``sqrt(SSR / (2 n_points - 6))``), on the candidate's own frames;
  the best score is the first leader;
- **margin** (:class:`Margin`): the leader and each other candidate are refitted on the frames both
  pair, and the candidate's excess squared residual is divided by the noise it would have were the
  leader's residuals noise, estimated from those residuals over :data:`BLOCKS` blocks of consecutive
  frames: a statistic in units of this recording's own noise, on the frames the two share. A candidate
  with a negative margin takes the lead (the fair comparison);
- **vertex** (:class:`Vertex`): where between ``lag - 1`` and ``lag + 1`` the curve's minimum lies, and
  its standard error from the spread of the same blocks (a jackknife).

The lag is the integer nearest the curve's minimum. The estimate is *confident* when (1) every
candidate more than one frame away has a margin of at least Student's t quantile at ``1 -``
:data:`ALPHA` (no other minimum), and (2) the minimum's interval, its offset ± that quantile times its
standard error, stays within half a frame of ``lag`` (the nearest integer is certain); the
recording's noise and the overlap set both, no absolute threshold does. It also needs
:data:`MIN_OVERLAP_FRAMES` labelled frames and a leader that is not at an end of the searched range
(the minimum could lie beyond); otherwise ``reason`` says why, and the lag is a best guess not to be
applied blindly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.stats import t as student_t
from tqdm import tqdm

from surgcalib.data.lag_fit import Observations, RigidFit, fit_rigid, observations
from surgcalib.data.recording import Recording
from surgcalib.data.surgpose import sample_gaps
from surgcalib.errors import DataError
from surgcalib.kinematics import PSM

#: labelled frames below which there is nothing to estimate
MIN_FRAMES = 12
#: a candidate lag must pair at least this many labelled frames (and a confident estimate needs as many)
MIN_OVERLAP_FRAMES = 30
#: ... and at least this share of the labelled frames
MIN_OVERLAP_FRACTION = 0.6
#: own-frame score ratio beyond which a candidate is not a contender (not refitted on common frames)
REFIT_RATIO = 4.0
#: leaders tried by the fair comparison before it settles (a cycle means no lag beats all others)
MAX_LEADS = 4
#: blocks of consecutive frames over which a margin's noise is estimated (its degrees of freedom)
BLOCKS = 8
#: a margin leaves out the points the leader fits worse than CAP_SIGMAS times its RMS (outliers)
CAP_SIGMAS = 3.0
#: one-sided level of each margin's test
ALPHA = 1e-3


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
        margin_t: ``[K]`` each candidate's :class:`Margin` t over the winner (NaN: not compared).
        searched: ``(lo, hi)`` the lags searched: those of ``±max_lag`` that pair ``min_overlap`` frames.
        min_overlap: labelled frames a searched lag pairs at least.
        runner_up: of the candidates more than one frame from the winner, the one closest to it (lowest
            margin relative to its threshold); None when there is none.
        margin: its margin t; ``threshold``: the t it needed; ``blocks``: the blocks it compared.
        offset, offset_se: where between frames the minimum lies, relative to ``lag``, and its standard
            error (:class:`Vertex`).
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
    margin_t: np.ndarray
    searched: tuple[int, int]
    min_overlap: int
    runner_up: int | None
    margin: float
    threshold: float
    blocks: int
    offset: float
    offset_se: float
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
        return {"arm": self.arm, "lag": self.lag, "runner_up": self.runner_up,
                "margin": floats([self.margin])[0], "threshold": floats([self.threshold])[0],
                "blocks": self.blocks, "offset": floats([self.offset])[0], "offset_se": floats([self.offset_se])[0],
                "confident": self.confident, "reason": self.reason, "searched": list(self.searched),
                "min_overlap": self.min_overlap, "n_frames_observed": self.n_frames_observed,
                "lags": self.lags.tolist(), "score_px": floats(self.score_px), "margin_t": floats(self.margin_t),
                "residual_mm": floats(self.residual_mm), "n_pairs": self.n_pairs.tolist()}


def _reported_points(recording: Recording, arm: str) -> np.ndarray:
    """``[M, 7, 3]`` the arm's keypoints of every kinematics sample in the reported frame (FK); NaN for a
    sample that is a gap of the recording (a missing jaw angle counts as closed)."""
    joints, cp = recording.raw_joints[arm], recording.raw_cp[arm]
    gap = sample_gaps(cp, joints)
    q = torch.as_tensor(np.nan_to_num(joints), dtype=torch.float64)
    jaw = recording.raw_jaw[arm]
    j = None if jaw is None else torch.as_tensor(np.clip(np.nan_to_num(jaw), 0.0, None), dtype=torch.float64)
    pose = PSM.classic_lnd().forward(q, j)
    T_tip_rcm = torch.linalg.inv(pose.T_rcm_tip)
    local = (pose.keypoints @ T_tip_rcm[:, :3, :3].transpose(-1, -2) + T_tip_rcm[:, None, :3, 3]).numpy()
    cp = np.nan_to_num(cp)
    out = np.einsum("mij,mkj->mki", cp[:, :3, :3], local) + cp[:, None, :3, 3]
    out[gap] = np.nan
    return out


class _Scorer:
    """Fits of candidate lags on chosen image frames, cached by (lag, frames)."""

    def __init__(self, obs: Observations, P_ref: np.ndarray, cam):
        self.obs, self.P_ref, self.cam = obs, P_ref, cam
        self.frames = np.flatnonzero(obs.seen)
        self.sample_ok = np.isfinite(P_ref).all(axis=(1, 2))   # False: a gap of the kinematics
        self._cache: dict[tuple, RigidFit | None] = {}

    def _pairs(self, L: int) -> np.ndarray:
        """``[len(frames)]`` whether lag ``L`` pairs each labelled frame with a recorded sample."""
        k = self.frames + L
        ok = (k >= 0) & (k < len(self.P_ref))
        ok[ok] &= self.sample_ok[k[ok]]
        return ok

    def paired(self, L: int) -> np.ndarray:
        """Labelled image frames that lag ``L`` pairs with a kinematics sample."""
        return self.frames[self._pairs(L)]

    def common(self, lags) -> np.ndarray:
        """Labelled image frames that every lag of ``lags`` pairs."""
        ok = np.ones(len(self.frames), bool)
        for L in set(lags):
            ok &= self._pairs(int(L))
        return self.frames[ok]

    def fit(self, L: int, frames: np.ndarray) -> RigidFit | None:
        """The rigid fit pairing image frames ``frames`` with kinematics samples ``frames + L``."""
        key = (int(L), frames.tobytes())
        if key not in self._cache:
            self._cache[key] = fit_rigid(self.P_ref[frames + L], self.obs.select(frames), self.cam)
        return self._cache[key]


@dataclass(frozen=True)
class Margin:
    """How much worse a candidate fits than the leader, on the frames both pair (each refitted there).

    Over the points the leader fits within :data:`CAP_SIGMAS` times its RMS, ``D = sum |r_L|^2 - |r_lead|^2``
    (residual vectors ``r``). Were the leader's residuals pure noise, ``D`` would differ from its
    expectation by the cross term ``2 sum r_lead · (r_L - r_lead)``; its variance is estimated by the sum
    of the squared cross terms of :data:`BLOCKS` blocks of consecutive frames (so the residuals'
    correlation in time, and any systematic pull of the leader towards the candidate, count as noise).
    ``t = D / sqrt(that)``: the margin in units of the recording's own noise, over the frames both pair.
    ``inf`` when the candidate's own-frame score is :data:`REFIT_RATIO` times the leader's (not a
    contender); NaN when the two share fewer than :data:`MIN_FRAMES` frames or a fit failed."""

    t: float
    blocks: int


def _margin(scorer: _Scorer, lead: int, L: int, stage1: dict[int, float]) -> Margin:
    """:class:`Margin` of candidate ``L`` over ``lead``."""
    if not stage1[L] < REFIT_RATIO * stage1[lead]:
        return Margin(math.inf, 0)
    frames = scorer.common([lead, L])
    a = scorer.fit(lead, frames) if len(frames) >= MIN_FRAMES else None
    b = scorer.fit(L, frames) if a is not None else None
    if a is None or b is None:
        return Margin(float("nan"), 0)
    keep = np.linalg.norm(a.resid_px, axis=1) <= CAP_SIGMAS * a.rms
    ra, rb = a.resid_px[keep], b.resid_px[keep]
    g = min(BLOCKS, len(frames))
    block = (a.frame[keep] * g) // len(frames)
    cross = np.bincount(block, weights=2.0 * (ra * (rb - ra)).sum(1), minlength=g)
    d = float((rb ** 2).sum() - (ra ** 2).sum())
    noise = math.sqrt(float((cross ** 2).sum()))
    return Margin(d / noise if noise > 0 else math.copysign(math.inf, d) if d else 0.0, g)


def _margins(scorer: _Scorer, lead: int, searched: np.ndarray, stage1: dict[int, float]) -> dict[int, Margin]:
    """:func:`_margin` of every searched candidate with a score, other than ``lead``."""
    return {int(L): _margin(scorer, lead, int(L), stage1) for L in searched
            if int(L) != lead and np.isfinite(stage1[int(L)])}


def _choose(scorer: _Scorer, searched: np.ndarray, stage1: dict[int, float]):
    """The leader and its margins: from the best own-frame score, the candidate that beats the leader most
    clearly on their common frames takes the lead, until none does (or a leader returns: a cycle)."""
    lead = min((L for L in stage1 if np.isfinite(stage1[L])), key=stage1.get)
    tried = {lead}
    for _ in range(MAX_LEADS):
        margins = _margins(scorer, lead, searched, stage1)
        beaten = {L: m.t for L, m in margins.items() if m.t < 0}
        if not beaten:
            break
        other = min(beaten, key=beaten.get)
        if other in tried:
            break
        lead = other
        tried.add(lead)
    else:
        margins = _margins(scorer, lead, searched, stage1)
    return lead, margins


@dataclass(frozen=True)
class Vertex:
    """Where between frames the residual curve's minimum lies: ``offset`` (frames, from the leader) of the
    parabola through the costs of ``lead - 1, lead, lead + 1`` on the frames all three pair, and its
    standard error ``se`` from a delete-one-block jackknife over :data:`BLOCKS` blocks of consecutive
    frames (NaN / inf when a neighbour is not searched, a fit failed or the curve is not convex)."""

    offset: float
    se: float
    blocks: int


def _vertex(scorer: _Scorer, lead: int, searched: np.ndarray) -> Vertex:
    """:class:`Vertex` of the minimum at ``lead``; each point's cost is its squared residual, over the
    points the leader fits within :data:`CAP_SIGMAS` times its RMS."""
    near = [lead - 1, lead, lead + 1]
    frames = scorer.common(near)
    fits = [scorer.fit(L, frames) for L in near] if set(near) <= set(searched.tolist()) and \
        len(frames) >= MIN_FRAMES else [None]
    if any(f is None for f in fits):
        return Vertex(float("nan"), math.inf, 0)
    keep = np.linalg.norm(fits[1].resid_px, axis=1) <= CAP_SIGMAS * fits[1].rms
    g = min(BLOCKS, len(frames))
    block = (fits[1].frame[keep] * g) // len(frames)
    cost = np.stack([np.bincount(block, weights=(f.resid_px[keep] ** 2).sum(1), minlength=g) for f in fits])

    def offset(c: np.ndarray) -> float:
        curvature = c[0] - 2.0 * c[1] + c[2]
        return float(0.5 * (c[0] - c[2]) / curvature) if curvature > 0 else float("nan")

    full = offset(cost.sum(1))
    jack = np.array([offset(cost.sum(1) - cost[:, k]) for k in range(g)])
    if not np.isfinite(full) or not np.isfinite(jack).all():
        return Vertex(full, math.inf, g)
    return Vertex(full, float(math.sqrt((g - 1) / g * ((jack - jack.mean()) ** 2).sum())), g)


def _threshold(dof: int) -> float:
    """Student's t quantile at ``1 - ALPHA`` with ``dof`` degrees of freedom (inf below 1)."""
    return float(student_t.ppf(1.0 - ALPHA, dof)) if dof >= 1 else math.inf


def _slack(m: Margin) -> float:
    """How far a margin clears its threshold (NaN, a comparison that could not be made, counts as none)."""
    return -math.inf if math.isnan(m.t) else m.t - _threshold(m.blocks) if m.blocks else math.inf


def _verdict(lag: int, runner_up: int | None, margin: Margin | None, vertex: Vertex, n_obs: int,
             searched: tuple[int, int]) -> str:
    """Why the estimate is not confident, or ""."""
    if n_obs < MIN_OVERLAP_FRAMES:
        return f"only {n_obs} labelled frames (a confident lag needs {MIN_OVERLAP_FRAMES})"
    if lag in (searched[0], searched[1]) and searched[0] != searched[1]:
        return (f"the best lag is at the end of the searched range {searched[0]:+d}..{searched[1]:+d}: "
                "the minimum may lie beyond")
    reach = abs(vertex.offset) + _threshold(vertex.blocks - 1) * vertex.se
    if not np.isfinite(reach):
        return (f"no clear minimum at {lag:+d}: the curve through {lag - 1:+d}..{lag + 1:+d} is flat or not convex "
                "(too little motion or too few labels)")
    if not reach < 0.5:
        return (f"the minimum lies between two frames: {vertex.offset:+.2f} ± {vertex.se:.2f} frames from "
                f"{lag:+d} (its interval reaches {reach:.2f}, an exact lag needs under 0.5)")
    if margin is not None and math.isnan(margin.t):
        return f"lag {runner_up:+d} could not be compared with {lag:+d} (too few common frames or a failed fit)"
    if margin is not None and margin.t < _threshold(margin.blocks):
        return (f"lag {runner_up:+d} fits about as well as {lag:+d}: margin t = {margin.t:.1f} over "
                f"{margin.blocks} blocks of frames (needs {_threshold(margin.blocks):.1f}): too little motion or "
                "too few labels for one minimum")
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
    lag, margins = _choose(scorer, searched, stage1)
    far = {L: m for L, m in margins.items() if abs(L - lag) > 1}
    runner_up = min(far, key=lambda L: _slack(far[L]), default=None)
    margin = None if runner_up is None else far[runner_up]
    margin_t = np.full(len(lags), np.nan)
    for L, m in margins.items():
        margin_t[L - lags[0]] = m.t
    rng = (int(searched[0]), int(searched[-1]))
    vertex = _vertex(scorer, lag, searched)
    reason = _verdict(lag, runner_up, margin, vertex, n_obs, rng)
    return LagEstimate(arm=arm, lag=int(lag), lags=lags, score_px=score, residual_mm=resid, n_pairs=n_pairs,
                       margin_t=margin_t, searched=rng, min_overlap=int(min_overlap), runner_up=runner_up,
                       margin=math.inf if margin is None else margin.t,
                       threshold=math.nan if margin is None else _threshold(margin.blocks),
                       blocks=0 if margin is None else margin.blocks, offset=vertex.offset, offset_se=vertex.se,
                       confident=not reason, reason=reason, n_frames_observed=n_obs)
