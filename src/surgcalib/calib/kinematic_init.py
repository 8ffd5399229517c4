"""A kinematics-based initialisation: one PnP over the whole video, then per-frame refinement.

The per-frame EPnP of :mod:`surgcalib.calib.init` works on the ~5 nearly collinear keypoints of one
frame and is ill-conditioned (the roll about the shaft, and often the depth, are barely observed). This
module uses the reported kinematics of *all* frames instead:

1. :func:`global_pnp`: every labelled keypoint of every frame is placed by the forward kinematics of the
   reported joints in the arm's reported frame (``p_ref = cp_n · T_tip_rcm(q_n) · p_rcm(q_n)``), which
   spans the whole workspace, and a single ``T_cam_ref`` is solved for by EPnP + RANSAC (OpenCV) and
   Levenberg-Marquardt on the inliers. The jaw tips are order-free (labels swap): RANSAC sees the tip
   midpoint, and each frame's tip order is then resolved under the current pose. ``T_cam_ref`` is
   itself a hand-eye estimate (the reported frame is the arm's ``base_frame``).
2. :func:`kinematic_prior`: per frame ``T_cam_shaft = T_cam_ref · cp_n · T_tip_rcm(q_n) · T_rcm_shaft(q_n)``.
3. :func:`init_from_global`: the prior refined per frame by a damped Gauss-Newton on the reprojection of
   that frame's keypoints (Huber weights) with the prior as a regulariser, so that 3-4 collinear points
   cannot flip the roll; a refinement is kept only when its reprojection RMS and its distance from the
   prior pass gates, else the frame keeps the prior. The result is a :class:`~surgcalib.calib.init.PnPInit`
   (a :class:`KinematicInit`, with the prior and the refinement flags added), so the pipeline can use it
   wherever it used :func:`~surgcalib.calib.init.pnp_init`.
4. :func:`kinematic_init`: steps 1-3, then alternately a hand-eye fit
   (:func:`~surgcalib.calib.handeye.fit_hand_eye`) of the refined jaw pivots and the refinement again
   from the prior of that fit. A 2D fit of one rigid transform to kinematics whose error is not rigid
   is poorly conditioned in rotation when the workspace is small; the 3D hand-eye fit of the refined
   poses is not, and a few rounds bring ``T_cam_ref`` to the hand-eye fit of the true poses
   (benchmarks/results/init_compare.md).

Conventions (OpenCV camera, ``T_a_b`` maps b-coordinates into a): docs/conventions.md.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from surgcalib.calib.handeye import HandEyeFit, fit_hand_eye
from surgcalib.calib.init import TIP_IDS, PnPInit, paper_joints, shaft_keypoints
from surgcalib.errors import DataError, ShapeError
from surgcalib.geometry.registration import kabsch_umeyama
from surgcalib.geometry.se3 import rotation_angle
from surgcalib.kinematics import PaperPose

_TIPS = [TIP_IDS[0] - 1, TIP_IDS[1] - 1]  # indices 3, 4 in the 7 keypoints
_SWAP = np.array([0, 1, 2, 4, 3, 5, 6])


@dataclass
class GlobalPnP:
    """Result of :func:`global_pnp`.

    Attributes:
        T_cam_ref: ``[4, 4]`` the arm's reported frame -> left camera (m).
        inliers: ``[N, 7]`` bool, label k of frame n was an inlier of the final fit.
        swapped: ``[N]`` bool, the tip labels of the frame were used in swapped order.
        rms_px: reprojection RMS (px) over all inliers.
        n_points: correspondences available (labelled keypoints on frames with valid kinematics).
        n_inliers: inlier correspondences.
        per_frame_rms: ``[N]`` reprojection RMS (px) over each frame's inliers (NaN: none).
        points_ref: ``[N, 7, 3]`` the FK keypoints in the reported frame (m), label order.
    """

    T_cam_ref: np.ndarray
    inliers: np.ndarray
    swapped: np.ndarray
    rms_px: float
    n_points: int
    n_inliers: int
    per_frame_rms: np.ndarray
    points_ref: np.ndarray


@dataclass
class KinematicInit(PnPInit):
    """:class:`~surgcalib.calib.init.PnPInit` from :func:`init_from_global`, plus where it came from.

    Attributes:
        T_prior: ``[N, 4, 4]`` the kinematic prior ``T_cam_shaft`` (NaN where the kinematics are invalid).
        refined: ``[N]`` bool, the frame's pose is the per-frame refinement (else the prior).
        prior_rms_px: ``[N]`` reprojection RMS (px) of the prior over the frame's labels (NaN: none).
    """

    T_prior: np.ndarray | None = None
    refined: np.ndarray | None = None
    prior_rms_px: np.ndarray | None = None
    insertion_offset: float = 0.0
    """Correction (m) added to the reported q3 in the prior (:func:`kinematic_init` with ``insertion``)."""
    joint_offsets: np.ndarray | None = None
    """``[6]`` correction (rad, m) added to the reported q1..q6 in the prior (None: only ``insertion_offset``)."""
    rounds: int = 0
    """Hand-eye rounds :func:`kinematic_init` ran (0: the global fit was kept)."""


# --------------------------------------------------------------------------------------------------
# inputs
def _check_inputs(cp, joints, jaw, kp2d, K, dist):
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 2 or joints.shape[1] != 6:
        raise ShapeError(f"joints: expected [N, 6], got {list(joints.shape)}")
    n = len(joints)
    cp = np.asarray(cp, dtype=np.float64)
    if cp.shape != (n, 4, 4):
        raise ShapeError(f"cp: expected [{n}, 4, 4] (reported measured_cp per frame), got {list(cp.shape)}")
    kp2d = np.asarray(kp2d, dtype=np.float64)
    if kp2d.shape != (n, 7, 2):
        raise ShapeError(f"kp2d: expected [{n}, 7, 2] (keypoints 1..7 of one arm), got {list(kp2d.shape)}")
    if jaw is not None:
        jaw = np.asarray(jaw, dtype=np.float64)
        if jaw.shape != (n,):
            raise ShapeError(f"jaw: expected [{n}] or None, got {list(jaw.shape)}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ShapeError(f"K: expected [3, 3], got {list(K.shape)}")
    if dist is not None and np.any(np.asarray(dist) != 0):
        # Work on undistorted pixels throughout (the refinement below is a pinhole model).
        flat = kp2d.reshape(-1, 1, 2)
        good = np.isfinite(flat).all(-1).ravel()
        und = np.full_like(flat, np.nan)
        if good.any():
            und[good] = cv2.undistortPoints(np.ascontiguousarray(flat[good]), K,
                                            np.asarray(dist, dtype=np.float64), P=K)
        kp2d = und.reshape(n, 7, 2)
    return cp, joints, jaw, kp2d, K


def _fk(psm, joints: np.ndarray, jaw: np.ndarray | None):
    """``(T_tip_rcm [N,4,4], T_rcm_shaft [N,4,4], keypoints_rcm [N,7,3])`` of the reported joints."""
    q = torch.as_tensor(joints, dtype=torch.float64)
    pose = psm.forward(q, None if jaw is None else torch.as_tensor(np.nan_to_num(jaw), dtype=torch.float64))
    T_rcm_tip = pose.T_rcm_tip.numpy()
    return np.linalg.inv(T_rcm_tip), pose.parts[:, 0].numpy(), pose.keypoints.numpy()


def reference_keypoints(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None) -> np.ndarray:
    """FK keypoints 1..7 in the arm's reported frame, ``[N, 7, 3]`` (m): ``cp_n · T_tip_rcm(q_n) · p_rcm(q_n)``.

    Args:
        cp: ``[N, 4, 4]`` reported ``measured_cp``; joints ``[N, 6]``; jaw ``[N]`` or None.
    """
    T_tip_rcm, _, kp = _fk(psm, joints, jaw)
    T_ref_rcm = cp @ T_tip_rcm
    return np.einsum("nij,nkj->nki", T_ref_rcm[:, :3, :3], kp) + T_ref_rcm[:, None, :3, 3]


def _project(T: np.ndarray, P: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of ``P [..., 3]`` under ``T [4, 4]`` (or broadcasting ``[..., 4, 4]``)."""
    X = np.einsum("...ij,...j->...i", T[..., :3, :3], P) + T[..., :3, 3]
    z = np.where(np.abs(X[..., 2]) < 1e-9, 1e-9, X[..., 2])
    x = X[..., :2] / z[..., None]
    return x @ K[:2, :2].T + K[:2, 2]


