"""Network outputs -> keypoints with confidences, and mask logits -> class maps.

Each single-keypoint channel gives its highest local maximum; a tip channel gives its two highest
local maxima (3x3 non-maximum suppression). A tip channel with one strong peak is a closed jaw: both
tips take that peak. The position is the peak cell plus the predicted sub-cell offset, mapped to input
pixels (pixel-centre rule, ``docs/conventions.md``); the confidence is the heatmap probability there.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from surgcalib.perception.layout import KEYPOINT_CHANNELS, MAX_PEAKS, grid_to_image


class Keypoints(NamedTuple):
    """Decoded keypoints in input-image pixels, in the order of ``layout.DETECTED_IDS``."""

    uv: torch.Tensor  # [B, K, 2]
    confidence: torch.Tensor  # [B, K] heatmap probability at the peak, in [0, 1]


#: a predicted sub-cell offset is clamped to this many cells either way
OFFSET_LIMIT = 1.5


def local_maxima(prob: torch.Tensor) -> torch.Tensor:
    """Where a heatmap ``[B, C, H, W]`` is a local maximum (3x3 non-maximum suppression); bool, same shape."""
    return prob == F.max_pool2d(prob, 3, 1, 1)


def arm_probabilities(mask_logits: torch.Tensor) -> torch.Tensor:
    """Per arm (PSM1, PSM3) the probability that a pixel belongs to it: ``[B, 2, H, W]`` from the mask
    logits ``[B, K, H, W]`` (class ``a + 1`` is arm ``a``)."""
    return mask_logits.softmax(1)[:, 1:]


def decode_keypoints(heat_logits: torch.Tensor, offset: torch.Tensor, stride: int,
                     second_peak: float = 0.3,
                     channels: tuple[tuple[int, ...], ...] = KEYPOINT_CHANNELS) -> Keypoints:
    """Decode keypoints from the heatmap and offset heads.

    Args:
        heat_logits: ``[B, C, Hg, Wg]``.
        offset: ``[B, C, 2, Hg, Wg]`` (dx, dy) in grid cells.
        stride: grid stride in input pixels.
        second_peak: a tip channel's second local maximum counts as the other tip only above this
            probability; below it, both tips are the first peak (closed jaws).
        channels: the ids each heatmap channel holds (two ids: a two-peak channel).

    Returns:
        :class:`Keypoints` with one point per id of ``channels`` (``layout.DETECTED_IDS`` by
        default), in that order; the two points of a channel ordered by confidence.
    """
    b, c, hg, wg = heat_logits.shape
    prob = heat_logits.sigmoid()
    peak = local_maxima(prob)
    score = torch.where(peak, prob, torch.zeros_like(prob)).flatten(2)  # [B,C,Hg*Wg]
    top, idx = score.topk(MAX_PEAKS, dim=2)  # [B,C,P]
    off = offset.flatten(3)  # [B,C,2,Hg*Wg]
    o = off.gather(3, idx[:, :, None, :].expand(b, c, 2, MAX_PEAKS)).clamp(-OFFSET_LIMIT, OFFSET_LIMIT)  # [B,C,2,P]
    gx = (idx % wg).to(prob.dtype) + o[:, :, 0]
    gy = torch.div(idx, wg, rounding_mode="floor").to(prob.dtype) + o[:, :, 1]
    uv = grid_to_image(torch.stack([gx, gy], -1), stride)  # [B,C,P,2]
    out_uv, out_conf = [], []
    for ch, ids in enumerate(channels):
        out_uv.append(uv[:, ch, 0])
        out_conf.append(top[:, ch, 0])
        if len(ids) == 2:
            strong = top[:, ch, 1] >= second_peak
            out_uv.append(torch.where(strong[:, None], uv[:, ch, 1], uv[:, ch, 0]))
            out_conf.append(torch.where(strong, top[:, ch, 1], top[:, ch, 0]))
    return Keypoints(torch.stack(out_uv, 1), torch.stack(out_conf, 1))


def decode_masks(mask_logits: torch.Tensor, size: tuple[int, int] | None = None) -> torch.Tensor:
    """Per-pixel class (0 background, 1 PSM1, 2 PSM3), optionally at another image size.

    Args:
        mask_logits: ``[B, K, H, W]``.
        size: output (W, H); the logits are resized bilinearly before the argmax.

    Returns:
        ``[B, H', W']`` uint8 classes.
    """
    if size is not None and tuple(mask_logits.shape[-2:]) != (size[1], size[0]):
        mask_logits = F.interpolate(mask_logits, size=(size[1], size[0]), mode="bilinear", align_corners=False)
    return mask_logits.argmax(1).to(torch.uint8)
