"""Least-squares intersection of 3D lines with iterative outlier rejection (the RCM estimate).

Each line ``n`` is an origin ``o_n`` and a direction ``x_n`` (normalised here). The point minimises
``sum_n w_n |(I - x_n x_n^T)(p - o_n)|^2``, a 3x3 linear solve; the residual of a line is its
perpendicular distance to ``p``. Outliers are rejected by re-solving on the lines within a threshold
until the inlier set stops changing. Units follow the inputs (metres in this project); frames are
whatever frame the lines are in (docs/conventions.md).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from surgcalib.errors import ShapeError, SurgcalibError
from surgcalib.geometry._checks import check_shape, numpy_interop

__all__ = ["LineIntersection", "intersect_lines"]

# Median of the Rayleigh distribution with unit sigma: perpendicular distances of lines with isotropic
# Gaussian offsets have median sigma * sqrt(2 ln 2).
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))


class LineIntersection(NamedTuple):
    """Result of :func:`intersect_lines`."""

    point: torch.Tensor
    """The least-squares point of the inlier lines.  # [..., 3]"""
    residuals: torch.Tensor
    """Perpendicular distance of every line to ``point`` (NaN for NaN lines).  # [..., N]"""
    inliers: torch.Tensor
    """Lines used in the final solve.  # [..., N] bool"""
    threshold: torch.Tensor
    """Inlier threshold of the last rejection step (inf when no rejection ran).  # [...]"""
    n_iters: int
    """Rejection rounds run (0: a single least-squares solve)."""


def _solve(M: torch.Tensor, origins: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    A = (w[..., None, None] * M).sum(-3)
    b = (w[..., None, None] * M @ origins.unsqueeze(-1)).sum(-3)
    with torch.no_grad():
        ev = torch.linalg.eigvalsh(A)
        degenerate = ev[..., 0] <= 1e-10 * ev[..., -1].clamp_min(torch.finfo(A.dtype).tiny)
    if bool(degenerate.any()):
        raise SurgcalibError("intersect_lines: the (inlier) lines are parallel or fewer than two carry "
                             "weight, so their intersection is not defined; expected at least two "
                             "non-parallel lines with positive weight")
    return torch.linalg.solve(A, b).squeeze(-1)


@numpy_interop
def intersect_lines(origins: torch.Tensor, dirs: torch.Tensor, weights: torch.Tensor | None = None,
                    threshold: float | None = None, max_iters: int = 10,
                    k_sigma: float = 3.0) -> LineIntersection:
    """Point closest to a bundle of 3D lines, rejecting outlier lines iteratively.

    Each round solves the weighted least-squares problem on the current inliers, then keeps the lines
    whose distance to the point is at most the threshold: ``threshold`` if given (absolute, in the
    units of ``origins``), otherwise ``k_sigma * sigma`` with the robust noise scale
    ``sigma = median(inlier residuals) / sqrt(2 ln 2)`` (the median of perpendicular distances under
    isotropic Gaussian noise). It stops when the inlier set repeats or after ``max_iters`` rounds;
    ``max_iters=0`` is a single solve on all lines. The final solve is differentiable in ``origins``,
    ``dirs`` and ``weights`` (the inlier mask is held fixed). Lines with NaN entries are ignored and
    get NaN residuals.

    Args:
        origins: a point on each line.  # [..., N, 3]
        dirs: line directions, any non-zero length.  # [..., N, 3]
        weights: non-negative per-line weights, default 1.  # [..., N]
        threshold: absolute inlier threshold, or None for the robust ``k_sigma`` rule.
        max_iters: rejection rounds at most.
        k_sigma: multiple of the robust noise scale used as threshold when ``threshold`` is None.

    Returns:
        LineIntersection(point, residuals, inliers, threshold, n_iters).

    Raises:
        ShapeError: mismatched shapes.
        SurgcalibError: negative weights, or lines that do not define a point (parallel, too few).
    """
    origins, dirs, weights, valid = _checked_lines(origins, dirs, weights)

    x = dirs / torch.linalg.vector_norm(dirs, dim=-1, keepdim=True)
    eye = torch.eye(3, dtype=origins.dtype, device=origins.device)
    M = eye - x.unsqueeze(-1) * x.unsqueeze(-2)  # [..., N, 3, 3] projector orthogonal to each line

    def distances(p: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm((M @ (p[..., None, :] - origins).unsqueeze(-1)).squeeze(-1), dim=-1)

    inliers = valid & (weights > 0)
    thr = torch.full(origins.shape[:-2], float("inf"), dtype=origins.dtype, device=origins.device)
    n_iters = 0
    for n_iters in range(1, max_iters + 1):
        with torch.no_grad():
            r = distances(_solve(M, origins, weights * inliers))
            if threshold is not None:
                thr = torch.full_like(thr, float(threshold))
            else:
                med = torch.where(inliers, r, torch.full_like(r, float("nan"))).nanmedian(dim=-1).values
                thr = k_sigma * med / _RAYLEIGH_MEDIAN
            new = valid & (weights > 0) & (r <= thr[..., None])
            # Never drop below two lines: keep the previous set where the new one is too small.
            new = torch.where((new.sum(-1) >= 2)[..., None], new, inliers)
        if bool((new == inliers).all()):
            break
        inliers = new
    point = _solve(M, origins, weights * inliers)
    residuals = torch.where(valid, distances(point), torch.full_like(weights, float("nan")))
    return LineIntersection(point, residuals, inliers, thr, n_iters)


def _checked_lines(origins: torch.Tensor, dirs: torch.Tensor,
                   weights: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(origins, dirs, weights, valid)`` checked, the lines with NaN entries (``~valid``) replaced by
    finite stand-ins of zero weight."""
    check_shape(origins, "origins", (None, 3))
    check_shape(dirs, "dirs", (None, 3))
    if origins.shape != dirs.shape:
        raise ShapeError(f"origins, dirs: expected the same shape [..., N, 3], got {list(origins.shape)} "
                         f"and {list(dirs.shape)}")
    if weights is None:
        weights = torch.ones_like(origins[..., 0])
    if weights.shape != origins.shape[:-1]:
        raise ShapeError(f"weights: expected shape {list(origins.shape[:-1])} (one per line), "
                         f"got {list(weights.shape)}")
    if bool((weights < 0).any()):
        raise SurgcalibError("weights: expected non-negative line weights, got negative values")
    valid = torch.isfinite(origins).all(-1) & torch.isfinite(dirs).all(-1) & torch.isfinite(weights)
    origins = torch.where(valid[..., None], origins, torch.zeros_like(origins))
    dirs = torch.where(valid[..., None], dirs, torch.ones_like(dirs))
    weights = torch.where(valid, weights, torch.zeros_like(weights))

    return origins, dirs, weights, valid
