"""Step 1 of the method: per-frame instrument pose from 2D keypoints by EPnP + RANSAC (OpenCV).

The 3D model keypoints come from the forward kinematics of the *raw* joints, expressed in the shaft
frame (they depend only on the wrist and jaw joints, α = q5, θ_l/θ_r = q6 ± jaw/2); OpenCV's
``solvePnPRansac`` (EPnP minimal solver) then ``solvePnPRefineLM`` on the inliers gives
``T_cam_shaft``. The labels of the jaw tips and of the two dot pairs are interchangeable
(:mod:`surgcalib.calib.pairs`), so every assignment of each labelled pair is tried and the one with the
most inliers (then the lowest RMS) kept. Frames where this fails are excluded and counted by reason.

No gate is in pixels: a label is an inlier within ``InitConfig.inlier_mm`` millimetres at the
instrument's depth (:func:`px_per_mm`), so the same setting holds at any resolution, focal length and
instrument distance, and a frame's solution is rejected for its RMS only when that RMS is an outlier
among the frames (:func:`robust_limit`), so a model that is not exactly the instrument, which raises
every frame's RMS, does not remove frames wholesale.
Conventions: docs/conventions.md (OpenCV camera, ``T_cam_shaft`` maps shaft into camera coordinates).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from surgcalib.calib.config import InitConfig
from surgcalib.calib.pairs import pair_orders, swapped
from surgcalib.errors import ShapeError
from surgcalib.kinematics import PaperPose

TIP_IDS = (4, 5)
"""Per-arm keypoint numbers of the jaw tips (left, right), whose labels may be swapped."""
TOO_FEW_POINTS = "too few keypoints"
"""The failure counted for a frame with fewer than ``min_points`` usable keypoints (``PnPInit.failures``)."""
RMS_OUTLIER = "reprojection RMS an outlier among the frames"
"""The failure counted for a frame whose RMS exceeds :func:`robust_limit` of all frames' RMS."""
MAD_SIGMA = 1.4826
"""Standard deviations per median absolute deviation of a normal distribution."""
RMS_SPREAD = 0.25
"""The spread of the frames' RMS that the RMS gate assumes at the least, as a share of ``inlier_mm`` (the
label noise of a labeller or detector): exact labels give a MAD near 0, which alone would reject every
frame with any noise."""
RANSAC_SLACK = 2.0
"""RANSAC's threshold is this times ``inlier_mm`` at the frame's apparent scale (:func:`apparent_px_per_mm`,
a lower bound of the true scale where the instrument is foreshortened); the final inliers use the solved depth."""


@dataclass
class PnPInit:
    """Per-frame initialisation of one arm (from :func:`pnp_init` or the kinematic initialisation).

    Attributes:
        T_cam_shaft: ``[N, 4, 4]`` float64, NaN where ``ok`` is False.
        alpha, theta_l, theta_r: ``[N]`` the paper's joint parameters from the reported joints.
        ok: ``[N]`` bool, the frame has a pose that passed the checks.
        rms_px: ``[N]`` reprojection RMS over the inliers (NaN where no solution).
        n_points: ``[N]`` keypoints available; ``n_inliers``: ``[N]`` inliers of the pose.
        swapped: ``[N]`` bool, the tip labels were used in swapped order.
        order: ``[N, 7]`` int, model keypoint k was matched with label ``order[n, k]`` (all pairs).
        failures: reason -> count of the frames that failed.
    """

    T_cam_shaft: np.ndarray
    alpha: np.ndarray
    theta_l: np.ndarray
    theta_r: np.ndarray
    ok: np.ndarray
    rms_px: np.ndarray
    n_points: np.ndarray
    n_inliers: np.ndarray
    swapped: np.ndarray
    order: np.ndarray
    failures: dict[str, int] = field(default_factory=dict)


