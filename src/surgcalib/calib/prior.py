"""The kinematic prior of every frame's pose, refined per frame on that frame's keypoints.

:func:`kinematic_prior`: ``T_cam_shaft = T_cam_ref · cp_n · T_tip_rcm(q_n) · T_rcm_shaft(q_n)``.
:func:`init_from_prior`: the prior refined per frame by a damped Gauss-Newton on the reprojection of
that frame's keypoints (Huber weights) with the prior as a regulariser, so that 3-4 nearly collinear
points cannot flip the roll. A frame's pair assignments (:mod:`surgcalib.calib.pairs`) start from the
prior's and every flip of a fully labelled pair is refined too, the lowest cost kept. A refinement is
kept only when its reprojection RMS and its distance from the prior pass gates, else the frame keeps
the prior. The residual scales are millimetres at the frame's depth (:func:`~surgcalib.calib.pnp.px_per_mm`)
and the RMS gates are relative to the other frames (:func:`~surgcalib.calib.pnp.robust_limit`), so they
hold at any resolution, focal length and instrument distance, and a systematic mismatch of the model that
raises every frame's residuals does not reject frames wholesale.
"""

from __future__ import annotations

import itertools
from collections import Counter
from dataclasses import dataclass

import numpy as np

from surgcalib.calib.config import InitConfig
from surgcalib.calib.pairs import PAIRS, apply_order, resolve_pairs, swapped
from surgcalib.calib.pnp import (
    PnPInit,
    keypoint_mask,
    paper_joints,
    point_depths,
    px_per_mm,
    robust_limit,
    shaft_keypoints,
)
from surgcalib.calib.reported import check_inputs, fk, valid_frames
from surgcalib.errors import ShapeError
from surgcalib.geometry.camera import project_rigid_np
from surgcalib.geometry.se3 import rotation_angle, so3_exp


@dataclass(frozen=True)
class RefineGates:
    """Settings of the per-frame refinement that the config does not expose (units in the names; ``mm``
    of a residual: millimetres at the frame's depth, its pixels divided by :func:`~surgcalib.calib.pnp.px_per_mm`)."""

    min_points: int = 3
    """A frame is refined with at least this many labels, and kept with this many inliers."""
    sigma_mm: float = 0.25
    """Label noise of the reprojection residuals."""
    huber_mm: float = 0.5
    """Huber threshold of the reprojection residuals."""
    rms_spread_mm: float = 0.2
    """A refinement whose inlier RMS is an outlier among the refinements (``InitConfig.mad_k`` times their
    spread, taken to be at least this) is dropped (the frame keeps the prior) ..."""
    max_dev_deg: float = 15.0
    """... and one farther than this from the prior in rotation ..."""
    max_dev_mm: float = 15.0
    """... or in translation."""
    prior_floor_mm: float = 5.0
    """A frame whose labels miss the prior by an RMS that is an outlier among the frames and above this,
    with no accepted refinement, fails."""
    iters: int = 15
    """Gauss-Newton iterations."""


@dataclass
class PriorInit:
    """Result of :func:`init_from_prior`.

    Attributes:
        init: the per-frame poses (``n_inliers``: labels within ``inlier_mm`` at the frame's depth of the final pose).
        T_prior: ``[N, 4, 4]`` the kinematic prior ``T_cam_shaft`` (NaN where the kinematics are invalid).
        refined: ``[N]`` bool, the frame's pose is the refinement (else the prior).
        prior_rms_px: ``[N]`` reprojection RMS (px) of the prior over the frame's labels (NaN: none).
    """

    init: PnPInit
    T_prior: np.ndarray
    refined: np.ndarray
    prior_rms_px: np.ndarray


