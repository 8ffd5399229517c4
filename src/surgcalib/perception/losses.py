"""Training targets and losses of the perception network.

Keypoints: a penalty-reduced focal loss on Gaussian heatmaps (as in CenterNet/CornerNet) centred on the
keypoint's nearest grid cell, plus an L1 loss on the sub-cell offsets in the 3x3 cells around each
keypoint (so a peak found one cell off still gets the right offset). A channel with two peaks (the jaw
tips) takes the max of its Gaussians, and each offset cell points to its nearer tip: the loss does not
depend on which tip is labelled "left" (the labels swap on ~5% of SurgPose frames).

Masks: cross-entropy + soft Dice on the instrument classes, skipped for samples without a mask. The
cross-entropy can weigh the pixels about the labelled jaw tips more (:func:`tip_pixel_weights`): the jaws
are a small share of an arm's pixels, and where the two instruments cross it is there that a mask gives a
jaw to the wrong arm.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from surgcalib.perception.layout import TIP_CHANNELS, image_to_grid
from surgcalib.perception.model import PerceptionOutput


class Targets(NamedTuple):
    """Dense keypoint targets on the head grid."""

    heat: torch.Tensor  # [B, C, Hg, Wg] in [0, 1], exactly 1 at keypoint cells
    pos: torch.Tensor  # [B, C, Hg, Wg] bool, the keypoint cells
    offset: torch.Tensor  # [B, C, 2, Hg, Wg] (dx, dy) from cell centre to keypoint, grid cells
    offset_weight: torch.Tensor  # [B, C, Hg, Wg] 1 in the 3x3 cells around keypoints


def build_targets(peaks: torch.Tensor, grid: tuple[int, int], stride: int, sigma: float) -> Targets:
    """Heatmap and offset targets from keypoints.

    Args:
        peaks: ``[B, C, P, 2]`` keypoints in input-image pixels, NaN where missing (P = peaks/channel).
        grid: head grid (Wg, Hg).
        stride: grid stride in input pixels.
        sigma: Gaussian std in grid cells.
    """
    wg, hg = grid
    p = image_to_grid(peaks, stride)  # [B,C,P,2]
    valid = torch.isfinite(p).all(-1) & (p[..., 0] > -0.5) & (p[..., 0] < wg - 0.5) \
        & (p[..., 1] > -0.5) & (p[..., 1] < hg - 0.5)
    p = torch.where(valid[..., None], p, torch.zeros_like(p))
    r = torch.round(p)
    xs = torch.arange(wg, dtype=p.dtype, device=p.device).view(1, 1, 1, wg)
    ys = torch.arange(hg, dtype=p.dtype, device=p.device).view(1, 1, hg, 1)
    shape = (*p.shape[:2], hg, wg)
    heat = torch.zeros(shape, dtype=p.dtype, device=p.device)
    pos = torch.zeros(shape, dtype=torch.bool, device=p.device)
    best = torch.full(shape, float("inf"), dtype=p.dtype, device=p.device)
    dx_best = torch.zeros(shape, dtype=p.dtype, device=p.device)
    dy_best = torch.zeros(shape, dtype=p.dtype, device=p.device)
    # one peak at a time (P <= 2): separable Gaussians and row/column masks, so no [B,C,P,Hg,Wg] tensors
    for k in range(p.shape[2]):
        v = valid[:, :, k, None, None]  # [B,C,1,1]
        px, py = p[:, :, k, 0, None, None], p[:, :, k, 1, None, None]
        rx, ry = r[:, :, k, 0, None, None], r[:, :, k, 1, None, None]
        gx = torch.exp(-((xs - rx) ** 2) / (2 * sigma**2))  # [B,C,1,Wg]
        gy = torch.exp(-((ys - ry) ** 2) / (2 * sigma**2))  # [B,C,Hg,1]
        heat = torch.maximum(heat, torch.where(v, gy * gx, torch.zeros_like(heat)))
        pos |= (xs == rx) & (ys == ry) & v
        near = ((xs - rx).abs() <= 1) & ((ys - ry).abs() <= 1) & v
        dx, dy = px - xs, py - ys  # [B,C,1,Wg], [B,C,Hg,1]
        d2 = torch.where(near, dx**2 + dy**2, torch.full_like(best, float("inf")))
        take = d2 < best  # strict: ties keep the earlier peak
        best = torch.where(take, d2, best)
        dx_best = torch.where(take, dx.expand(shape), dx_best)
        dy_best = torch.where(take, dy.expand(shape), dy_best)
    weight = torch.isfinite(best).to(p.dtype)
    off = torch.stack([dx_best, dy_best], 2) * weight[:, :, None]
    return Targets(heat, pos, off, weight)


def focal_loss(logits: torch.Tensor, target: torch.Tensor, pos: torch.Tensor, alpha: float = 2.0,
               beta: float = 4.0, per_sample: bool = False) -> torch.Tensor:
    """Penalty-reduced pixel-wise focal loss, normalised by the number of keypoints.

    Args:
        logits, target, pos: ``[B, C, Hg, Wg]``.
        per_sample: return ``[B]``, each sample's loss normalised by its own keypoints, instead of the
            batch's (a scalar).
    """
    logp = F.logsigmoid(logits)
    log1mp = F.logsigmoid(-logits)
    prob = logp.exp()
    pos_f = pos.to(logits.dtype)
    l_pos = -((1 - prob) ** alpha) * logp * pos_f
    l_neg = -(prob**alpha) * log1mp * (1 - target) ** beta * (1 - pos_f)
    if per_sample:
        return (l_pos + l_neg).flatten(1).sum(1) / pos_f.flatten(1).sum(1).clamp(min=1.0)
    return (l_pos.sum() + l_neg.sum()) / pos_f.sum().clamp(min=1.0)


def offset_loss(pred: torch.Tensor, t: Targets) -> torch.Tensor:
    """L1 on offsets in the cells around keypoints. ``pred`` ``[B, C, 2, Hg, Wg]``."""
    w = t.offset_weight[:, :, None]
    return ((pred - t.offset).abs() * w).sum() / w.sum().clamp(min=1.0)


def tip_pixel_weights(peaks: torch.Tensor, size: tuple[int, int], radius: float, weight: float) -> torch.Tensor:
    """Per-pixel weights ``[B, H, W]``: ``weight`` within ``radius`` input px of a labelled jaw tip of either
    arm, 1 elsewhere.

    Args:
        peaks: ``[B, C, P, 2]`` keypoints in input pixels, NaN where missing (the tip channels are
            ``layout.TIP_CHANNELS``).
        size: the mask's (W, H).
    """
    w, h = size
    tips = peaks[:, list(TIP_CHANNELS)].flatten(1, 2)  # [B, T, 2]
    xs = torch.arange(w, dtype=peaks.dtype, device=peaks.device)
    ys = torch.arange(h, dtype=peaks.dtype, device=peaks.device)
    d2 = (xs.view(1, 1, 1, w) - tips[..., 0, None, None]) ** 2 + (ys.view(1, 1, h, 1) - tips[..., 1, None, None]) ** 2
    near = (torch.nan_to_num(d2, nan=float("inf")) <= radius**2).any(1)  # [B, H, W]
    return torch.where(near, torch.full_like(near, weight, dtype=peaks.dtype), torch.ones_like(near, dtype=peaks.dtype))


def mask_loss(logits: torch.Tensor, classes: torch.Tensor, has_mask: torch.Tensor,
              weight: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-entropy and soft Dice (instrument classes) over the samples that have a mask.

    Args:
        logits: ``[B, K, H, W]``.
        classes: ``[B, H, W]`` int64 class per pixel.
        has_mask: ``[B]`` bool.
        weight: ``[B, H, W]`` per-pixel factors of the cross-entropy (default 1; the mean is over pixels,
            so pixels of weight 1 count as without it).

    Returns:
        (ce, dice_loss), each 0 when no sample has a mask.
    """
    if not bool(has_mask.any()):
        z = logits.sum() * 0.0
        return z, z
    lg, cl = logits[has_mask], classes[has_mask]
    if weight is None:
        ce = F.cross_entropy(lg, cl)
    else:
        ce = (F.cross_entropy(lg, cl, reduction="none") * weight[has_mask]).mean()
    prob = lg.softmax(1)[:, 1:]
    onehot = F.one_hot(cl, lg.shape[1]).permute(0, 3, 1, 2)[:, 1:].to(prob.dtype)
    inter = (prob * onehot).sum((0, 2, 3))
    denom = prob.sum((0, 2, 3)) + onehot.sum((0, 2, 3))
    dice = 1 - ((2 * inter + 1.0) / (denom + 1.0)).mean()
    return ce, dice


