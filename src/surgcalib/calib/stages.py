"""The stages of one arm's calibration, as functions over one state object.

:class:`ArmContext` holds what an arm's run reads (recording, inputs, config, model); :class:`ArmState`
what the stages produce, and is what a checkpoint stores. :func:`arm_stages` lists the stages of a
method: ``init``, then for ``surgcalib`` ``phase1``, ``phase2`` and ``final``, then ``handeye``, and for
``surgcalib`` ``select`` (the comparison with simpler estimates on held-out frames). docs/calibration.md describes the method.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.depth_scale import fit_with_depth_scale
from surgcalib.calib.handeye import HandEyeFit, fit_hand_eye
from surgcalib.calib.pnp import PnPInit
from surgcalib.calib.phases import final_terms, run_phase1, run_phase2
from surgcalib.calib.problem import N_PARAMS, ArmObservations, ArmProblem
from surgcalib.calib.rcm import RCMEstimate, estimate_rcm
from surgcalib.calib.select import Candidate, choose, cross_validated_errors, fold_ids, keypoint_error
from surgcalib.errors import DataError
from surgcalib.geometry.camera import project_rigid_np, scale_intrinsics
from surgcalib.kinematics import PSM, PaperPose

#: Frames kept for the diagnostics' silhouette overlays.
N_OVERLAYS = 6


@dataclass
class ArmInputs:
    """One arm's inputs on the frames of the recording (all ``[F, ...]``, F = recording frames).

    ``kp``: ``[F, 7, 2]`` this arm's keypoints 1..7 (left camera, working size, undistorted).
    """

    arm: str
    joints: np.ndarray
    jaw: np.ndarray | None
    cp: np.ndarray
    valid: np.ndarray
    kp: np.ndarray


@dataclass
class ArmContext:
    """What the stages of one arm read; ``frames`` are recording indices with valid kinematics."""

    recording: Any
    inputs: ArmInputs
    frames: np.ndarray
    cfg: CalibConfig
    psm: PSM
    K_work: np.ndarray
    work_size: tuple[int, int]
    model: Any = None
    mask_fn: Callable[[int], np.ndarray | None] | None = None
    device: str = "cpu"
    _problem: ArmProblem | None = None

    @property
    def jaw(self) -> np.ndarray | None:
        return None if self.inputs.jaw is None else self.inputs.jaw[self.frames]

    @property
    def p_base(self) -> np.ndarray:
        """``[N, 3]`` reported jaw pivots (measured_cp origins) of the frames."""
        return self.inputs.cp[self.frames][:, :3, 3]

    def axes_base(self) -> np.ndarray | None:
        """``[N, 3, 3]`` the reported shaft frames' axes (rows x, y, z) in the arm's reported frame (None: not used)."""
        if not (self.cfg.handeye.frame_axes and self.cfg.method == "surgcalib"):
            return None
        from surgcalib.calib.reported import fk, valid_frames

        cp, q = self.inputs.cp[self.frames], self.inputs.joints[self.frames]
        out = np.full((len(self.frames), 3, 3), np.nan)
        ok = valid_frames(cp, q)
        if ok.any():
            T_tip_rcm, T_rcm_shaft, _ = fk(self.psm, q[ok], None if self.jaw is None else self.jaw[ok])
            out[ok] = np.swapaxes((cp[ok] @ T_tip_rcm @ T_rcm_shaft)[:, :3, :3], 1, 2)
        return out


@dataclass
class ArmState:
    """What the stages of one arm have produced so far (checkpointed after each stage)."""

    done: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    init: PnPInit | None = None
    init_summary: dict[str, Any] = field(default_factory=dict)
    x: torch.Tensor | None = None
    epoch: int = 0
    adam: dict | None = None
    rcm: dict[str, RCMEstimate] = field(default_factory=dict)
    shaft: dict[str, np.ndarray] = field(default_factory=dict)
    pivots: dict[str, np.ndarray] = field(default_factory=dict)
    history: dict[str, list] = field(default_factory=dict)
    iterations: np.ndarray | None = None
    terms: dict[str, np.ndarray] = field(default_factory=dict)
    overlays: dict[int, np.ndarray] = field(default_factory=dict)
    renders: int = 0
    fit: HandEyeFit | None = None
    depth_scale: dict[str, Any] = field(default_factory=dict)
    selection: dict[str, Any] = field(default_factory=dict)

    @property
    def used(self) -> np.ndarray:
        return self.init.ok

    def p_cam(self) -> np.ndarray:
        """``[N, 3]`` the current jaw-pivot estimate of every frame in the camera (NaN where unused)."""
        return self._pivots("phase2" if "phase2" in self.pivots else "init")

    def p_cam_init(self) -> np.ndarray:
        """``[N, 3]`` the initialisation's jaw-pivot estimate of every frame (NaN where unused)."""
        return self._pivots("init")

    def _pivots(self, stage: str) -> np.ndarray:
        out = np.full((len(self.init.ok), 3), np.nan)
        out[self.used] = self.pivots[stage]
        return out

    def axes_cam(self, stage: str) -> np.ndarray:
        """``[N, 3, 3]`` the shaft frames' axes (rows x, y, z) in the camera after ``stage`` (NaN where unused)."""
        out = np.full((len(self.init.ok), 3, 3), np.nan)
        out[self.used] = np.swapaxes(self.shaft[stage][:, :3, :3], 1, 2)
        return out


