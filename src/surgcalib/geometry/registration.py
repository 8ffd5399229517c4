"""Weighted rigid registration of corresponding 3D points (Kabsch-Umeyama; roma underneath).

Solves ``min_{R, t} sum_n w_n |R src_n + t - dst_n|^2`` (optionally with a scale ``s R``), the closed
form by SVD of the weighted cross-covariance with the determinant fixed to +1. In this project it
turns per-frame estimates into one transform, e.g. ``T_cam_base`` from tool tips in the robot base
and in the camera: ``src`` in frame b, ``dst`` in frame a give ``T_a_b`` (docs/conventions.md).
Degenerate inputs (too few points, collinear points, no weight, NaN) raise instead of returning an
arbitrary rotation.
"""

from __future__ import annotations

from typing import NamedTuple

import roma
import torch

from surgcalib.errors import ShapeError, SurgcalibError
from surgcalib.geometry._checks import check_shape, numpy_interop
from surgcalib.geometry.se3 import make_T

__all__ = ["RigidFit", "kabsch_umeyama"]


class RigidFit(NamedTuple):
    """Result of :func:`kabsch_umeyama`: ``dst ≈ scale * R @ src + t``."""

    T: torch.Tensor
    """Homogeneous ``[[scale R, t], [0, 1]]`` (``T_dst_src``; rigid when ``scale`` is 1).  # [..., 4, 4]"""
    R: torch.Tensor
    """Rotation.  # [..., 3, 3]"""
    t: torch.Tensor
    """Translation.  # [..., 3]"""
    residuals: torch.Tensor
    """Per-point distance ``|scale R src + t - dst|`` (units of the input).  # [..., N]"""
    rms: torch.Tensor
    """Weighted root-mean-square residual ``sqrt(sum w r^2 / sum w)``.  # [...]"""
    scale: torch.Tensor
    """Estimated scale, exactly 1 unless ``with_scale``.  # [...]"""


def _check_spread(x: torch.Tensor, w: torch.Tensor, name: str) -> None:
    """Raise if the weighted points are (nearly) collinear: second principal spread ~ 0."""
    with torch.no_grad():
        mean = (w[..., None] * x).sum(-2) / w.sum(-1, keepdim=True)
        c = x - mean[..., None, :]
        cov = (w[..., None, None] * c.unsqueeze(-1) * c.unsqueeze(-2)).sum(-3)
        ev = torch.linalg.eigvalsh(cov)  # ascending
        bad = ev[..., 1] <= 1e-12 * ev[..., 2].clamp_min(torch.finfo(x.dtype).tiny)
    if bool(bad.any()):
        spread = f"{float(ev[..., 1].min()):.3g} vs largest {float(ev[..., 2].max()):.3g}"
        raise SurgcalibError(f"kabsch_umeyama: {name} points are collinear or coincide (second principal "
                             f"spread {spread}); a rotation needs at least 3 non-collinear points "
                             "with positive weight")


@numpy_interop
def kabsch_umeyama(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None,
                   with_scale: bool = False) -> RigidFit:
    """Best rigid transform taking ``src`` onto ``dst`` in weighted least squares.

    Minimises ``sum_n w_n |s R src_n + t - dst_n|^2`` over rotations ``R`` (det +1), translations
    ``t`` and, only if ``with_scale``, a scale ``s > 0`` (Umeyama); otherwise ``s = 1``.
    Differentiable (through roma's SVD-based Procrustes).

    Args:
        src: points in the source frame b.  # [..., N, 3]
        dst: corresponding points in the target frame a.  # [..., N, 3]
        weights: non-negative per-point weights (need not sum to 1), default 1.  # [..., N]
        with_scale: also estimate a global scale.

    Returns:
        RigidFit(T, R, t, residuals, rms, scale), ``T`` being ``T_a_b``.

    Raises:
        ShapeError: mismatched shapes or fewer than 3 points.
        SurgcalibError: NaN/inf values, negative or all-zero weights, collinear points.

    Example:
        >>> fit = kabsch_umeyama(p_base, p_cam)  # p_cam ≈ fit.R @ p_base + fit.t
    """
    check_shape(src, "src", (None, 3))
    check_shape(dst, "dst", (None, 3))
    if src.shape != dst.shape:
        raise ShapeError(f"src, dst: expected the same shape [..., N, 3], got {list(src.shape)} and "
                         f"{list(dst.shape)}")
    if src.shape[-2] < 3:
        raise ShapeError(f"src: expected at least 3 corresponding points, got shape {list(src.shape)}")
    for name, x in (("src", src), ("dst", dst)):
        if not bool(torch.isfinite(x).all()):
            n = int((~torch.isfinite(x).all(-1)).sum())
            raise SurgcalibError(f"kabsch_umeyama: {name} has {n} point(s) with NaN/inf; drop them (or give "
                                 "them zero weight after replacing the values) before registering")
    if weights is None:
        weights = torch.ones_like(src[..., 0])
    if weights.shape != src.shape[:-1]:
        raise ShapeError(f"weights: expected shape {list(src.shape[:-1])} (one per point), got "
                         f"{list(weights.shape)}")
    if not bool(torch.isfinite(weights).all()) or bool((weights < 0).any()):
        raise SurgcalibError("weights: expected finite non-negative point weights")
    if bool(((weights > 0).sum(-1) < 3).any()):
        raise SurgcalibError("weights: expected at least 3 points with positive weight, got fewer")
    _check_spread(src, weights, "src")
    _check_spread(dst, weights, "dst")

    w = weights / weights.sum(-1, keepdim=True)
    if with_scale:
        R, t, s = roma.rigid_points_registration(src, dst, weights=w, compute_scaling=True)
    else:
        R, t = roma.rigid_points_registration(src, dst, weights=w)
        s = torch.ones_like(w[..., 0])
    sR = s[..., None, None] * R
    residuals = torch.linalg.vector_norm(src @ sR.transpose(-1, -2) + t[..., None, :] - dst, dim=-1)
    rms = torch.sqrt((w * residuals * residuals).sum(-1))
    return RigidFit(make_T(sR, t), R, t, residuals, rms, s)
