"""One PnP over the whole video: ``T_cam_ref`` from every frame's labels through the reported kinematics.

Every labelled keypoint of every frame is placed by the forward kinematics of the reported joints in
the arm's reported frame (``p_ref = cp_n · T_tip_rcm(q_n) · p_rcm(q_n)``), which spans the whole
workspace, and a single ``T_cam_ref`` is solved for by EPnP + RANSAC (OpenCV) and Levenberg-Marquardt
on the inliers. RANSAC runs twice: on what no labelling convention changes (the jaw-pivot dot and the
midpoint of each interchangeable pair labelled in full, :mod:`surgcalib.calib.pairs`), and on the labels
as given (tips as their midpoint); each start is refined by rounds that resolve every frame's pair
assignment under the current pose and use every label, and the result with more inliers is kept.
``T_cam_ref`` is itself a hand-eye estimate (the reported frame is the arm's ``base_frame``).

The errors are compared in millimetres at each label's depth (:func:`~surgcalib.calib.pnp.px_per_mm`), and
the inlier threshold is ``InitConfig.inlier_mm`` or, where the labels' errors are larger across the video
(kinematic errors, a model that is not exactly the instrument), their median + ``mad_k`` · 1.4826 · MAD
(:func:`~surgcalib.calib.pnp.robust_limit`): a gross outlier is still rejected, a systematic error does not
reject every label.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from surgcalib.calib.config import InitConfig
from surgcalib.calib.pairs import PAIRS, apply_order, resolve_pairs, swapped
from surgcalib.calib.pnp import (
    RANSAC_SLACK,
    apparent_px_per_mm,
    keypoint_mask,
    point_depths,
    pose_from_rvec,
    px_per_mm,
    robust_limit,
)
from surgcalib.calib.reported import check_inputs, reference_keypoints, valid_frames
from surgcalib.errors import DataError
from surgcalib.geometry.camera import project_rigid_np

RANSAC_ITERS = 500
"""RANSAC iterations of the global PnP (thousands of correspondences, a small outlier share)."""
REFINE_ROUNDS = 3
"""Rounds of (pair assignment, inlier set, LM) after RANSAC."""
_PIVOT = 2  # 0-based index of the jaw-pivot dot (id 3), the one dot no convention moves


@dataclass
class GlobalPnP:
    """Result of :func:`global_pnp`.

    Attributes:
        T_cam_ref: ``[4, 4]`` the arm's reported frame -> left camera (m).
        inliers: ``[N, 7]`` bool, label k of frame n was an inlier of the final fit.
        swapped: ``[N]`` bool, the tip labels of the frame were used in swapped order.
        order: ``[N, 7]`` int, model keypoint k was matched with label ``order[n, k]``.
        rms_px: reprojection RMS (px) over all inliers.
        n_points: correspondences available (labelled keypoints on frames with valid kinematics).
        n_inliers: inlier correspondences.
        per_frame_rms: ``[N]`` reprojection RMS (px) over each frame's inliers (NaN: none).
        points_ref: ``[N, 7, 3]`` the FK keypoints in the reported frame (m), model order.
        inlier_mm: the inlier threshold of the final fit (mm at each label's depth).
    """

    T_cam_ref: np.ndarray
    inliers: np.ndarray
    swapped: np.ndarray
    order: np.ndarray
    rms_px: float
    n_points: int
    n_inliers: int
    per_frame_rms: np.ndarray
    points_ref: np.ndarray
    inlier_mm: float


def _ransac_sets(P: np.ndarray, kp2d: np.ndarray, have: np.ndarray):
    """The two RANSAC inputs ``(obj, img)``: the labels as given (tips as their midpoint), and the
    convention-free points (the pivot dot, each fully labelled pair's midpoint)."""
    tips = list(PAIRS[0])
    body = have.copy()
    body[:, tips] = False
    both = have[:, tips].all(1)
    yield (np.concatenate([P[body], P[both][:, tips].mean(1)]),
           np.concatenate([kp2d[body], kp2d[both][:, tips].mean(1)]))
    obj, img = [P[have[:, _PIVOT], _PIVOT]], [kp2d[have[:, _PIVOT], _PIVOT]]
    for a, b in PAIRS:
        both = have[:, a] & have[:, b]
        obj.append(P[both][:, [a, b]].mean(1))
        img.append(kp2d[both][:, [a, b]].mean(1))
    yield np.concatenate(obj), np.concatenate(img)


def _apparent_scale(P: np.ndarray, kp2d: np.ndarray, have: np.ndarray) -> float:
    """Median over frames with >= 3 labels of :func:`~surgcalib.calib.pnp.apparent_px_per_mm` (px per mm);
    where no frame has 3 (the jaw tips alone, as ``detect`` writes them), the same of every label of every
    frame together, whose spread is the workspace's."""
    s = [apparent_px_per_mm(P[i, h], kp2d[i, h]) for i, h in enumerate(have) if h.sum() >= 3]
    if not s and have.sum() >= 3:
        s = [apparent_px_per_mm(P[have], kp2d[have])]
    s = np.asarray(s, dtype=np.float64)
    s = s[np.isfinite(s) & (s > 0)]
    if not len(s):
        raise DataError("global PnP: fewer than 3 labelled keypoints with valid kinematics")
    return float(np.median(s))


def _ransac(obj: np.ndarray, img: np.ndarray, K: np.ndarray, thr_px: float, seed: int):
    if len(obj) < 6:
        raise DataError(f"global PnP: {len(obj)} usable correspondences (labelled keypoints on frames with "
                        f"valid kinematics), need at least 6")
    cv2.setRNGSeed(seed)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            np.ascontiguousarray(obj), np.ascontiguousarray(img), K, None, iterationsCount=RANSAC_ITERS,
            reprojectionError=thr_px, confidence=0.9999, flags=cv2.SOLVEPNP_EPNP)
    except cv2.error as exc:
        raise DataError(f"global PnP: OpenCV failed on {len(obj)} correspondences: {exc}") from exc
    if not ok or inl is None or len(inl) < 6:
        raise DataError(f"global PnP: RANSAC found no pose with >= 6 inliers among {len(obj)} correspondences")
    inl = inl.ravel()
    return cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)


