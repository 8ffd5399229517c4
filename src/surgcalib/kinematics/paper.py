"""The maps between dVRK joints and the SurgCalib paper's instrument parameters (:class:`~.psm.PaperPose`).

The paper writes the instrument's state as ``q = {theta_l, theta_r, alpha, T_cam_shaft}``:
the shaft pose in the camera plus the wrist pitch and the two jaw angles. With dVRK joints
(``docs/conventions.md``, "The robot")::

    alpha = q5,  theta_l = q6 + jaw/2,  theta_r = q6 - jaw/2,  T_cam_shaft = T_cam_rcm · T_rcm_shaft(q1..q4)
    q5 = alpha,  q6 = (theta_l + theta_r)/2,  jaw = theta_l - theta_r

Our shaft axis is z (dVRK DH frame 4); the paper calls it x. Only the axis name differs.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from surgcalib.errors import ConfigError, ShapeError
from surgcalib.geometry.se3 import invert
from surgcalib.kinematics.dh import DHJoint
from surgcalib.kinematics.psm import PSM, PaperPose


def shaft_line(T_cam_shaft: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The shaft centreline: origin of the shaft frame and its unit z axis (distal).

    Args:
        T_cam_shaft: ``[..., 4, 4]``.

    Returns:
        ``(origin [..., 3], direction [..., 3])`` in the same frame as ``T_cam_shaft``.
    """
    T_cam_shaft = torch.as_tensor(T_cam_shaft)
    if T_cam_shaft.ndim < 2 or T_cam_shaft.shape[-2:] != (4, 4):
        raise ShapeError(f"T_cam_shaft: expected [..., 4, 4], got {tuple(T_cam_shaft.shape)}")
    d = T_cam_shaft[..., :3, 2]
    return T_cam_shaft[..., :3, 3], d / torch.linalg.norm(d, dim=-1, keepdim=True)


def paper_from_joints(
    psm: PSM,
    q: torch.Tensor,
    jaw: torch.Tensor | float | None,
    T_cam_rcm: torch.Tensor,
) -> PaperPose:
    """dVRK joints -> the paper's parameters.

    Args:
        psm: the arm + tool.
        q: ``[..., 6]`` joints.
        jaw: ``[...]`` jaw opening or ``None`` (closed); clamped at 0 as in :meth:`PSM.forward`, so
            that ``psm.parts_from_paper(paper_from_joints(...))`` equals ``T_cam_rcm · forward(q).parts``.
        T_cam_rcm: ``[..., 4, 4]`` the arm's RCM frame in the camera.

    Returns:
        :class:`PaperPose` in the camera frame.
    """
    q = psm.check_q(q)
    jaw = torch.clamp(psm.check_jaw(jaw, q), min=0.0)
    T_cam_rcm = _check_T(T_cam_rcm, "T_cam_rcm").to(q)
    T_cam_shaft = T_cam_rcm @ psm.shaft_frame(q[..., :4])
    q6 = q[..., 5]
    batch = T_cam_shaft.shape[:-2]
    return PaperPose(
        T_cam_shaft=T_cam_shaft,
        alpha=q[..., 4].expand(batch),
        theta_l=(q6 + 0.5 * jaw).expand(batch),
        theta_r=(q6 - 0.5 * jaw).expand(batch),
    )


class JointsFromPaper(NamedTuple):
    """Result of :func:`joints_from_paper`.

    Attributes:
        q: ``[..., 6]`` joints.
        jaw: ``[...]`` jaw opening ``theta_l - theta_r`` (not clamped).
        rcm_distance: ``[...]`` distance (m) of the shaft origin from the line through the RCM along the
            shaft direction; 0 when the shaft passes through the RCM.
    """

    q: torch.Tensor
    jaw: torch.Tensor
    rcm_distance: torch.Tensor


