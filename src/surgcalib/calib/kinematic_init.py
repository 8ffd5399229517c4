"""A kinematics-based initialisation: one PnP over the whole video, then rounds of hand-eye fit and
per-frame refinement.

The per-frame EPnP of :mod:`surgcalib.calib.pnp` works on the ~5 nearly collinear keypoints of one
frame and is ill-conditioned (the roll about the shaft, and often the depth, are barely observed).
:func:`kinematic_init` uses the reported kinematics of *all* frames instead: the global PnP
(:mod:`surgcalib.calib.global_pnp`), its kinematic prior refined per frame (:mod:`surgcalib.calib.prior`),
then alternately a hand-eye fit of the refined jaw pivots and the refinement again from the prior of
that fit. A 2D fit of one rigid transform to kinematics whose error is not rigid is poorly conditioned
in rotation when the workspace is small; the 3D hand-eye fit of the refined poses is not.

Conventions (OpenCV camera, ``T_a_b`` maps b-coordinates into a): docs/conventions.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from surgcalib.calib.config import InitConfig
from surgcalib.calib.global_pnp import GlobalPnP, global_pnp
from surgcalib.calib.handeye import HandEyeFit, fit_hand_eye
from surgcalib.calib.insertion import (
    InsertionEstimate,
    confounder_directions,
    corrected_kinematics,
    fit_insertion,
    insertion_directions,
)
from surgcalib.calib.pnp import PnPInit
from surgcalib.calib.prior import PriorInit, init_from_prior
from surgcalib.calib.reported import check_inputs
from surgcalib.calib.stereo_init import (
    N_EXACT,
    DepthScale,
    RightLabels,
    compared_points,
    depth_scale,
    scale_depth,
    shift_reference,
)
from surgcalib.errors import ShapeError
from surgcalib.geometry.se3 import rotation_angle
from surgcalib.kinematics import PaperPose

MIN_REFINED = 10
"""The hand-eye fit of a round uses the refined frames when there are at least this many, else every ok one."""
MIN_SPREAD_MM = 2.0
"""The rounds run only when the reported positions span at least this along their thinnest axis."""
MAD_K = 3.0
"""Outlier rule of each round's hand-eye fit (:func:`~surgcalib.calib.handeye.fit_hand_eye`)."""


@dataclass
class KinematicInitResult:
    """Result of :func:`kinematic_init`.

    Attributes:
        init: the final per-frame poses.
        T_prior: ``[N, 4, 4]`` the kinematic prior of ``init`` (NaN where the kinematics are invalid).
        refined: ``[N]`` bool, the frame's pose is the per-frame refinement (else the prior).
        prior_rms_px: ``[N]`` reprojection RMS (px) of the prior over the frame's labels.
        glob: the global PnP the rounds started from.
        T_cam_ref: ``[4, 4]`` the last hand-eye fit (reported frame -> camera, for the corrected
            kinematics when ``insertion.accepted``), the transform of ``T_prior``.
        fit: that hand-eye fit; None when no round ran (too little spread).
        history: per round, ``(rotation change deg, translation change mm at the centroid)`` of ``T_cam_ref``.
        rounds: rounds run (``len(history)``).
        insertion: the insertion correction of the last round and its evidence (not estimated: default).
        depth: the depth scale from the right view applied to the final poses (not measured: default).
    """

    init: PnPInit
    T_prior: np.ndarray
    refined: np.ndarray
    prior_rms_px: np.ndarray
    glob: GlobalPnP
    T_cam_ref: np.ndarray
    fit: HandEyeFit | None
    history: list[tuple[float, float]]
    rounds: int
    insertion: InsertionEstimate = field(default_factory=InsertionEstimate)
    depth: DepthScale = field(default_factory=DepthScale)


def jaw_pivots(psm, init: PnPInit) -> np.ndarray:
    """``[N, 3]`` jaw-pivot (dVRK tool-tip origin) positions in the camera of ``init`` (NaN where not ok)."""
    out = np.full((len(init.ok), 3), np.nan)
    sel = init.ok
    if sel.any():
        pose = PaperPose(torch.as_tensor(init.T_cam_shaft[sel]), torch.as_tensor(init.alpha[sel]),
                         torch.as_tensor(init.theta_l[sel]), torch.as_tensor(init.theta_r[sel]))
        out[sel] = psm.ee_from_paper(pose)[:, :3, 3].numpy()
    return out


def _n_rounds(p_base: np.ndarray, cfg: InitConfig) -> int:
    """``cfg.rounds``, or 0 when the motion is (nearly) a line: a rigid 3D fit cannot fix the rotation
    about it, and the global 2D fit (which sees every keypoint's direction) is kept."""
    ok = p_base[np.isfinite(p_base).all(1)]
    spread = np.linalg.svd(ok - ok.mean(0), compute_uv=False) / np.sqrt(max(len(ok) - 1, 1))
    return cfg.rounds if len(spread) == 3 and spread.min() >= MIN_SPREAD_MM * 1e-3 else 0


