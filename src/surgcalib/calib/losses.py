"""The loss terms of both optimisation phases, per frame (``[B]``), differentiable in torch.

- :func:`silhouette_l1`: L_silh, L1 between rendered alpha and the arm's mask, normalised by the mask
  area (so that it reads like 1 − IoU and does not depend on how large the instrument appears);
  pixels covered by the *other* arm are ignored (``valid``), since only one arm is rendered.
- :func:`photometric_l1`: L_px, L1 between rendered colour and image inside the mask.
- :func:`keypoint_chamfer`: L_kpt, order-free for the two jaw tips (symmetric Chamfer over the tip
  set), direct for the other ids, Huber-robust, normalised by a pixel scale.
- :func:`rcm_loss`: L_rcm, squared orthogonal distance of the shaft line to the RCM, normalised.
- :func:`ray_depth_loss` (stereo): L_depth, Huber distance along the left camera's ray between the model's
  pivot and tips and the ones triangulated from both views' keypoints, normalised.
- :func:`mask_iou`: the soft IoU used by the outlier rule and the diagnostics.
"""

from __future__ import annotations

import torch

from surgcalib.calib.rcm import line_distance_sq

_EPS = 1e-6


def silhouette_l1(alpha: torch.Tensor, mask: torch.Tensor, valid: torch.Tensor | None = None,
                  min_area: float = 25.0) -> torch.Tensor:
    """L_silh per frame: ``Σ|α − m|·v / max(Σ m·v, min_area)``.

    Args:
        alpha: ``[B, H, W]`` rendered silhouette in [0, 1].
        mask: ``[B, H, W]`` the arm's mask in [0, 1] (soft where downsampled).
        valid: ``[B, H, W]`` 1 where the pixel counts (0 on the other arm), None = all.
    Returns:
        ``[B]``.
    """
    v = torch.ones_like(mask) if valid is None else valid
    num = ((alpha - mask).abs() * v).flatten(1).sum(1)
    den = (mask * v).flatten(1).sum(1).clamp_min(min_area)
    return num / den


def photometric_l1(rgb: torch.Tensor, image: torch.Tensor, mask: torch.Tensor,
                   min_area: float = 25.0) -> torch.Tensor:
    """L_px per frame: mean L1 over the channels of ``rgb [B,H,W,3]`` vs ``image [B,H,W,3]`` (in [0, 1])
    inside ``mask [B,H,W]``; ``[B]``."""
    num = ((rgb - image).abs().mean(-1) * mask).flatten(1).sum(1)
    return num / mask.flatten(1).sum(1).clamp_min(min_area)


def _huber(r: torch.Tensor, delta: float) -> torch.Tensor:
    """Huber of a non-negative distance, scaled so that it equals r²/2δ near 0 and r − δ/2 beyond δ."""
    return torch.where(r <= delta, 0.5 * r * r / delta, r - 0.5 * delta)


