"""The numba EWA projection (hand-written backward) against the torch-autograd projection."""

from __future__ import annotations

import torch
from render_scenes import random_scene

from surgcalib.render.numba_projection import project_gaussians_numba
from surgcalib.render.projection import project_gaussians


def _project_and_grads(fn, means, quats, scales, opac, K, g_seed):
    leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales)]
    p = fn(leaves[0], leaves[1], leaves[2], opac, K, 64, 48, 0.01, 1.0, 1e-3)
    g = torch.Generator().manual_seed(g_seed)
    loss = sum((t * torch.randn(t.shape, generator=g, dtype=t.dtype)).sum() for t in (p.means2d, p.conics, p.depths))
    loss.backward()
    return p, [x.grad for x in leaves]


def test_numba_projection_matches_torch_float64(seed):
    """Random batch of 2 with unnormalised quaternions, Gaussians behind the camera, beyond far,
    far outside the frame (clamped Jacobian) and per-item intrinsics: outputs and gradients agree."""
    g = torch.Generator().manual_seed(seed)
    sc = random_scene(seed, n=250, dtype=torch.float64)
    B, N = 2, 250
    means = sc.means[None].repeat(B, 1, 1) + 1e-3 * torch.randn(B, N, 3, generator=g, dtype=torch.float64)
    means[0, :8, 2] = -0.05  # behind the camera
    means[1, 8:12, 2] = 2.0  # beyond far
    means[1, 12:30, :2] *= 25.0  # far outside the frame: the Jacobian is clamped
    quats = torch.randn(B, N, 4, generator=g, dtype=torch.float64) * 2.0
    scales = sc.scales[None].expand(B, N, 3)
    opac = sc.opacities.clone()
    opac[:5] = 5e-4  # below alpha_min: culled
    opac = opac.expand(B, N)
    K = sc.camera.K[None].repeat(B, 1, 1)
    K[1, 0, 0] *= 1.1
    K[1, 1, 2] += 2.5
    ref, g_ref = _project_and_grads(project_gaussians, means, quats, scales, opac, K, seed)
    fast, g_fast = _project_and_grads(project_gaussians_numba, means, quats, scales, opac, K, seed)
    assert ref.visible.any() and not ref.visible.all()
    for name in ("means2d", "conics", "depths", "log_thresh"):
        torch.testing.assert_close(getattr(fast, name), getattr(ref, name), rtol=1e-12, atol=1e-12, msg=name)
    assert torch.equal(fast.bbox, ref.bbox) and torch.equal(fast.visible, ref.visible)
    for name, a, b in zip(("means", "quats", "scales"), g_fast, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12 * b.abs().max().item(), msg=name)


def test_numba_projection_float32_output_dtype(seed):
    sc = random_scene(seed, n=40)
    p = project_gaussians_numba(sc.means[None], sc.quats[None], sc.scales[None], sc.opacities[None], sc.camera.K[None],
                                64, 48, 0.01, 1.0, 1e-3)
    ref = project_gaussians(sc.means[None], sc.quats[None], sc.scales[None], sc.opacities[None], sc.camera.K[None],
                            64, 48, 0.01, 1.0, 1e-3)
    assert p.means2d.dtype == p.conics.dtype == p.depths.dtype == torch.float32
    torch.testing.assert_close(p.conics, ref.conics, rtol=1e-4, atol=1e-6)