def _resolve(P, kp2d, have, rvec, tvec, K):
    return resolve_pairs(project_rigid_np(pose_from_rvec(rvec, tvec), np.nan_to_num(P), K), kp2d, have)


def _errors_mm(P, kp2d, have, rvec, tvec, K, cfg: InitConfig):
    """The pair assignment under a pose, each label's error in mm at its depth ``[N, 7]`` (inf: none) and
    the inlier threshold (mm): ``inlier_mm``, or the errors' :func:`~surgcalib.calib.pnp.robust_limit`."""
    res = _resolve(P, kp2d, have, rvec, tvec, K)
    with np.errstate(invalid="ignore"):
        e_mm = res.err / px_per_mm(K, point_depths(pose_from_rvec(rvec, tvec), np.nan_to_num(P)))
    e_mm = np.where(have & np.isfinite(e_mm), e_mm, np.inf)
    return res, e_mm, max(cfg.inlier_mm, robust_limit(e_mm, cfg.mad_k))


def _refine_rounds(P, kp2d, have, rvec, tvec, K, cfg: InitConfig):
    """Rounds of (pair assignment, inlier set, LM) from a RANSAC pose: ``(rvec, tvec, assignment,
    errors mm [N, 7], threshold mm)`` (:func:`_errors_mm` of the final pose)."""
    for _ in range(REFINE_ROUNDS):
        res, e_mm, thr = _errors_mm(P, kp2d, have, rvec, tvec, K, cfg)
        inl_m = e_mm < thr  # model order
        if inl_m.sum() < 6:
            raise DataError(f"global PnP: only {int(inl_m.sum())} inliers after refinement (threshold "
                            f"{thr:.2f} mm at the instrument's depth); the labels and the kinematics disagree")
        uv = apply_order(kp2d, res.order)
        rvec, tvec = cv2.solvePnPRefineLM(np.ascontiguousarray(P[inl_m]), np.ascontiguousarray(uv[inl_m]), K,
                                          None, rvec, tvec)
    return (rvec, tvec) + _errors_mm(P, kp2d, have, rvec, tvec, K, cfg)


