"""The SurgCalib pipeline end to end: :func:`calibrate` (a Recording in, T_cam_base per arm out).

Per arm, the stages of :mod:`surgcalib.calib.stages` run under a :class:`~surgcalib.calib.checkpoint.Checkpointer`
(``--resume`` continues after the last finished stage): the initialisation, phase 1 (with the RCM), phase 2,
the final read-out and the hand-eye fit (``pnp-kabsch``: the initialisation straight into the hand-eye fit).
docs/calibration.md describes the method and its settings.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from surgcalib.calib.checkpoint import Checkpointer, checkpoint_path, run_stages
from surgcalib.calib.config import CalibConfig
from surgcalib.calib.result import ArmResult, CalibrationResult
from surgcalib.calib.sources import right_keypoints
from surgcalib.calib.stages import arm_stages
from surgcalib.calib.state import ArmContext, ArmInputs, ArmState
from surgcalib.calib.stereo import StereoInputs, resolve_views
from surgcalib.data.frames import parse_frames
from surgcalib.errors import ConfigError, DataError, SurgcalibError
from surgcalib.kinematics import PSM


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


def default_model(cfg: CalibConfig):
    """The procedural LND Gaussian model the pipeline renders (``cfg.model``, ``cfg.seed``)."""
    from surgcalib.instrument import procedural

    return procedural(n_gaussians=cfg.model.n_gaussians, seed=cfg.seed, size_factor=cfg.model.size_factor)


def calibrate_arm(ctx: ArmContext, out: Path | None = None, resume: bool = False) -> ArmResult:
    """Run the stages of one arm (resuming from its checkpoint in ``out`` when asked)."""
    ck = Checkpointer(checkpoint_path(out, ctx.inputs.arm) if out is not None else None, ctx.cfg.to_dict(),
                      ctx.frames.tolist())
    st = (ck.load() if resume else None) or ArmState()
    ctx.use_jaw_length(st.jaw_length)
    run_stages(arm_stages(ctx, st, lambda: ck.save(st)), st.done, lambda: ck.save(st))
    return ArmResult(ctx.inputs.arm, st.fit.T_cam_base, ctx.frames, st.init, st.used.copy(), st.p_cam(),
                     ctx.p_base, st.fit, init_summary=st.init_summary, rcm=st.rcm, shaft=st.shaft,
                     pivots=st.pivots, terms=st.terms, history=st.history, iterations=st.iterations,
                     timings=st.timings, renders=st.renders, overlays=st.overlays, selection=st.selection,
                     uncertainty=st.uncertainty)


def calibrate(recording, config: CalibConfig | None = None, arms: list[str] | None = None,
              frames: str | np.ndarray | None = None, out: str | Path | None = None, resume: bool = False,
              keypoint_source: str = "labels", kp_left: np.ndarray | None = None,
              mask_source: str = "masks_left", mask_fn=None,
              psm: PSM | Mapping[str, PSM] | None = None, model=None, device: str = "cpu",
              kp_right: np.ndarray | None = None, mask_right_fn=None) -> CalibrationResult:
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
        psm: the kinematic model of every arm, or ``{arm: PSM}`` (an arm not in it, and None: the Classic
            PSM + LND 400006).
        model: the Gaussian model (default procedural).
        device: ``"cpu"`` or ``"cuda"`` (render on the GPU with the gsplat backend; checked by
            :func:`check_device`).
        kp_right, mask_right_fn: the right view's keypoints ``[N, 14, 2]`` and masks (``n -> uint8 [H, W]``)
            at the working size; default: the recording's right labels and ``masks_right/``, each only when
            the left keypoints / masks are the recording's own too. Used as ``config.views`` says
            (:mod:`.stereo`).
    """
    cfg = config or CalibConfig()
    check_device(device)
    torch.set_num_threads(cfg.threads)
    psm_of = _psm_per_arm(psm)
    arms = list(arms or recording.arms)
    K_work = _pinhole_K(recording)
    work_size = _work_size(recording)
    idx = frames if isinstance(frames, np.ndarray) else parse_frames(frames, recording.n_frames)
    results: dict[str, ArmResult] = {}
    t_all = time.perf_counter()
    if model is None and cfg.method == "surgcalib":
        model = default_model(cfg)
    failed: dict[str, str] = {}
    stereo, views = right_view_inputs(recording, cfg, (kp_left, mask_fn), kp_right, mask_right_fn)
    for arm in tqdm(arms, desc="arms", unit="arm", leave=False):
        try:
            ctx = arm_context(recording, arm, idx, cfg, psm_of(arm), kp_left, model=model, mask_fn=mask_fn,
                              device=device, stereo=stereo)
            results[arm] = calibrate_arm(ctx, out=Path(out) if out else None, resume=resume)
            results[arm].init_summary["views"] = views
        except DataError as exc:  # one arm out of view must not sink the other
            failed[arm] = str(exc)
    if not results:
        raise DataError(f"{recording.folder}: no arm could be calibrated: " + "; ".join(failed.values()))
    cam_info = {"K_left_working": K_work.tolist(), "working_size": list(work_size), "undistorted": True}
    return CalibrationResult(results, cfg, keypoint_source, mask_source, cam_info,
                             {"total": time.perf_counter() - t_all}, failed)


