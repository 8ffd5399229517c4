"""The render-and-compare problem of one arm: masks, keypoints and images at the render size (the left
view, and with ``views: stereo`` the right view too)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from surgcalib.calib.pnp import PnPInit
from surgcalib.calib.problem import ArmObservations, ArmProblem
from surgcalib.calib.state import ArmContext, ArmState
from surgcalib.calib.stereo import RightView, triangulated_keypoints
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


def _to_render_px(kp: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Working-size pixels ``[..., 2]`` at the render size (pixel-centre rule, docs/conventions.md)."""
    kp = kp.copy()
    kp[..., 0] = (kp[..., 0] + 0.5) * sx - 0.5
    kp[..., 1] = (kp[..., 1] + 0.5) * sy - 0.5
    return kp


def _masks(ctx: ArmContext, frames: np.ndarray, get_mask, side: str, missing: str, size: tuple[int, int]
           ) -> tuple[np.ndarray, np.ndarray]:
    """``[N, H, W]`` this arm's masks and the valid pixels (not another arm's) of ``side`` at ``size`` (W, H)."""
    W, H = size
    number = arm_number(ctx.inputs.arm)
    masks, valid = [], []
    for n in tqdm(frames, desc=f"{ctx.inputs.arm}: {side} masks", leave=False, unit="frame"):
        m = get_mask(int(n))
        if m is None:
            raise DataError(f"frame {int(n)}: no {side} instrument mask for {ctx.inputs.arm}; {missing}")
        masks.append(_resize((m == number).astype(np.float32), (W, H)))
        other = _resize(((m > 0) & (m != number)).astype(np.float32), (W, H))
        valid.append(np.clip(1.0 - other, 0.0, 1.0))
    return np.stack(masks), np.stack(valid)


def build_observations(ctx: ArmContext, init: PnPInit) -> ArmObservations:
    """Masks (this arm / other arms), keypoints and images of the used frames at ``cfg.render_size``."""
    W, H = ctx.cfg.render_size
    sx, sy = W / ctx.work_size[0], H / ctx.work_size[1]
    sel = init.ok
    frames = ctx.frames[sel]
    masks, valid = _masks(ctx, frames, ctx.mask_fn or ctx.recording.mask, "left",
                          "the surgcalib method needs masks (masks_left/frame{N}.png or --masks DIR), "
                          "or use --method pnp-kabsch", ctx.cfg.render_size)
    images = [_resize(ctx.recording.frame(int(n)), (W, H)).astype(np.float32) / 255.0
              for n in frames] if ctx.cfg.loss.px > 0 else []
    kp = _to_render_px(ctx.inputs.kp[ctx.frames][sel], sx, sy)
    q = np.stack([init.alpha, init.theta_l, init.theta_r], 1)[sel]
    return ArmObservations(
        frames=frames, T_init=torch.as_tensor(init.T_cam_shaft[sel]), q_init=torch.as_tensor(q),
        kp=torch.as_tensor(kp), mask=torch.as_tensor(masks), valid=torch.as_tensor(valid),
        image=torch.as_tensor(np.stack(images)) if images else None)


def build_right_view(ctx: ArmContext, init: PnPInit) -> RightView:
    """The right view of the used frames (``ctx.stereo``: masks and/or keypoints): keypoints at
    ``cfg.render_size``, the silhouette at ``stereo.render_scale`` of it."""
    stereo, cfg = ctx.stereo, ctx.cfg
    W, H = cfg.render_size
    silh_size = silhouette_size(cfg.render_size, cfg.stereo.render_scale)
    frames = ctx.frames[init.ok]
    mask = valid = kp = None
    if stereo.mask_fn is not None:
        mask, valid = _masks(ctx, frames, stereo.mask_fn, "right",
                             "views: stereo needs a right mask for every frame (masks_right/ or --masks-right "
                             "DIR), or use --views left", silh_size)
        mask, valid = torch.as_tensor(mask), torch.as_tensor(valid)
    tri = None
    if stereo.kp is not None:
        kp_work = ctx.right_keypoints()[init.ok]
        kp = torch.as_tensor(_to_render_px(kp_work, W / ctx.work_size[0], H / ctx.work_size[1]))
        tri = torch.as_tensor(triangulated_keypoints(stereo.camera, ctx.inputs.kp[frames], kp_work))
    K_kpt = render_camera(stereo.K_right, ctx.work_size, cfg.render_size).K
    return RightView(render_camera(stereo.K_right, ctx.work_size, silh_size),
                     torch.as_tensor(stereo.T_right_left, dtype=torch.float64), kp, mask, valid, tri,
                     weight=cfg.stereo.weight, depth=cfg.stereo.depth, depth_scale=cfg.stereo.depth_scale_mm * 1e-3,
                     K_keypoints=torch.as_tensor(K_kpt, dtype=torch.float64))


def silhouette_size(render_size: tuple[int, int], scale: float) -> tuple[int, int]:
    """(W, H) the right silhouette is rendered at: ``render_size`` times ``scale``, at least 1 pixel."""
    return max(1, round(render_size[0] * scale)), max(1, round(render_size[1] * scale))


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
        right = None if ctx.stereo is None else build_right_view(ctx, st.init)
        st.timings["load_observations"] = time.perf_counter() - t0
        cam = render_camera(ctx.K_work, ctx.work_size, ctx.cfg.render_size)
        ctx._problem = ArmProblem(ctx.model, ctx.psm, cam, obs, ctx.cfg.loss, device=ctx.device, right=right)
        ctx._problem.n_renders = st.renders
    return ctx._problem
