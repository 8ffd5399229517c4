"""The SurgCalib pipeline end to end: :func:`calibrate` (a Recording in, T_cam_base per arm out).

Per arm (docs/calibration.md has the method, the settings and the evidence):

1. :func:`~surgcalib.calib.init.pnp_init` on the chosen frames (EPnP + RANSAC on the 2D keypoints);
   failed frames are excluded and counted.
2. :func:`~surgcalib.calib.rcm.estimate_rcm` on the initial shaft lines.
3. :func:`~surgcalib.calib.phases.run_phase1` (silhouette + keypoints, p_rcm re-estimated each epoch).
4. :func:`~surgcalib.calib.phases.run_phase2` (p_rcm frozen, + RCM loss, per-frame early stop).
5. :func:`~surgcalib.calib.handeye.fit_hand_eye` on the refined jaw-pivot positions against the
   reported ``measured_cp`` origins (MAD residual rule, low-IoU frames out, IoU weights).

``method="pnp-kabsch"`` goes from step 1 straight to step 5 (the keypoint-only baseline).
Each stage is checkpointed (``--resume``); timings and render counts are recorded per stage.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from surgcalib.calib.checkpoint import checkpoint_path, load_checkpoint, save_checkpoint
from surgcalib.calib.config import CalibConfig
from surgcalib.calib.handeye import HandEyeFit, fit_hand_eye
from surgcalib.calib.init import TOO_FEW_POINTS, PnPInit, pnp_init
from surgcalib.calib.phases import final_terms, run_phase1, run_phase2
from surgcalib.calib.problem import N_PARAMS, ArmObservations, ArmProblem
from surgcalib.calib.rcm import RCMEstimate, estimate_rcm
from surgcalib.data.calibration_file import Calibration
from surgcalib.errors import ConfigError, DataError, SurgcalibError
from surgcalib.geometry.camera import scale_intrinsics
from surgcalib.kinematics import PSM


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
class ArmResult:
    """Everything :func:`calibrate` found for one arm.

    Attributes:
        T_cam_base: ``[4, 4]`` (m), reported frame -> left OpenCV camera.
        frames: ``[N]`` the recording frames that were tried.
        init: the PnP initialisation on those frames.
        used: ``[N]`` frames that entered the optimisation (PnP succeeded).
        p_cam: ``[N, 3]`` refined (or PnP, for pnp-kabsch) jaw-pivot positions in the camera (NaN if unused).
        p_base: ``[N, 3]`` reported jaw-pivot positions (measured_cp origins).
        fit: the hand-eye fit (residuals, inliers over the N frames).
        rcm: stage -> :class:`RCMEstimate` ("init", "phase1", "phase2"; residuals over the used frames).
        shaft: stage -> ``[n_used, 4, 4]`` T_cam_shaft after that stage.
        pivots: stage -> ``[n_used, 3]`` jaw-pivot positions in the camera after that stage.
        terms: final per-frame loss terms and IoU over the used frames.
        history: phase -> per-epoch/iteration records; ``iterations``: phase-2 iterations per used frame.
        timings: stage -> seconds; ``renders``: number of frame renders.
    """

    arm: str
    T_cam_base: np.ndarray
    frames: np.ndarray
    init: PnPInit
    used: np.ndarray
    p_cam: np.ndarray
    p_base: np.ndarray
    fit: HandEyeFit
    rcm: dict[str, RCMEstimate] = field(default_factory=dict)
    shaft: dict[str, np.ndarray] = field(default_factory=dict)
    pivots: dict[str, np.ndarray] = field(default_factory=dict)
    terms: dict[str, np.ndarray] = field(default_factory=dict)
    history: dict[str, list] = field(default_factory=dict)
    iterations: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)
    renders: int = 0
    overlays: dict[int, np.ndarray] = field(default_factory=dict)


@dataclass
class CalibrationResult:
    """The result of :func:`calibrate`: per-arm results plus what the run used."""

    arms: dict[str, ArmResult]
    config: CalibConfig
    keypoint_source: str
    mask_source: str
    camera: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)
    """arm -> why it could not be calibrated (it is left out of the calibration)."""

    def to_calibration(self) -> Calibration:
        """The ``calibration.json`` content (docs/calibration-format.md)."""
        cal = Calibration.from_transforms({a: r.T_cam_base for a, r in self.arms.items()},
                                          method=self.config.method,
                                          keypoints=self.keypoint_source, masks=self.mask_source)
        cal.extra["init"] = self.config.init_method
        if self.failed:
            cal.extra["failed_arms"] = dict(self.failed)
        for name, r in self.arms.items():
            extra = cal.arms[name].extra
            extra["n_frames_tried"] = int(len(r.frames))
            extra["n_frames_used"] = int(r.used.sum())
            extra["n_frames_inliers"] = int(r.fit.inliers.sum())
            extra["pnp_failures"] = dict(r.init.failures)
            if hasattr(r.init, "insertion_offset"):
                extra["init_insertion_correction_mm"] = float(r.init.insertion_offset) * 1e3
            if hasattr(r.init, "rounds"):
                extra["init_rounds"] = int(r.init.rounds)
            dq = getattr(r.init, "joint_offsets", None)
            if dq is not None and np.any(np.asarray(dq)[:2] != 0):
                extra["init_joint_correction_deg_q1_q2"] = np.degrees(np.asarray(dq)[:2]).tolist()
            extra["kabsch_rms_mm"] = r.fit.rms * 1e3
            extra["inlier_spread_mm"] = (r.fit.spread * 1e3).tolist()
            extra["well_posed"] = r.fit.well_posed
            if "phase2" in r.rcm:
                extra["rcm_cam"] = r.rcm["phase2"].point.tolist()
        cal.camera = self.camera
        return cal


def parse_frames(spec: str | None, n_frames: int) -> np.ndarray:
    """Frame indices from ``"start:stop:step"`` (Python slice rules, any part optional) or None = all."""
    if spec is None or spec == "":
        return np.arange(n_frames)
    parts = spec.split(":")
    if len(parts) > 3:
        raise DataError(f"--frames {spec!r}: expected start:stop:step")
    try:
        vals = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise DataError(f"--frames {spec!r}: start, stop and step must be integers") from None
    if len(vals) == 1:
        return np.array([vals[0]]) if vals[0] is not None and 0 <= vals[0] < n_frames else np.array([], int)
    sl = slice(*vals)
    return np.arange(n_frames)[sl]


def arm_number(arm: str) -> int:
    """Mask value / SurgPose arm number of ``"PSM1"`` / ``"PSM3"``."""
    digits = "".join(c for c in arm if c.isdigit())
    if not digits:
        raise DataError(f"arm {arm!r}: expected a name like PSM1 or PSM3")
    return int(digits)


def arm_inputs(recording, arm: str, kp_left: np.ndarray | None = None) -> ArmInputs:
    """Collect one arm's arrays from a :class:`surgcalib.data.Recording`.

    ``kp_left``: ``[N, 14, 2]`` keypoints to use instead of the recording's labels (working size,
    undistorted like the recording).
    """
    if arm not in recording.arms:
        raise DataError(f"{recording.folder}: arm {arm!r} not in the recording (arms {list(recording.arms)})")
    ids = recording.keypoint_ids(arm)
    kp_all = np.asarray(recording.kp_left if kp_left is None else kp_left, dtype=np.float64)
    kp = kp_all[:, [i - 1 for i in ids]]
    jaw = recording.jaw[arm]
    jaw = None if jaw is None else np.nan_to_num(np.asarray(jaw, dtype=np.float64))
    return ArmInputs(arm, np.asarray(recording.joints[arm], np.float64), jaw,
                     np.asarray(recording.cp[arm], np.float64), np.asarray(recording.valid[arm], bool), kp)


def _resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if img.shape[1] == size[0] and img.shape[0] == size[1]:
        return img
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def build_observations(recording, arm: str, frames: np.ndarray, init: PnPInit, sel: np.ndarray,
                       kp_work: np.ndarray, cfg: CalibConfig, mask_fn=None) -> ArmObservations:
    """Masks (this arm / other arms), keypoints and images of the used frames at ``cfg.render_size``."""
    W, H = cfg.render_size
    wh = _work_size(recording)
    sx, sy = W / wh[0], H / wh[1]
    number = arm_number(arm)
    masks, valid, images = [], [], []
    get_mask = mask_fn or recording.mask
    for n in tqdm(frames[sel], desc=f"{arm}: masks", leave=False, unit="frame"):
        m = get_mask(int(n))
        if m is None:
            raise DataError(f"frame {int(n)}: no instrument mask for {arm}; the surgcalib method needs "
                            "masks (masks_left/frame{N}.png or --masks DIR), or use --method pnp-kabsch")
        mine = _resize((m == number).astype(np.float32), (W, H))
        other = _resize(((m > 0) & (m != number)).astype(np.float32), (W, H))
        masks.append(mine)
        valid.append(np.clip(1.0 - other, 0.0, 1.0))
        if cfg.lambda_px > 0:
            images.append(_resize(recording.frame(int(n)), (W, H)).astype(np.float32) / 255.0)
    kp = kp_work[sel].copy()
    kp[..., 0] = (kp[..., 0] + 0.5) * sx - 0.5
    kp[..., 1] = (kp[..., 1] + 0.5) * sy - 0.5
    q = np.stack([init.alpha, init.theta_l, init.theta_r], 1)[sel]
    return ArmObservations(
        frames=frames[sel], T_init=torch.as_tensor(init.T_cam_shaft[sel]), q_init=torch.as_tensor(q),
        kp=torch.as_tensor(kp), mask=torch.as_tensor(np.stack(masks)),
        valid=torch.as_tensor(np.stack(valid)),
        image=torch.as_tensor(np.stack(images)) if images else None)


def _render_camera(K_work: np.ndarray, work_size: tuple[int, int], cfg: CalibConfig):
    from surgcalib.render import PinholeCamera

    W, H = cfg.render_size
    K = scale_intrinsics(torch.as_tensor(K_work, dtype=torch.float64), W / work_size[0], H / work_size[1])
    return PinholeCamera(K=K.to(torch.float32), width=W, height=H, near=0.005, far=1.0)


def default_model(cfg: CalibConfig):
    """The procedural LND Gaussian model the pipeline renders (``cfg.n_gaussians``, ``cfg.seed``,
    ``cfg.model_size_factor``)."""
    from surgcalib.instrument import InstrumentModel

    return InstrumentModel.procedural(n_gaussians=cfg.n_gaussians, seed=cfg.seed,
                                      size_factor=cfg.model_size_factor)


def calibrate_arm(recording, inputs: ArmInputs, frames: np.ndarray, cfg: CalibConfig, psm: PSM,
                  K_work: np.ndarray, work_size: tuple[int, int], model=None, out: Path | None = None,
                  resume: bool = False, mask_fn=None, device: str = "cpu") -> ArmResult:
    """Steps 1-5 for one arm on ``frames`` (recording indices, already restricted to valid ones)."""
    arm = inputs.arm
    timings: dict[str, float] = {}
    ck_path = checkpoint_path(out, arm) if out is not None else None
    ck_cfg = cfg.to_dict()
    state = load_checkpoint(ck_path, ck_cfg, frames.tolist()) if (resume and ck_path) else None

    def save(stage: str, **kw: Any) -> None:
        if ck_path is not None:
            save_checkpoint(ck_path, {"stage": stage, "config": ck_cfg, "frames": frames.tolist(),
                                      "timings": timings, **kw})

    # step 1: PnP
    if state is None:
        t0 = time.perf_counter()
        jaw = None if inputs.jaw is None else inputs.jaw[frames]
        if cfg.init_method == "kinematic":
            from surgcalib.calib.kinematic_init import kinematic_init

            # global PnP over all frames, then rounds of (hand-eye fit, per-frame refinement from its
            # prior): benchmarks/results/init_compare.md (the rounds took PSM1 from 5.1 to 3.3 mm)
            kin = kinematic_init(psm, inputs.cp[frames], inputs.joints[frames], jaw, inputs.kp[frames],
                                 K_work, keypoints=cfg.pnp_keypoints, seed=cfg.seed,
                                 reproj_px=cfg.pnp_reproj_px, insertion=cfg.use_insertion(len(frames)),
                                 insertion_prior_mm=cfg.insertion_prior_mm, bundle=cfg.use_bundle(len(frames)),
                                 bundle_prior=cfg.init_bundle_prior, rounds=cfg.init_rounds,
                                 tol_mm=cfg.init_round_tol_mm, tol_deg=cfg.init_round_tol_deg,
                                 prior_trans_mm=cfg.init_prior_trans_mm, prior_rot_deg=cfg.init_prior_rot_deg)
            init = kin.init
        else:
            init = pnp_init(psm, inputs.joints[frames], jaw, inputs.kp[frames], K_work, None,
                            keypoints=cfg.pnp_keypoints, reproj_px=cfg.pnp_reproj_px,
                            max_rms_px=cfg.pnp_max_rms_px, min_points=cfg.pnp_min_points,
                            depth_range=cfg.pnp_depth_range, seed=cfg.seed)
        timings["pnp_init"] = time.perf_counter() - t0
        save("init", init=init)
        state = {"stage": "init", "init": init}
    else:
        timings.update(state.get("timings", {}))
        init = state["init"]
    sel = init.ok.copy()
    if sel.sum() < 3:
        few = ("" if TOO_FEW_POINTS not in init.failures else
               f"; per-frame PnP needs {cfg.pnp_min_points} of the arm's keypoints {list(cfg.pnp_keypoints)} in a "
               "frame, and `surgcalib detect` writes only the jaw tips unless run with --ids all")
        raise DataError(f"{arm}: PnP succeeded on {int(sel.sum())} of {len(frames)} frames "
                        f"({init.failures}); need at least 3{few}")
    p_base = inputs.cp[frames][:, :3, 3]
    pivots_init = psm.ee_from_paper(_paper(init, sel))[:, :3, 3].numpy()
    p_cam = np.full((len(frames), 3), np.nan)
    result_kw: dict[str, Any] = {}
    renders = int(state.get("renders", 0))
    done_state: dict[str, Any] = {"init": init}
    if cfg.method == "pnp-kabsch":
        p_cam[sel] = pivots_init
        cand, weights = sel, None
    else:
        t0 = time.perf_counter()
        obs = build_observations(recording, arm, frames, init, sel, inputs.kp[frames], cfg, mask_fn)
        timings["load_observations"] = time.perf_counter() - t0
        cam = _render_camera(K_work, work_size, cfg)
        problem = ArmProblem(model if model is not None else default_model(cfg), psm, cam, obs, cfg, device=device)
        problem.n_renders = renders
        n = len(obs)
        shaft = {"init": init.T_cam_shaft[sel]}
        pivots = {"init": pivots_init}
        t0 = time.perf_counter()
        rcm0 = estimate_rcm(init.T_cam_shaft[sel], threshold=cfg.rcm_threshold, max_iters=cfg.rcm_max_iters)
        timings["rcm_init"] = time.perf_counter() - t0
        rcms = {"init": rcm0}
        history: dict[str, list] = {}
        if state["stage"] in ("init", "phase1"):
            x = state.get("x", torch.zeros(n, N_PARAMS, dtype=torch.float64)).clone()
            epoch = int(state.get("epoch", 0))
            rcm1 = state.get("rcm", rcm0)
            t_phase1 = float(timings.get("phase1", 0.0))
            t0 = time.perf_counter()

            def on_epoch(ep: int, xx: torch.Tensor, rcm: RCMEstimate, adam, hist: list) -> None:
                timings["phase1"] = t_phase1 + time.perf_counter() - t0
                save("phase1", init=init, x=xx.clone(), epoch=ep, rcm=rcm, adam=adam.state_dict(),
                     history=hist, renders=problem.n_renders)

            ph1 = run_phase1(problem, x, cfg, rcm1, start_epoch=epoch, adam_state=state.get("adam"),
                             on_epoch=on_epoch, history=state.get("history"), desc=f"{arm} phase 1")
            timings["phase1"] = t_phase1 + time.perf_counter() - t0
            history["phase1"] = ph1.history
            rcm1 = ph1.rcm
            shaft["phase1"] = problem.shaft_poses(x).numpy()
            pivots["phase1"] = problem.pivots(x).numpy()
            rcms["phase1"] = rcm1
            t0 = time.perf_counter()
            ph2 = run_phase2(problem, x, cfg, rcm1, desc=f"{arm} phase 2")
            timings["phase2"] = time.perf_counter() - t0
            history["phase2"] = ph2.history
            iterations = ph2.iterations
            done_state = dict(init=init, x=x.clone(), rcm=rcm1, shaft_phase1=shaft["phase1"],
                              pivots_phase1=pivots["phase1"], history=history, iterations=iterations,
                              renders=problem.n_renders)
            save("phase2", **done_state)
        else:
            done_state = {k: state[k] for k in ("init", "x", "rcm", "shaft_phase1", "pivots_phase1",
                                                 "history", "iterations", "renders")}
            x = state["x"].clone()
            rcm1 = state["rcm"]
            shaft["phase1"] = state["shaft_phase1"]
            pivots["phase1"] = state["pivots_phase1"]
            rcms["phase1"] = rcm1
            history = state["history"]
            iterations = state["iterations"]
        shaft["phase2"] = problem.shaft_poses(x).numpy()
        p = torch.as_tensor(rcm1.point, dtype=torch.float64)
        d = problem.rcm_distances(x, p).numpy()
        # phase-2 RCM: the frozen point, with the refined lines' residuals; and the re-estimate.
        rcms["phase2_frozen"] = RCMEstimate(rcm1.point, d, d <= cfg.rcm_threshold)
        rcms["phase2"] = estimate_rcm(shaft["phase2"], threshold=cfg.rcm_threshold,
                                      max_iters=cfg.rcm_max_iters)
        t0 = time.perf_counter()
        terms = final_terms(problem, x, p, cfg.batch_size)
        timings["final_eval"] = time.perf_counter() - t0
        pick = np.unique(np.linspace(0, len(obs) - 1, min(6, len(obs))).round().astype(int))
        with torch.no_grad():
            alpha = problem.render(torch.as_tensor(pick), x[pick]).alpha.numpy()
        overlays = {int(obs.frames[i]): a for i, a in zip(pick, alpha)}
        pivots["phase2"] = problem.pivots(x).numpy()
        p_cam[sel] = pivots["phase2"]
        cand = sel.copy()
        iou = np.full(len(frames), np.nan)
        iou[sel] = terms["iou"]
        cand &= np.nan_to_num(iou) >= cfg.min_iou
        weights = np.where(np.isfinite(iou), iou, 0.0) if cfg.kabsch_weighting == "iou" else None
        renders = problem.n_renders
        result_kw = dict(rcm=rcms, shaft=shaft, pivots=pivots, terms=terms, history=history, iterations=iterations,
                         overlays=overlays)
    t0 = time.perf_counter()
    fit = fit_hand_eye(p_base, p_cam, candidates=cand, weights=weights, mad_k=cfg.kabsch_mad_k,
                       context=f"{arm} hand-eye")
    timings["handeye"] = time.perf_counter() - t0
    save("done", **{**done_state, "T_cam_base": fit.T_cam_base, "renders": renders})
    return ArmResult(arm, fit.T_cam_base, frames, init, sel, p_cam, p_base, fit, timings=timings,
                     renders=renders, **result_kw)


def _paper(init: PnPInit, sel: np.ndarray):
    from surgcalib.kinematics import PaperPose

    return PaperPose(torch.as_tensor(init.T_cam_shaft[sel]), torch.as_tensor(init.alpha[sel]),
                     torch.as_tensor(init.theta_l[sel]), torch.as_tensor(init.theta_r[sel]))


def calibrate(recording, config: CalibConfig | None = None, arms: list[str] | None = None,
              frames: str | np.ndarray | None = None, out: str | Path | None = None, resume: bool = False,
              keypoint_source: str = "labels", kp_left: np.ndarray | None = None,
              mask_source: str = "masks_left", mask_fn=None,
              psm: PSM | None = None, model=None, device: str = "cpu") -> CalibrationResult:
    """Calibrate every arm of ``recording`` (loaded with ``undistort=True``).

    Args:
        recording: a :class:`surgcalib.data.Recording` at the working size, undistorted (the renderer is
            a pinhole: distortion must be out of the images, masks and keypoints).
        config: the settings (default :class:`CalibConfig`).
        arms: arms to calibrate (default: the recording's).
        frames: ``"start:stop:step"`` or indices; frames whose kinematics are invalid are dropped.
        out: where checkpoints go (``out/checkpoint/``), or None for no checkpoints.
        resume: continue from the checkpoints in ``out``.
        keypoint_source, mask_source: what the keypoints/masks are (written into the result).
        kp_left: ``[N, 14, 2]`` keypoints replacing the recording's labels (see :mod:`.sources`).
        mask_fn: ``n -> uint8 [H, W]`` mask at the working size, instead of ``recording.mask``.
        psm, model: kinematics (default Classic + LND) and Gaussian model (default procedural).
        device: ``"cpu"`` or ``"cuda"`` (render on the GPU with the gsplat backend; checked by
            :func:`check_device`).
    """
    cfg = config or CalibConfig()
    check_device(device)
    torch.set_num_threads(cfg.threads)
    psm = psm or PSM.classic_lnd()
    arms = list(arms or recording.arms)
    cam = recording.camera
    K_work = np.asarray(cam.K_left, dtype=np.float64)
    dist = getattr(cam, "dist_left", None)
    if dist is not None and np.any(np.abs(np.asarray(dist)) > 0):
        raise DataError("calibrate: the recording still has lens distortion; load it with undistort=True "
                        "(the renderer is a pinhole camera)")
    work_size = _work_size(recording)
    idx = frames if isinstance(frames, np.ndarray) else parse_frames(frames, recording.n_frames)
    results: dict[str, ArmResult] = {}
    t_all = time.perf_counter()
    if model is None and cfg.method == "surgcalib":
        model = default_model(cfg)
    failed: dict[str, str] = {}
    for arm in tqdm(arms, desc="arms", unit="arm", leave=False):
        inputs = arm_inputs(recording, arm, kp_left)
        use = idx[inputs.valid[idx]]
        try:
            if len(use) < 3:
                raise DataError(f"{arm}: only {len(use)} of the requested frames have valid kinematics")
            results[arm] = calibrate_arm(recording, inputs, use, cfg, psm, K_work, work_size, model=model,
                                         out=Path(out) if out else None, resume=resume, mask_fn=mask_fn,
                                         device=device)
        except DataError as exc:  # one arm out of view must not sink the other
            failed[arm] = str(exc)
    if not results:
        raise DataError(f"{recording.folder}: no arm could be calibrated: " +
                        "; ".join(failed.values()))
    cam_info = {"K_left_working": K_work.tolist(), "working_size": list(work_size), "undistorted": True}
    return CalibrationResult(results, cfg, keypoint_source, mask_source, cam_info,
                             {"total": time.perf_counter() - t_all}, failed)


def check_device(device: str) -> None:
    """Raise :class:`ConfigError` unless ``device`` can render: ``"cpu"`` always; ``"cuda"`` needs a
    CUDA device visible to torch and the optional gsplat package (``pip install 'surgcalib[cuda]'``)."""
    if device not in ("cpu", "cuda"):
        raise ConfigError(f"--device must be cpu or cuda, got {device!r}")
    if device == "cpu":
        return
    if not torch.cuda.is_available():
        built = torch.version.cuda
        raise ConfigError("--device cuda: torch sees no CUDA device (torch.cuda.is_available() is False; "
                          + (f"this torch was built for CUDA {built}, so check the driver / "
                             "CUDA_VISIBLE_DEVICES)" if built else "this torch is a CPU-only build)")
                          + "; use --device cpu (the numba renderer)")
    from surgcalib.render.gsplat_backend import import_gsplat

    try:
        import_gsplat()
    except SurgcalibError as exc:
        raise ConfigError(f"--device cuda: {exc}") from None


def _work_size(recording) -> tuple[int, int]:
    return int(recording.size[0]), int(recording.size[1])
