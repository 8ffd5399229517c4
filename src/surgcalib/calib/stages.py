"""The stages of one arm's calibration, as functions over one state object (:mod:`.state`).

:func:`arm_stages` lists the stages of a method: ``init``, then for ``surgcalib`` ``phase1``, ``phase2`` and
``final``, then ``handeye``, and for ``surgcalib`` ``select`` (the comparison with simpler estimates on
held-out frames). docs/calibration.md describes the method.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from surgcalib.calib.handeye import fit_hand_eye
from surgcalib.calib.jaw_length import fit_jaw_length
from surgcalib.calib.observations import problem
from surgcalib.calib.phases import final_terms, run_phase1, run_phase2
from surgcalib.calib.pnp import PnPInit
from surgcalib.calib.problem import N_PARAMS
from surgcalib.calib.rcm import RCMEstimate, estimate_rcm
from surgcalib.calib.select import (
    Candidate,
    choose,
    cross_validated_errors,
    fold_ids,
    held_out_predictor,
)
from surgcalib.calib.state import ArmContext, ArmState
from surgcalib.errors import DataError
from surgcalib.kinematics import PaperPose

#: Frames kept for the diagnostics' silhouette overlays.
N_OVERLAYS = 6


def _paper(init: PnPInit, sel: np.ndarray) -> PaperPose:
    return PaperPose(torch.as_tensor(init.T_cam_shaft[sel]), torch.as_tensor(init.alpha[sel]),
                     torch.as_tensor(init.theta_l[sel]), torch.as_tensor(init.theta_r[sel]))


# --------------------------------------------------------------------------------------------------
def kinematic_summary(kin) -> dict[str, Any]:
    """What the kinematic initialisation decided, for ``calibration.json``: rounds and the insertion."""
    ins = kin.insertion
    return {"init_rounds": int(kin.rounds),
            "init_depth_scale": kin.depth.to_dict(),
            "init_insertion_correction_mm": float(ins.offset_m) * 1e3,
            "init_insertion": {"accepted": bool(ins.accepted), "reason": ins.reason,
                               "estimate_mm": float(ins.estimate_m) * 1e3,
                               "ci_mm": [float(v) * 1e3 for v in ins.ci_m], "frames": int(ins.n_frames)}}


def stage_init(ctx: ArmContext, st: ArmState) -> None:
    """Step 1: per-frame poses (kinematic init or per-frame EPnP); at least 3 frames must succeed."""
    from surgcalib.calib.kinematic_init import kinematic_init
    from surgcalib.calib.pnp import TOO_FEW_POINTS, pnp_init

    cfg, inp, fr = ctx.cfg, ctx.inputs, ctx.frames
    t0 = time.perf_counter()
    st.init = None
    if cfg.init_method == "kinematic" and cfg.init.jaw_length:
        jl = fit_jaw_length(ctx.psm, inp.cp[fr], inp.joints[fr], ctx.jaw, inp.kp[fr], ctx.K_work, cfg.init,
                            seed=cfg.seed)
        st.jaw_length = jl.length_m if jl.accepted else None
        ctx.use_jaw_length(st.jaw_length)
        st.init_summary["jaw_length"] = jl.to_dict()
    if cfg.init_method == "kinematic":
        try:
            kin = kinematic_init(ctx.psm, inp.cp[fr], inp.joints[fr], ctx.jaw, inp.kp[fr], ctx.K_work, cfg.init,
                                 seed=cfg.seed, right=ctx.right_labels())
            st.init = kin.init
            st.init_summary.update(kinematic_summary(kin))
        except DataError as exc:  # no global fit (too few or contradictory keypoints): per-frame EPnP instead
            st.init_summary["init_fallback"] = f"per-frame EPnP, since the kinematic initialisation failed: {exc}"
    if st.init is None:
        st.init = pnp_init(ctx.psm, inp.joints[fr], ctx.jaw, inp.kp[fr], ctx.K_work, cfg.init, seed=cfg.seed)
    if cfg.method == "surgcalib" and cfg.init.shaft_from_mask:
        _align_to_masks(ctx, st)
    st.timings["init"] = time.perf_counter() - t0
    n_ok = int(st.init.ok.sum())
    if n_ok < 3:
        few = ("" if TOO_FEW_POINTS not in st.init.failures else
               f"; per-frame PnP needs {cfg.init.min_points} of the arm's keypoints {list(cfg.init.keypoints)} "
               "in a frame, and `surgcalib detect` writes only the jaw tips unless run with --ids all")
        raise DataError(f"{inp.arm}: the initialisation succeeded on {n_ok} of {len(fr)} frames "
                        f"({st.init.failures}); need at least 3{few}")
    st.shaft["init"] = st.init.T_cam_shaft[st.used]
    st.pivots["init"] = ctx.psm.ee_from_paper(_paper(st.init, st.used))[:, :3, 3].numpy()


def _align_to_masks(ctx: ArmContext, st: ArmState) -> None:
    """The initial poses' shafts turned onto the masks' shafts in the image (:mod:`.shaft_mask`)."""
    from surgcalib.calib.kinematic_init import jaw_pivots
    from surgcalib.calib.observations import arm_number
    from surgcalib.calib.shaft_mask import align_to_masks

    get, number = ctx.mask_fn or ctx.recording.mask, arm_number(ctx.inputs.arm)

    def mask_of(i: int) -> np.ndarray | None:
        m = get(int(ctx.frames[i]))
        return None if m is None else m == number

    st.init, alignment = align_to_masks(st.init, jaw_pivots(ctx.psm, st.init), mask_of, ctx.K_work)
    st.init_summary["shaft_from_mask"] = alignment.to_dict()


# --------------------------------------------------------------------------------------------------
def stage_phase1(ctx: ArmContext, st: ArmState, save: Callable[[], None]) -> None:
    """Steps 2-3: the RCM of the initial shaft lines, then phase 1 (resumable per epoch)."""
    cfg = ctx.cfg
    prob = problem(ctx, st)
    if "init" not in st.rcm:
        st.rcm["init"] = estimate_rcm(st.shaft["init"], threshold=cfg.rcm.threshold, max_iters=cfg.rcm.max_iters)
    if st.x is None:
        st.x = torch.zeros(len(prob.obs), N_PARAMS, dtype=torch.float64)
    t_before = st.timings.get("phase1", 0.0)
    t0 = time.perf_counter()

    def on_epoch(ep: int, x: torch.Tensor, rcm: RCMEstimate, adam, hist: list) -> None:
        st.epoch, st.rcm["phase1"], st.adam, st.history["phase1"] = ep, rcm, adam.state_dict(), hist
        st.renders = prob.n_renders
        st.timings["phase1"] = t_before + time.perf_counter() - t0
        save()

    ph1 = run_phase1(prob, st.x, cfg, st.rcm.get("phase1", st.rcm["init"]), start_epoch=st.epoch,
                     adam_state=st.adam, on_epoch=on_epoch, history=st.history.get("phase1"),
                     desc=f"{ctx.inputs.arm} phase 1")
    st.timings["phase1"] = t_before + time.perf_counter() - t0
    st.history["phase1"], st.rcm["phase1"], st.adam = ph1.history, ph1.rcm, None
    st.shaft["phase1"] = prob.shaft_poses(st.x).numpy()
    st.pivots["phase1"] = prob.pivots(st.x).numpy()
    st.renders = prob.n_renders


def stage_phase2(ctx: ArmContext, st: ArmState) -> None:
    """Step 4: per-frame refinement with the RCM frozen."""
    prob = problem(ctx, st)
    t0 = time.perf_counter()
    ph2 = run_phase2(prob, st.x, ctx.cfg, st.rcm["phase1"], desc=f"{ctx.inputs.arm} phase 2")
    st.timings["phase2"] = time.perf_counter() - t0
    st.history["phase2"], st.iterations, st.renders = ph2.history, ph2.iterations, prob.n_renders


def stage_final(ctx: ArmContext, st: ArmState) -> None:
    """The refined poses read out: shaft poses, pivots, RCM residuals, loss terms, IoU, overlays."""
    cfg, prob = ctx.cfg, problem(ctx, st)
    st.shaft["phase2"] = prob.shaft_poses(st.x).numpy()
    st.pivots["phase2"] = prob.pivots(st.x).numpy()
    p = torch.as_tensor(st.rcm["phase1"].point, dtype=torch.float64)
    d = prob.rcm_distances(st.x, p).numpy()
    st.rcm["phase2_frozen"] = RCMEstimate(st.rcm["phase1"].point, d, d <= cfg.rcm.threshold)
    st.rcm["phase2"] = estimate_rcm(st.shaft["phase2"], threshold=cfg.rcm.threshold, max_iters=cfg.rcm.max_iters)
    t0 = time.perf_counter()
    st.terms = final_terms(prob, st.x, p, cfg.optim.batch_size)
    st.timings["final_eval"] = time.perf_counter() - t0
    n = len(prob.obs)
    pick = np.unique(np.linspace(0, n - 1, min(N_OVERLAYS, n)).round().astype(int))
    with torch.no_grad():
        alpha = prob.render(torch.as_tensor(pick), st.x[pick]).alpha.numpy()
    st.overlays = {int(prob.obs.frames[i]): a for i, a in zip(pick, alpha)}
    st.renders = prob.n_renders


def frame_iou(st: ArmState) -> np.ndarray:
    """``[N]`` final mask IoU of every frame (NaN where unused or not rendered)."""
    iou = np.full(len(st.init.ok), np.nan)
    if "iou" in st.terms:
        iou[st.used] = st.terms["iou"]
    return iou


def relative_iou_frames(iou: np.ndarray, k: float) -> np.ndarray:
    """``[N]`` frames whose mask IoU is not an outlier below the others: ``>= median - k · 1.4826 · MAD``.

    A systematic mismatch of model and images (a slimmer wrist, other masks) lowers every frame's IoU
    together; only frames that fit much worse than the rest of this recording are excluded.
    """
    ok = np.isfinite(iou)
    if not ok.any():
        return ok
    med = np.median(iou[ok])
    mad = np.median(np.abs(iou[ok] - med))
    return ok & (iou >= med - k * 1.4826 * max(mad, 1e-6))


def own_candidate(ctx: ArmContext, st: ArmState) -> Candidate:
    """The method's own estimate: refined pivots (surgcalib: IoU-selected and weighted) or the initial ones."""
    cfg = ctx.cfg.handeye
    if ctx.cfg.method != "surgcalib":
        return Candidate(ctx.cfg.method, st.p_cam(), st.used.copy())
    iou = frame_iou(st)
    weights = np.where(np.isfinite(iou), iou, 0.0) if cfg.weighting == "iou" else None
    return Candidate("surgcalib", st.p_cam(), st.used & relative_iou_frames(iou, cfg.iou_mad_k), weights,
                     st.axes_cam("phase2"))


