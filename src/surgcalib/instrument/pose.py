"""Where the instrument is, from the kinematics: part transforms, keypoints and shaft line together.

The renderer (through :class:`~surgcalib.instrument.model.InstrumentModel`), the keypoint loss and the
RCM loss must agree about where the instrument is, so all three come out of one call to the
kinematics (:meth:`surgcalib.kinematics.PSM.frames_from_paper`): :func:`pose_from_paper` for the
paper's parameters ``q = {theta_l, theta_r, alpha, T_cam_shaft}``, :func:`pose_from_joints` for dVRK
joints plus the arm's RCM frame in the camera (it converts to the paper's parameters first, so both
take the same code path). Frames: docs/conventions.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from surgcalib.geometry import project_points
from surgcalib.kinematics import PSM, TIP_INDEX, PaperPose, paper_from_joints, shaft_line

__all__ = ["InstrumentPose", "ProjectedFeatures", "pose_from_paper", "pose_from_joints"]


class ProjectedFeatures(NamedTuple):
    """Image features of a posed instrument.

    Attributes:
        keypoints: SurgPose keypoints ids 1..7 (NaN behind the camera).  # [..., 7, 2]
        shaft_points: the shaft centreline's origin (at the wrist-pitch axis) and a point
            ``shaft_length`` proximal of it, in pixels; the projected line runs through both.  # [..., 2, 2]
    """

    keypoints: Tensor
    shaft_points: Tensor


@dataclass(frozen=True)
class InstrumentPose:
    """One instrument pose, everything in the camera frame (metres).

    Attributes:
        T_cam_parts: ``T_cam_part`` for ``PARTS`` (the model's ``render``/``posed`` input).  # [..., 4, 4, 4]
        T_cam_tip: the end-effector (dVRK tool-tip) frame.  # [..., 4, 4]
        keypoints: SurgPose keypoints ids 1..7 (arm-local order).  # [..., 7, 3]
        tips: left and right jaw tips.  # [..., 2, 3]
        shaft_origin: shaft-frame origin, on the axis at the wrist-pitch axis.  # [..., 3]
        shaft_dir: unit shaft direction, distal.  # [..., 3]
    """

    T_cam_parts: Tensor
    T_cam_tip: Tensor
    keypoints: Tensor
    tips: Tensor
    shaft_origin: Tensor
    shaft_dir: Tensor

    def project(self, K: Tensor, dist: Tensor | None = None, shaft_length: float = 0.05) -> ProjectedFeatures:
        """Project the keypoints and the shaft line with the OpenCV model.

        Args:
            K: intrinsics.  # [3, 3] or [..., 3, 3]
            dist: distortion (OpenCV order) or None for the undistorted images the renderer draws.
            shaft_length: distance (m) of the second shaft point proximal of the origin.
        """
        K = K.to(self.keypoints)
        kp = project_points(self.keypoints, K, dist)
        ends = torch.stack([self.shaft_origin, self.shaft_origin - shaft_length * self.shaft_dir], dim=-2)
        return ProjectedFeatures(kp, project_points(ends, K, dist))


def pose_from_paper(psm: PSM, pose: PaperPose) -> InstrumentPose:
    """Everything the model, keypoint and RCM losses need, from the paper's parameters.

    Args:
        psm: the arm + tool (e.g. ``PSM.classic_lnd()``).
        pose: :class:`~surgcalib.kinematics.PaperPose` in the camera frame (any batch shape).

    Returns:
        :class:`InstrumentPose`; differentiable w.r.t. every field of ``pose``.
    """
    frames = psm.frames_from_paper(pose)
    keypoints = frames.keypoints()
    origin, direction = shaft_line(frames.shaft)
    return InstrumentPose(
        T_cam_parts=frames.parts,
        T_cam_tip=frames.tip,
        keypoints=keypoints,
        tips=keypoints[..., list(TIP_INDEX), :],
        shaft_origin=origin,
        shaft_dir=direction,
    )


def pose_from_joints(psm: PSM, q: Tensor, jaw: Tensor | float | None, T_cam_rcm: Tensor) -> InstrumentPose:
    """The same as :func:`pose_from_paper`, from dVRK joints and the RCM frame in the camera.

    Args:
        psm: the arm + tool.
        q: joints q1..q6.  # [..., 6]
        jaw: jaw opening (clamped at 0), or None for closed.  # [...]
        T_cam_rcm: the arm's RCM (PSM base) frame in the camera, e.g. ``T_cam_base @ T_base_rcm``.  # [..., 4, 4]
    """
    return pose_from_paper(psm, paper_from_joints(psm, q, jaw, T_cam_rcm))