def _to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = np.ravel(tvec)
    return T


# --------------------------------------------------------------------------------------------------
# 1. one PnP over every frame
def global_pnp(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None, kp2d: np.ndarray,
               K: np.ndarray, dist: np.ndarray | None = None,
               keypoints: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7), reproj_px: float = 8.0,
               ransac_iters: int = 500, refine_rounds: int = 3, seed: int = 0) -> GlobalPnP:
    """One rigid ``T_cam_ref`` for the whole video from every frame's labels and reported kinematics.

    Args:
        psm: a :class:`surgcalib.kinematics.PSM`.
        cp: ``[N, 4, 4]`` reported ``measured_cp`` (tool tip in the arm's reported frame).
        joints: ``[N, 6]`` reported joints; ``jaw``: ``[N]`` or None (closed).
        kp2d: ``[N, 7, 2]`` this arm's keypoints 1..7 in pixels (NaN = missing); undistorted when
            ``dist`` is None, else they are undistorted here.
        K: ``[3, 3]`` intrinsics of the image the keypoints are in.
        keypoints: which of 1..7 may be used.
        reproj_px: inlier threshold (px) of RANSAC and of the final inlier set.
        refine_rounds: rounds of (tip order, inlier set, LM) after RANSAC.
    Returns:
        :class:`GlobalPnP`.
    Raises:
        ShapeError: inputs of the wrong shape. DataError: fewer than 6 usable correspondences or no
            RANSAC solution.
    """
    cp, joints, jaw, kp2d, K = _check_inputs(cp, joints, jaw, kp2d, K, dist)
    n = len(joints)
    use = np.zeros(7, bool)
    use[[k - 1 for k in keypoints]] = True
    frame_ok = np.isfinite(cp).all((1, 2)) & np.isfinite(joints).all(1)
    P = np.full((n, 7, 3), np.nan)
    if frame_ok.any():
        P[frame_ok] = reference_keypoints(psm, cp[frame_ok], joints[frame_ok],
                                          None if jaw is None else jaw[frame_ok])
    have = use & np.isfinite(kp2d).all(-1) & frame_ok[:, None]
    n_points = int(have.sum())
    # RANSAC set: non-tip keypoints, and the tip midpoint where both tips are labelled (order-free).
    body = have.copy()
    body[:, _TIPS] = False
    both = have[:, _TIPS].all(1)
    obj = np.concatenate([P[body], P[both][:, _TIPS].mean(1)])
    img = np.concatenate([kp2d[body], kp2d[both][:, _TIPS].mean(1)])
    if len(obj) < 6:
        raise DataError(f"global PnP: {len(obj)} usable correspondences (labelled non-tip keypoints and "
                        f"tip midpoints on frames with valid kinematics), need at least 6")
    cv2.setRNGSeed(seed)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            np.ascontiguousarray(obj), np.ascontiguousarray(img), K, None, iterationsCount=ransac_iters,
            reprojectionError=reproj_px, confidence=0.9999, flags=cv2.SOLVEPNP_EPNP)
    except cv2.error as exc:
        raise DataError(f"global PnP: OpenCV failed on {len(obj)} correspondences: {exc}") from exc
    if not ok or inl is None or len(inl) < 6:
        raise DataError(f"global PnP: RANSAC found no pose with >= 6 inliers among {len(obj)} correspondences")
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    swapped = np.zeros(n, bool)
    for _ in range(max(refine_rounds, 1)):
        swapped, err = _resolve_tips(P, kp2d, have, _to_T(rvec, tvec), K)
        inl_m = err < reproj_px  # model order
        if inl_m.sum() < 6:
            raise DataError(f"global PnP: only {int(inl_m.sum())} inliers after refinement (threshold "
                            f"{reproj_px} px); the labels and the kinematics disagree")
        rvec, tvec = cv2.solvePnPRefineLM(np.ascontiguousarray(P[inl_m]),
                                          np.ascontiguousarray(_ordered(kp2d, swapped)[inl_m]), K, None,
                                          rvec, tvec)
    T = _to_T(rvec, tvec)
    swapped, err = _resolve_tips(P, kp2d, have, T, K)
    inl_m = err < reproj_px
    e2 = np.where(inl_m, err, 0.0) ** 2
    cnt = inl_m.sum(1)
    per_frame = np.where(cnt > 0, np.sqrt(e2.sum(1) / np.maximum(cnt, 1)), np.nan)
    rms = float(np.sqrt(e2.sum() / max(int(inl_m.sum()), 1)))
    inliers = _ordered(inl_m, swapped)  # label order (the swap is its own inverse)
    return GlobalPnP(T, inliers, swapped, rms, n_points, int(inl_m.sum()), per_frame, P)