class LossTerms(NamedTuple):
    """The loss and its parts (for logging)."""

    total: torch.Tensor
    heat: torch.Tensor
    offset: torch.Tensor
    ce: torch.Tensor
    dice: torch.Tensor


def perception_loss(out: PerceptionOutput, peaks: torch.Tensor, classes: torch.Tensor, has_mask: torch.Tensor,
                    stride: int, sigma: float, weights: tuple[float, float, float, float] = (1, 1, 1, 1),
                    tip_weight: float = 1.0, tip_radius: float = 0.0) -> LossTerms:
    """All training losses of one batch.

    Args:
        out: network outputs.
        peaks: ``[B, C, P, 2]`` keypoints in input pixels (NaN = missing).
        classes: ``[B, H, W]`` mask classes. has_mask: ``[B]`` bool.
        weights: (heatmap, offset, cross-entropy, dice).
        tip_weight, tip_radius: the cross-entropy's weight of the pixels within ``tip_radius`` input px of
            a labelled jaw tip (:func:`tip_pixel_weights`); 1 is none.
    """
    hg, wg = out.heatmap.shape[-2:]
    t = build_targets(peaks, (wg, hg), stride, sigma)
    lh = focal_loss(out.heatmap, t.heat, t.pos)
    lo = offset_loss(out.offset, t)
    pixel_w = None
    if tip_weight != 1.0 and tip_radius > 0:
        pixel_w = tip_pixel_weights(peaks, (classes.shape[-1], classes.shape[-2]), tip_radius, tip_weight)
    ce, dice = mask_loss(out.mask, classes, has_mask, pixel_w)
    total = weights[0] * lh + weights[1] * lo + weights[2] * ce + weights[3] * dice
    return LossTerms(total, lh, lo, ce, dice)
