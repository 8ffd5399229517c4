"""One arm's render-and-compare problem: per-frame parameters -> poses -> renders -> per-frame losses.

Each selected frame n has 9 parameters ``x_n = (ρ [3] m, ω [3] rad, δα, δθ_l, δθ_r)``: the instrument
pose is ``T_cam_shaft,n = T_init,n · [exp(ω) | ρ]`` (increment in the shaft frame, so ω turns the shaft
about its own wrist-pitch point) and the joints are the reported ones plus the δ's. Both optimisers
(:mod:`surgcalib.calib.optim`) only see :meth:`ArmProblem.losses` (Adam, autograd) and
:meth:`ArmProblem.residuals` (Levenberg-Marquardt). Every render is counted in ``n_renders``.
Conventions: docs/conventions.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from surgcalib.calib.config import LossConfig
from surgcalib.calib.losses import (
    keypoint_chamfer,
    mask_iou,
    photometric_l1,
    ray_depth_loss,
    ray_offsets,
    rcm_loss,
    silhouette_l1,
)
from surgcalib.calib.rcm import line_distance_sq
from surgcalib.calib.stereo import RightView, project_right, to_right
from surgcalib.geometry.camera import project_points
from surgcalib.geometry.se3 import so3_exp
from surgcalib.kinematics import PaperPose

N_PARAMS = 9
LOSS_KEYPOINTS = (3, 4, 5)
"""Keypoints in L_kpt: the jaw pivot and the two tips (order-free). The dots around the shaft/wrist are
placed at an azimuth that is the model's choice (docs/conventions.md), so they only serve PnP."""


@dataclass
class ArmObservations:
    """What the images say about one arm on the selected frames, at the optimisation size.

    Attributes:
        frames: ``[N]`` recording frame indices.
        T_init: ``[N, 4, 4]`` float64 T_cam_shaft initialisation.
        q_init: ``[N, 3]`` float64 (α, θ_l, θ_r) from the reported joints.
        kp: ``[N, 7, 2]`` keypoints 1..7 in pixels of the optimisation size (NaN = missing).
        mask: ``[N, H, W]`` float32 this arm's mask (soft after downsampling).
        valid: ``[N, H, W]`` float32, 0 where the other arm covers the pixel.
        image: ``[N, H, W, 3]`` float32 in [0, 1], or None when L_px is off.
    """

    frames: np.ndarray
    T_init: torch.Tensor
    q_init: torch.Tensor
    kp: torch.Tensor
    mask: torch.Tensor
    valid: torch.Tensor
    image: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.frames)