def _paper(init: PnPInit, sel: np.ndarray) -> PaperPose:
    return PaperPose(torch.as_tensor(init.T_cam_shaft[sel]), torch.as_tensor(init.alpha[sel]),
                     torch.as_tensor(init.theta_l[sel]), torch.as_tensor(init.theta_r[sel]))


# --------------------------------------------------------------------------------------------------
def kinematic_summary(kin) -> dict[str, Any]:
    """What the kinematic initialisation decided, for ``calibration.json``: rounds and the insertion."""
    ins = kin.insertion
    return {"init_rounds": int(kin.rounds),
            "init_insertion_correction_mm": float(ins.offset_m) * 1e3,
            "init_insertion": {"accepted": bool(ins.accepted), "reason": ins.reason,
                               "estimate_mm": float(ins.estimate_m) * 1e3,
                               "ci_mm": [float(v) * 1e3 for v in ins.ci_m], "frames": int(ins.n_frames)}}


def stage_init(ctx: ArmContext, st: ArmState) -> None:
    """Step 1: per-frame poses (kinematic init or per-frame EPnP); at least 3 frames must succeed."""
    from surgcalib.calib.pnp import TOO_FEW_POINTS, pnp_init
    from surgcalib.calib.kinematic_init import kinematic_init

    cfg, inp, fr = ctx.cfg, ctx.inputs, ctx.frames
    t0 = time.perf_counter()
    if cfg.init_method == "kinematic":
        kin = kinematic_init(ctx.psm, inp.cp[fr], inp.joints[fr], ctx.jaw, inp.kp[fr], ctx.K_work, cfg.init,
                             seed=cfg.seed)
        st.init, st.init_summary = kin.init, kinematic_summary(kin)
    else:
        st.init = pnp_init(ctx.psm, inp.joints[fr], ctx.jaw, inp.kp[fr], ctx.K_work, cfg.init, seed=cfg.seed)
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


# --------------------------------------------------------------------------------------------------
def _resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if img.shape[1] == size[0] and img.shape[0] == size[1]:
        return img
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def arm_number(arm: str) -> int:
    """Mask value / SurgPose arm number of ``"PSM1"`` / ``"PSM3"``."""
    digits = "".join(c for c in arm if c.isdigit())
    if not digits:
        raise DataError(f"arm {arm!r}: expected a name like PSM1 or PSM3")
    return int(digits)


def build_observations(ctx: ArmContext, init: PnPInit) -> ArmObservations:
    """Masks (this arm / other arms), keypoints and images of the used frames at ``cfg.render_size``."""
    W, H = ctx.cfg.render_size
    sx, sy = W / ctx.work_size[0], H / ctx.work_size[1]
    number = arm_number(ctx.inputs.arm)
    sel = init.ok
    masks, valid, images = [], [], []
    get_mask = ctx.mask_fn or ctx.recording.mask
    for n in tqdm(ctx.frames[sel], desc=f"{ctx.inputs.arm}: masks", leave=False, unit="frame"):
        m = get_mask(int(n))
        if m is None:
            raise DataError(f"frame {int(n)}: no instrument mask for {ctx.inputs.arm}; the surgcalib method "
                            "needs masks (masks_left/frame{N}.png or --masks DIR), or use --method pnp-kabsch")
        masks.append(_resize((m == number).astype(np.float32), (W, H)))
        other = _resize(((m > 0) & (m != number)).astype(np.float32), (W, H))
        valid.append(np.clip(1.0 - other, 0.0, 1.0))
        if ctx.cfg.loss.px > 0:
            images.append(_resize(ctx.recording.frame(int(n)), (W, H)).astype(np.float32) / 255.0)
    kp = ctx.inputs.kp[ctx.frames][sel].copy()
    kp[..., 0] = (kp[..., 0] + 0.5) * sx - 0.5
    kp[..., 1] = (kp[..., 1] + 0.5) * sy - 0.5
    q = np.stack([init.alpha, init.theta_l, init.theta_r], 1)[sel]
    return ArmObservations(
        frames=ctx.frames[sel], T_init=torch.as_tensor(init.T_cam_shaft[sel]), q_init=torch.as_tensor(q),
        kp=torch.as_tensor(kp), mask=torch.as_tensor(np.stack(masks)), valid=torch.as_tensor(np.stack(valid)),
        image=torch.as_tensor(np.stack(images)) if images else None)


def render_camera(K_work: np.ndarray, work_size: tuple[int, int], render_size: tuple[int, int]):
    """The pinhole camera of the working intrinsics scaled to ``render_size``."""
    from surgcalib.render import PinholeCamera

    W, H = render_size
    K = scale_intrinsics(torch.as_tensor(K_work, dtype=torch.float64), W / work_size[0], H / work_size[1])
    return PinholeCamera(K=K.to(torch.float32), width=W, height=H, near=0.005, far=1.0)