def fit_candidate(ctx: ArmContext, st: ArmState, c: Candidate) -> None:
    """The hand-eye fit of candidate ``c`` into ``st.fit``."""
    cfg = ctx.cfg.handeye
    context = f"{ctx.inputs.arm} hand-eye" + ("" if c.name == ctx.cfg.method else f" ({c.name})")
    st.fit = fit_hand_eye(ctx.p_base, c.p_cam, candidates=c.candidates, weights=c.weights, mad_k=cfg.mad_k,
                          context=context, axes=c.axes(ctx.axes_base()))
    st.candidate = c


def stage_handeye(ctx: ArmContext, st: ArmState) -> None:
    """Step 5: the robust weighted Kabsch-Umeyama fit of T_cam_base."""
    t0 = time.perf_counter()
    fit_candidate(ctx, st, own_candidate(ctx, st))
    st.timings["handeye"] = time.perf_counter() - t0


def baseline_candidate(ctx: ArmContext, st: ArmState) -> Candidate | None:
    """The keypoint-only estimate on the same inputs: per-frame EPnP pivots (None when EPnP fails)."""
    from surgcalib.calib.pnp import pnp_init

    inp, fr = ctx.inputs, ctx.frames
    pnp = pnp_init(ctx.psm, inp.joints[fr], ctx.jaw, inp.kp[fr], ctx.K_work, ctx.cfg.init, seed=ctx.cfg.seed)
    if int(pnp.ok.sum()) < 3:
        return None
    p = np.full((len(fr), 3), np.nan)
    p[pnp.ok] = ctx.psm.ee_from_paper(_paper(pnp, pnp.ok))[:, :3, 3].numpy()
    return Candidate("pnp-kabsch", p, pnp.ok.copy(), axes_cam=np.swapaxes(pnp.T_cam_shaft[:, :3, :3], 1, 2))


