"""Rigid per-part posing of Gaussians (the step before :func:`surgcalib.render.rasterize`).

``mean_cam = R_cam_part @ mean + t_cam_part`` and ``quat_cam = quat(R_cam_part) * quat`` (Hamilton
product, quaternions x, y, z, w) for the part of each Gaussian, as
:meth:`surgcalib.instrument.InstrumentModel.posed` defines it; docs/conventions.md for ``T_a_b``.

:func:`pose_by_parts` picks the implementation: a numba kernel with a hand-written backward on CPU
tensors (the gradient w.r.t. the part transforms is a per-part sum over its Gaussians, reduced in
numba instead of torch's gather/matmul autograd over ``[B, N, 3, 3]`` tensors), else plain torch
(:func:`pose_by_parts_torch`, the reference, also used when the part-frame means or quaternions
themselves need gradients).
"""

from __future__ import annotations

import numpy as np
import roma
import torch
from torch import Tensor

CHUNKS = 16
"""Gaussian chunks per item in the backward's parallel reduction."""


def pose_by_parts_torch(T_parts: Tensor, means: Tensor, quats: Tensor, part_index: Tensor) -> tuple[Tensor, Tensor]:
    """Reference: ``(means [B, N, 3], quats [B, N, 4])`` from ``T_parts [B, P, 4, 4]``, ``means [N, 3]``,
    ``quats [N, 4]`` (x, y, z, w) and ``part_index [N]`` (int64 in ``[0, P)``)."""
    R, t = T_parts[..., :3, :3], T_parts[..., :3, 3]
    q_part = roma.rotmat_to_unitquat(R)  # [B, P, 4]: P conversions instead of N
    R_g = R[:, part_index]  # [B, N, 3, 3]
    m = (R_g @ means.unsqueeze(-1)).squeeze(-1) + t[:, part_index]
    q = roma.quat_product(q_part[:, part_index], quats.expand(T_parts.shape[0], -1, -1))
    return m, q


def pose_by_parts(T_parts: Tensor, means: Tensor, quats: Tensor, part_index: Tensor) -> tuple[Tensor, Tensor]:
    """Pose part-frame Gaussians with one rigid transform per part (differentiable w.r.t. ``T_parts``).

    Args:
        T_parts: ``T_cam_part`` per part.  # [B, P, 4, 4]
        means: centres in their part's frame.  # [N, 3]
        quats: orientations (x, y, z, w) in their part's frame.  # [N, 4]
        part_index: part of each Gaussian, int64 in ``[0, P)``.  # [N]

    Returns:
        ``(means [B, N, 3], quats [B, N, 4])`` in the frame the transforms map into, in ``means``' dtype.
    """
    cpu = T_parts.device.type == "cpu" and means.device.type == "cpu"
    if not cpu or means.requires_grad or quats.requires_grad or not _numba_ok() or means.shape[0] == 0:
        return pose_by_parts_torch(T_parts, means, quats, part_index)
    T = T_parts.to(means.dtype)
    R, t = T[..., :3, :3], T[..., :3, 3]
    q_part = roma.rotmat_to_unitquat(R)
    return _PoseParts.apply(R, t, q_part, means, quats, part_index)


def _numba_ok() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def _np(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().numpy())


class _PoseParts(torch.autograd.Function):
    """``(R [B,P,3,3], t [B,P,3], q_part [B,P,4], means, quats, part) -> (means [B,N,3], quats [B,N,4])``;
    gradients to ``R``, ``t``, ``q_part`` only."""

    @staticmethod
    def forward(ctx, R, t, q_part, means, quats, part_index):  # noqa: D102
        from surgcalib.render import numba_pose as npo

        B, N = R.shape[0], means.shape[0]
        Rn, tn, qn = (np.ascontiguousarray(x.detach().numpy().astype(np.float64)) for x in (R, t, q_part))
        m, q, part = _np(means), _np(quats), np.ascontiguousarray(part_index.numpy().astype(np.int64))
        out_m, out_q = np.empty((B, N, 3), m.dtype), np.empty((B, N, 4), m.dtype)
        npo.pose_forward(Rn, tn, qn, m, q, part, out_m, out_q)
        ctx.saved = (m, q, part, R.shape[1], R.dtype)
        return torch.from_numpy(out_m), torch.from_numpy(out_q)

    @staticmethod
    def backward(ctx, g_m, g_q):  # noqa: D102
        from surgcalib.render import numba_pose as npo

        m, q, part, P, dt = ctx.saved
        B, N = g_m.shape[0] if g_m is not None else g_q.shape[0], m.shape[0]
        gm = np.zeros((B, N, 3), m.dtype) if g_m is None else _np(g_m)
        gq = np.zeros((B, N, 4), m.dtype) if g_q is None else _np(g_q)
        n_chunks = min(CHUNKS, N)
        partial = np.zeros((B, n_chunks, P, 16), np.float64)
        npo.pose_backward(m, q, part, gm, gq, n_chunks, partial)
        s = partial.sum(axis=1)  # [B, P, 16]
        gR = torch.from_numpy(s[..., :9].reshape(B, P, 3, 3)).to(dt)
        gt = torch.from_numpy(np.ascontiguousarray(s[..., 9:12])).to(dt)
        gqp = torch.from_numpy(np.ascontiguousarray(s[..., 12:16])).to(dt)
        return gR, gt, gqp, None, None, None