def problem(ctx: ArmContext, st: ArmState) -> ArmProblem:
    """The render-and-compare problem of the used frames (built once per run, also after a resume)."""
    if ctx._problem is None:
        t0 = time.perf_counter()
        obs = build_observations(ctx, st.init)
        st.timings["load_observations"] = time.perf_counter() - t0
        cam = render_camera(ctx.K_work, ctx.work_size, ctx.cfg.render_size)
        ctx._problem = ArmProblem(ctx.model, ctx.psm, cam, obs, ctx.cfg.loss, device=ctx.device)
        ctx._problem.n_renders = st.renders
    return ctx._problem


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
    """The hand-eye fit of candidate ``c`` into ``st.fit`` (with the depth scale where configured)."""
    cfg = ctx.cfg.handeye
    context = f"{ctx.inputs.arm} hand-eye" + ("" if c.name == ctx.cfg.method else f" ({c.name})")
    axes = c.axes(ctx.axes_base())
    if cfg.depth_scale and ctx.cfg.method == "surgcalib":
        st.fit, scale = fit_with_depth_scale(ctx.p_base, c.p_cam, candidates=c.candidates, weights=c.weights,
                                             mad_k=cfg.mad_k, seed=ctx.cfg.seed, context=context, axes=axes)
        st.depth_scale = scale.to_dict()
    else:
        st.fit = fit_hand_eye(ctx.p_base, c.p_cam, candidates=c.candidates, weights=c.weights, mad_k=cfg.mad_k,
                              context=context, axes=axes)


def stage_handeye(ctx: ArmContext, st: ArmState) -> None:
    """Step 5: the robust weighted Kabsch-Umeyama fit of T_cam_base."""
    t0 = time.perf_counter()
    fit_candidate(ctx, st, own_candidate(ctx, st))
    st.timings["handeye"] = time.perf_counter() - t0


def baseline_candidates(ctx: ArmContext, st: ArmState) -> list[Candidate]:
    """The simpler estimates the method's own is compared with: its initial poses, and per-frame EPnP."""
    from surgcalib.calib.pnp import pnp_init

    out = [Candidate("init", st.p_cam_init(), st.used.copy(), axes_cam=st.axes_cam("init"))]
    if ctx.cfg.init_method != "pnp":
        inp, fr = ctx.inputs, ctx.frames
        pnp = pnp_init(ctx.psm, inp.joints[fr], ctx.jaw, inp.kp[fr], ctx.K_work, ctx.cfg.init, seed=ctx.cfg.seed)
        if int(pnp.ok.sum()) >= 3:
            p = np.full((len(fr), 3), np.nan)
            p[pnp.ok] = ctx.psm.ee_from_paper(_paper(pnp, pnp.ok))[:, :3, 3].numpy()
            out.append(Candidate("pnp-kabsch", p, pnp.ok.copy(), axes_cam=np.swapaxes(pnp.T_cam_shaft[:, :3, :3], 1, 2)))
    return out


def stage_select(ctx: ArmContext, st: ArmState) -> None:
    """Keep the method's estimate unless a simpler one predicts held-out frames better (:mod:`.select`)."""
    from surgcalib.calib.reported import reference_keypoints

    cfg, inp, fr = ctx.cfg.handeye, ctx.inputs, ctx.frames
    t0 = time.perf_counter()
    P_ref = reference_keypoints(ctx.psm, inp.cp[fr], inp.joints[fr], ctx.jaw)
    kp = inp.kp[fr]

    def predict(T: np.ndarray) -> np.ndarray:
        return keypoint_error(project_rigid_np(T, P_ref, ctx.K_work), kp)

    own = own_candidate(ctx, st)
    cands = [own] + baseline_candidates(ctx, st)
    folds = fold_ids(len(fr), cfg.select_folds)
    axes_base = ctx.axes_base()
    errors = {c.name: cross_validated_errors(c, ctx.p_base, predict, folds, cfg.mad_k, axes_base) for c in cands}
    best, st.selection = choose(errors, own.name, cfg.select_z)
    if best != own.name:
        fit_candidate(ctx, st, next(c for c in cands if c.name == best))
    st.timings["select"] = time.perf_counter() - t0


def arm_stages(ctx: ArmContext, st: ArmState, save: Callable[[], None]) -> list[tuple[str, Callable[[], None]]]:
    """The ``(name, run)`` stages of ``ctx.cfg.method`` over ``st``."""
    stages = [("init", lambda: stage_init(ctx, st))]
    if ctx.cfg.method == "surgcalib":
        stages += [("phase1", lambda: stage_phase1(ctx, st, save)), ("phase2", lambda: stage_phase2(ctx, st)),
                   ("final", lambda: stage_final(ctx, st))]
    stages.append(("handeye", lambda: stage_handeye(ctx, st)))
    if ctx.cfg.method == "surgcalib" and ctx.cfg.handeye.select:
        stages.append(("select", lambda: stage_select(ctx, st)))
    return stages