def stage_select(ctx: ArmContext, st: ArmState) -> None:
    """Keep the method's estimate unless the keypoint-only one predicts held-out frames better (:mod:`.select`)."""
    from surgcalib.calib.reported import reference_keypoints

    cfg, inp, fr = ctx.cfg.handeye, ctx.inputs, ctx.frames
    t0 = time.perf_counter()
    P_ref = reference_keypoints(ctx.psm, inp.cp[fr], inp.joints[fr], ctx.jaw)
    kp_right = ctx.right_keypoints()
    right = None if kp_right is None else (kp_right, ctx.stereo.T_right_left, ctx.stereo.K_right)
    predict = held_out_predictor(P_ref, inp.kp[fr], ctx.K_work, right)

    own = own_candidate(ctx, st)
    base = baseline_candidate(ctx, st)
    cands = [own] + ([] if base is None else [base])
    folds = fold_ids(len(fr), cfg.select_folds)
    axes_base = ctx.axes_base()
    errors = {c.name: cross_validated_errors(c, ctx.p_base, predict, folds, cfg.mad_k, axes_base) for c in cands}
    best, st.selection = choose(errors, own.name, folds, cfg.select_z)
    st.selection["views"] = "left" if kp_right is None else "left and right"
    if best != own.name:
        fit_candidate(ctx, st, next(c for c in cands if c.name == best))
    st.timings["select"] = time.perf_counter() - t0


