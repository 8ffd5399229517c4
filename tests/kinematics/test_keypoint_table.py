"""The SurgPose keypoint table and id helpers."""

from __future__ import annotations

import pytest

from surgcalib.errors import SurgcalibError
from surgcalib.kinematics import (
    KEYPOINT_IDS,
    KEYPOINTS,
    TIP_IDS,
    TIP_INDEX,
    arm_of_id,
    global_id,
    keypoint_ids,
    keypoint_of_id,
)
from surgcalib.kinematics.keypoints import KEYPOINT_FRAMES


def test_table_matches_conventions():
    assert [k.index for k in KEYPOINTS] == list(range(1, 8))
    assert [k.frame for k in KEYPOINTS] == ["shaft", "wrist", "dh6", "jaw_left", "jaw_right", "wrist", "shaft"]
    assert KEYPOINTS[0].position == (0.004, 0.0, -0.009) and KEYPOINTS[6].position == (-0.004, 0.0, -0.009)
    assert KEYPOINTS[1].position == (0.0045, 0.0028, 0.0) and KEYPOINTS[5].position == (0.0045, -0.0028, 0.0)
    assert KEYPOINTS[2].position == (0.0, 0.0, 0.00275)
    assert KEYPOINTS[3].position == KEYPOINTS[4].position == (0.0, 0.0, 0.0102)
    assert all(k.frame in KEYPOINT_FRAMES for k in KEYPOINTS)


def test_ids():
    assert KEYPOINT_IDS == {"PSM1": tuple(range(1, 8)), "PSM2": tuple(range(15, 22)), "PSM3": tuple(range(8, 15))}
    assert TIP_IDS == {"PSM1": (4, 5), "PSM2": (18, 19), "PSM3": (11, 12)}
    for arm, (left, right) in TIP_IDS.items():
        assert keypoint_ids(arm)[TIP_INDEX[0]] == left and keypoint_ids(arm)[TIP_INDEX[1]] == right
    assert arm_of_id(7) == "PSM1" and arm_of_id(8) == "PSM3" and arm_of_id(21) == "PSM2"
    assert keypoint_of_id(11).name == "tip_left" and keypoint_of_id(4) is keypoint_of_id(11) is keypoint_of_id(18)
    assert global_id("PSM3", 1) == 8 and global_id("PSM1", 7) == 7 and global_id("PSM2", 5) == 19
    for bad in (0, 22):
        with pytest.raises(SurgcalibError, match=r"keypoint id .* is not an arm's id \(expected PSM1 1\.\.7"):
            arm_of_id(bad)
    with pytest.raises(SurgcalibError, match=r"'PSM4' is not an instrument arm surgcalib knows"):
        keypoint_ids("PSM4")
    with pytest.raises(SurgcalibError, match=r"keypoint index must be in 1\.\.7, got 8"):
        global_id("PSM1", 8)


def test_one_arm_table_for_the_loader_and_the_kinematics():
    from surgcalib import arms
    from surgcalib.data import surgpose

    assert surgpose.ARM_KEYPOINT_IDS is arms.KEYPOINT_IDS is KEYPOINT_IDS
    assert surgpose.TIP_IDS is arms.TIP_IDS is TIP_IDS
    assert arms.N_KEYPOINT_IDS == 21 and arms.ARM_NUMBERS == {"PSM1": 1, "PSM2": 2, "PSM3": 3}
