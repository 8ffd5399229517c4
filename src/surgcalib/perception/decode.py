"""Network outputs -> keypoints with confidences, and mask logits -> class maps.

Each channel gives its highest cell (one peak per channel: the two tips of an arm have channels of
their own, ``layout.order_tips``). The position is that cell plus the predicted sub-cell offset,
mapped to input pixels (pixel-centre rule, ``docs/conventions.md``); the confidence is the heatmap
probability there.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from surgcalib.perception.layout import grid_to_image


class Keypoints(NamedTuple):
    """Decoded keypoints in input-image pixels, in the order of ``layout.DETECTED_IDS``."""

    uv: torch.Tensor  # [B, K, 2]
    confidence: torch.Tensor  # [B, K] heatmap probability at the peak, in [0, 1]


def decode_keypoints(heat_logits: torch.Tensor, offset: torch.Tensor, stride: int) -> Keypoints:
    """Decode keypoints from the heatmap and offset heads.

    Args:
        heat_logits: ``[B, K, Hg, Wg]``.
        offset: ``[B, K, 2, Hg, Wg]`` (dx, dy) in grid cells.
        stride: grid stride in input pixels.

    Returns:
        :class:`Keypoints`, one per channel (``K = len(DETECTED_IDS)``).
    """
    b, k, hg, wg = heat_logits.shape
    top, idx = heat_logits.flatten(2).max(2)  # [B,K]
    o = offset.flatten(3).gather(3, idx[:, :, None, None].expand(b, k, 2, 1))[..., 0].clamp(-1.5, 1.5)
    gx = (idx % wg).to(heat_logits.dtype) + o[:, :, 0]
    gy = torch.div(idx, wg, rounding_mode="floor").to(heat_logits.dtype) + o[:, :, 1]
    return Keypoints(grid_to_image(torch.stack([gx, gy], -1), stride), top.sigmoid())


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