def stage_uncertainty(ctx: ArmContext, st: ArmState) -> None:
    """The bootstrap of the returned estimate's hand-eye fit (:mod:`.uncertainty`), on the candidate that fit
    used, so no per-frame pose is recomputed."""
    from surgcalib.calib.uncertainty import HandEyeProblem, SharedError, bootstrap

    cfg = ctx.cfg.uncertainty
    c = st.candidate
    problem = HandEyeProblem(ctx.p_base, c.p_cam, c.candidates, c.weights, c.axes(ctx.axes_base()),
                             ctx.cfg.handeye.mad_k)
    st.uncertainty = bootstrap(problem, st.fit, cfg.n_boot, cfg.block, cfg.seed, cfg.segments, cfg.scale,
                               cfg.inflation,
                               SharedError(cfg.shared_offset_mm, cfg.shared_warp_mm, cfg.shared_axis_deg))
    st.timings["uncertainty"] = st.uncertainty.seconds


def arm_stages(ctx: ArmContext, st: ArmState, save: Callable[[], None]) -> list[tuple[str, Callable[[], None]]]:
    """The ``(name, run)`` stages of ``ctx.cfg.method`` over ``st``."""
    stages = [("init", lambda: stage_init(ctx, st))]
    if ctx.cfg.method == "surgcalib":
        stages += [("phase1", lambda: stage_phase1(ctx, st, save)), ("phase2", lambda: stage_phase2(ctx, st)),
                   ("final", lambda: stage_final(ctx, st))]
    stages.append(("handeye", lambda: stage_handeye(ctx, st)))
    if ctx.cfg.method == "surgcalib" and ctx.cfg.handeye.select:
        stages.append(("select", lambda: stage_select(ctx, st)))
    if ctx.cfg.uncertainty.n_boot > 0:
        stages.append(("uncertainty", lambda: stage_uncertainty(ctx, st)))
    return stages