def joints_from_paper(
    psm: PSM,
    pose: PaperPose,
    T_cam_rcm: torch.Tensor,
    roll_ref: torch.Tensor | float | None = None,
) -> JointsFromPaper:
    """The paper's parameters -> dVRK joints (inverse of :func:`paper_from_joints`).

    ``T_rcm_shaft = T_cam_rcm⁻¹ · T_cam_shaft``. The shaft **direction** (z column) fixes q1 and q2
    exactly (solved in closed form with the chain's own alpha and offsets, so the configs' 1.5708 is
    honoured); q3 is the **projection** of the shaft origin onto that direction (the least-squares
    insertion: the point of the RCM line closest to the given origin); q4 is the roll of the shaft frame
    about its axis relative to DH frame 3. When the shaft does not pass through the RCM (a free-floating
    pose from an optimiser), the orientation is kept exactly and the origin moves along the
    perpendicular onto the RCM line; ``rcm_distance`` reports how far that was.

    Args:
        psm: the arm + tool (a dVRK PSM structure: A1..A4 = D1 = D2 = 0, alpha4 = 0).
        pose: paper parameters, in the camera frame.
        T_cam_rcm: ``[..., 4, 4]`` the arm's RCM frame in the camera.
        roll_ref: optional ``[...]`` roll (rad) to unwrap q4 towards (the roll range exceeds ±pi);
            default: q4 in (-pi, pi].

    Returns:
        :class:`JointsFromPaper`.

    Raises:
        ConfigError: the PSM's chain is not of the dVRK structure this inversion assumes.
    """
    _check_invertible(psm)
    T_cam_shaft = _check_T(pose.T_cam_shaft, "pose.T_cam_shaft")
    like = dict(dtype=T_cam_shaft.dtype, device=T_cam_shaft.device)
    T_cam_rcm = _check_T(T_cam_rcm, "T_cam_rcm").to(**like)
    T_rcm_shaft = invert(T_cam_rcm) @ T_cam_shaft
    j3 = psm.arm.joints[2]
    j4 = psm.tool.joints[0]
    o, d = shaft_line(T_rcm_shaft)

    q1, q2 = _pitch_yaw(psm, d)

    # q3: projection of the shaft origin onto the shaft direction through the RCM.
    s = (o * d).sum(-1)
    q3 = s - j3.D - j3.offset - j4.D
    rcm_distance = torch.linalg.norm(o - s[..., None] * d, dim=-1)

    # q4: roll of the shaft frame about z relative to DH frame 3.
    R_rcm_3 = psm.arm.forward(torch.stack([q1, q2, q3], dim=-1))[..., 3, :3, :3]
    R_3_4 = R_rcm_3.transpose(-1, -2) @ T_rcm_shaft[..., :3, :3]
    t4 = torch.atan2(R_3_4[..., 1, 0], R_3_4[..., 0, 0])
    ref = torch.zeros_like(t4) if roll_ref is None else torch.as_tensor(roll_ref, **like)
    q4 = _wrap(t4 - j4.theta - j4.offset - ref) + ref

    theta_l = torch.as_tensor(pose.theta_l, **like)
    theta_r = torch.as_tensor(pose.theta_r, **like)
    alpha = torch.as_tensor(pose.alpha, **like)
    batch = q1.shape
    q = torch.stack(
        [q1, q2, q3, q4, alpha.expand(batch), (0.5 * (theta_l + theta_r)).expand(batch)], dim=-1
    )
    return JointsFromPaper(q=q, jaw=(theta_l - theta_r).expand(batch), rcm_distance=rcm_distance)


def _pitch_yaw(psm: PSM, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(q1, q2)`` that point the shaft along ``d [..., 3]`` (RCM frame), in closed form from
    ``d = Rx(a1) Rz(t1) Rx(a2) Rz(t2) Rx(a3) e_z`` (``t_i = theta_i + offset_i + q_i``); of q2's two
    solutions the one nearer the middle of its range."""
    j1, j2, j3 = psm.arm.joints
    s1, c1 = math.sin(j1.alpha), math.cos(j1.alpha)
    s2, c2 = math.sin(j2.alpha), math.cos(j2.alpha)
    s3, c3 = math.sin(j3.alpha), math.cos(j3.alpha)
    dx = d[..., 0]
    dy = c1 * d[..., 1] + s1 * d[..., 2]  # Rx(a1)^T d
    dz = -s1 * d[..., 1] + c1 * d[..., 2]
    cos_t2 = torch.clamp((c2 * c3 - dz) / (s2 * s3), -1.0, 1.0)
    t2a = torch.acos(cos_t2)
    base2 = j2.theta + j2.offset
    mid2 = _mid(j2)
    qa, qb = _wrap(t2a - base2 - mid2) + mid2, _wrap(-t2a - base2 - mid2) + mid2
    q2 = torch.where((qa - mid2).abs() <= (qb - mid2).abs(), qa, qb)
    t2 = q2 + base2
    ux = s3 * torch.sin(t2)
    uy = -c2 * s3 * torch.cos(t2) - s2 * c3
    t1 = torch.atan2(dy, dx) - torch.atan2(uy, ux)
    mid1 = _mid(j1)
    q1 = _wrap(t1 - j1.theta - j1.offset - mid1) + mid1
    return q1, q2


def _wrap(a: torch.Tensor) -> torch.Tensor:
    """Angles to (-pi, pi]."""
    return a - 2 * math.pi * torch.ceil((a - math.pi) / (2 * math.pi))


def _mid(joint: DHJoint) -> float:
    """Middle of the joint range (0 when unbounded): the branch the closed-form solution prefers."""
    if math.isfinite(joint.qmin) and math.isfinite(joint.qmax):
        return 0.5 * (joint.qmin + joint.qmax)
    return 0.0


def _check_T(T: torch.Tensor, what: str) -> torch.Tensor:
    T = torch.as_tensor(T)
    if not T.is_floating_point():
        T = T.to(torch.float64)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ShapeError(f"{what}: expected [..., 4, 4], got {tuple(T.shape)}")
    return T


def _check_invertible(psm: PSM) -> None:
    j1, j2, j3 = psm.arm.joints
    j4 = psm.tool.joints[0]
    problems = [
        f"{j.name}.{k} = {getattr(j, k)} (must be 0)"
        for j, keys in ((j1, ("A", "D")), (j2, ("A", "D")), (j3, ("A",)), (j4, ("A", "alpha")))
        for k in keys
        if abs(getattr(j, k)) > 1e-12
    ]
    if abs(math.sin(j2.alpha) * math.sin(j3.alpha)) < 1e-6:
        problems.append("sin(alpha2)·sin(alpha3) = 0 (the shaft direction does not fix q2)")
    if problems:
        raise ConfigError(
            f"{psm.name}: joints_from_paper assumes a dVRK PSM chain (RCM at the origin, roll about the "
            f"shaft); this chain has {', '.join(problems)}"
        )
