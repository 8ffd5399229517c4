"""The render-and-compare problem of one arm: masks, keypoints and images at the render size."""

from __future__ import annotations

import time

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from surgcalib.calib.pnp import PnPInit
from surgcalib.calib.problem import ArmObservations, ArmProblem
from surgcalib.calib.state import ArmContext, ArmState
from surgcalib.errors import DataError
from surgcalib.geometry.camera import scale_intrinsics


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
