"""The SurgPose keypoints of the Large Needle Driver, fixed in the instrument's frames.

The table is the contract in ``docs/conventions.md`` ("Keypoints"). Each arm's ids (SurgPose's PSM1
1-7, PSM3 8-14; PSM2 15-21) come from the one arm table, :mod:`surgcalib.arms`. Each point is a constant
position (metres) in one instrument frame: ``shaft`` (DH frame 4), ``wrist`` (DH frame 5), ``dh6`` (DH frame 6, before the tool-tip rotation),
``jaw_left`` / ``jaw_right`` (the tool-tip frame turned to each jaw).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from surgcalib.arms import (
    ARM_ID_OFFSETS,
    KEYPOINT_IDS,
    N_KEYPOINT_IDS,
    TIP_IDS,
    TIP_INDEX,
    arm_of_id,
    check_arm,
)
from surgcalib.errors import SurgcalibError

__all__ = ["JAW_LENGTH", "KEYPOINTS", "KEYPOINT_FRAMES", "KEYPOINT_IDS", "N_KEYPOINTS", "N_KEYPOINT_IDS", "PARTS",
           "TIP_IDS", "TIP_INDEX", "Keypoint", "arm_of_id", "global_id", "keypoint_ids", "keypoint_of_id",
           "keypoint_positions", "keypoints_in_frames"]

#: The rigid parts of the instrument, in the order of every ``[..., 4, ...]`` part axis.
PARTS: tuple[str, ...] = ("shaft", "wrist", "jaw_left", "jaw_right")

#: Frames a keypoint may be attached to.
KEYPOINT_FRAMES: tuple[str, ...] = ("shaft", "wrist", "dh6", "jaw_left", "jaw_right")

#: Jaw length: jaw pivot (wrist-yaw axis) to jaw tip, metres (LND).
JAW_LENGTH = 0.0102


@dataclass(frozen=True)
class Keypoint:
    """One SurgPose keypoint of one instrument.

    Attributes:
        index: 1..7, the PSM1 id (another arm's id is ``index`` + its offset, :mod:`surgcalib.arms`).
        name: short name.
        frame: one of :data:`KEYPOINT_FRAMES`.
        position: ``(x, y, z)`` in that frame, metres.
        description: what the point is on the instrument.
    """

    index: int
    name: str
    frame: str
    position: tuple[float, float, float]
    description: str


#: The keypoint table of ``docs/conventions.md``, in id order (index 1..7).
KEYPOINTS: tuple[Keypoint, ...] = (
    Keypoint(1, "shaft_dot", "shaft", (0.004, 0.0, -0.009),
             "shaft dot, 9 mm proximal of the pitch axis, on the shaft surface"),
    Keypoint(2, "wrist_dot", "wrist", (0.0045, 0.0028, 0.0), "wrist (pitch-link) dot"),
    Keypoint(3, "pivot_dot", "dh6", (0.0, 0.0, 0.00275), "jaw-pivot dot (yaw pin end)"),
    Keypoint(4, "tip_left", "jaw_left", (0.0, 0.0, JAW_LENGTH), "left jaw tip"),
    Keypoint(5, "tip_right", "jaw_right", (0.0, 0.0, JAW_LENGTH), "right jaw tip"),
    Keypoint(6, "wrist_dot_2", "wrist", (0.0045, -0.0028, 0.0), "second wrist dot, other side"),
    Keypoint(7, "shaft_dot_2", "shaft", (-0.004, 0.0, -0.009), "second shaft dot, other side"),
)

N_KEYPOINTS = len(KEYPOINTS)


def keypoint_ids(arm: str) -> tuple[int, ...]:
    """Keypoint ids of an arm's keypoints (PSM1 1-7, PSM3 8-14, PSM2 15-21), in the order of :data:`KEYPOINTS`."""
    return KEYPOINT_IDS[check_arm(arm)]


def keypoint_of_id(kp_id: int) -> Keypoint:
    """The table entry of a keypoint id (any arm's)."""
    return KEYPOINTS[kp_id - 1 - ARM_ID_OFFSETS[arm_of_id(kp_id)]]


def global_id(arm: str, index: int) -> int:
    """Keypoint id of keypoint ``index`` (1..7) of ``arm``."""
    if not 1 <= index <= N_KEYPOINTS:
        raise SurgcalibError(f"keypoint index must be in 1..{N_KEYPOINTS}, got {index!r}")
    return keypoint_ids(arm)[index - 1]


def keypoint_positions(dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> torch.Tensor:
    """``[7, 3]`` local positions (m) of the keypoints in their frames (:data:`KEYPOINTS` order)."""
    return torch.tensor([k.position for k in KEYPOINTS], dtype=dtype, device=device)


def keypoints_in_frames(frames: dict[str, torch.Tensor], local: torch.Tensor | None = None) -> torch.Tensor:
    """Place the 7 keypoints given the pose of each frame they are attached to.

    Args:
        frames: ``{name: T_x_name [..., 4, 4]}`` for every name in :data:`KEYPOINT_FRAMES`
            (all in one frame ``x``).
        local: ``[7, 3]`` positions in their frames; default :func:`keypoint_positions`.

    Returns:
        ``[..., 7, 3]`` keypoint positions in frame ``x`` (ids 1..7 in order).
    """
    ref = frames["shaft"]
    local = keypoint_positions() if local is None else local
    local = local.to(dtype=ref.dtype, device=ref.device)
    pts = []
    for k, p in zip(KEYPOINTS, local):
        T = frames[k.frame]
        pts.append(T[..., :3, :3] @ p + T[..., :3, 3])
    return torch.stack(pts, dim=-2)