def paper_joints(joints: np.ndarray, jaw: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(α, θ_l, θ_r) from dVRK joints ``[N, 6]`` and jaw opening ``[N]`` (None = closed; clamped at 0)."""
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 2 or joints.shape[1] != 6:
        raise ShapeError(f"joints: expected [N, 6], got {list(joints.shape)}")
    opening = np.zeros(len(joints)) if jaw is None else np.clip(np.asarray(jaw, dtype=np.float64), 0, None)
    return joints[:, 4].copy(), joints[:, 5] + opening / 2, joints[:, 5] - opening / 2


def shaft_keypoints(psm, alpha: np.ndarray, theta_l: np.ndarray, theta_r: np.ndarray) -> np.ndarray:
    """Model keypoints 1..7 in the shaft frame, ``[N, 7, 3]`` (m), for the given wrist/jaw angles."""
    n = len(alpha)
    eye = torch.eye(4, dtype=torch.float64).expand(n, 4, 4)
    pose = PaperPose(eye, torch.as_tensor(alpha, dtype=torch.float64),
                     torch.as_tensor(theta_l, dtype=torch.float64),
                     torch.as_tensor(theta_r, dtype=torch.float64))
    return psm.keypoints_from_paper(pose).detach().cpu().numpy()


def pose_from_rvec(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """``[4, 4]`` pose of OpenCV's ``(rvec, tvec)`` (a rotation vector and a translation)."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0], np.ravel(tvec)
    return T


def keypoint_mask(keypoints: tuple[int, ...]) -> np.ndarray:
    """``[7]`` bool: which of the per-arm keypoints 1..7 may be used."""
    use = np.zeros(7, bool)
    use[[k - 1 for k in keypoints]] = True
    return use


def px_per_mm(K: np.ndarray, depth_m: np.ndarray | float) -> np.ndarray:
    """Pixels per millimetre at camera depth ``depth_m`` (m): the image scale of an object there (mean
    focal length / depth); NaN where the depth is not positive."""
    d = np.asarray(depth_m, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(d > 0, 0.5 * (K[0, 0] + K[1, 1]) / d * 1e-3, np.nan)


def point_depths(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Camera depth (m) of points ``P [..., 3]`` under ``T [..., 4, 4]`` (broadcast)."""
    return np.einsum("...j,...j->...", T[..., 2, :3], P) + T[..., 2, 3]


def apparent_px_per_mm(obj: np.ndarray, img: np.ndarray) -> float:
    """Pixels per millimetre from the spread of labels ``img [M, 2]`` (px) against that of their model
    points ``obj [M, 3]`` (m) before any pose is known; foreshortening makes it at most the true scale."""
    s3 = np.sqrt(((obj - obj.mean(0)) ** 2).sum(1).mean()) * 1e3
    s2 = np.sqrt(((img - img.mean(0)) ** 2).sum(1).mean())
    return float(s2 / s3) if s3 > 0 else np.nan


def robust_limit(values: np.ndarray, k: float, min_spread: float = 0.0) -> float:
    """``median + k · max(1.4826 · MAD, min_spread)`` of the finite ``values`` (inf when none): a value
    above it is an outlier among its peers, however large they all are."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if not len(v):
        return np.inf
    med = float(np.median(v))
    return med + k * max(MAD_SIGMA * float(np.median(np.abs(v - med))), float(min_spread))


def _solve(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray | None, inlier_mm: float,
           seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float] | None:
    """EPnP-RANSAC then LM refinement; (rvec, tvec, inlier idx, rms px, px per mm of the inliers) or None."""
    thr = RANSAC_SLACK * inlier_mm * apparent_px_per_mm(obj, img)
    if not np.isfinite(thr) or thr <= 0:
        return None
    cv2.setRNGSeed(seed)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj, img, K, dist, iterationsCount=200, reprojectionError=thr, confidence=0.999,
            flags=cv2.SOLVEPNP_EPNP)
    except cv2.error:
        return None
    if not ok or inl is None or len(inl) < 4:
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
    # Re-collect inliers after refinement at the solved depth (refinement can bring an outlier back in).
    scale = px_per_mm(K, point_depths(pose_from_rvec(rvec, tvec), obj))
    inl = np.flatnonzero(err < inlier_mm * scale)
    if len(inl) < 4:
        return None
    return rvec, tvec, inl, float(np.sqrt(np.mean(err[inl] ** 2))), float(scale[inl].mean())


def _best_assignment(model: np.ndarray, kp: np.ndarray, have: np.ndarray, K: np.ndarray,
                     dist: np.ndarray | None, inlier_mm: float, seed: int):
    """One frame: EPnP of every pair assignment (:func:`~surgcalib.calib.pairs.pair_orders`); the
    solution with the most inliers, then the lowest RMS: ``((rvec, tvec, inl, rms, scale), order)`` or None."""
    best = None
    for order in pair_orders(have):
        h = have[order]
        obj = np.ascontiguousarray(model[h])
        img = np.ascontiguousarray(kp[order][h])
        sol = _solve(obj, img, K, dist, inlier_mm, seed)
        if sol is not None and (best is None or (len(sol[2]), -sol[3]) > (len(best[0][2]), -best[0][3])):
            best = (sol, order)
    return best


def pnp_init(psm, joints: np.ndarray, jaw: np.ndarray | None, kp2d: np.ndarray, K: np.ndarray,
             cfg: InitConfig, dist: np.ndarray | None = None, seed: int = 0) -> PnPInit:
    """EPnP + RANSAC initialisation of ``T_cam_shaft`` for every frame of one arm.

    Args:
        psm: a :class:`surgcalib.kinematics.PSM`.
        joints: ``[N, 6]`` raw (reported) joints; ``jaw``: ``[N]`` or None.
        kp2d: ``[N, 7, 2]`` this arm's keypoints 1..7 in pixels (NaN = missing), undistorted when
            ``dist`` is None.
        K: ``[3, 3]`` intrinsics of the image the keypoints are in.
        cfg: ``keypoints``, ``inlier_mm`` (inlier threshold at the instrument's depth), ``mad_k`` (a
            frame whose RMS in mm at its depth exceeds :func:`robust_limit` of all frames' fails),
            ``min_points``, ``depth_range``.
        seed: RANSAC seed (frame i uses ``seed + i``).
    Returns:
        :class:`PnPInit`; frames that fail are flagged, never dropped silently.
    """
    kp2d = np.asarray(kp2d, dtype=np.float64)
    n = len(joints)
    if kp2d.shape != (n, 7, 2):
        raise ShapeError(f"kp2d: expected [{n}, 7, 2] (keypoints 1..7 of one arm), got {list(kp2d.shape)}")
    K = np.asarray(K, dtype=np.float64)
    dist = None if dist is None else np.asarray(dist, dtype=np.float64)
    alpha, th_l, th_r = paper_joints(joints, jaw)
    model = shaft_keypoints(psm, alpha, th_l, th_r)
    use = keypoint_mask(cfg.keypoints)
    T = np.full((n, 4, 4), np.nan)
    ok = np.zeros(n, bool)
    rms = np.full(n, np.nan)
    n_pts = np.zeros(n, int)
    n_inl = np.zeros(n, int)
    order = np.tile(np.arange(7), (n, 1))
    rms_mm = np.full(n, np.nan)
    fail: Counter[str] = Counter()
    for i in range(n):
        have = use & np.isfinite(kp2d[i]).all(axis=1)
        n_pts[i] = have.sum()
        if n_pts[i] < cfg.min_points:
            fail[TOO_FEW_POINTS] += 1
            continue
        best = _best_assignment(model[i], kp2d[i], have, K, dist, cfg.inlier_mm, seed + i)
        if best is None:
            fail["PnP found no solution"] += 1
            continue
        (rvec, tvec, inl, err, scale), order[i] = best
        Ti = pose_from_rvec(rvec, tvec)
        rms[i], n_inl[i] = err, len(inl)
        if not cfg.depth_range[0] <= Ti[2, 3] <= cfg.depth_range[1]:
            fail["depth out of range"] += 1
            continue
        T[i], ok[i], rms_mm[i] = Ti, True, err / scale
    high = ok & (rms_mm > robust_limit(rms_mm[ok], cfg.mad_k, RMS_SPREAD * cfg.inlier_mm))
    if high.any():
        fail[RMS_OUTLIER] += int(high.sum())
        ok &= ~high
        T[high] = np.nan
    return PnPInit(T, alpha, th_l, th_r, ok, rms, n_pts, n_inl, swapped(order), order, dict(fail))
