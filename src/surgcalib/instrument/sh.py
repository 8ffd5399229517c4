"""Real spherical harmonics (degree 0..3) for view-dependent Gaussian colour, 3DGS convention.

A Gaussian's colour for a viewing direction ``d`` (unit, from the camera centre towards the Gaussian,
expressed in the Gaussian's *part* frame so that appearance moves with the part) is
``rgb = max(0, 0.5 + sum_k sh[k] * Y_k(d))`` with the real, orthonormal SH basis ``Y_k`` ordered and
signed as in 3D Gaussian Splatting (Kerbl et al. 2023), so that coefficients read from or written to
a 3DGS PLY mean the same thing. ``K = (degree + 1)^2`` coefficients per colour channel.
"""

from __future__ import annotations

import math

import torch

from surgcalib.errors import ShapeError

__all__ = ["SH_C0", "MAX_SH_DEGREE", "n_sh_coeffs", "sh_degree_of", "sh_basis", "eval_sh", "rgb_to_sh_dc",
           "sh_dc_to_rgb"]

MAX_SH_DEGREE = 3
SH_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
       -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def n_sh_coeffs(degree: int) -> int:
    """Number of SH coefficients per channel for ``degree`` (1, 4, 9, 16)."""
    if not 0 <= degree <= MAX_SH_DEGREE:
        raise ShapeError(f"SH degree: expected 0..{MAX_SH_DEGREE}, got {degree}")
    return (degree + 1) ** 2


def sh_degree_of(n_coeffs: int) -> int:
    """Inverse of :func:`n_sh_coeffs`; raises ShapeError for a count that is not a square <= 16."""
    degree = math.isqrt(n_coeffs) - 1
    if degree < 0 or (degree + 1) ** 2 != n_coeffs or degree > MAX_SH_DEGREE:
        raise ShapeError(f"SH coefficients: expected 1, 4, 9 or 16 per channel, got {n_coeffs}")
    return degree


def sh_basis(dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """Real SH basis functions at unit directions.

    Args:
        dirs: unit directions.  # [..., 3]
        degree: 0..3.

    Returns:
        ``Y_k(dirs)`` for k < (degree+1)^2.  # [..., K]
    """
    n_sh_coeffs(degree)
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [_C2[0] * x * y, _C2[1] * y * z, _C2[2] * (2 * zz - xx - yy), _C2[3] * x * z,
                _C2[4] * (xx - yy)]
    if degree >= 3:
        out += [_C3[0] * y * (3 * xx - yy), _C3[1] * x * y * z, _C3[2] * y * (4 * zz - xx - yy),
                _C3[3] * z * (2 * zz - 3 * xx - 3 * yy), _C3[4] * x * (4 * zz - xx - yy),
                _C3[5] * z * (xx - yy), _C3[6] * x * (xx - 3 * yy)]
    return torch.stack(out, dim=-1)


def eval_sh(sh: torch.Tensor, dirs: torch.Tensor | None) -> torch.Tensor:
    """Colours from SH coefficients.

    Args:
        sh: coefficients, 3DGS convention.  # [..., N, K, 3]
        dirs: unit viewing directions (camera -> Gaussian) in the frame the SH are expressed in;
            may be None when K == 1 (no view dependence).  # [..., N, 3]

    Returns:
        RGB in [0, inf) (clamped at 0 like 3DGS; values above 1 are left to the renderer).  # [..., N, 3]
    """
    degree = sh_degree_of(sh.shape[-2])
    if degree == 0 or dirs is None:
        return torch.clamp_min(0.5 + SH_C0 * sh[..., 0, :], 0.0)
    basis = sh_basis(dirs, degree)  # [..., N, K]
    return torch.clamp_min(0.5 + (basis.unsqueeze(-1) * sh).sum(dim=-2), 0.0)


def rgb_to_sh_dc(rgb: torch.Tensor) -> torch.Tensor:
    """DC coefficient that renders as ``rgb`` from every direction.  # [..., 3] -> [..., 3]"""
    return (rgb - 0.5) / SH_C0


def sh_dc_to_rgb(dc: torch.Tensor) -> torch.Tensor:
    """View-independent colour of a DC coefficient.  # [..., 3] -> [..., 3]"""
    return 0.5 + SH_C0 * dc
