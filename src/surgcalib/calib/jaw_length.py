"""The jaw length of the recording's instrument, measured against the metric kinematics where identified.

The jaw tips are the keypoints every recording labels and every detector finds, and they sit one jaw
length from the jaw pivot: a model whose jaws are longer than the real ones puts its tips too far apart in
the image at the true pose, so the poses fitted to them move away from the camera (10 % too long: about
10 % too far). The kinematics fix the scale of the workspace, so one PnP over all frames
(:func:`~surgcalib.calib.global_pnp.global_pnp`) tells jaw lengths apart: it is refitted for lengths
within ±:data:`SPAN` of the model's, and the length with the lowest truncated reprojection cost over all
labels is used where the data identify it: the minimum inside the searched range, a likelihood-ratio test
against the model's length at 1 %, and the estimates of :data:`BLOCKS` blocks of consecutive frames on their
own at least 3 standard errors from the model's length (the kinematics' errors are correlated over
neighbouring frames, which the likelihood ratio alone takes for evidence), and the per-frame refinement of
each frame's pose from the global fit (:func:`~surgcalib.calib.prior.init_from_prior`, which absorbs what
the kinematics get wrong frame by frame) fitting the labels better with that length than with the model's
by 3 standard errors of the paired per-frame costs: a constant joint error biases every block's global
fit alike, but it does not change the instrument's shape that one frame's labels show. Otherwise the
model's length is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from surgcalib.calib.config import InitConfig
from surgcalib.calib.global_pnp import global_pnp
from surgcalib.calib.pairs import apply_order, resolve_pairs
from surgcalib.calib.pnp import keypoint_mask, point_depths, px_per_mm, shaft_keypoints
from surgcalib.calib.prior import init_from_prior
from surgcalib.errors import DataError
from surgcalib.geometry.camera import project_rigid_np
from surgcalib.kinematics import PSM

#: Relative range of jaw lengths searched around the model's.
SPAN = 0.25
#: Lengths tried across that range.
STEPS = 11
#: Significance of the likelihood-ratio test against the model's length.
ALPHA = 0.01
#: Blocks of consecutive frames estimated on their own, and the standard errors their mean must be away.
BLOCKS = 5
SIGMAS = 3.0


@dataclass
class JawLength:
    """The jaw length used and the evidence.

    Attributes:
        length_m: the length used (the model's unless ``accepted``); ``model_m``: the model's.
        accepted: the test identified another length; ``reason``: in words.
    """

    length_m: float
    model_m: float
    accepted: bool
    reason: str

    def to_dict(self) -> dict:
        return {"length_mm": self.length_m * 1e3, "model_mm": self.model_m * 1e3, "accepted": self.accepted,
                "reason": self.reason}


def with_jaw_length(psm: PSM, length: float) -> PSM:
    """A copy of ``psm`` whose jaw tips (keypoints 4, 5) sit ``length`` metres from the jaw pivot."""
    return PSM(psm.arm, psm.tool, psm.tooltip_offset, psm.jaw_limits, length, psm.name)


def _cost(psm: PSM, cp, joints, jaw, kp2d, K, cfg: InitConfig, seed: int) -> tuple[float, int, float]:
    """``(Σ min(e², thr²), labels, σ²)`` of the global fit with ``psm``'s jaws over every usable label, the
    errors ``e`` in mm at the label's depth and ``thr`` = ``cfg.inlier_mm`` (the same for every length)."""
    glob = global_pnp(psm, cp, joints, jaw, kp2d, K, cfg, seed=seed)
    have = keypoint_mask(cfg.keypoints) & np.isfinite(kp2d).all(-1) & np.isfinite(glob.points_ref).all(-1)
    P = np.nan_to_num(glob.points_ref)
    proj = project_rigid_np(glob.T_cam_ref, P, K)
    with np.errstate(invalid="ignore"):
        err = resolve_pairs(proj, kp2d, have).err / px_per_mm(K, point_depths(glob.T_cam_ref, P))
    thr = cfg.inlier_mm
    e2 = np.minimum(np.where(np.isfinite(err), err, thr) ** 2, thr ** 2)[have]
    inl = e2 < thr ** 2
    return float(e2.sum()), int(have.sum()), float(e2[inl].mean()) if inl.any() else np.inf


def _frame_costs(psm: PSM, cp, joints, jaw, kp2d, K, cfg: InitConfig, seed: int) -> np.ndarray:
    """``[N]`` per frame ``Σ min(e², inlier_mm²)`` (``e`` in mm at the label's depth) of the labels under the
    per-frame refinement from the global fit with ``psm``'s jaws; NaN where the frame has no pose."""
    glob = global_pnp(psm, cp, joints, jaw, kp2d, K, cfg, seed=seed)
    init = init_from_prior(psm, glob.T_cam_ref, cp, joints, jaw, kp2d, K, cfg).init
    T = np.where(init.ok[:, None, None], init.T_cam_shaft, np.eye(4))[:, None]
    model = shaft_keypoints(psm, init.alpha, init.theta_l, init.theta_r)
    uv = apply_order(kp2d, init.order)
    have = apply_order(keypoint_mask(cfg.keypoints) & np.isfinite(kp2d).all(-1), init.order)
    with np.errstate(invalid="ignore", divide="ignore"):
        e = np.linalg.norm(project_rigid_np(T, model, K) - uv, axis=-1) / px_per_mm(K, point_depths(T, model))
    e2 = np.where(have, np.minimum(np.nan_to_num(e, nan=cfg.inlier_mm), cfg.inlier_mm) ** 2, 0.0)
    return np.where(init.ok, e2.sum(1), np.nan)


def _per_frame_t(psm: PSM, length: float, data: tuple, cfg: InitConfig, seed: int) -> float:
    """How many standard errors the per-frame cost (:func:`_frame_costs`) is lower with jaws ``length``
    long than with the model's, paired over the frames with a pose in both (0 with fewer than 3)."""
    d = _frame_costs(psm, *data, cfg, seed) - _frame_costs(with_jaw_length(psm, length), *data, cfg, seed)
    d = d[np.isfinite(d)]
    if len(d) < 3:
        return 0.0
    sd = d.std(ddof=1)
    return float(d.mean() / (sd / np.sqrt(len(d)))) if sd > 0 else (np.inf if d.mean() > 0 else 0.0)


def _minimum(psm: PSM, grid: np.ndarray, data: tuple, cfg: InitConfig,
             seed: int) -> tuple[float | None, list[tuple[float, int, float]]]:
    """The length of lowest cost on ``grid`` (parabola through its neighbours; None at an end) and
    :func:`_cost` of every length on it."""
    res = [_cost(with_jaw_length(psm, L), *data, cfg, seed) for L in grid]
    costs = np.array([r[0] for r in res])
    i = int(np.argmin(costs))
    if i in (0, len(grid) - 1):
        return None, res
    a, b, c = costs[i - 1:i + 2]
    den = a - 2 * b + c
    return float(grid[i] + (0.5 * (grid[1] - grid[0]) * (a - c) / den if den > 0 else 0.0)), res


def _block_estimates(psm: PSM, grid: np.ndarray, data: tuple, cfg: InitConfig, seed: int) -> np.ndarray:
    """Each block's own length (NaN where its minimum is at an end or its global fit fails)."""
    out = []
    for b in np.array_split(np.arange(len(data[0])), BLOCKS):
        try:
            out.append(_minimum(psm, grid, tuple(x if x is None else x[b] for x in data[:4]) + data[4:], cfg,
                                seed)[0])
        except DataError:
            out.append(None)
    return np.array([np.nan if v is None else v for v in out])


def fit_jaw_length(psm: PSM, cp, joints, jaw, kp2d, K, cfg: InitConfig, seed: int = 0) -> JawLength:
    """The jaw length of the module docstring for one arm's frames (inputs as :func:`global_pnp`)."""
    L0 = psm.jaw_length
    grid = L0 * (1.0 + np.linspace(-SPAN, SPAN, STEPS))  # odd STEPS: the middle one is the model's length
    data = (cp, joints, jaw, kp2d, K)
    try:
        best, res = _minimum(psm, grid, data, cfg, seed)
        if best is None:
            return JawLength(L0, L0, False, "not identified: the cost is lowest at the end of the searched range")
        c_best = _cost(with_jaw_length(psm, best), *data, cfg, seed)[0]
        c0 = res[STEPS // 2]
    except DataError as exc:
        return JawLength(L0, L0, False, f"not estimated: {exc}")
    lr = (c0[0] - c_best) / max(c0[2], 1e-9)
    if not lr > stats.chi2.ppf(1 - ALPHA, 1):
        return JawLength(L0, L0, False, f"not identified: {best * 1e3:.2f} mm lowers the cost by {lr:.1f} "
                         f"(noise-scaled), below the test's {stats.chi2.ppf(1 - ALPHA, 1):.1f}")
    blocks = _block_estimates(psm, grid, data, cfg, seed)
    ok = blocks[np.isfinite(blocks)]
    t = (ok.mean() - L0) / (ok.std(ddof=1) / np.sqrt(len(ok))) if len(ok) >= 3 else 0.0
    mm = ", ".join("-" if not np.isfinite(v) else f"{v * 1e3:.2f}" for v in blocks)
    if not abs(t) >= SIGMAS:
        return JawLength(L0, L0, False, f"not identified: the blocks' own lengths [{mm}] mm are {abs(t):.1f} < "
                         f"{SIGMAS:g} standard errors from the model's")
    t_frame = _per_frame_t(psm, best, data, cfg, seed)
    if not t_frame >= SIGMAS:
        return JawLength(L0, L0, False, f"not identified: {best * 1e3:.2f} mm fits the global PnP better, but the "
                         f"per-frame refinements fit the labels better by {t_frame:.1f} < {SIGMAS:g} standard errors "
                         f"(an error of the kinematics, not of the jaws)")
    return JawLength(best, L0, True, f"identified: {best * 1e3:.2f} mm (model {L0 * 1e3:.2f} mm; blocks [{mm}] mm, "
                     f"{abs(t):.1f} standard errors; per frame {t_frame:.1f}), the cost lower by {lr:.1f} "
                     f"(noise-scaled) over {c0[1]} labels")