def _ordered(kp2d: np.ndarray, swapped: np.ndarray) -> np.ndarray:
    """Labels with the tips of the ``swapped`` frames exchanged, ``[N, 7, 2]``."""
    out = kp2d.copy()
    out[swapped] = kp2d[swapped][:, _SWAP]
    return out


def _resolve_tips(P, kp2d, have, T, K):
    """Per frame, the tip order that reprojects better under ``T``.

    Returns ``(swapped [N], err [N, 7])``: err[n, k] (px) of model point k against the label assigned to
    it (inf where that label is missing). With one tip labelled, it goes to the nearer projected tip.
    """
    proj = _project(T, np.nan_to_num(P), K)
    err = np.where(have, np.linalg.norm(proj - kp2d, axis=-1), np.inf)
    err_sw = np.where(have[:, _SWAP], np.linalg.norm(proj - kp2d[:, _SWAP], axis=-1), np.inf)
    tip = lambda e: np.where(np.isfinite(e[:, _TIPS]), e[:, _TIPS], 0.0).sum(1)  # noqa: E731
    swapped = tip(err_sw) < tip(err)
    return swapped, np.where(swapped[:, None], err_sw, err)


# --------------------------------------------------------------------------------------------------
# 2. the kinematic prior
def kinematic_prior(psm, T_cam_ref: np.ndarray, cp: np.ndarray, joints: np.ndarray,
                    jaw: np.ndarray | None = None) -> np.ndarray:
    """Per-frame ``T_cam_shaft = T_cam_ref · cp_n · T_tip_rcm(q_n) · T_rcm_shaft(q_n)``, ``[N, 4, 4]``.

    Args:
        T_cam_ref: ``[4, 4]`` (e.g. :attr:`GlobalPnP.T_cam_ref`); cp ``[N, 4, 4]``; joints ``[N, 6]``.
    Returns:
        ``[N, 4, 4]``, NaN on frames whose kinematics are not finite.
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
    ok = np.isfinite(cp).all((1, 2)) & np.isfinite(joints).all(1)
    out = np.full((len(joints), 4, 4), np.nan)
    if ok.any():
        T_tip_rcm, T_rcm_shaft, _ = _fk(psm, joints[ok], None if jaw is None else np.asarray(jaw)[ok])
        out[ok] = T_cam_ref @ cp[ok] @ T_tip_rcm @ T_rcm_shaft
    return out


# --------------------------------------------------------------------------------------------------
# 3. per-frame refinement around the prior
def _hat(w: np.ndarray) -> np.ndarray:
    z = np.zeros(w.shape[:-1])
    return np.stack([np.stack([z, -w[..., 2], w[..., 1]], -1), np.stack([w[..., 2], z, -w[..., 0]], -1),
                     np.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def _exp_so3(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    W = _hat(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0, np.sin(ths) / ths)
    b = np.where(small, 0.5, (1 - np.cos(ths)) / ths ** 2)
    return np.eye(3) + a * W + b * (W @ W)


def _refine(T0, model, uv, w, K, sigma_px, sigma_rot, sigma_t, huber_px, iters):
    """Damped Gauss-Newton of ``[B]`` poses, each ``T = [R(ω) R0, t0 + v]`` (rotation about the shaft
    origin), on Huber-weighted reprojection residuals plus the prior ``(ω/σ_r, v/σ_t)``.

    Args:
        T0: ``[B, 4, 4]`` priors; model ``[B, M, 3]`` points in the shaft frame; uv ``[B, M, 2]``;
            w ``[B, M]`` 1 for a labelled point, 0 otherwise.
    Returns:
        ``(T [B, 4, 4], cost [B])``.
    """
    B = len(T0)
    x = np.zeros((B, 6))
    lam = np.full(B, 1e-3)
    uv = np.nan_to_num(uv)
    prior_scale = np.array([1 / sigma_rot] * 3 + [1 / sigma_t] * 3)

    def pose(xx):
        T = T0.copy()
        T[:, :3, :3] = _exp_so3(xx[:, :3]) @ T0[:, :3, :3]
        T[:, :3, 3] = T0[:, :3, 3] + xx[:, 3:]
        return T

    def residuals(xx):
        r = (_project(pose(xx)[:, None], model, K) - uv) / sigma_px  # [B, M, 2]
        return r

    def cost_of(xx, weights):
        r = residuals(xx)
        return (weights[..., None] * r ** 2).sum((1, 2)) + ((xx * prior_scale) ** 2).sum(1)

    def huber(xx):
        e = np.linalg.norm(residuals(xx), axis=-1) * sigma_px
        return w * np.minimum(1.0, huber_px / np.maximum(e, 1e-12))

    eps = 1e-6
    for _ in range(iters):
        wt = huber(x)
        r0 = residuals(x)
        J = np.empty((B, r0.shape[1], 2, 6))
        for j in range(6):
            d = np.zeros(6)
            d[j] = eps
            J[..., j] = (residuals(x + d) - residuals(x - d)) / (2 * eps)
        Jw = J * wt[..., None, None]
        H = np.einsum("bmkj,bmkl->bjl", Jw, J) + np.diag(prior_scale ** 2)
        g = np.einsum("bmkj,bmk->bj", Jw, r0) + prior_scale ** 2 * x
        c0 = cost_of(x, wt)
        damp = lam[:, None, None] * np.eye(6) * np.diagonal(H, axis1=1, axis2=2)[:, None, :]
        step = -np.linalg.solve(H + damp, g[..., None])[..., 0]
        better = cost_of(x + step, wt) < c0
        x = np.where(better[:, None], x + step, x)
        lam = np.where(better, lam * 0.3, lam * 10.0)
    return pose(x), cost_of(x, huber(x))


def init_from_global(psm, glob: GlobalPnP | np.ndarray, cp: np.ndarray, joints: np.ndarray,
                     jaw: np.ndarray | None, kp2d: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None,
                     keypoints: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7), refine: bool = True,
                     min_points: int = 3, sigma_px: float = 2.0, prior_rot_deg: float = 2.0,
                     prior_trans_mm: float = 5.0, huber_px: float = 4.0, reproj_px: float = 8.0,
                     max_rms_px: float = 5.0, max_dev_deg: float = 15.0, max_dev_mm: float = 15.0,
                     max_prior_rms_px: float = 40.0, iters: int = 15) -> KinematicInit:
    """Per-frame ``T_cam_shaft`` from the global fit: the kinematic prior, refined where the labels allow.

    A frame's refinement is kept when it has ``>= min_points`` labels, at least ``min_points`` of them
    reproject within ``reproj_px``, their RMS is ``<= max_rms_px`` and the refined pose is within
    ``max_dev_deg`` / ``max_dev_mm`` of the prior; otherwise the frame keeps the prior. A frame fails
    (``ok`` False, counted in ``failures``) only when its kinematics are invalid or when its labels
    contradict the prior (>= ``min_points`` labels, prior RMS > ``max_prior_rms_px``, no accepted refinement).

    Args:
        psm: a :class:`surgcalib.kinematics.PSM`.
        glob: :class:`GlobalPnP` or a ``[4, 4]`` ``T_cam_ref``.
        cp, joints, jaw, kp2d, K, dist, keypoints: as :func:`global_pnp`.
        refine: False gives the prior alone (every valid frame ok).
        sigma_px: label noise (px) of the reprojection residuals.
        prior_rot_deg, prior_trans_mm: the prior's standard deviations (the regulariser); 2° / 5 mm
            measured best of {1, 2, 5}° x {5, 10} mm on the twin (benchmarks/results/init_compare.md).
        huber_px: Huber threshold of the reprojection residuals (px).
    Returns:
        :class:`KinematicInit` (a :class:`PnPInit`); ``n_inliers`` counts the labels within ``reproj_px``
        of the final pose, ``swapped`` the tip order used.
    """
    cp, joints, jaw, kp2d, K = _check_inputs(cp, joints, jaw, kp2d, K, dist)
    n = len(joints)
    T_ref = glob.T_cam_ref if isinstance(glob, GlobalPnP) else np.asarray(glob, dtype=np.float64)
    prior = kinematic_prior(psm, T_ref, cp, joints, jaw)
    alpha, th_l, th_r = paper_joints(np.nan_to_num(joints), jaw)
    valid = np.isfinite(prior).all((1, 2))
    use = np.zeros(7, bool)
    use[[k - 1 for k in keypoints]] = True
    have = use & np.isfinite(kp2d).all(-1) & valid[:, None]
    n_pts = have.sum(1)
    model = shaft_keypoints(psm, alpha, th_l, th_r)  # [N, 7, 3] shaft frame
    T_prior_safe = np.where(valid[:, None, None], prior, np.eye(4))
    # Tip order under the prior.
    err_p = np.linalg.norm(_project(T_prior_safe[:, None], model, K) - kp2d, axis=-1)
    err_ps = np.linalg.norm(_project(T_prior_safe[:, None], model, K) - kp2d[:, _SWAP], axis=-1)
    tip = lambda e, h: np.where(h[:, _TIPS], e[:, _TIPS], 0.0).sum(1)  # noqa: E731
    swapped = tip(err_ps, have[:, _SWAP]) < tip(err_p, have)
    prior_err = np.where(swapped[:, None], err_ps[:, _SWAP], err_p)
    prior_rms = np.array([np.sqrt(np.mean(prior_err[i][have[i]] ** 2)) if have[i].any() else np.nan
                          for i in range(n)])
    T_out = prior.copy()
    refined = np.zeros(n, bool)
    final_err = np.where(have, prior_err, np.inf)
    cand = np.flatnonzero(refine & valid & (n_pts >= min_points))
    if len(cand):
        # Both tip orders where both tips are labelled, the prior's order elsewhere; keep the better.
        orders = [(cand, swapped[cand])]
        two = cand[have[cand][:, _TIPS].all(1)]
        if len(two):
            orders.append((two, ~swapped[two]))
        best_cost = np.full(n, np.inf)
        best_T = np.full((n, 4, 4), np.nan)
        best_sw = swapped.copy()
        for idx, sw in orders:
            uv = np.where(sw[:, None, None], kp2d[idx][:, _SWAP], kp2d[idx])
            h = np.where(sw[:, None], have[idx][:, _SWAP], have[idx]).astype(np.float64)
            T, cost = _refine(prior[idx], model[idx], uv, h, K, sigma_px, np.radians(prior_rot_deg),
                              prior_trans_mm * 1e-3, huber_px, iters)
            better = cost < best_cost[idx]
            sel = idx[better]
            best_cost[sel], best_T[sel], best_sw[sel] = cost[better], T[better], sw[better]
        T_c = best_T[cand]
        sw_c = best_sw[cand]
        uv_c = np.where(sw_c[:, None, None], kp2d[cand][:, _SWAP], kp2d[cand])
        h_c = np.where(sw_c[:, None], have[cand][:, _SWAP], have[cand])
        e = np.where(h_c, np.linalg.norm(_project(T_c[:, None], model[cand], K) - uv_c, axis=-1), np.inf)
        inl = e < reproj_px
        cnt = inl.sum(1)
        rms_c = np.sqrt((np.where(inl, e, 0.0) ** 2).sum(1) / np.maximum(cnt, 1))
        dev_r = np.degrees(rotation_angle(T_c[:, :3, :3], prior[cand][:, :3, :3]))
        dev_t = np.linalg.norm(T_c[:, :3, 3] - prior[cand][:, :3, 3], axis=1) * 1e3
        accept = (cnt >= min_points) & (rms_c <= max_rms_px) & (dev_r <= max_dev_deg) & (dev_t <= max_dev_mm)
        acc = cand[accept]
        T_out[acc] = T_c[accept]
        refined[acc] = True
        swapped[acc] = sw_c[accept]
        final_err[acc] = np.where(sw_c[accept][:, None], e[accept][:, _SWAP], e[accept])
    inl_all = final_err < reproj_px
    cnt = inl_all.sum(1)
    sq = (np.where(inl_all, final_err, 0.0) ** 2).sum(1)
    rms = np.where(cnt > 0, np.sqrt(sq / np.maximum(cnt, 1)), np.nan)
    ok = valid.copy()
    fail: Counter[str] = Counter()
    fail["invalid kinematics"] += int((~valid).sum())
    contra = valid & ~refined & (n_pts >= min_points) & (np.nan_to_num(prior_rms, nan=0.0) > max_prior_rms_px)
    ok[contra] = False
    fail["labels contradict the kinematic prior"] += int(contra.sum())
    T_final = np.where(ok[:, None, None], T_out, np.nan)
    return KinematicInit(T_final, alpha, th_l, th_r, ok, rms, n_pts.astype(int), cnt.astype(int), swapped,
                         {k: v for k, v in fail.items() if v}, T_prior=prior, refined=refined,
                         prior_rms_px=prior_rms)


# --------------------------------------------------------------------------------------------------
# 4. alternate hand-eye fit and refinement
@dataclass
class KinematicInitResult:
    """Result of :func:`kinematic_init`.

    Attributes:
        init: the final per-frame initialisation (a :class:`PnPInit`).
        glob: the global PnP the rounds started from.
        T_cam_ref: ``[4, 4]`` the last hand-eye fit (reported frame -> camera), the prior of ``init``.
        fit: that hand-eye fit (residuals, inliers, spread); None when no round ran (too little spread).
        history: per round, ``(rotation change deg, translation change mm at the centroid)`` of
            ``T_cam_ref``.
    """

    init: KinematicInit
    glob: GlobalPnP
    T_cam_ref: np.ndarray
    fit: HandEyeFit | None
    history: list[tuple[float, float]]
    insertion_offset: float = 0.0
    """The constant correction (m) added to the reported insertion q3 in the last round's prior
    (0 when not estimated): about minus the arm's insertion offset error."""
    joint_offsets: np.ndarray | None = None
    """``[6]`` the constant correction added to the reported q1..q6 in the final prior (rad, m)."""


