"""Random scenes and helpers of the renderer tests (a uniquely named module, not conftest, so that
``import`` finds it whatever other test folders' conftest files are called)."""

from __future__ import annotations

from dataclasses import dataclass

import roma
import torch

from surgcalib.render import PinholeCamera


@dataclass
class Scene:
    """Camera-frame Gaussians and a camera."""

    means: torch.Tensor  # [N, 3]
    quats: torch.Tensor  # [N, 4]
    scales: torch.Tensor  # [N, 3]
    opacities: torch.Tensor  # [N]
    colors: torch.Tensor  # [N, 3]
    labels: torch.Tensor  # [N]
    camera: PinholeCamera


def make_camera(width: int = 64, height: int = 48, f: float = 120.0, dtype=torch.float32) -> PinholeCamera:
    K = torch.tensor([[f, 0, width / 2 - 0.3], [0, f * 1.02, height / 2 + 0.2], [0, 0, 1]], dtype=dtype)
    return PinholeCamera(K, width, height, near=0.01, far=1.0)


def random_scene(
    seed: int, n: int = 60, dtype=torch.float32, depth_gap: float = 0.0, max_opacity: float = 0.95,
    width: int = 64, height: int = 48,
) -> Scene:
    """Gaussians of 1-6 px in front of the camera, mostly in frame.

    ``depth_gap`` > 0 puts the centres on distinct depths at least that far apart (a fixed order
    under small perturbations, for finite differences).
    """
    g = torch.Generator().manual_seed(seed)
    cam = make_camera(width, height, dtype=dtype)
    if depth_gap > 0:
        z = 0.08 + depth_gap * torch.arange(n, dtype=dtype)[torch.randperm(n, generator=g)]
    else:
        z = 0.06 + 0.06 * torch.rand(n, generator=g, dtype=dtype)
    uv = torch.rand(n, 2, generator=g, dtype=dtype) * torch.tensor([width, height], dtype=dtype) * 1.1 - 3
    K = cam.K
    xy = (uv - K[:2, 2]) / torch.stack([K[0, 0], K[1, 1]]) * z[:, None]
    means = torch.cat([xy, z[:, None]], dim=1)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g, dtype=dtype), dim=-1)
    scales = (0.4 + 2.0 * torch.rand(n, 3, generator=g, dtype=dtype)) * z[:, None] / K[0, 0]
    opac = 0.05 + (max_opacity - 0.05) * torch.rand(n, generator=g, dtype=dtype)
    colors = torch.rand(n, 3, generator=g, dtype=dtype)
    labels = torch.randint(0, 3, (n,), generator=g)
    return Scene(means, quats, scales, opac, colors, labels, cam)


def apply_pose(xi: torch.Tensor, means: torch.Tensor, quats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Move camera-frame Gaussians by the rigid motion ``xi = (t, rotvec)`` about the scene centre."""
    q = roma.rotvec_to_unitquat(xi[3:])
    R = roma.unitquat_to_rotmat(q)
    c = means.detach().mean(0)
    new_means = (means - c) @ R.T + c + xi[:3]
    new_quats = roma.quat_product(q.expand_as(quats), quats)
    return new_means, new_quats


def random_cotangents(out, g: torch.Generator) -> torch.Tensor:
    """A random linear loss over every output of a render (rgb, alpha, depth, labels)."""
    loss = 0.0
    for x in (out.rgb, out.alpha, out.depth, out.label_alpha):
        if x is not None:
            loss = loss + (x * torch.randn(x.shape, generator=g, dtype=torch.float64).to(x.dtype)).sum()
    return loss
