"""The dVRK Patient Side Manipulator with a Large Needle Driver: joints -> every instrument frame.

A :class:`PSM` is an arm chain (yaw, pitch, insertion), a tool chain (roll, wrist pitch, wrist yaw), the
tool's ``tooltip_offset`` and the jaw geometry. :meth:`PSM.forward` gives, relative to the RCM (the PSM
base frame), the DH frames, the dVRK ``local/measured_cp``, the four rigid parts of ``PARTS``, the jaw
tips and the SurgPose keypoints. The wrist and jaws are built by one function,
:meth:`PSM.instrument_frames`, from the shaft frame and the paper's articulation (alpha, theta_l,
theta_r); :meth:`PSM.forward` and :meth:`PSM.parts_from_paper` (from a :class:`PaperPose`, the paper's
instrument parameters) both call it.

Frames, the jaw split and the keypoint table: ``docs/conventions.md``. Constants:
``../shared/docs/dvrk-kinematics.md`` (copies of the dVRK files are in ``kinematics/configs/``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from surgcalib.errors import ConfigError, ShapeError, SurgcalibError
from surgcalib.kinematics.dh import DHChain
from surgcalib.kinematics.dvrk_json import (
    ToolConfig,
    builtin_config,
    dh_chain_from_config,
    load_dh_chain,
    load_tool,
    tool_from_config,
)
from surgcalib.kinematics.keypoints import JAW_LENGTH, TIP_INDEX, keypoint_positions, keypoints_in_frames

ARM_JOINTS = ("yaw", "pitch", "insertion")
TOOL_JOINTS = ("roll", "wrist_pitch", "wrist_yaw")


@dataclass(frozen=True)
class InstrumentFrames:
    """Every instrument frame in one common frame ``x`` (the RCM or the camera); each ``[..., 4, 4]``.

    Attributes:
        shaft: ``T_x_shaft`` (DH frame 4).
        wrist: ``T_x_wrist`` (DH frame 5).
        dh6: ``T_x_dh6`` (DH frame 6, wrist yaw at the jaw bisector q6).
        tip: ``T_x_tip`` (DH frame 6 · tooltip_offset; dVRK measured_cp).
        jaw_left: ``T_x_jaw_left`` (tip frame with q6 -> theta_l).
        jaw_right: ``T_x_jaw_right`` (tip frame with q6 -> theta_r).
    """

    shaft: torch.Tensor
    wrist: torch.Tensor
    dh6: torch.Tensor
    tip: torch.Tensor
    jaw_left: torch.Tensor
    jaw_right: torch.Tensor

    @property
    def parts(self) -> torch.Tensor:
        """``[..., 4, 4, 4]``: shaft, wrist, jaw_left, jaw_right (the order of ``PARTS``)."""
        return torch.stack([self.shaft, self.wrist, self.jaw_left, self.jaw_right], dim=-3)

    def keypoints(self, local: torch.Tensor | None = None) -> torch.Tensor:
        """``[..., 7, 3]`` SurgPose keypoints (ids 1..7) in frame ``x``.

        Args:
            local: ``[7, 3]`` positions in their frames (default: the table in ``keypoints.py``).
        """
        return keypoints_in_frames(
            {"shaft": self.shaft, "wrist": self.wrist, "dh6": self.dh6,
             "jaw_left": self.jaw_left, "jaw_right": self.jaw_right},
            local,
        )


@dataclass(frozen=True)
class PaperPose:
    """The paper's instrument parameters (one pose per batch element).

    Attributes:
        T_cam_shaft: ``[..., 4, 4]`` shaft frame (origin on the axis at the wrist-pitch axis, z distal).
        alpha: ``[...]`` wrist pitch (rad) = q5.
        theta_l: ``[...]`` left-jaw angle (rad) = q6 + jaw/2.
        theta_r: ``[...]`` right-jaw angle (rad) = q6 - jaw/2.
    """

    T_cam_shaft: torch.Tensor
    alpha: torch.Tensor
    theta_l: torch.Tensor
    theta_r: torch.Tensor

    @property
    def q6(self) -> torch.Tensor:
        """``[...]`` wrist yaw of the jaw bisector, ``(theta_l + theta_r) / 2``."""
        return 0.5 * (self.theta_l + self.theta_r)

    @property
    def jaw(self) -> torch.Tensor:
        """``[...]`` jaw opening ``theta_l - theta_r`` (negative when the jaws cross)."""
        return self.theta_l - self.theta_r


@dataclass(frozen=True)
class PSMPose:
    """Result of :meth:`PSM.forward`; every pose relative to the RCM (the PSM base frame).

    Attributes:
        frames: ``[..., 7, 4, 4]`` ``T_rcm_dh_i`` for DH frames 0..6 (frame 0 is the identity).
        T_rcm_tip: ``[..., 4, 4]`` tool-tip frame = dVRK ``local/measured_cp``.
        parts: ``[..., 4, 4, 4]`` ``T_rcm_part`` for ``PARTS`` (shaft, wrist, jaw_left, jaw_right).
        tips: ``[..., 2, 3]`` left and right jaw tips (m).
        keypoints: ``[..., 7, 3]`` SurgPose keypoints, ids 1..7 (m).
        jaw: ``[...]`` the jaw opening used for the geometry (input clamped at 0).
    """

    frames: torch.Tensor
    T_rcm_tip: torch.Tensor
    parts: torch.Tensor
    tips: torch.Tensor
    keypoints: torch.Tensor
    jaw: torch.Tensor


class PSM:
    """A dVRK PSM + tool: DH chains, tool-tip offset and jaw geometry.

    Use the constructors :meth:`classic_lnd` (Classic PSM + LND 400006, SurgPose's hardware),
    :meth:`si_lnd` (Si PSM + LND 420006) or :meth:`from_dvrk_json`.

    Args:
        arm: the arm's DH chain (yaw R, pitch R, insertion P).
        tool: the tool's DH chain (roll R, wrist pitch R, wrist yaw R).
        tooltip_offset: ``[4, 4]`` ``T_dh6_tip``.
        jaw_limits: ``(qmin, qmax)`` of the jaw opening (rad).
        jaw_length: jaw pivot to jaw tip (m); places keypoints 4 and 5.
        name: a label for messages.

    Example:
        >>> psm = PSM.classic_lnd()
        >>> pose = psm.forward(torch.tensor([0.1, -0.2, 0.12, 0.3, 0.2, -0.1]), jaw=torch.tensor(0.4))
        >>> pose.T_rcm_tip.shape, pose.keypoints.shape
        (torch.Size([4, 4]), torch.Size([7, 3]))
    """

    def __init__(
        self,
        arm: DHChain,
        tool: DHChain,
        tooltip_offset: torch.Tensor | None = None,
        jaw_limits: tuple[float, float] = (-math.inf, math.inf),
        jaw_length: float = JAW_LENGTH,
        name: str = "PSM",
    ) -> None:
        _check_types(arm, ("revolute", "revolute", "prismatic"), "arm", name)
        _check_types(tool, ("revolute", "revolute", "revolute"), "tool", name)
        self.arm = arm
        self.tool = tool
        self.chain = arm + tool
        self._to_shaft = arm + DHChain(tool.joints[:1])
        self._wrist_pitch = DHChain(tool.joints[1:2])
        self._wrist_yaw = DHChain(tool.joints[2:3])
        T = torch.eye(4, dtype=torch.float64) if tooltip_offset is None else torch.as_tensor(tooltip_offset)
        if T.shape != (4, 4):
            raise ShapeError(f"{name}: tooltip_offset must be [4, 4], got {tuple(T.shape)}")
        self.tooltip_offset = T.to(torch.float64)
        self.jaw_limits = (float(jaw_limits[0]), float(jaw_limits[1]))
        self.jaw_length = float(jaw_length)
        self.name = name
        local = keypoint_positions()
        local[list(TIP_INDEX), 2] = self.jaw_length
        self.keypoint_local = local  # [7, 3] keypoint positions in their frames (docs/conventions.md)

    # ----------------------------------------------------------------------------------------------
    # constructors
    @classmethod
    def classic_lnd(cls) -> PSM:
        """Classic PSM (``PSM.json``) + Large Needle Driver 400006: SurgPose's hardware, the default."""
        return cls._builtin("PSM.json", "LARGE_NEEDLE_DRIVER_400006.json", "Classic PSM + LND 400006")

    @classmethod
    def si_lnd(cls) -> PSM:
        """Si PSM (``PSM_Si.json``) + Large Needle Driver 420006."""
        return cls._builtin("PSM_Si.json", "LARGE_NEEDLE_DRIVER_420006.json", "Si PSM + LND 420006")

    @classmethod
    def from_dvrk_json(cls, arm_json: str | Path, tool_json: str | Path, jaw_length: float = JAW_LENGTH) -> PSM:
        """Build from the user's own dVRK arm and tool files (JSON with comments).

        Raises:
            ConfigError: a file is unreadable or malformed, or its chain is not a PSM / PSM tool.
        """
        arm = load_dh_chain(arm_json)
        tool = load_tool(tool_json)
        return cls._from_parts(arm, tool, f"{Path(arm_json).name} + {Path(tool_json).name}", jaw_length)

    @classmethod
    def _builtin(cls, arm_file: str, tool_file: str, name: str) -> PSM:
        arm = dh_chain_from_config(builtin_config(arm_file), arm_file)
        tool = tool_from_config(builtin_config(tool_file), tool_file)
        return cls._from_parts(arm, tool, name, JAW_LENGTH)

    @classmethod
    def _from_parts(cls, arm: DHChain, tool: ToolConfig, name: str, jaw_length: float) -> PSM:
        return cls(arm, tool.chain, tool.tooltip_offset, (tool.jaw_qmin, tool.jaw_qmax), jaw_length, name)

    def __repr__(self) -> str:
        return f"PSM({self.name!r}: {self.chain})"

    # ----------------------------------------------------------------------------------------------
    # the one wrist/jaw function
    def instrument_frames(
        self,
        T_x_shaft: torch.Tensor,
        alpha: torch.Tensor,
        theta_l: torch.Tensor,
        theta_r: torch.Tensor,
    ) -> InstrumentFrames:
        """Wrist, jaw-pivot, tool-tip and jaw frames from the shaft frame and the paper's articulation.

        Both :meth:`forward` and :meth:`parts_from_paper` use this function.

        Args:
            T_x_shaft: ``[..., 4, 4]`` shaft frame (DH frame 4) in some frame ``x``.
            alpha: ``[...]`` wrist pitch (= q5, rad).
            theta_l: ``[...]`` left-jaw angle (= q6 + jaw/2, rad).
            theta_r: ``[...]`` right-jaw angle (= q6 - jaw/2, rad).

        Returns:
            :class:`InstrumentFrames` in frame ``x``. Conventions: ``docs/conventions.md``.
        """
        T_x_shaft = torch.as_tensor(T_x_shaft)
        if T_x_shaft.ndim < 2 or T_x_shaft.shape[-2:] != (4, 4):
            raise ShapeError(f"T_x_shaft: expected [..., 4, 4], got {tuple(T_x_shaft.shape)}")
        like = dict(dtype=T_x_shaft.dtype, device=T_x_shaft.device)
        alpha, theta_l, theta_r = (torch.as_tensor(a, **like) for a in (alpha, theta_l, theta_r))
        batch = T_x_shaft.shape[:-2]
        for nm, a in (("alpha", alpha), ("theta_l", theta_l), ("theta_r", theta_r)):
            try:
                batch = torch.broadcast_shapes(a.shape, batch)
            except RuntimeError:
                raise ShapeError(
                    f"{nm}: shape {tuple(a.shape)} does not broadcast with the shaft frames' batch "
                    f"{tuple(T_x_shaft.shape[:-2])}"
                ) from None
        T_x_shaft = T_x_shaft.expand(*batch, 4, 4)
        alpha, theta_l, theta_r = (a.expand(batch) for a in (alpha, theta_l, theta_r))
        offset = self.tooltip_offset.to(**like)
        wrist = T_x_shaft @ self._wrist_pitch.links(alpha[..., None])[..., 0, :, :]
        q6 = 0.5 * (theta_l + theta_r)
        yaw = self._wrist_yaw.links(torch.stack([q6, theta_l, theta_r], dim=-1)[..., None])[..., 0, :, :]
        dh6, left, right = (wrist[..., None, :, :] @ yaw).unbind(dim=-3)  # [..., 4, 4] each
        return InstrumentFrames(
            shaft=T_x_shaft,
            wrist=wrist,
            dh6=dh6,
            tip=dh6 @ offset,
            jaw_left=left @ offset,
            jaw_right=right @ offset,
        )

    # ----------------------------------------------------------------------------------------------
    # joints -> frames
    def check_q(self, q: torch.Tensor | Sequence[float]) -> torch.Tensor:
        """Validate joints ``[..., 6]`` (q1..q6) and return them as a floating tensor."""
        return self.chain.check_q(q, what=f"{self.name} joints q (yaw, pitch, insertion, roll, wrist_pitch, wrist_yaw)")

    def check_jaw(self, jaw: torch.Tensor | float | None, q: torch.Tensor) -> torch.Tensor:
        """Jaw opening ``[...]`` matching ``q [..., 6]``; ``None`` means closed (0)."""
        if jaw is None:
            return torch.zeros(q.shape[:-1], dtype=q.dtype, device=q.device)
        jaw = torch.as_tensor(jaw, dtype=q.dtype, device=q.device)
        try:
            shape = torch.broadcast_shapes(jaw.shape, q.shape[:-1])
        except RuntimeError:
            shape = None
        if shape != q.shape[:-1]:
            raise ShapeError(
                f"jaw: expected shape {tuple(q.shape[:-1])} (one value per joint vector q [..., 6]), "
                f"got {tuple(jaw.shape)}"
            )
        if not bool(torch.isfinite(jaw).all()):
            raise SurgcalibError("jaw: values must be finite, got NaN or inf")
        return jaw

    def shaft_frame(self, q4: torch.Tensor | Sequence[float]) -> torch.Tensor:
        """``T_rcm_shaft [..., 4, 4]`` (DH frame 4) from ``q1..q4 [..., 4]``."""
        return self._to_shaft.forward(q4)[..., -1, :, :]

    def forward(
        self,
        q: torch.Tensor | Sequence[float],
        jaw: torch.Tensor | float | None = None,
        check_limits: bool = False,
    ) -> PSMPose:
        """Forward kinematics relative to the RCM.

        Args:
            q: ``[..., 6]`` joints (yaw, pitch rad; insertion m; roll, wrist pitch, wrist yaw rad).
            jaw: ``[...]`` total jaw opening (rad) or ``None`` (closed); clamped at 0 for the geometry.
            check_limits: raise if a joint or the jaw is outside its limits (from the dVRK files).

        Returns:
            :class:`PSMPose`. Frames and keypoints: ``docs/conventions.md``.

        Raises:
            ShapeError: ``q`` is not ``[..., 6]`` or ``jaw`` does not match its batch.
        """
        q = self.check_q(q)
        jaw = self.check_jaw(jaw, q)
        if check_limits:
            self.chain.check_limits(q)
            lo, hi = self.jaw_limits
            if bool(((jaw < lo - 1e-9) | (jaw > hi + 1e-9)).any()):
                raise SurgcalibError(
                    f"{self.name}: jaw outside its limits [{lo}, {hi}]: got values in "
                    f"[{float(jaw.min())}, {float(jaw.max())}]"
                )
        to_shaft = self._to_shaft.forward(q[..., :4])  # [..., 5, 4, 4]
        jaw_g = torch.clamp(jaw, min=0.0)
        q6 = q[..., 5]
        f = self.instrument_frames(to_shaft[..., 4, :, :], q[..., 4], q6 + 0.5 * jaw_g, q6 - 0.5 * jaw_g)
        frames = torch.cat([to_shaft, torch.stack([f.wrist, f.dh6], dim=-3)], dim=-3)
        kp = f.keypoints(self.keypoint_local)
        return PSMPose(
            frames=frames,
            T_rcm_tip=f.tip,
            parts=f.parts,
            tips=kp[..., list(TIP_INDEX), :],
            keypoints=kp,
            jaw=jaw_g.expand(q.shape[:-1]),
        )

    def measured_cp(self, q: torch.Tensor | Sequence[float]) -> torch.Tensor:
        """dVRK ``local/measured_cp`` ``T_rcm_tip [..., 4, 4]`` from ``q [..., 6]``."""
        return self.forward(q).T_rcm_tip

    # ----------------------------------------------------------------------------------------------
    # paper parameters -> frames (camera frame)
    def frames_from_paper(self, pose: PaperPose) -> InstrumentFrames:
        """All instrument frames in the camera from the paper's ``q = {theta_l, theta_r, alpha, T_cam_shaft}``."""
        return self.instrument_frames(pose.T_cam_shaft, pose.alpha, pose.theta_l, pose.theta_r)

    def parts_from_paper(self, pose: PaperPose) -> torch.Tensor:
        """``T_cam_part [..., 4, 4, 4]`` for ``PARTS`` from the paper's parameters (conventions.md)."""
        return self.frames_from_paper(pose).parts

    def keypoints_from_paper(self, pose: PaperPose) -> torch.Tensor:
        """``[..., 7, 3]`` SurgPose keypoints (ids 1..7) in the camera frame (m)."""
        return self.frames_from_paper(pose).keypoints(self.keypoint_local)

    def tips_from_paper(self, pose: PaperPose) -> torch.Tensor:
        """``[..., 2, 3]`` left and right jaw tips in the camera frame (m)."""
        return self.keypoints_from_paper(pose)[..., list(TIP_INDEX), :]

    def ee_from_paper(self, pose: PaperPose) -> torch.Tensor:
        """``T_cam_tip [..., 4, 4]``: the end-effector (dVRK tool-tip) frame in the camera."""
        return self.frames_from_paper(pose).tip


def _check_types(chain: DHChain, expected: tuple[str, ...], what: str, name: str) -> None:
    got = tuple(j.type for j in chain.joints)
    if got != expected:
        raise ConfigError(
            f"{name}: the {what} chain must have joints of types {expected} "
            f"({', '.join(ARM_JOINTS if what == 'arm' else TOOL_JOINTS)}), got {got} ({', '.join(chain.names)})"
        )
