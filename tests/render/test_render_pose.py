"""pose_by_parts (numba, hand-written backward) against the torch reference and an independent formula."""

from __future__ import annotations

import pytest
import roma
import torch

from surgcalib.render.pose import pose_by_parts, pose_by_parts_torch


def _random_parts(seed, B=3, P=4, N=700, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    T = torch.zeros(B, P, 4, 4, dtype=torch.float64)
    T[..., :3, :3] = roma.rotvec_to_rotmat(2 * torch.randn(B, P, 3, generator=g, dtype=torch.float64))
    T[..., :3, 3] = 0.05 * torch.randn(B, P, 3, generator=g, dtype=torch.float64)
    T[..., 3, 3] = 1
    means = 0.01 * torch.randn(N, 3, generator=g, dtype=dtype)
    quats = torch.nn.functional.normalize(torch.randn(N, 4, generator=g, dtype=dtype), dim=-1)
    part = torch.randint(0, P, (N,), generator=g)
    return T.to(dtype), means, quats, part, g


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_pose_by_parts_matches_torch(seed, dtype):
    T, means, quats, part, g = _random_parts(seed, dtype=dtype)
    wm = torch.randn(3, 700, 3, generator=g, dtype=dtype)
    wq = torch.randn(3, 700, 4, generator=g, dtype=dtype)
    res = []
    for fn in (pose_by_parts, pose_by_parts_torch):
        TT = T.clone().requires_grad_(True)
        m, q = fn(TT, means, quats, part)
        ((m * wm).sum() + (q * wq).sum()).backward()
        res.append((m, q, TT.grad))
    tol = dict(rtol=1e-10, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-5)
    for a, b in zip(*res):
        assert a.dtype == dtype
        torch.testing.assert_close(a, b, **tol)
    # independent check of the values: rotate each point and compose each rotation by matrices
    R = T[:, part, :3, :3].double()
    torch.testing.assert_close(res[0][0].double(), (R @ means.double()[..., None])[..., 0] + T[:, part, :3, 3].double(),
                               rtol=1e-5, atol=1e-6)
    R_ref = R @ roma.unitquat_to_rotmat(quats.double())
    torch.testing.assert_close(roma.unitquat_to_rotmat(res[0][1].double()), R_ref, rtol=1e-5, atol=1e-5)


def test_pose_by_parts_gradient_finite_differences(seed):
    """float64: the gradient w.r.t. a 6-DoF perturbation of every part transform."""
    T, means, quats, part, g = _random_parts(seed, B=2, N=200)
    wm, wq = torch.randn(2, 200, 3, generator=g, dtype=torch.float64), torch.randn(2, 200, 4, generator=g,
                                                                                 dtype=torch.float64)

    def loss(xi):  # xi [2, 4, 6]
        d = torch.zeros(2, 4, 4, 4, dtype=torch.float64)
        d[..., :3, :3] = roma.rotvec_to_rotmat(xi[..., 3:])
        d[..., :3, 3] = xi[..., :3]
        d[..., 3, 3] = 1
        m, q = pose_by_parts(d @ T, means, quats, part)
        return (m * wm).sum() + (q * wq).sum()

    xi0 = 1e-3 * torch.randn(2, 4, 6, generator=g, dtype=torch.float64)
    xi = xi0.clone().requires_grad_(True)
    loss(xi).backward()
    h = 1e-6
    fd = torch.zeros_like(xi0)
    for idx in range(xi0.numel()):
        e = torch.zeros(xi0.numel(), dtype=torch.float64)
        e[idx] = h
        e = e.reshape(xi0.shape)
        fd.view(-1)[idx] = (loss(xi0 + e) - loss(xi0 - e)) / (2 * h)
    torch.testing.assert_close(xi.grad, fd, rtol=1e-6, atol=1e-7 * fd.abs().max().item())


def test_pose_by_parts_falls_back_when_local_geometry_needs_grad(seed):
    T, means, quats, part, _ = _random_parts(seed, N=50)
    m_leaf = means.clone().requires_grad_(True)
    m, _ = pose_by_parts(T, m_leaf, quats, part)
    m.sum().backward()
    assert m_leaf.grad is not None and m_leaf.grad.abs().sum() > 0
