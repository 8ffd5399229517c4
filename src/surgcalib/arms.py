"""The instrument arms surgcalib reads: names, mask numbers and keypoint ids (the one table of them).

Every arm carries the same seven keypoints (``surgcalib.kinematics.keypoints.KEYPOINTS``, index 1..7);
an arm's ids are its offset + index: SurgPose's PSM1 1-7 and PSM3 8-14, and PSM2 15-21 (surgcalib's
own ids: SurgPose has no PSM2). A keypoint array ``[..., N_KEYPOINT_IDS, 2]`` holds id ``i`` at index
``i - 1``. Masks hold the arm's number (PSM1 -> 1, PSM2 -> 2, PSM3 -> 3). ``docs/conventions.md``
("Keypoints", "Masks") is the contract.

A leaf module (no torch, no numpy): the loader, the kinematics and the twin all read it.
"""

from __future__ import annotations

from surgcalib.errors import DataError

#: Keypoints per arm (the rows of the keypoint table).
N_ARM_KEYPOINTS = 7
#: Id offset of each arm: its ids are ``offset + 1 .. offset + 7``.
ARM_ID_OFFSETS: dict[str, int] = {"PSM1": 0, "PSM2": 14, "PSM3": 7}
#: Every arm, in name order.
ARMS: tuple[str, ...] = tuple(ARM_ID_OFFSETS)
#: Mask value of each arm (its number).
ARM_NUMBERS: dict[str, int] = {arm: int(arm[3:]) for arm in ARMS}
#: Keypoint ids of each arm, in the order of the keypoint table (index 1..7).
KEYPOINT_IDS: dict[str, tuple[int, ...]] = {
    arm: tuple(range(off + 1, off + N_ARM_KEYPOINTS + 1)) for arm, off in ARM_ID_OFFSETS.items()}
#: Index (0-based, into one arm's 7 keypoints) of the left and right jaw tips.
TIP_INDEX: tuple[int, int] = (3, 4)
#: The (left, right) jaw-tip ids of each arm (labels swap on some frames).
TIP_IDS: dict[str, tuple[int, int]] = {arm: (ids[TIP_INDEX[0]], ids[TIP_INDEX[1]]) for arm, ids in KEYPOINT_IDS.items()}
#: Rows of a keypoint array: every id at index ``id - 1``.
N_KEYPOINT_IDS = max(max(ids) for ids in KEYPOINT_IDS.values())
#: Every arm's ids, in words (for messages).
IDS_TEXT = ", ".join(f"{arm} {ids[0]}..{ids[-1]}" for arm, ids in KEYPOINT_IDS.items())


def check_arm(arm: str, where: str = "arm") -> str:
    """``arm`` when it is one of :data:`ARMS`, else a :class:`DataError` naming ``where``."""
    if arm not in ARM_ID_OFFSETS:
        raise DataError(f"{where}: {arm!r} is not an instrument arm surgcalib knows (expected one of "
                        f"{', '.join(ARMS)})")
    return arm


def arm_of_id(kp_id: int) -> str:
    """The arm a keypoint id belongs to (:class:`DataError` for an id outside every arm's range)."""
    for arm, ids in KEYPOINT_IDS.items():
        if kp_id in ids:
            return arm
    raise DataError(f"keypoint id {kp_id!r} is not an arm's id (expected {IDS_TEXT})")
