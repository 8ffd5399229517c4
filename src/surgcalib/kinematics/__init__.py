"""Kinematics of the dVRK PSM + Large Needle Driver (torch, batched, differentiable).

Owns: modified-DH chains (:mod:`.dh`), the reader for the dVRK's JSON configs (:mod:`.dvrk_json`, with
copies of the dVRK files the package needs in ``configs/``), the PSM + tool model that turns joints or
the paper's instrument parameters into every instrument frame, jaw tip and SurgPose keypoint
(:mod:`.psm`), the maps between joints and the paper's parameters (:mod:`.paper`), and the keypoint
table (:mod:`.keypoints`).
Frames and the keypoint table: ``docs/conventions.md``.
"""

from surgcalib.kinematics.dh import DHChain, DHJoint, dh_link_transform
from surgcalib.kinematics.dvrk_json import (
    ToolConfig,
    builtin_config,
    load_dh_chain,
    load_tool,
    read_dvrk_json,
    strip_json_comments,
)
from surgcalib.kinematics.keypoints import (
    JAW_LENGTH,
    KEYPOINT_IDS,
    KEYPOINTS,
    PARTS,
    TIP_IDS,
    TIP_INDEX,
    Keypoint,
    arm_of_id,
    global_id,
    keypoint_ids,
    keypoint_of_id,
)
from surgcalib.kinematics.paper import (
    JointsFromPaper,
    joints_from_paper,
    paper_from_joints,
    shaft_line,
)
from surgcalib.kinematics.psm import PSM, InstrumentFrames, PaperPose, PSMPose

__all__ = [
    "DHChain",
    "DHJoint",
    "dh_link_transform",
    "ToolConfig",
    "builtin_config",
    "load_dh_chain",
    "load_tool",
    "read_dvrk_json",
    "strip_json_comments",
    "JAW_LENGTH",
    "KEYPOINT_IDS",
    "KEYPOINTS",
    "PARTS",
    "TIP_IDS",
    "TIP_INDEX",
    "Keypoint",
    "arm_of_id",
    "global_id",
    "keypoint_ids",
    "keypoint_of_id",
    "JointsFromPaper",
    "PaperPose",
    "joints_from_paper",
    "paper_from_joints",
    "shaft_line",
    "PSM",
    "InstrumentFrames",
    "PSMPose",
]