def keypoint_chamfer(pred: torch.Tensor, obs: torch.Tensor, ids: tuple[int, ...] = (3, 4, 5),
                     tips: tuple[int, int] = (4, 5), scale_px: float = 20.0,
                     huber_px: float = 3.0) -> torch.Tensor:
    """L_kpt per frame.

    The tips are matched as a set (symmetric Chamfer: each observed tip to its nearest projected tip and
    each projected tip to its nearest observed one), since their labels swap; every other id in ``ids``
    is compared with its own label. Missing labels (NaN) contribute nothing.

    Args:
        pred: ``[B, 7, 2]`` projected model keypoints 1..7 (px).
        obs: ``[B, 7, 2]`` labelled/detected keypoints (px, NaN = missing).
        ids: keypoint numbers (1..7) in the loss; ``tips``: the two of them matched order-free.
    Returns:
        ``[B]``: mean Huber distance over the available terms divided by ``scale_px``.
    """
    total = pred.new_zeros(pred.shape[0])
    count = pred.new_zeros(pred.shape[0])
    have = torch.isfinite(obs).all(-1)  # [B, 7]
    obs0 = torch.nan_to_num(obs, nan=0.0)
    fixed = [i - 1 for i in ids if i not in tips]
    if fixed:
        d = ((pred[:, fixed] - obs0[:, fixed]).square().sum(-1) + _EPS).sqrt()
        h = have[:, fixed].to(pred.dtype)
        total = total + (_huber(d, huber_px) * h).sum(1)
        count = count + h.sum(1)
    t = [i - 1 for i in tips if i in ids]
    if len(t) == 2:
        p, o, h = pred[:, t], obs0[:, t], have[:, t].to(pred.dtype)  # [B,2,2], [B,2]
        d = ((p[:, :, None] - o[:, None]).square().sum(-1) + _EPS).sqrt()  # [B, pred, obs]
        big = torch.finfo(pred.dtype).max / 4
        d_obs = torch.where(h[:, None, :] > 0, d, torch.full_like(d, big))
        obs_to_pred = d.min(1).values  # [B, obs]
        pred_to_obs = d_obs.min(2).values  # [B, pred]
        any_obs = (h.sum(1) > 0).to(pred.dtype)
        total = total + (_huber(obs_to_pred, huber_px) * h).sum(1) \
            + (_huber(torch.where(any_obs[:, None] > 0, pred_to_obs, torch.zeros_like(pred_to_obs)),
                      huber_px) * any_obs[:, None]).sum(1)
        count = count + h.sum(1) + 2 * any_obs
    return total / count.clamp_min(1.0) / scale_px


def rcm_loss(T_cam_shaft: torch.Tensor, p_rcm: torch.Tensor, scale: float = 0.002) -> torch.Tensor:
    """L_rcm per frame: squared orthogonal distance of the shaft line of ``T_cam_shaft [B,4,4]`` to
    ``p_rcm [3]``, divided by ``scale²``; ``[B]``."""
    return line_distance_sq(T_cam_shaft, p_rcm) / (scale * scale)


def ray_offsets(pred: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """Signed offsets ``[B, 3]`` (m) along the left camera's ray of the model's pivot and tips from the
    triangulated ones (NaN where not triangulated).

    Args:
        pred: ``[B, 7, 3]`` model keypoints 1..7 in the left camera.
        tri: ``[B, 7, 3]`` triangulated keypoints (ids 3, 4, 5 used; NaN = missing).
    Returns:
        ``[B, 3]``: pivot, then the two tips matched order-free (the assignment of smaller 3D distance).
    """
    p, t = pred[:, 2:5], tri[:, 2:5]
    swapped = t[:, [0, 2, 1]]
    d_keep = (p - t).norm(dim=-1).nan_to_num(0).sum(1)
    d_swap = (p - swapped).norm(dim=-1).nan_to_num(0).sum(1)
    t = torch.where((d_swap < d_keep)[:, None, None], swapped, t)
    have = torch.isfinite(t).all(-1)
    t = torch.where(have[..., None], t, p.detach())  # NaN-free, so that no NaN reaches the gradients
    ray = t / t.norm(dim=-1, keepdim=True)
    off = ((p - t) * ray).sum(-1)
    return torch.where(have, off, torch.full_like(off, float("nan")))


def ray_depth_loss(pred: torch.Tensor, tri: torch.Tensor, scale: float = 0.002) -> torch.Tensor:
    """L_depth per frame: mean Huber (corner ``scale``) of :func:`ray_offsets` over the triangulated points,
    divided by ``scale`` (0 where none is triangulated); ``[B]``."""
    r = ray_offsets(pred, tri)
    have = torch.isfinite(r)
    h = _huber(torch.where(have, r, torch.zeros_like(r)).abs(), scale) / scale
    return (h * have).sum(1) / have.sum(1).clamp_min(1).to(r.dtype)


def mask_iou(alpha: torch.Tensor, mask: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Soft IoU ``Σ min(α, m) / Σ max(α, m)`` per frame over valid pixels; ``[B]``."""
    v = torch.ones_like(mask) if valid is None else valid
    inter = (torch.minimum(alpha, mask) * v).flatten(1).sum(1)
    union = (torch.maximum(alpha, mask) * v).flatten(1).sum(1)
    return inter / union.clamp_min(_EPS)
