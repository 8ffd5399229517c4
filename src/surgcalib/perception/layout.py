"""What the network predicts, channel by channel, and how its grids map to image pixels.

Mask classes: 0 = background, 1 = PSM1, 2 = PSM3 (on disk the ``masks_left/`` values are the arm
numbers 0/1/3; :data:`MASK_VALUES` maps class -> value).

Keypoint heatmap channels: per arm the shaft dot, the wrist dot, the jaw-pivot dot and the two jaw tips
as **one** channel with two peaks (SurgPose swaps the left/right tip labels on ~5% of frames, and the
two jaws look alike; a single "tip" class cannot learn a wrong order). Ids follow SurgPose
(``docs/conventions.md``): PSM1 1-5, PSM3 8-12.

Coordinates: pixel centres at integer coordinates (``docs/conventions.md``). A grid of stride ``s``
over an image has its cell ``j`` centred at image coordinate ``s * (j + 0.5) - 0.5``.
"""

from __future__ import annotations

import numpy as np

ARMS: tuple[str, ...] = ("PSM1", "PSM3")
#: mask class index -> value written in masks_left/ PNGs (the arm number)
MASK_VALUES: tuple[int, ...] = (0, 1, 3)
#: heatmap channel -> the SurgPose ids it holds (the tip channel holds two peaks)
KEYPOINT_CHANNELS: tuple[tuple[int, ...], ...] = (
    (1,), (2,), (3,), (4, 5),
    (8,), (9,), (10,), (11, 12),
)
#: the channel of each arm's tips
TIP_CHANNELS: tuple[int, ...] = (3, 7)
#: each arm's two tip ids, in the order of :data:`ARMS`
TIP_IDS: tuple[tuple[int, int], ...] = ((4, 5), (11, 12))
#: every id the network predicts, in order
DETECTED_IDS: tuple[int, ...] = tuple(i for ids in KEYPOINT_CHANNELS for i in ids)
#: per arm the positions of its two tips in :data:`DETECTED_IDS` (the detector's output order), ``[arm, 2]``
TIP_SLOTS = np.array([(DETECTED_IDS.index(a), DETECTED_IDS.index(b)) for a, b in TIP_IDS])
N_CLASSES = len(MASK_VALUES)
N_CHANNELS = len(KEYPOINT_CHANNELS)
MAX_PEAKS = 2


def channel_peaks(kp: np.ndarray) -> np.ndarray:
    """Group SurgPose keypoints into heatmap channels.

    Args:
        kp: ``[..., 14, 2]`` keypoints indexed by id - 1, NaN where missing.

    Returns:
        ``[..., N_CHANNELS, MAX_PEAKS, 2]``; single-id channels have NaN in their second peak.
    """
    out = np.full(kp.shape[:-2] + (N_CHANNELS, MAX_PEAKS, 2), np.nan, dtype=np.float32)
    for c, ids in enumerate(KEYPOINT_CHANNELS):
        for p, i in enumerate(ids):
            out[..., c, p, :] = kp[..., i - 1, :]
    return out


def mask_values_to_classes(mask: np.ndarray) -> np.ndarray:
    """``masks_left/`` values (0, 1, 3) -> classes (0, 1, 2); anything else -> background.

    Args:
        mask: ``uint8 [H, W]``.
    """
    lut = np.zeros(256, dtype=np.uint8)
    for c, v in enumerate(MASK_VALUES):
        lut[v] = c
    return lut[mask]


def classes_to_mask_values(classes: np.ndarray) -> np.ndarray:
    """Classes (0, 1, 2) -> ``masks_left/`` values (0, 1, 3), ``uint8``."""
    return np.asarray(MASK_VALUES, dtype=np.uint8)[classes]


def image_to_grid(uv, stride: float):
    """Image pixel coordinates -> coordinates on a grid of the given stride (same array type)."""
    return (uv + 0.5) / stride - 0.5


def grid_to_image(xy, stride: float):
    """Grid coordinates -> image pixel coordinates (inverse of :func:`image_to_grid`)."""
    return (xy + 0.5) * stride - 0.5


def rescale_points(uv, src_size: tuple[int, int], dst_size: tuple[int, int]):
    """Pixel coordinates in an image of ``src_size`` (W, H) -> the same points after a resize to
    ``dst_size`` (pixel-centre rule of ``docs/conventions.md``).

    Args:
        uv: ``[..., 2]`` array or tensor.
    """
    sx = dst_size[0] / src_size[0]
    sy = dst_size[1] / src_size[1]
    out = uv * 1.0
    out[..., 0] = (uv[..., 0] + 0.5) * sx - 0.5
    out[..., 1] = (uv[..., 1] + 0.5) * sy - 0.5
    return out