def kinematic_prior(psm, T_cam_ref: np.ndarray, cp: np.ndarray, joints: np.ndarray,
                    jaw: np.ndarray | None = None) -> np.ndarray:
    """Per-frame ``T_cam_shaft = T_cam_ref · cp_n · T_tip_rcm(q_n) · T_rcm_shaft(q_n)``, ``[N, 4, 4]``.

    Returns NaN on frames whose kinematics are not finite.
    """
    T_cam_ref = np.asarray(T_cam_ref, dtype=np.float64)
    if T_cam_ref.shape != (4, 4):
        raise ShapeError(f"T_cam_ref: expected [4, 4], got {list(T_cam_ref.shape)}")
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 2 or joints.shape[1] != 6:
        raise ShapeError(f"joints: expected [N, 6], got {list(joints.shape)}")
    cp = np.asarray(cp, dtype=np.float64)
    if cp.shape != (len(joints), 4, 4):
        raise ShapeError(f"cp: expected [{len(joints)}, 4, 4], got {list(cp.shape)}")
    ok = valid_frames(cp, joints)
    out = np.full((len(joints), 4, 4), np.nan)
    if ok.any():
        T_tip_rcm, T_rcm_shaft, _ = fk(psm, joints[ok], None if jaw is None else np.asarray(jaw)[ok])
        out[ok] = T_cam_ref @ cp[ok] @ T_tip_rcm @ T_rcm_shaft
    return out


def _refine(T0, model, uv, w, K, g: RefineGates, sigma_rot, sigma_t):
    """Damped Gauss-Newton of ``[B]`` poses ``T = [R(ω) R0, t0 + v]`` (rotation about the shaft origin) on
    Huber-weighted reprojection residuals plus the prior ``(ω/σ_r, v/σ_t)``.

    Args:
        T0: ``[B, 4, 4]`` priors; model ``[B, M, 3]`` points in the shaft frame; uv ``[B, M, 2]``;
            w ``[B, M]`` 1 for a labelled point, 0 otherwise. The residual scales (``g.sigma_mm``,
            ``g.huber_mm``) are converted to pixels at each prior's depth.
    Returns:
        ``(T [B, 4, 4], cost [B])``.
    """
    B = len(T0)
    x = np.zeros((B, 6))
    lam = np.full(B, 1e-3)
    uv = np.nan_to_num(uv)
    prior_scale = np.array([1 / sigma_rot] * 3 + [1 / sigma_t] * 3)
    eps = 1e-6
    steps = np.concatenate([np.eye(6), -np.eye(6)]) * eps  # central differences, evaluated in one batch
    scale = frame_px_per_mm(T0, model, K)
    sigma_px, huber_px = (g.sigma_mm * scale)[:, None, None], (g.huber_mm * scale)[:, None]

    def pose(xx):  # [..., B, 6] -> [..., B, 4, 4]
        T = np.broadcast_to(T0, xx.shape[:-1] + (4, 4)).copy()
        T[..., :3, :3] = so3_exp(xx[..., :3]) @ T0[:, :3, :3]
        T[..., :3, 3] = T0[:, :3, 3] + xx[..., 3:]
        return T

    def residuals(xx):  # [..., B, M, 2]
        return (project_rigid_np(pose(xx)[..., None, :, :], model, K) - uv) / sigma_px

    def cost_of(r, xx, weights):
        return (weights[..., None] * r ** 2).sum((-2, -1)) + ((xx * prior_scale) ** 2).sum(-1)

    def huber(r):
        e = np.linalg.norm(r, axis=-1) * sigma_px[..., 0]
        return w * np.minimum(1.0, huber_px / np.maximum(e, 1e-12))

    r0 = residuals(x)
    for _ in range(g.iters):
        wt = huber(r0)
        rd = residuals(x[None] + steps[:, None])
        J = np.moveaxis((rd[:6] - rd[6:]) / (2 * eps), 0, -1)  # [B, M, 2, 6]
        Jw = J * wt[..., None, None]
        H = np.einsum("bmkj,bmkl->bjl", Jw, J) + np.diag(prior_scale ** 2)
        grad = np.einsum("bmkj,bmk->bj", Jw, r0) + prior_scale ** 2 * x
        damp = lam[:, None, None] * np.eye(6) * np.diagonal(H, axis1=1, axis2=2)[:, None, :]
        step = -np.linalg.solve(H + damp, grad[..., None])[..., 0]
        r1 = residuals(x + step)
        better = cost_of(r1, x + step, wt) < cost_of(r0, x, wt)
        x = np.where(better[:, None], x + step, x)
        r0 = np.where(better[:, None, None], r1, r0)
        lam = np.where(better, lam * 0.3, lam * 10.0)
    return pose(x), cost_of(r0, x, huber(r0))


