"""EWA projection of 3D Gaussians (camera frame) to 2D image Gaussians, shared by the CPU backends.

Differentiable with torch autograd w.r.t. means, quaternions, scales (and nothing else needs it).
Geometry: docs/conventions.md (OpenCV camera frame, pixel centres at integer coordinates, quaternions
x, y, z, w). Rules: :mod:`surgcalib.render.rules`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from surgcalib.render.rules import EPS2D, FOV_MARGIN, SIGMA_MAX


class Projected(NamedTuple):
    """2D Gaussians, one per input Gaussian (culled ones flagged, their values finite but unused).

    Attributes:
        means2d: ``[B, N, 2]`` centre (u, v) in pixels.
        conics: ``[B, N, 3]`` inverse 2D covariance as (a, b, c): ``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy``.
        depths: ``[B, N]`` camera z of the centre (metres).
        log_thresh: ``[B, N]`` ``min(ln(opacity / alpha_min), SIGMA_MAX)``: a pixel with ``sigma``
            above it is skipped. No gradient.
        bbox: ``[B, N, 4]`` int64 pixel box (u0, u1, v0, v1), inclusive, clipped to the frame.
        visible: ``[B, N]`` bool: not culled (depth in [near, far], opacity >= alpha_min, box in frame).
    """

    means2d: Tensor
    conics: Tensor
    depths: Tensor
    log_thresh: Tensor
    bbox: Tensor
    visible: Tensor


def quat_xyzw_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices of (not necessarily unit) quaternions ordered (x, y, z, w).

    Args:
        q: ``[..., 4]`` quaternions (x, y, z, w); normalised here.

    Returns:
        ``[..., 3, 3]`` rotation matrices.
    """
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z, w = q.unbind(-1)
    r = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def project_gaussians(
    means: Tensor,  # [B, N, 3]
    quats: Tensor,  # [B, N, 4]
    scales: Tensor,  # [B, N, 3]
    opacities: Tensor,  # [B, N]
    K: Tensor,  # [B, 3, 3]
    width: int,
    height: int,
    near: float,
    far: float,
    alpha_min: float,
) -> Projected:
    """Project camera-frame 3D Gaussians to the image (EWA, gsplat's rules).

    Args:
        means: ``[B, N, 3]`` centres in the OpenCV camera frame (metres).
        quats: ``[B, N, 4]`` orientations (x, y, z, w).
        scales: ``[B, N, 3]`` standard deviations along the Gaussian's axes (metres).
        opacities: ``[B, N]`` in (0, 1); only used for the extent and culling here.
        K: ``[B, 3, 3]`` intrinsics (fx, fy, cx, cy used; skew ignored).
        width, height: image size in pixels.
        near, far: depth range (metres) of the centres kept.
        alpha_min: per-pixel alpha cut-off, sets the extent.

    Returns:
        :class:`Projected`.
    """
    x, y, z = means.unbind(-1)
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    cx, cy = K[:, 0, 2, None], K[:, 1, 2, None]
    in_depth = (z >= near) & (z <= far)
    zs = torch.where(in_depth, z, torch.ones_like(z))  # keeps culled ones finite (no NaN gradients)
    xn, yn = x / zs, y / zs

    J = _clamped_jacobian(xn, yn, zs, fx, fy, cx, cy, width, height)

    R = quat_xyzw_to_matrix(quats)
    M = J @ (R * scales[..., None, :])  # [B, N, 2, 3] = J R S
    cov = M @ M.transpose(-1, -2)
    ca = cov[..., 0, 0] + EPS2D
    cb = cov[..., 0, 1]
    cc = cov[..., 1, 1] + EPS2D
    det = ca * cc - cb * cb
    conics = torch.stack([cc / det, -cb / det, ca / det], dim=-1)
    means2d = torch.stack([fx * xn + cx, fy * yn + cy], dim=-1)

    log_thresh, bbox, visible = _extent(means2d, ca, cc, det, opacities, in_depth, width, height, alpha_min)
    return Projected(means2d, conics, zs, log_thresh, bbox, visible)


def _clamped_jacobian(xn: Tensor, yn: Tensor, zs: Tensor, fx: Tensor, fy: Tensor, cx: Tensor, cy: Tensor,
                      width: int, height: int) -> Tensor:
    """``[B, N, 2, 3]`` perspective Jacobian at the means, their normalised coordinates clamped to a margin
    outside the frame (as gsplat), so that Gaussians far off-screen do not blow up."""
    half_x, half_y = 0.5 * width / fx, 0.5 * height / fy
    lim_xp, lim_xn = (width - cx) / fx + FOV_MARGIN * half_x, cx / fx + FOV_MARGIN * half_x
    lim_yp, lim_yn = (height - cy) / fy + FOV_MARGIN * half_y, cy / fy + FOV_MARGIN * half_y
    txn = torch.minimum(torch.maximum(xn, -lim_xn), lim_xp)
    tyn = torch.minimum(torch.maximum(yn, -lim_yn), lim_yp)
    zero = torch.zeros_like(zs)
    return torch.stack(
        [fx / zs, zero, -fx * txn / zs, zero, fy / zs, -fy * tyn / zs], dim=-1
    ).reshape(zs.shape + (2, 3))


@torch.no_grad()
def _extent(means2d: Tensor, ca: Tensor, cc: Tensor, det: Tensor, opacities: Tensor, in_depth: Tensor, width: int,
            height: int, alpha_min: float) -> tuple[Tensor, Tensor, Tensor]:
    """``(log_thresh, bbox, visible)``: where each Gaussian's alpha falls to ``alpha_min`` (no gradients)."""
    if alpha_min > 0:
        log_thresh = torch.log(opacities.clamp_min(1e-30) / alpha_min).clamp_max(SIGMA_MAX)
    else:
        log_thresh = torch.full_like(opacities, SIGMA_MAX)
    t = torch.sqrt(2.0 * log_thresh.clamp_min(0.0))
    u, v = means2d.detach().unbind(-1)
    rx, ry = t * ca.detach().sqrt(), t * cc.detach().sqrt()
    u0 = torch.ceil(u - rx).clamp(-1, width).nan_to_num(width)
    u1 = torch.floor(u + rx).clamp(-1, width).nan_to_num(-1)
    v0 = torch.ceil(v - ry).clamp(-1, height).nan_to_num(height)
    v1 = torch.floor(v + ry).clamp(-1, height).nan_to_num(-1)
    visible = (
        in_depth
        & (log_thresh >= 0)
        & (det.detach() > 0)
        & (u0 <= width - 1) & (u1 >= 0) & (v0 <= height - 1) & (v1 >= 0)
        & (u0 <= u1) & (v0 <= v1)
    )
    bbox = torch.stack(
        [u0.clamp(0, width - 1), u1.clamp(0, width - 1), v0.clamp(0, height - 1), v1.clamp(0, height - 1)],
        dim=-1,
    ).to(torch.int64)
    return log_thresh, bbox, visible