def insertion_directions(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None = None,
                         h: float = 1e-3) -> np.ndarray:
    """``[N, 3]`` derivative of the reported jaw-pivot position (arm's reported frame) w.r.t. q3.

    The reported RCM frame ``cp_n · T_tip_rcm(q_n)`` is held fixed and q3 moved by ``h``: a unit
    vector along the shaft (the insertion axis), NaN where the kinematics are not finite.
    """
    cp = np.asarray(cp, dtype=np.float64)
    joints = np.asarray(joints, dtype=np.float64)
    cp_h, _ = corrected_kinematics(psm, cp, joints, jaw, h)
    out = (cp_h[:, :3, 3] - cp[:, :3, 3]) / h
    out[~(np.isfinite(cp).all((1, 2)) & np.isfinite(joints).all(1))] = np.nan
    return out


def _joint_correction(dq: float | np.ndarray | None) -> np.ndarray:
    """``[6]`` joint correction from a float (the insertion q3, m), ``[k <= 6]`` (q1..qk) or None (zero)."""
    out = np.zeros(6)
    if dq is None:
        return out
    if np.ndim(dq) == 0:
        out[2] = float(dq)
    else:
        out[:len(np.ravel(dq))] = np.ravel(dq)
    return out


def corrected_kinematics(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None,
                         dq3: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(cp', joints')`` with a constant joint correction added, the reported RCM frame held fixed.

    ``dq3``: a float, added to the insertion q3 (m), or ``[k <= 6]`` added to q1..qk (rad, m).
    """
    cp = np.asarray(cp, dtype=np.float64)
    joints = np.asarray(joints, dtype=np.float64).copy()
    dq = _joint_correction(dq3)
    if not dq.any():
        return cp, joints
    ok = np.isfinite(cp).all((1, 2)) & np.isfinite(joints).all(1)
    out = cp.copy()
    if ok.any():
        j = None if jaw is None else np.asarray(jaw)[ok]
        T_tip_rcm, _, _ = _fk(psm, joints[ok], j)
        q2 = joints[ok] + dq
        out[ok] = cp[ok] @ T_tip_rcm @ np.linalg.inv(_fk(psm, q2, j)[0])
        joints[ok] = q2
    return out, joints


def fit_hand_eye_insertion(p_base: np.ndarray, u: np.ndarray, p_cam: np.ndarray,
                           candidates: np.ndarray | None = None, mad_k: float = 3.0,
                           prior_mm: float = 10.0, point_mm: float = 1.0, max_mm: float = 30.0,
                           min_frames: int = 10, context: str = "hand-eye") -> tuple[HandEyeFit, float]:
    """Rigid ``T`` and a constant insertion correction ``d`` with ``p_cam ≈ T · (p_base + d · u)``.

    A constant insertion error is not rigid (a spherical warp about the RCM): a rigid fit alone
    leaves it in the poses it predicts. ``d`` minimises the Kabsch cost of the corrected points over
    the inliers of the uncorrected robust fit, ``Σ‖T(p + d u) − c‖² / σ² + d² / prior_mm²`` with
    ``σ = max(point_mm, RMS of the uncorrected fit)`` (bounded 1-D search within ``±max_mm``; the prior
    keeps ``d`` near 0 when the shaft directions barely change, where ``d`` and a translation cannot be
    told apart); the returned fit is the robust :func:`~surgcalib.calib.handeye.fit_hand_eye` of the
    corrected points. ``d`` is 0 (the plain rigid fit) with fewer than ``min_frames`` inliers or
    when the search ends at its bound (no well-determined minimum).

    Args:
        p_base: ``[N, 3]`` reported jaw pivots; ``u``: ``[N, 3]`` their derivative w.r.t. q3
            (:func:`insertion_directions`); ``p_cam``: ``[N, 3]`` estimated pivots in the camera (m).
    Returns:
        ``(fit, d)`` with ``d`` in m.
    """
    from scipy.optimize import minimize_scalar

    p_base = np.asarray(p_base, dtype=np.float64)
    u = np.nan_to_num(np.asarray(u, dtype=np.float64))
    p_cam = np.asarray(p_cam, dtype=np.float64)
    fit0 = fit_hand_eye(p_base, p_cam, candidates=candidates, mad_k=mad_k, context=context)
    inl = fit0.inliers
    if int(inl.sum()) < min_frames:
        return fit0, 0.0
    sigma = max(point_mm * 1e-3, fit0.rms)

    def cost(d: float) -> float:
        r = np.asarray(kabsch_umeyama(p_base[inl] + d * u[inl], p_cam[inl]).residuals)
        return float((r ** 2).sum() / sigma ** 2 + d ** 2 / (prior_mm * 1e-3) ** 2)

    res = minimize_scalar(cost, bounds=(-max_mm * 1e-3, max_mm * 1e-3), method="bounded",
                          options={"xatol": 1e-6})
    d = float(res.x)
    if abs(d) > 0.98 * max_mm * 1e-3:
        return fit0, 0.0
    fit = fit_hand_eye(p_base + d * u, p_cam, candidates=candidates, mad_k=mad_k, context=context)
    return fit, d


@dataclass
class BundleResult:
    """Result of :func:`bundle_adjust`.

    Attributes:
        T_cam_ref: ``[4, 4]`` reported frame -> camera, for the *corrected* kinematics.
        dq: ``[6]`` the constant joint correction added to the reported q1..q6 (rad, m).
        rms_px: reprojection RMS (px) over the inlier labels at the result; ``n_inliers``: their count.
        rms_history: that RMS at (the start, the result).
    """

    T_cam_ref: np.ndarray
    dq: np.ndarray
    rms_px: float
    n_inliers: int
    rms_history: tuple[float, float]


def bundle_adjust(psm, T0: np.ndarray, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None,
                  kp2d: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None,
                  keypoints: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7), joints_fit: tuple[int, ...] = (3,),
                  dq0: np.ndarray | float | None = None, prior: tuple[float, ...] = (0.035, 0.035, 0.010),
                  reproj_px: float = 8.0, huber_px: float = 3.0, max_nfev: int = 60) -> BundleResult:
    """One ``T_cam_ref`` and a constant correction of joints ``joints_fit`` from every frame's labels.

    The model keypoints of frame n are ``T · cp_n · T_tip_rcm(q_n) · p_rcm(q_n + dq)`` (the reported
    RCM frame held fixed): the 2D counterpart of :func:`fit_hand_eye_insertion` over *all* labels of
    all frames at once (a bundle adjustment over the hand-eye transform and the joint offsets). A
    constant joint offset is not a rigid motion of the keypoints, so a rigid ``T`` alone fits it with a
    pose error, mostly along the viewing ray where one image says least; with ``dq`` free, the change of
    the shaft direction across frames tells an insertion offset from a translation. Robust
    (``scipy.optimize.least_squares``, Huber at ``huber_px``) on the labels within ``reproj_px`` of the
    start, each tip order resolved at the start; zero-mean Gaussian prior ``prior[j-1]`` (rad, rad, m
    for q1, q2, q3, ...) on each fitted offset (q1 alone is a rotation about the RCM that ``T``
    absorbs: it needs its prior).

    Args:
        T0: ``[4, 4]`` start (e.g. the last hand-eye round), for the kinematics corrected by ``dq0``.
        joints_fit: 1-based joint numbers whose offsets are fitted (default the insertion only).
        dq0: start of the correction (float = q3, or ``[k]`` for q1..qk).
        cp, joints, jaw, kp2d, K, dist, keypoints: as :func:`global_pnp`.
    Returns:
        :class:`BundleResult`.
    Raises:
        DataError: fewer than 6 inlier labels at the start.
    """
    from scipy.optimize import least_squares

    cp, joints, jaw, kp2d, K = _check_inputs(cp, joints, jaw, kp2d, K, dist)
    ok = np.isfinite(cp).all((1, 2)) & np.isfinite(joints).all(1)
    cp, joints, kp2d = cp[ok], joints[ok], kp2d[ok]
    jaw_t = None if jaw is None else torch.as_tensor(np.nan_to_num(np.asarray(jaw)[ok]), dtype=torch.float64)
    start = _joint_correction(dq0)
    fit_idx = np.array([j - 1 for j in joints_fit], dtype=int)
    sig = np.array([prior[j] for j in fit_idx], dtype=np.float64)
    T_tip_rcm, _, _ = _fk(psm, joints, None if jaw is None else np.asarray(jaw)[ok])
    T_ref_rcm = cp @ T_tip_rcm  # the reported RCM frame, held fixed
    q_rep = torch.as_tensor(joints, dtype=torch.float64)

    def points(dq: np.ndarray) -> np.ndarray:  # [N, 7, 3] keypoints in the reported frame
        kp = psm.forward(q_rep + torch.as_tensor(dq), jaw_t).keypoints.numpy()
        return np.einsum("nij,nkj->nki", T_ref_rcm[:, :3, :3], kp) + T_ref_rcm[:, None, :3, 3]

    use = np.zeros(7, bool)
    use[[k - 1 for k in keypoints]] = True
    have = use & np.isfinite(kp2d).all(-1)
    P0 = points(start)
    swapped, err = _resolve_tips(P0, kp2d, have, T0, K)
    uv = np.nan_to_num(_ordered(kp2d, swapped))  # model order
    inl = err < reproj_px
    if int(inl.sum()) < 6:
        raise DataError(f"bundle adjustment: {int(inl.sum())} labels within {reproj_px} px of the start, need 6")
    c = (T0[:3, :3] @ np.nanmean(P0[inl], axis=0)) + T0[:3, 3]  # rotate about the labelled centroid

    def unpack(x):
        R = _exp_so3(x[:3])
        T = np.eye(4)
        T[:3, :3] = R @ T0[:3, :3]
        T[:3, 3] = R @ (T0[:3, 3] - c) + c + x[3:6] * 1e-3
        dq = start.copy()
        dq[fit_idx] += x[6:] * sig
        return T, dq

    def resid(x):
        T, dq = unpack(x)
        r = (_project(T, points(dq), K) - uv)[inl].ravel()
        return np.concatenate([r, (dq[fit_idx] / sig) * huber_px])

    x0 = np.zeros(6 + len(fit_idx))
    sol = least_squares(resid, x0, loss="huber", f_scale=huber_px, x_scale=np.r_[[1e-2] * 3, [1.0] * 3,
                        [1.0] * len(fit_idx)], diff_step=1e-6, max_nfev=max_nfev)
    T, dq = unpack(sol.x)

    def rms(T_: np.ndarray, dq_: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum((_project(T_, points(dq_), K) - uv)[inl] ** 2, -1))))

    return BundleResult(T, dq, rms(T, dq), int(inl.sum()), (rms(T0, start), rms(T, dq)))


def jaw_pivots(psm, init: PnPInit) -> np.ndarray:
    """``[N, 3]`` jaw-pivot (dVRK tool-tip origin) positions in the camera of ``init`` (NaN where not ok)."""
    out = np.full((len(init.ok), 3), np.nan)
    sel = init.ok
    if sel.any():
        pose = PaperPose(torch.as_tensor(init.T_cam_shaft[sel]), torch.as_tensor(init.alpha[sel]),
                         torch.as_tensor(init.theta_l[sel]), torch.as_tensor(init.theta_r[sel]))
        out[sel] = psm.ee_from_paper(pose)[:, :3, 3].numpy()
    return out


def kinematic_init(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None, kp2d: np.ndarray,
                   K: np.ndarray, dist: np.ndarray | None = None,
                   keypoints: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7), rounds: int = 5, tol_deg: float = 0.05,
                   tol_mm: float = 0.1, min_refined: int = 10, mad_k: float = 3.0, seed: int = 0,
                   insertion: bool = False, insertion_prior_mm: float = 10.0, min_spread_mm: float = 2.0,
                   bundle: tuple[int, ...] = (), bundle_prior: tuple[float, ...] = (0.035, 0.035, 0.010),
                   **refine_kw) -> KinematicInitResult:
    """:func:`global_pnp`, :func:`init_from_global`, then up to ``rounds`` of (hand-eye fit, refinement).

    Each round fits ``T_cam_ref`` by :func:`~surgcalib.calib.handeye.fit_hand_eye` of the jaw pivots of
    the current poses against the reported ``cp`` origins (candidates: the refined frames when there
    are at least ``min_refined``, else every ok frame) and refines every frame again from the prior
    of that transform. It stops when ``T_cam_ref`` changes by less than ``tol_deg`` and ``tol_mm`` (at
    the centroid of the reported pivots).

    With ``insertion``, each round's fit also estimates a constant correction of the reported
    insertion q3 (:func:`fit_hand_eye_insertion`, prior ``insertion_prior_mm``), and the next prior
    is built from the corrected kinematics: a constant q3 error (often 5-10 mm on an uncalibrated
    dVRK) moves every prior along its shaft, and the part of that along the viewing ray, which one
    frame's keypoints barely observe, would otherwise stay in the refined poses as a depth bias.
    ``T_cam_ref`` is then the transform of the *corrected* kinematics (the prior's), not the
    rigid fit of the reported ones: the pipeline fits its ``T_cam_base`` afterwards.

    The rounds need 3D spread: when the reported positions span less than ``min_spread_mm`` along
    their thinnest principal axis (a motion along a line), a rigid 3D fit cannot fix the rotation
    about that line, and the global 2D fit (which sees every keypoint's direction) is kept, with no
    rounds.

    With ``bundle`` (1-based joint numbers, e.g. ``(3,)``), the rounds are followed by
    :func:`bundle_adjust` of ``T_cam_ref`` and a constant correction of those joints on every label of
    every frame (started from the last round, prior ``bundle_prior``), and the final refinement starts
    from the prior of its corrected kinematics.

    Args:
        psm, cp, joints, jaw, kp2d, K, dist, keypoints: as :func:`global_pnp`.
        refine_kw: passed to :func:`init_from_global` (``sigma_px``, ``prior_rot_deg``, ...).
    Raises:
        ShapeError, DataError: as :func:`global_pnp`; DataError when fewer than 3 frames are usable.
    """
    glob = global_pnp(psm, cp, joints, jaw, kp2d, K, dist, keypoints=keypoints, seed=seed)
    init = init_from_global(psm, glob, cp, joints, jaw, kp2d, K, dist, keypoints=keypoints, **refine_kw)
    p_base = np.asarray(cp, dtype=np.float64)[:, :3, 3]
    T = glob.T_cam_ref
    centre = np.nanmean(p_base, axis=0)
    history: list[tuple[float, float]] = []
    fit = None
    dq3 = 0.0
    u = insertion_directions(psm, cp, joints, jaw) if insertion else None
    ok_pb = p_base[np.isfinite(p_base).all(1)]
    spread = np.linalg.svd(ok_pb - ok_pb.mean(0), compute_uv=False) / np.sqrt(max(len(ok_pb) - 1, 1))
    n_rounds = max(rounds, 1) if len(spread) == 3 and spread.min() >= min_spread_mm * 1e-3 else 0
    for _ in range(n_rounds):
        cand = init.refined if int(init.refined.sum()) >= min_refined else init.ok
        ctx = f"{psm.name} kinematic init"
        if insertion:
            fit, dq3_new = fit_hand_eye_insertion(p_base, u, jaw_pivots(psm, init), candidates=cand,
                                                  mad_k=mad_k, prior_mm=insertion_prior_mm, context=ctx)
        else:
            fit, dq3_new = fit_hand_eye(p_base, jaw_pivots(psm, init), candidates=cand, mad_k=mad_k,
                                        context=ctx), 0.0
        dR = float(np.degrees(rotation_angle(fit.T_cam_base[:3, :3], T[:3, :3])))
        dt = float(np.linalg.norm((fit.T_cam_base[:3, :3] - T[:3, :3]) @ centre + fit.T_cam_base[:3, 3]
                                  - T[:3, 3]) * 1e3)
        dd = abs(dq3_new - dq3) * 1e3
        history.append((dR, dt))
        T, dq3 = fit.T_cam_base, dq3_new
        cp_c, joints_c = corrected_kinematics(psm, cp, joints, jaw, dq3)
        init = init_from_global(psm, T, cp_c, joints_c, jaw, kp2d, K, dist, keypoints=keypoints, **refine_kw)
        if dR < tol_deg and dt < tol_mm and dd < tol_mm:
            break
    dq = np.zeros(6)
    dq[2] = dq3
    if bundle:
        ba = bundle_adjust(psm, T, cp, joints, jaw, kp2d, K, dist, keypoints=keypoints, joints_fit=tuple(bundle),
                           dq0=dq3, prior=bundle_prior, reproj_px=refine_kw.get("reproj_px", 8.0))
        T, dq = ba.T_cam_ref, ba.dq
        dq3 = float(dq[2])
        cp_c, joints_c = corrected_kinematics(psm, cp, joints, jaw, dq)
        init = init_from_global(psm, T, cp_c, joints_c, jaw, kp2d, K, dist, keypoints=keypoints, **refine_kw)
    init.insertion_offset = float(dq3)
    init.joint_offsets = dq
    init.rounds = len(history)
    return KinematicInitResult(init, glob, T, fit, history, float(dq3), dq)
