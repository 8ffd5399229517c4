"""What the network predicts, channel by channel, and how its grids map to image pixels.

Mask classes: 0 = background, 1 = PSM1, 2 = PSM3 (on disk the ``masks_left/`` values are the arm
numbers 0/1/3; :data:`MASK_VALUES` maps class -> value).

Keypoint heatmap channels: one per detected id (PSM1 1-5, PSM3 8-12, ``docs/conventions.md``). The two
jaw-tip channels of an arm are not "left jaw" and "right jaw" (the jaws look alike and SurgPose swaps
their labels on ~5% of frames) but **sides in the image**: the tip channel of id 4 (11) holds the tip
on the positive side of the jaw axis, id 5 (12) the other (:func:`order_tips`). Each channel is then a
class a network can see, with one peak, and the tip's place on its jaw (the inner face, towards the
other tip) is the same for every sample of a channel.

Coordinates: pixel centres at integer coordinates (``docs/conventions.md``). A grid of stride ``s``
over an image has its cell ``j`` centred at image coordinate ``s * (j + 0.5) - 0.5``.
"""

from __future__ import annotations

import numpy as np

ARMS: tuple[str, ...] = ("PSM1", "PSM3")
#: mask class index -> value written in masks_left/ PNGs (the arm number)
MASK_VALUES: tuple[int, ...] = (0, 1, 3)
#: every id the network predicts, in heatmap-channel order
DETECTED_IDS: tuple[int, ...] = (1, 2, 3, 4, 5, 8, 9, 10, 11, 12)
#: per arm: (shaft dot, wrist dot, jaw pivot, tip channel "+", tip channel "-") ids
ARM_IDS: tuple[tuple[int, int, int, int, int], ...] = ((1, 2, 3, 4, 5), (8, 9, 10, 11, 12))
N_CLASSES = len(MASK_VALUES)
N_CHANNELS = len(DETECTED_IDS)
#: peaks per heatmap channel (the targets' P axis)
MAX_PEAKS = 1


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def order_tips(kp: np.ndarray) -> np.ndarray:
    """Put each arm's labelled tips into the tip channels by their side of the jaw axis in the image.

    The axis runs from the arm's nearest labelled proximal point (jaw pivot, else wrist dot, else shaft
    dot) to the midpoint of the two tips; the tip with the larger 2D cross product ``axis x (tip - ref)``
    goes to the "+" channel (id 4 / 11). The sign of a cross product survives rotation, zoom and shift
    (the augmentation has no flips), so the order may be taken before augmenting. One labelled tip
    (the other hidden) goes to both channels, as closed jaws put both tips on one place; two tips with
    no proximal point are ordered by image x (the larger x in "+").

    Args:
        kp: ``[..., 14, 2]`` keypoints indexed by id - 1, NaN where missing.

    Returns:
        A copy with ids 4/5 and 11/12 re-assigned.
    """
    out = np.array(kp, dtype=np.float64, copy=True)
    for ids in ARM_IDS:
        prox = [out[..., i - 1, :] for i in ids[2::-1]]  # pivot, wrist, shaft
        ref = prox[0].copy()
        for cand in prox[1:]:
            miss = ~np.isfinite(ref).all(-1)
            ref[miss] = cand[miss]
        a, b = out[..., ids[3] - 1, :].copy(), out[..., ids[4] - 1, :].copy()
        fa, fb = np.isfinite(a).all(-1), np.isfinite(b).all(-1)
        axis = 0.5 * (a + b) - ref
        ca, cb = _cross(axis, a - ref), _cross(axis, b - ref)
        no_ref = ~np.isfinite(ref).all(-1)
        swap = np.where(no_ref, a[..., 0] < b[..., 0], ca < cb) & fa & fb
        plus = np.where(swap[..., None], b, a)
        minus = np.where(swap[..., None], a, b)
        plus = np.where((~fa & fb)[..., None], b, plus)
        minus = np.where((fa & ~fb)[..., None], a, minus)
        out[..., ids[3] - 1, :], out[..., ids[4] - 1, :] = plus, minus
    return out


def channel_peaks(kp: np.ndarray) -> np.ndarray:
    """Heatmap-channel targets from SurgPose keypoints (tips ordered by :func:`order_tips`).

    Args:
        kp: ``[..., 14, 2]`` keypoints indexed by id - 1, NaN where missing.

    Returns:
        ``float32 [..., N_CHANNELS, MAX_PEAKS, 2]``.
    """
    ordered = order_tips(kp)
    return ordered[..., np.asarray(DETECTED_IDS) - 1, None, :].astype(np.float32)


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