def _change(T_new: np.ndarray, T: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation mm at ``centre``) between two transforms."""
    dR = float(np.degrees(rotation_angle(T_new[:3, :3], T[:3, :3])))
    dt = float(np.linalg.norm((T_new[:3, :3] - T[:3, :3]) @ centre + T_new[:3, 3] - T[:3, 3]) * 1e3)
    return dR, dt


def kinematic_init(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None, kp2d: np.ndarray,
                   K: np.ndarray, cfg: InitConfig, dist: np.ndarray | None = None,
                   seed: int = 0, right: RightLabels | None = None) -> KinematicInitResult:
    """Global PnP, refinement from its prior, then up to ``cfg.rounds`` of (hand-eye fit, refinement).

    Each round fits ``T_cam_ref`` by :func:`~surgcalib.calib.handeye.fit_hand_eye` of the jaw pivots of
    the current poses against the reported ``cp`` origins and refines every frame again from the prior
    of that transform; it stops when ``T_cam_ref`` (and the insertion correction) change by less than
    ``cfg.round_tol_deg`` / ``cfg.round_tol_mm``. With ``cfg.use_insertion(N)``, each round's fit is
    :func:`~surgcalib.calib.insertion.fit_insertion` and the next prior is built from the kinematics
    corrected by what it identified: a constant q3 error moves every prior along its shaft, and the part
    along the viewing ray, which one frame's keypoints barely observe, would stay as a depth bias.

    Args:
        psm, cp, joints, jaw, kp2d, K, dist, seed: as :func:`surgcalib.calib.global_pnp.global_pnp`.
        cfg: the initialisation settings.
        right: the right image's labels of the same frames, or None. With them, the global PnP's
            transform and every round's poses are scaled along the viewing rays to where the labels
            triangulate (:mod:`surgcalib.calib.stereo_init`).
    Raises:
        ShapeError, DataError: as :func:`~surgcalib.calib.global_pnp.global_pnp`; ShapeError also when
            ``right`` has another number of frames.
    """
    if right is not None and len(right.kp) != len(joints):
        raise ShapeError(f"right keypoints: expected [{len(joints)}, 7, 2] like the joints, got {list(right.kp.shape)}")
    glob = global_pnp(psm, cp, joints, jaw, kp2d, K, cfg, dist, seed=seed)
    tri = None if right is None else right.triangulated(check_inputs(cp, joints, jaw, kp2d, K, dist)[3])
    T = _stereo_reference(psm, glob.T_cam_ref, cp, joints, jaw, kp2d, K, cfg, dist, tri)
    cur, depth = _stereo_scaled(psm, init_from_prior(psm, T, cp, joints, jaw, kp2d, K, cfg, dist), tri)
    p_base = np.asarray(cp, dtype=np.float64)[:, :3, 3]
    centre = np.nanmean(p_base, axis=0)
    use_ins = cfg.use_insertion(len(joints))
    u = insertion_directions(psm, cp, joints, jaw) if use_ins else None
    W = confounder_directions(psm, cp, joints, jaw) if use_ins else None
    fit, est, history = None, InsertionEstimate(), []
    for _ in range(_n_rounds(p_base, cfg)):
        cand = cur.refined if int(cur.refined.sum()) >= MIN_REFINED else cur.init.ok
        ctx = f"{psm.name} kinematic init"
        if use_ins:
            fit, new = fit_insertion(p_base, u, jaw_pivots(psm, cur.init), W, candidates=cand, mad_k=MAD_K,
                                     prior_mm=cfg.insertion_prior_mm, context=ctx)
        else:
            fit, new = fit_hand_eye(p_base, jaw_pivots(psm, cur.init), candidates=cand, mad_k=MAD_K,
                                    context=ctx), est
        dR, dt = _change(fit.T_cam_base, T, centre)
        dd = abs(new.offset_m - est.offset_m) * 1e3
        history.append((dR, dt))
        T, est = fit.T_cam_base, new
        cp_c, joints_c = corrected_kinematics(psm, cp, joints, jaw, est.offset_m)
        cur, depth = _stereo_scaled(psm, init_from_prior(psm, T, cp_c, joints_c, jaw, kp2d, K, cfg, dist), tri)
        if dR < cfg.round_tol_deg and dt < cfg.round_tol_mm and dd < cfg.round_tol_mm:
            break
    return KinematicInitResult(cur.init, cur.T_prior, cur.refined, cur.prior_rms_px, glob, T, fit, history,
                               len(history), est, depth)


def _stereo_reference(psm, T_cam_ref, cp, joints, jaw, kp2d, K, cfg: InitConfig, dist,
                      tri: np.ndarray | None) -> np.ndarray:
    """``T_cam_ref`` moved along the viewing ray by the depth scale of its kinematic prior against the
    triangulated labels (unchanged without them, or where too few measure it)."""
    if tri is None:
        return T_cam_ref
    prior = init_from_prior(psm, T_cam_ref, cp, joints, jaw, kp2d, K, cfg, dist, refine=False).init
    posed = compared_points(psm, prior)
    depth = depth_scale(posed, tri, N_EXACT)
    if not depth.applied:
        return T_cam_ref
    return shift_reference(T_cam_ref, np.nanmedian(posed[:, 0], axis=0), depth.scale)


def _stereo_scaled(psm, cur: PriorInit, tri: np.ndarray | None) -> tuple[PriorInit, DepthScale]:
    """The per-frame poses of ``cur`` scaled along their rays by their depth scale against the
    triangulated labels (:mod:`surgcalib.calib.stereo_init`; unchanged without them)."""
    if tri is None:
        return cur, DepthScale()
    depth = depth_scale(compared_points(psm, cur.init), tri, N_EXACT)
    if not depth.applied:
        return cur, depth
    return replace(cur, init=scale_depth(cur.init, depth.scale)), depth