def _best_start(P, kp2d, have, K, cfg: InitConfig, seed: int):
    """:func:`_refine_rounds` from each RANSAC set (its threshold: ``inlier_mm`` at the labels' apparent
    scale, :data:`~surgcalib.calib.pnp.RANSAC_SLACK` times); the most labels within ``inlier_mm``, then
    the lowest error of those, wins."""
    best, key, error = None, None, None
    thr_px = RANSAC_SLACK * cfg.inlier_mm * _apparent_scale(P, kp2d, have)
    for obj, img in _ransac_sets(P, kp2d, have):
        try:
            sol = _refine_rounds(P, kp2d, have, *_ransac(obj, img, K, thr_px, seed), K, cfg)
        except DataError as exc:
            error = error or exc
            continue
        inl = sol[3] < cfg.inlier_mm  # compared at the same threshold: each start's own may differ
        k = (int(inl.sum()), -float((sol[3][inl] ** 2).sum()))
        if best is None or k > key:
            best, key = sol, k
    if best is None:
        raise error
    return best


def global_pnp(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None, kp2d: np.ndarray,
               K: np.ndarray, cfg: InitConfig, dist: np.ndarray | None = None, seed: int = 0) -> GlobalPnP:
    """One rigid ``T_cam_ref`` for the whole video from every frame's labels and reported kinematics.

    Args:
        psm: a :class:`surgcalib.kinematics.PSM`.
        cp: ``[N, 4, 4]`` reported ``measured_cp`` (tool tip in the arm's reported frame).
        joints: ``[N, 6]`` reported joints; ``jaw``: ``[N]`` or None (closed).
        kp2d: ``[N, 7, 2]`` this arm's keypoints 1..7 in pixels (NaN = missing); undistorted when
            ``dist`` is None, else they are undistorted here.
        K: ``[3, 3]`` intrinsics of the image the keypoints are in.
        cfg: ``keypoints`` (which of 1..7 may be used), ``inlier_mm`` and ``mad_k`` (the inlier
            threshold, see the module docstring).
    Raises:
        ShapeError: inputs of the wrong shape. DataError: fewer than 6 usable correspondences or no
            RANSAC solution.
    """
    cp, joints, jaw, kp2d, K = check_inputs(cp, joints, jaw, kp2d, K, dist)
    frame_ok = valid_frames(cp, joints)
    P = np.full((len(joints), 7, 3), np.nan)
    if frame_ok.any():
        P[frame_ok] = reference_keypoints(psm, cp[frame_ok], joints[frame_ok],
                                          None if jaw is None else jaw[frame_ok])
    have = keypoint_mask(cfg.keypoints) & np.isfinite(kp2d).all(-1) & frame_ok[:, None]
    rvec, tvec, res, e_mm, thr = _best_start(P, kp2d, have, K, cfg, seed)
    inl_m = e_mm < thr
    e2 = np.where(inl_m, res.err, 0.0) ** 2
    cnt = inl_m.sum(1)
    per_frame = np.where(cnt > 0, np.sqrt(e2.sum(1) / np.maximum(cnt, 1)), np.nan)
    rms = float(np.sqrt(e2.sum() / max(int(inl_m.sum()), 1)))
    inliers = np.zeros_like(inl_m)
    np.put_along_axis(inliers, res.order, inl_m, axis=1)  # label order
    return GlobalPnP(pose_from_rvec(rvec, tvec), inliers, swapped(res.order), res.order, rms, int(have.sum()),
                     int(inl_m.sum()), per_frame, P, thr)