def frame_px_per_mm(T: np.ndarray, model: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``[B]`` pixels per millimetre at the mean depth of each frame's model points ``[B, M, 3]`` under
    ``T [B, 4, 4]`` (:func:`~surgcalib.calib.pnp.px_per_mm`)."""
    return px_per_mm(K, point_depths(T[:, None], model).mean(1))


def _flip_groups(order0: np.ndarray, have: np.ndarray, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(frames [C'], orders [C', 7])`` to refine, in order of preference: the prior's assignment, then
    each combination of flipped pairs on the frames where all of those pairs are fully labelled."""
    frames, orders = [], []
    for flips in itertools.product((False, True), repeat=len(PAIRS)):
        idx = cand
        order = order0[cand].copy()
        for (a, b), flip in zip(PAIRS, flips):
            if flip:
                full = have[idx][:, a] & have[idx][:, b]
                idx, order = idx[full], order[full]
                order[:, [a, b]] = order[:, [b, a]]
        frames.append(idx)
        orders.append(order)
    return np.concatenate(frames), np.concatenate(orders)


def _refine_candidates(prior, model, kp2d, have, order0, cand, K, cfg: InitConfig, g: RefineGates):
    """The lowest-cost refinement over :func:`_flip_groups` (the first on a tie):
    ``(T [C, 4, 4], order [C, 7])`` of the frames ``cand``."""
    idx, order = _flip_groups(order0, have, cand)
    uv = apply_order(kp2d[idx], order)
    h = apply_order(have[idx], order).astype(np.float64)
    T, cost = _refine(prior[idx], model[idx], uv, h, K, g, np.radians(cfg.prior_rot_deg), cfg.prior_trans_mm * 1e-3)
    n = len(prior)
    best_cost = np.full(n, np.inf)
    best = np.zeros(n, int)
    for j in range(len(idx)):  # in order of preference: a later candidate must be strictly better
        if cost[j] < best_cost[idx[j]]:
            best_cost[idx[j]], best[idx[j]] = cost[j], j
    return T[best[cand]], order[best[cand]]


def _accept(T_c, order_c, prior_c, model_c, kp_c, have_c, K, cfg: InitConfig, g: RefineGates):
    """Gates of the refined poses: ``(accept [C], err [C, 7] model order)``. The inlier RMS (mm at the
    frame's depth) is gated by :func:`~surgcalib.calib.pnp.robust_limit` over the refinements."""
    uv = apply_order(kp_c, order_c)
    h = apply_order(have_c, order_c)
    e = np.where(h, np.linalg.norm(project_rigid_np(T_c[:, None], model_c, K) - uv, axis=-1), np.inf)
    e_mm = e / frame_px_per_mm(T_c, model_c, K)[:, None]
    inl = e_mm < cfg.inlier_mm
    cnt = inl.sum(1)
    rms_c = np.sqrt((np.where(inl, e_mm, 0.0) ** 2).sum(1) / np.maximum(cnt, 1))
    dev_r = np.degrees(rotation_angle(T_c[:, :3, :3], prior_c[:, :3, :3]))
    dev_t = np.linalg.norm(T_c[:, :3, 3] - prior_c[:, :3, 3], axis=1) * 1e3
    enough = cnt >= g.min_points
    rms_ok = rms_c <= robust_limit(rms_c[enough], cfg.mad_k, g.rms_spread_mm)
    ok = enough & rms_ok & (dev_r <= g.max_dev_deg) & (dev_t <= g.max_dev_mm)
    return ok, e


def _summary(err: np.ndarray, thr_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(rms [N], inlier count [N])`` of the errors ``[N, 7]`` (px) within ``thr_px [N]`` (NaN: none)."""
    inl = err < thr_px[:, None]
    cnt = inl.sum(1)
    sq = (np.where(inl, err, 0.0) ** 2).sum(1)
    return np.where(cnt > 0, np.sqrt(sq / np.maximum(cnt, 1)), np.nan), cnt


def init_from_prior(psm, T_cam_ref: np.ndarray, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None,
                    kp2d: np.ndarray, K: np.ndarray, cfg: InitConfig, dist: np.ndarray | None = None,
                    refine: bool = True, gates: RefineGates = RefineGates()) -> PriorInit:
    """Per-frame ``T_cam_shaft``: the kinematic prior of ``T_cam_ref``, refined where the labels allow.

    A frame fails (``ok`` False, counted in ``failures``) only when its kinematics are invalid or when
    its labels contradict the prior (>= ``min_points`` labels, no accepted refinement, and a prior RMS
    in mm at its depth above ``prior_floor_mm`` and an outlier among the frames').

    Args:
        T_cam_ref: ``[4, 4]`` the arm's reported frame -> camera.
        cp, joints, jaw, kp2d, K, dist: as :func:`surgcalib.calib.global_pnp.global_pnp`.
        cfg: ``keypoints``, ``inlier_mm``, ``mad_k``, ``prior_rot_deg`` / ``prior_trans_mm`` (the regulariser).
        refine: False gives the prior alone (every valid frame ok).
    """
    cp, joints, jaw, kp2d, K = check_inputs(cp, joints, jaw, kp2d, K, dist)
    prior = kinematic_prior(psm, T_cam_ref, cp, joints, jaw)
    alpha, th_l, th_r = paper_joints(np.nan_to_num(joints), jaw)
    valid = np.isfinite(prior).all((1, 2))
    have = keypoint_mask(cfg.keypoints) & np.isfinite(kp2d).all(-1) & valid[:, None]
    n_pts = have.sum(1)
    model = shaft_keypoints(psm, alpha, th_l, th_r)  # [N, 7, 3] shaft frame
    T_safe = np.where(valid[:, None, None], prior, np.eye(4))
    res = resolve_pairs(project_rigid_np(T_safe[:, None], model, K), kp2d, have)
    order, final_err = res.order.copy(), res.err.copy()
    scale = np.where(valid, frame_px_per_mm(T_safe, model, K), np.nan)
    with np.errstate(invalid="ignore"):
        prior_rms = np.sqrt(np.where(np.isfinite(res.err), res.err ** 2, 0.0).sum(1) / n_pts)
    T_out = prior.copy()
    refined = np.zeros(len(prior), bool)
    cand = np.flatnonzero(refine & valid & (n_pts >= gates.min_points))
    if len(cand):
        T_c, order_c = _refine_candidates(prior, model, kp2d, have, res.order, cand, K, cfg, gates)
        ok_c, e = _accept(T_c, order_c, prior[cand], model[cand], kp2d[cand], have[cand], K, cfg, gates)
        acc = cand[ok_c]
        T_out[acc], refined[acc], order[acc], final_err[acc] = T_c[ok_c], True, order_c[ok_c], e[ok_c]
    rms, cnt = _summary(final_err, cfg.inlier_mm * scale)
    fail: Counter[str] = Counter({"invalid kinematics": int((~valid).sum())})
    prior_mm = np.nan_to_num(prior_rms / scale)
    enough = valid & (n_pts >= gates.min_points)
    contra = enough & ~refined & (prior_mm > max(gates.prior_floor_mm, robust_limit(prior_mm[enough], cfg.mad_k)))
    ok = valid & ~contra
    fail["labels contradict the kinematic prior"] += int(contra.sum())
    init = PnPInit(np.where(ok[:, None, None], T_out, np.nan), alpha, th_l, th_r, ok, rms, n_pts.astype(int),
                   cnt.astype(int), swapped(order), order, {k: v for k, v in fail.items() if v})
    return PriorInit(init, prior, refined, prior_rms)