def arm_context(recording, arm: str, frames: np.ndarray, cfg: CalibConfig, psm: PSM,
                kp_left: np.ndarray | None = None, model=None, mask_fn=None, device: str = "cpu",
                stereo: StereoInputs | None = None) -> ArmContext:
    """One arm's calibration context on the ``frames`` of ``recording`` that have valid kinematics.

    Raises:
        DataError: fewer than 3 of those frames, or a recording that still has lens distortion.
    """
    inputs = arm_inputs(recording, arm, kp_left)
    use = frames[inputs.valid[frames]]
    if len(use) < 3:
        raise DataError(f"{arm}: only {len(use)} of the requested frames have valid kinematics")
    return ArmContext(recording, inputs, use, cfg, psm, _pinhole_K(recording), _work_size(recording), model=model,
                      mask_fn=mask_fn, device=device, stereo=stereo)


def _psm_per_arm(psm: PSM | Mapping[str, PSM] | None) -> Callable[[str], PSM]:
    """Each arm's kinematic model: ``psm``'s entry for it, else ``psm`` itself, else the Classic PSM + LND."""
    arm_psm = dict(psm) if isinstance(psm, Mapping) else {}
    default_psm = psm if isinstance(psm, PSM) else PSM.classic_lnd()
    return lambda arm: arm_psm.get(arm, default_psm)


def _pinhole_K(recording) -> np.ndarray:
    """The working left intrinsics, after checking that the recording is undistorted (the renderer's pinhole)."""
    cam = recording.camera
    dist = getattr(cam, "dist_left", None)
    if dist is not None and np.any(np.abs(np.asarray(dist)) > 0):
        raise DataError("calibrate: the recording still has lens distortion; load it with undistort=True "
                        "(the renderer is a pinhole camera)")
    return np.asarray(cam.K_left, dtype=np.float64)


def right_view_inputs(recording, cfg: CalibConfig, left: tuple, kp_right: np.ndarray | None,
                      mask_right_fn) -> tuple[StereoInputs | None, dict]:
    """The right view's inputs (None: left only) and the decision for ``calibration.json`` (:func:`.stereo.resolve_views`).

    ``left`` is ``(kp_left, mask_fn)`` of the left view; the recording's own right labels and ``masks_right/``
    stand in for a right input not given only where the left one is the recording's own too, so that a
    calibration from detections never takes the other view's ground truth."""
    kp_left, mask_fn = left
    kp_right = right_keypoints(recording, kp_left, kp_right)
    if mask_right_fn is None and mask_fn is None and recording.has_masks("right"):
        mask_right_fn = lambda n: recording.mask(n, "right")
    stereo, reason = resolve_views(cfg.views, cfg.method, recording, kp_right, mask_right_fn)
    return stereo, stereo.summary() if stereo is not None else {"views": "left", "reason": reason}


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