class ArmProblem:
    """Losses and residuals of the per-frame parameters of one arm.

    Args:
        model: an :class:`surgcalib.instrument.InstrumentModel`.
        psm: the :class:`surgcalib.kinematics.PSM`.
        camera: the :class:`surgcalib.render.PinholeCamera` at the optimisation size.
        obs: :class:`ArmObservations`.
        loss: the :class:`~surgcalib.calib.config.LossConfig` (weights and scales).
        device: where the model is rendered (``"cuda"``: the renderer's gsplat backend); the
            parameters, poses and losses stay on the CPU.
        right: the right view (:class:`~surgcalib.calib.stereo.RightView`; ``views: stereo``) or None;
            ``use_right`` switches its rendered silhouette off and on (``stereo.phase1``).
    """

    def __init__(self, model, psm, camera, obs: ArmObservations, loss: LossConfig,
                 device: str | torch.device = "cpu", right: RightView | None = None) -> None:
        self.device = torch.device(device)
        if model.device != self.device:
            model = model.to(self.device)
        self.model, self.psm, self.camera, self.obs, self.loss = model, psm, camera, obs, loss
        self.K = torch.as_tensor(camera.K, dtype=torch.float64)
        self.right = right
        self.use_right = right is not None
        self.n_renders = 0

    # --- parameters -> poses ---
    def pose(self, idx: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``T_cam_shaft [B,4,4]`` and (α, θ_l, θ_r) ``[B,3]`` of frames ``idx`` with parameters ``x [B,9]``."""
        inc = torch.zeros(x.shape[0], 4, 4, dtype=x.dtype)
        inc[:, :3, :3] = so3_exp(x[:, 3:6])
        inc[:, :3, 3] = x[:, :3]
        inc[:, 3, 3] = 1.0
        T = self.obs.T_init[idx] @ inc
        return T, self.obs.q_init[idx] + x[:, 6:9]

    def paper_pose(self, idx: torch.Tensor, x: torch.Tensor) -> PaperPose:
        T, q = self.pose(idx, x)
        return PaperPose(T, q[:, 0], q[:, 1], q[:, 2])

    def render(self, idx: torch.Tensor, x: torch.Tensor, colour: bool = False, view: str = "left"):
        """Render the arm for frames ``idx`` in ``view`` (``left`` or ``right``); the renderer's ``RenderOutput``."""
        parts = self.psm.parts_from_paper(self.paper_pose(idx, x))
        camera = self.camera
        if view == "right":
            parts, camera = to_right(self.right.T_right_left, parts), self.right.camera
        parts = parts.to(device=self.device, dtype=torch.float32)
        self.n_renders += int(x.shape[0])
        # The silhouette loss needs alpha only: the renderer's order-free "alpha" mode (no depth sort, no
        # transmittance stop; docs of surgcalib.render.rules) is ~3x cheaper than the ordered silhouette.
        out = self.model.render(parts, camera, mode="full" if colour else "alpha")
        if self.device.type != "cpu":  # the losses run on the CPU; gradients flow back through .to()
            out = out._replace(**{k: None if v is None else v.cpu()
                                  for k, v in (("rgb", out.rgb), ("alpha", out.alpha), ("depth", out.depth),
                                               ("label_alpha", out.label_alpha))})
        return out

    def project_keypoints(self, idx: torch.Tensor, x: torch.Tensor, view: str = "left") -> torch.Tensor:
        """Projected model keypoints 1..7 ``[B, 7, 2]`` in ``view``'s image (px, optimisation size)."""
        kp = self.psm.keypoints_from_paper(self.paper_pose(idx, x))
        if view == "right":
            return project_right(kp, self.right.T_right_left, self.right.K)
        return project_points(kp, self.K)

    def _views(self, idx: torch.Tensor) -> list[tuple[str, float, torch.Tensor | None, torch.Tensor | None,
                                                      torch.Tensor | None]]:
        """``(view, weight, mask, valid, kp)`` of frames ``idx`` per view in the losses (None: not observed).

        The right view's silhouette needs a render and is in only while ``use_right``; its keypoints always."""
        o = self.obs
        out = [("left", 1.0, o.mask[idx], o.valid[idx], o.kp[idx])]
        r = self.right
        if r is not None:
            rendered = self.use_right and r.mask is not None
            out.append(("right", r.weight, r.mask[idx] if rendered else None, r.valid[idx] if rendered else None,
                        None if r.kp is None else r.kp[idx]))
        return out

    def _depth_points(self, idx: torch.Tensor) -> torch.Tensor | None:
        """``[B, 7, 3]`` the triangulated keypoints of frames ``idx`` when L_depth is on, else None."""
        r = self.right
        return None if r is None or r.tri is None or r.depth <= 0 else r.tri[idx]

    # --- Adam: differentiable per-frame losses ---
    def losses(self, idx: torch.Tensor, x: torch.Tensor, p_rcm: torch.Tensor | None = None,
               with_iou: bool = False) -> dict[str, torch.Tensor]:
        """Weighted loss terms ``[B]`` and their sum ``"total"``; RCM term only when ``p_rcm`` is given.

        Each view's terms carry its name after the left's (``silh``, ``kpt``; ``silh_right``, ``kpt_right``,
        ``iou_right``); ``depth`` is L_depth against the keypoints triangulated from both views."""
        cfg, o = self.loss, self.obs
        terms: dict[str, torch.Tensor] = {}
        ious: dict[str, torch.Tensor] = {}
        for view, w, mask, valid, kp in self._views(idx):
            tag = "" if view == "left" else f"_{view}"
            colour = view == "left" and cfg.px > 0 and o.image is not None
            if mask is not None:
                out = self.render(idx, x, colour=colour, view=view)
                # image terms in float32 (the renderer's precision; sums over <= 1e6 pixels), the rest in float64
                alpha = out.alpha.to(torch.float32)
                mask, valid = mask.to(torch.float32), valid.to(torch.float32)
                terms[f"silh{tag}"] = w * cfg.silh * silhouette_l1(alpha, mask, valid).to(x.dtype)
                if colour:
                    terms["px"] = cfg.px * photometric_l1(out.rgb.to(torch.float32),
                                                          o.image[idx].to(torch.float32), mask * valid).to(x.dtype)
                if with_iou:
                    ious[f"iou{tag}"] = mask_iou(alpha.detach(), mask, valid).to(x.dtype)
            if cfg.kpt > 0 and kp is not None:
                terms[f"kpt{tag}"] = w * cfg.kpt * keypoint_chamfer(
                    self.project_keypoints(idx, x, view), kp, ids=LOSS_KEYPOINTS,
                    scale_px=cfg.kpt_scale_px, huber_px=cfg.kpt_huber_px)
        tri = self._depth_points(idx)
        if tri is not None:
            terms["depth"] = self.right.depth * ray_depth_loss(
                self.psm.keypoints_from_paper(self.paper_pose(idx, x)), tri, self.right.depth_scale)
        if cfg.joint > 0:
            terms["joint"] = cfg.joint * (x[:, 6:9] / cfg.joint_scale).square().sum(1)
        if p_rcm is not None and cfg.rcm > 0:
            T, _ = self.pose(idx, x)
            terms["rcm"] = cfg.rcm * rcm_loss(T, p_rcm, cfg.rcm_scale)
        terms["total"] = sum(terms.values())
        return {**terms, **ious}

    # --- LM: residual vectors whose squared norm is the (L2 form of the) same loss ---
    def _keypoint_residuals(self, pred: torch.Tensor, obs: torch.Tensor, scale: float,
                            swap: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixel offsets of the loss keypoints ``[B, 2k]`` · ``scale`` and the tip assignment ``[B]`` (True = swapped)."""
        swapped = obs[:, [4, 3]]
        if swap is None:
            d_keep = (pred[:, 3:5] - obs[:, 3:5]).norm(dim=-1).nan_to_num(0).sum(1)
            d_swap = (pred[:, 3:5] - swapped).norm(dim=-1).nan_to_num(0).sum(1)
            swap = d_swap < d_keep
        obs = obs.clone()
        obs[swap, 3:5] = swapped[swap]
        sel = [i - 1 for i in LOSS_KEYPOINTS]
        diff = (pred[:, sel] - obs[:, sel])  # [B, k, 2]
        have = torch.isfinite(diff).all(-1, keepdim=True)
        count = have.squeeze(-1).sum(1).clamp_min(1).to(pred.dtype)
        diff = torch.where(have, diff, torch.zeros_like(diff)).flatten(1)
        return diff * (scale / count).sqrt()[:, None] / self.loss.kpt_scale_px, swap

    def residuals(self, idx: torch.Tensor, x: torch.Tensor, p_rcm: torch.Tensor | None = None,
                  tip_order: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Residuals ``[B, R]`` and the tip assignment used ``[B]`` (int64: bit 0 set = the left view's tips
        swapped, bit 1 = the right view's).

        The silhouette residual is ``(α − m)·v / sqrt(area)`` per pixel (L2 instead of the L1 of
        :meth:`losses`: Gauss-Newton needs squares); keypoints are pixel offsets / scale; the RCM term is
        the 3-vector from the line to p_rcm / scale; the joint prior the δ's / scale. ``tip_order``
        fixes the tip assignment (so that a finite-difference Jacobian does not jump between them).
        """
        cfg = self.loss
        res = []
        order = torch.zeros(x.shape[0], dtype=torch.int64)
        for bit, (view, w, mask, valid, kp) in enumerate(self._views(idx)):
            if mask is not None:
                with torch.no_grad():
                    alpha = self.render(idx, x, view=view).alpha.to(torch.float64)
                mask, valid = mask.to(torch.float64), valid.to(torch.float64)
                area = (mask * valid).flatten(1).sum(1).clamp_min(25.0)
                res.append(((alpha - mask) * valid).flatten(1) * (w * cfg.silh / area).sqrt()[:, None])
            if cfg.kpt > 0 and kp is not None:
                fixed = None if tip_order is None else (tip_order >> bit) & 1 == 1
                r, swap = self._keypoint_residuals(self.project_keypoints(idx, x, view), kp, w * cfg.kpt, fixed)
                res.append(r)
                order |= swap.to(torch.int64) << bit
        tri = self._depth_points(idx)
        if tri is not None:
            off = ray_offsets(self.psm.keypoints_from_paper(self.paper_pose(idx, x)), tri)
            have = torch.isfinite(off)
            count = have.sum(1).clamp_min(1).to(x.dtype)
            res.append(torch.where(have, off, torch.zeros_like(off)) * (self.right.depth / count).sqrt()[:, None]
                       / self.right.depth_scale)
        if cfg.joint > 0:
            res.append(x[:, 6:9] * (cfg.joint ** 0.5) / cfg.joint_scale)
        if p_rcm is not None and cfg.rcm > 0:
            T, _ = self.pose(idx, x)
            o_, d = T[:, :3, 3], T[:, :3, 2]
            v = p_rcm - o_
            perp = v - (v * d).sum(-1, keepdim=True) * d
            res.append(perp * (cfg.rcm ** 0.5) / cfg.rcm_scale)
        return torch.cat(res, dim=1), order

    # --- read-outs ---
    def shaft_poses(self, x: torch.Tensor) -> torch.Tensor:
        """``T_cam_shaft [N,4,4]`` of all frames."""
        with torch.no_grad():
            return self.pose(torch.arange(len(self.obs)), x)[0]

    def pivots(self, x: torch.Tensor) -> torch.Tensor:
        """End-effector origins (jaw pivot) in the camera ``[N, 3]``."""
        with torch.no_grad():
            return self.psm.ee_from_paper(self.paper_pose(torch.arange(len(self.obs)), x))[:, :3, 3]

    def rcm_distances(self, x: torch.Tensor, p_rcm: torch.Tensor) -> torch.Tensor:
        """Distance (m) of each frame's shaft line to ``p_rcm``; ``[N]``."""
        return line_distance_sq(self.shaft_poses(x), p_rcm).sqrt()
