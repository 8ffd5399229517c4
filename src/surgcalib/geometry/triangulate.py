"""Two-view triangulation: linear DLT (as ``cv2.triangulatePoints``) and Levenberg-Marquardt refinement.

Conventions (docs/conventions.md): ``P = K [R | t]`` maps world points to *undistorted* pixels (remove
distortion first with :func:`surgcalib.geometry.undistort_points`; build ``P`` with
:func:`surgcalib.geometry.projection_matrix`). For the SurgPose stereo pair, ``P1 = K_l [I | 0]`` and
``P2 = K_r [R | T]`` give points in the left camera frame. NaN pixels (missing keypoints) give NaN rows.
"""

from __future__ import annotations

import torch

from surgcalib.errors import ShapeError
from surgcalib.geometry._checks import check_shape, numpy_interop

__all__ = ["triangulate_points", "reprojection_errors"]


def _project(P: torch.Tensor, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixels of ``X [..., N, 3]`` under ``P [..., 3, 4]`` and the Jacobian ``[..., N, 2, 3]``."""
    a = X @ P[..., :3].transpose(-1, -2) + P[..., None, :, 3]
    uv = a[..., :2] / a[..., 2:]
    rows = P[..., None, :2, :3] - uv.unsqueeze(-1) * P[..., None, 2:3, :3]
    return uv, rows / a[..., 2:, None]


@numpy_interop
def reprojection_errors(P: torch.Tensor, X: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Pixel distance between ``uv`` and the projection of ``X`` through ``P``.

    Args:
        P: projection matrix.  # [..., 3, 4]
        X: points.  # [..., N, 3]
        uv: observed (undistorted) pixels.  # [..., N, 2]

    Returns:
        Per-point reprojection error in pixels.  # [..., N]
    """
    check_shape(P, "P", (3, 4))
    check_shape(X, "X", (None, 3))
    check_shape(uv, "uv", (None, 2))
    return torch.linalg.vector_norm(_project(P, X)[0] - uv, dim=-1)


def _dlt(P1: torch.Tensor, P2: torch.Tensor, uv1: torch.Tensor, uv2: torch.Tensor) -> torch.Tensor:
    rows = []
    for P, uv in ((P1, uv1), (P2, uv2)):
        for i in (0, 1):
            rows.append(uv[..., i, None] * P[..., None, 2, :] - P[..., None, i, :])
    A = torch.stack(rows, dim=-2)  # [..., N, 4, 4]
    Xh = torch.linalg.svd(A).Vh[..., -1, :]
    return Xh[..., :3] / Xh[..., 3:]


def _lm(P1: torch.Tensor, P2: torch.Tensor, uv1: torch.Tensor, uv2: torch.Tensor, X: torch.Tensor,
        max_iters: int) -> torch.Tensor:
    """Per-point Levenberg-Marquardt on the summed squared reprojection error of both views."""

    def residuals(X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        (p1, J1), (p2, J2) = _project(P1, X), _project(P2, X)
        return torch.cat([p1 - uv1, p2 - uv2], dim=-1), torch.cat([J1, J2], dim=-2)

    with torch.no_grad():
        X = X.detach().clone()
        r, J = residuals(X)
        cost = (r * r).sum(-1)
        lam = torch.full_like(cost, 1e-3)
        eye = torch.eye(3, dtype=X.dtype, device=X.device)
        for _ in range(max_iters):
            JtJ = J.transpose(-1, -2) @ J
            H = JtJ + lam[..., None, None] * (torch.diagonal(JtJ, dim1=-2, dim2=-1).unsqueeze(-1) * eye)
            step, info = torch.linalg.solve_ex(H, -(J.transpose(-1, -2) @ r.unsqueeze(-1)))
            X_new = X + step.squeeze(-1)
            r_new, J_new = residuals(X_new)
            cost_new = (r_new * r_new).sum(-1)
            better = (cost_new < cost) & (info == 0)
            X = torch.where(better[..., None], X_new, X)
            r = torch.where(better[..., None], r_new, r)
            J = torch.where(better[..., None, None], J_new, J)
            cost = torch.where(better, cost_new, cost)
            lam = torch.where(better, lam * 0.1, lam * 10.0).clamp(1e-9, 1e9)
            if bool((step.abs().amax((-1, -2)) < 1e-12).all()):
                break
    # One Gauss-Newton step with autograd: the exact first-order gradient at the optimum (zero residual).
    r, J = residuals(X)
    Jd = J.detach()
    step, _ = torch.linalg.solve_ex(Jd.transpose(-1, -2) @ Jd, -(Jd.transpose(-1, -2) @ r.unsqueeze(-1)))
    return X + step.squeeze(-1)


@numpy_interop
def triangulate_points(P1: torch.Tensor, P2: torch.Tensor, uv1: torch.Tensor, uv2: torch.Tensor,
                       refine: bool = False, max_iters: int = 10) -> torch.Tensor:
    """Triangulate corresponding pixels of two views.

    The linear step is the homogeneous DLT of ``cv2.triangulatePoints`` (same equations, no
    normalisation, smallest right singular vector); with ``refine`` it is followed by per-point
    Levenberg-Marquardt on ``|proj1(X) - uv1|^2 + |proj2(X) - uv2|^2`` (the gold-standard estimate).

    Args:
        P1: projection matrix of view 1.  # [..., 3, 4]
        P2: projection matrix of view 2.  # [..., 3, 4]
        uv1: undistorted pixels in view 1, NaN where missing.  # [..., N, 2]
        uv2: undistorted pixels in view 2, NaN where missing.  # [..., N, 2]
        refine: run the non-linear refinement after the linear solution.
        max_iters: LM iterations at most.

    Returns:
        Points in the frame ``P1`` and ``P2`` map from; NaN rows where either pixel is NaN.  # [..., N, 3]
    """
    check_shape(P1, "P1", (3, 4))
    check_shape(P2, "P2", (3, 4))
    check_shape(uv1, "uv1", (None, 2))
    check_shape(uv2, "uv2", (None, 2))
    if uv1.shape[-2] != uv2.shape[-2]:
        raise ShapeError(f"uv1, uv2: expected the same number of points, got {list(uv1.shape)} "
                         f"and {list(uv2.shape)}")
    valid = torch.isfinite(uv1).all(-1) & torch.isfinite(uv2).all(-1)
    uv1 = torch.where(valid[..., None], uv1, torch.zeros_like(uv1))
    uv2 = torch.where(valid[..., None], uv2, torch.zeros_like(uv2))
    X = _dlt(P1, P2, uv1, uv2)
    if refine:
        X = _lm(P1, P2, uv1, uv2, X, max_iters)
    return torch.where(valid[..., None], X, torch.full_like(X, float("nan")))
