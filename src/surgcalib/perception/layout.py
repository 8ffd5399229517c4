"""What the network predicts, channel by channel, and how its grids map to image pixels.

The network tells two instruments apart, the right-hand one and the left-hand one, and names them by
the arms SurgPose holds there (:data:`ARMS`: PSM1 right, PSM3 left). Mask classes: 0 = background,
1 = right-hand, 2 = left-hand (SurgPose's ``masks_left/`` values are the arm numbers 0/1/3;
:data:`MASK_VALUES` maps class -> value).

Keypoint heatmap channels: per arm the shaft dot, the wrist dot, the jaw-pivot dot and the two jaw tips
as **one** channel with two peaks (SurgPose swaps the left/right tip labels on ~5% of frames, and the
two jaws look alike; a single "tip" class cannot learn a wrong order). The network's ids are SurgPose's
(``docs/conventions.md``): PSM1 1-5, PSM3 8-12.

A recording with other arms in those places (PSM2, the usual left-hand arm of a dVRK lab,
``docs/twin.md``) gets its detections under its own arms' ids and mask numbers: :func:`arm_layout`.

Coordinates: pixel centres at integer coordinates (``docs/conventions.md``). A grid of stride ``s``
over an image has its cell ``j`` centred at image coordinate ``s * (j + 0.5) - 0.5``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from surgcalib.arms import ARM_ID_OFFSETS, ARM_NUMBERS, arm_of_id
from surgcalib.errors import DataError

#: the network's instruments (right-hand, left-hand), named by SurgPose's arms there
ARMS: tuple[str, ...] = ("PSM1", "PSM3")
#: the place of each instrument of :data:`ARMS`, in words (for messages)
HANDS: tuple[str, ...] = ("right-hand", "left-hand")
#: per instrument of :data:`ARMS`, the arms a recording may hold in its place (its own arm first)
HAND_ARMS: tuple[tuple[str, ...], ...] = (("PSM1",), ("PSM3", "PSM2"))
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


@dataclass(frozen=True)
class ArmLayout:
    """Which arm of a recording each of the network's instruments is: the ids and mask numbers its
    detections are written with."""

    arms: tuple[str, ...]
    """per instrument of :data:`ARMS` (right-hand, left-hand) the recording's arm in its place"""

    @property
    def ids(self) -> tuple[int, ...]:
        """Per entry of :data:`DETECTED_IDS` the id it is written as."""
        to = dict(zip(ARMS, self.arms))
        return tuple(i - ARM_ID_OFFSETS[arm_of_id(i)] + ARM_ID_OFFSETS[to[arm_of_id(i)]] for i in DETECTED_IDS)

    @property
    def tip_ids(self) -> tuple[int, ...]:
        """Every arm's two tip ids as written, in the order of :data:`ARMS`."""
        ids = self.ids
        return tuple(ids[k] for pair in TIP_SLOTS for k in pair)

    def relabel_mask(self, values: np.ndarray) -> np.ndarray:
        """The network's mask values (SurgPose's arm numbers, :data:`MASK_VALUES`) -> this layout's arm
        numbers, ``uint8``."""
        lut = np.zeros(256, dtype=np.uint8)
        for v, arm in zip(MASK_VALUES[1:], self.arms):
            lut[v] = ARM_NUMBERS[arm]
        return lut[values]


def arm_layout(arms: Iterable[str], where: str = "the recording") -> ArmLayout:
    """The :class:`ArmLayout` of a recording with ``arms``: each instrument of :data:`ARMS` becomes the
    recording's arm in its place (:data:`HAND_ARMS`), or stays SurgPose's arm where the recording has
    none there. A :class:`~surgcalib.errors.DataError` naming ``where`` for two arms in one place (the
    network cannot tell them apart)."""
    have = set(arms)
    out = []
    for hand, allowed in zip(HANDS, HAND_ARMS):
        found = [a for a in allowed if a in have]
        if len(found) > 1:
            raise DataError(f"{where}: {' and '.join(found)} are both {hand} instruments; the detector tells "
                            f"only a right-hand ({'/'.join(HAND_ARMS[0])}) from a left-hand "
                            f"({'/'.join(HAND_ARMS[1])}) one: detect on a recording of one of them")
        out.append(found[0] if found else allowed[0])
    return ArmLayout(tuple(out))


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
