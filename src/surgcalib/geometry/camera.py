"""Pinhole camera with the OpenCV distortion model: projection, undistortion, rays, resized intrinsics.

Conventions (docs/conventions.md): points are in the OpenCV camera frame (x right, y down, z forward);
``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``; pixel centres sit at integer ``(u, v)``; distortion is
OpenCV's ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4]]])``, i.e. 4, 5, 8 or 12 coefficients
(the tilted model, 14, is not supported). The model, on normalised coordinates ``x = X/Z, y = Y/Z``
with ``r^2 = x^2 + y^2``::

    radial = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)
    x' = x radial + 2 p1 x y + p2 (r^2 + 2 x^2) + s1 r^2 + s2 r^4
    y' = y radial + p1 (r^2 + 2 y^2) + 2 p2 x y + s3 r^2 + s4 r^4
    u = fx x' + s y' + cx,   v = fy y' + cy

Everything is torch, batched over leading dims and differentiable; numpy arrays are accepted too
(numpy in, numpy out), which is what the data loader uses.
"""

from __future__ import annotations

import numpy as np
import torch

from surgcalib.errors import ShapeError
from surgcalib.geometry._checks import check_shape, numpy_interop

__all__ = [
    "DIST_SIZES",
    "distort_normalized",
    "undistort_normalized",
    "project_points",
    "undistort_points",
    "pixel_to_ray",
    "scale_intrinsics",
    "projection_matrix",
    "project_rigid_np",
]

#: Supported lengths of the distortion vector (OpenCV's 4, 5, 8 and 12-coefficient models).
DIST_SIZES = (4, 5, 8, 12)


def _coeffs(dist: torch.Tensor) -> list[torch.Tensor]:
    """The 12 coefficients (k1, k2, p1, p2, k3, k4, k5, k6, s1..s4), each ``[..., 1]``, zero-padded."""
    check_shape(dist, "dist", (None,))
    if dist.shape[-1] not in DIST_SIZES:
        raise ShapeError(f"dist: expected {DIST_SIZES} coefficients in OpenCV order "
                         f"(k1, k2, p1, p2, k3, k4, k5, k6, s1..s4), got shape {list(dist.shape)}")
    pad = torch.zeros(*dist.shape[:-1], 12 - dist.shape[-1], dtype=dist.dtype, device=dist.device)
    return list(torch.cat([dist, pad], dim=-1).unsqueeze(-2).unbind(-1))


def _distort(xy: torch.Tensor, c: list[torch.Tensor],
             jacobian: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Apply the distortion model to normalised points; optionally its 2x2 Jacobian per point."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = c
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    rad = num / den
    xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) + r2 * (s1 + r2 * s2)
    yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y + r2 * (s3 + r2 * s4)
    out = torch.stack([xd, yd], dim=-1)
    if not jacobian:
        return out, None
    drad = ((k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)) * den
            - num * (k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2))) / (den * den)  # d rad / d r2
    dpx = s1 + 2.0 * s2 * r2  # d (thin prism x) / d r2
    dpy = s3 + 2.0 * s4 * r2
    j00 = rad + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x + 2.0 * x * dpx
    j01 = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y + 2.0 * y * dpx
    j10 = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y + 2.0 * x * dpy
    j11 = rad + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x + 2.0 * y * dpy
    J = torch.stack([j00, j01, j10, j11], dim=-1).reshape(*out.shape, 2)
    return out, J


def _solve2(J: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """``J^-1 r`` for a batch of 2x2 systems, in closed form (singular gives inf/NaN, never raises)."""
    j00, j01, j10, j11 = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
    det = j00 * j11 - j01 * j10
    x = torch.stack([j11 * r[..., 0] - j01 * r[..., 1], j00 * r[..., 1] - j10 * r[..., 0]], dim=-1)
    return x / det[..., None]


@numpy_interop
def distort_normalized(xy: torch.Tensor, dist: torch.Tensor | None) -> torch.Tensor:
    """Apply the OpenCV distortion model to normalised image coordinates.

    Args:
        xy: undistorted normalised coordinates ``(X/Z, Y/Z)``.  # [..., N, 2]
        dist: distortion coefficients, OpenCV order, or None for none.  # [..., D]

    Returns:
        Distorted normalised coordinates.  # [..., N, 2]
    """
    check_shape(xy, "xy", (None, 2))
    if dist is None:
        return xy
    return _distort(xy, _coeffs(dist))[0]


@numpy_interop
def undistort_normalized(xy_d: torch.Tensor, dist: torch.Tensor | None, max_iters: int = 20,
                         tol: float | None = None) -> torch.Tensor:
    """Invert :func:`distort_normalized` by Newton's method.

    The iterations run without autograd; one last Newton step is taken with it, which gives the exact
    first-order gradient (implicit function theorem) at the cost of one step. Points where the model
    cannot be inverted (no convergence, e.g. far outside the calibrated field of view) come back NaN.

    Args:
        xy_d: distorted normalised coordinates.  # [..., N, 2]
        dist: distortion coefficients, OpenCV order, or None.  # [..., D]
        max_iters: Newton iterations at most.
        tol: convergence tolerance on the distorted coordinates (default ``max(1e-12, 1e3 eps)``).

    Returns:
        Undistorted normalised coordinates, NaN where not converged.  # [..., N, 2]
    """
    check_shape(xy_d, "xy_d", (None, 2))
    if dist is None:
        return xy_d
    c = _coeffs(dist)
    tol = tol if tol is not None else max(1e-12, 1e3 * torch.finfo(xy_d.dtype).eps)
    with torch.no_grad():
        cd = [k.detach() for k in c]
        target = xy_d.detach()
        x = target.clone()
        for _ in range(max_iters):
            f, J = _distort(x, cd, jacobian=True)
            step = _solve2(J, f - target)
            x = x - step
            if bool((step.abs().amax(-1) <= tol).logical_or(~torch.isfinite(step).all(-1)).all()):
                break
    f, J = _distort(x, c, jacobian=True)
    x = x - _solve2(J.detach(), f - xy_d)
    with torch.no_grad():
        bad = (_distort(x, cd)[0] - target).abs().amax(-1) > 10.0 * tol
    return torch.where(bad.unsqueeze(-1), torch.full_like(x, float("nan")), x)


def _check_K(K: torch.Tensor) -> None:
    check_shape(K, "K", (3, 3))


def _apply_K(xy: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    return xy @ K[..., :2, :2].transpose(-1, -2) + K[..., None, :2, 2]


def _remove_K(uv: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    fx, s, cx = K[..., 0, 0, None], K[..., 0, 1, None], K[..., 0, 2, None]
    fy, cy = K[..., 1, 1, None], K[..., 1, 2, None]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    return torch.stack([x, y], dim=-1)


@numpy_interop
def project_points(p_cam: torch.Tensor, K: torch.Tensor, dist: torch.Tensor | None = None,
                   min_depth: float = 1e-6) -> torch.Tensor:
    """Project camera-frame points to pixels with the OpenCV model (as ``cv2.projectPoints``).

    Points at or behind ``z = min_depth`` project to NaN (their gradient is zero, never NaN), so
    ``torch.isfinite(uv).all(-1)`` is the visibility mask; NaN inputs (missing points) give NaN.

    Args:
        p_cam: points in the OpenCV camera frame, metres.  # [..., N, 3]
        K: intrinsics.  # [..., 3, 3]
        dist: distortion coefficients, OpenCV order, or None for a pure pinhole.  # [..., D]
        min_depth: smallest depth (m) that still projects.

    Returns:
        Pixel coordinates ``(u, v)``, pixel centres at integers; leading dims broadcast.  # [..., N, 2]

    Example:
        >>> K = torch.tensor([[1000.0, 0, 640], [0, 1000, 512], [0, 0, 1]])
        >>> project_points(torch.tensor([[0.01, 0.0, 0.1]]), K)
        tensor([[740., 512.]])
    """
    check_shape(p_cam, "p_cam", (None, 3))
    _check_K(K)
    z = p_cam[..., 2]
    front = z > min_depth
    xy = p_cam[..., :2] / torch.where(front, z, torch.ones_like(z)).unsqueeze(-1)
    if dist is not None:
        xy = _distort(xy, _coeffs(dist))[0]
    uv = _apply_K(xy, K)
    return torch.where(front.unsqueeze(-1), uv, torch.full_like(uv, float("nan")))


@numpy_interop
def undistort_points(uv: torch.Tensor, K: torch.Tensor, dist: torch.Tensor | None,
                     max_iters: int = 20) -> torch.Tensor:
    """Remove lens distortion from pixel coordinates, staying in pixels of the same ``K``.

    Equivalent to ``cv2.undistortPoints(uv, K, dist, P=K)`` iterated to convergence (OpenCV's default
    5 fixed-point iterations are less accurate at strong distortion). NaN stays NaN; points where the
    model cannot be inverted come back NaN (see :func:`undistort_normalized`).

    Args:
        uv: distorted pixel coordinates.  # [..., N, 2]
        K: intrinsics.  # [..., 3, 3]
        dist: distortion coefficients, OpenCV order, or None (returns ``uv``).  # [..., D]
        max_iters: Newton iterations at most.

    Returns:
        Undistorted pixel coordinates.  # [..., N, 2]
    """
    check_shape(uv, "uv", (None, 2))
    _check_K(K)
    if dist is None:
        return uv
    return _apply_K(undistort_normalized(_remove_K(uv, K), dist, max_iters=max_iters), K)


@numpy_interop
def pixel_to_ray(uv: torch.Tensor, K: torch.Tensor, dist: torch.Tensor | None = None,
                 normalize: bool = True) -> torch.Tensor:
    """Back-project pixels to viewing rays in the OpenCV camera frame (origin at the camera centre).

    Args:
        uv: pixel coordinates (distorted if ``dist`` is given).  # [..., N, 2]
        K: intrinsics.  # [..., 3, 3]
        dist: distortion coefficients, OpenCV order, or None.  # [..., D]
        normalize: unit-length rays if True, else rays with ``z = 1``.

    Returns:
        Ray directions.  # [..., N, 3]
    """
    check_shape(uv, "uv", (None, 2))
    _check_K(K)
    xy = _remove_K(uv, K)
    if dist is not None:
        xy = undistort_normalized(xy, dist)
    ray = torch.cat([xy, torch.ones_like(xy[..., :1])], dim=-1)
    return ray / torch.linalg.vector_norm(ray, dim=-1, keepdim=True) if normalize else ray


@numpy_interop
def scale_intrinsics(K: torch.Tensor, sx: float | torch.Tensor, sy: float | torch.Tensor) -> torch.Tensor:
    """Intrinsics of an image resized by ``sx = W'/W`` and ``sy = H'/H`` (pixel-centre rule).

    ``fx' = sx fx``, ``cx' = sx (cx + 0.5) - 0.5``, ``fy' = sy fy``, ``cy' = sy (cy + 0.5) - 0.5``
    (the skew scales with ``sx``). This matches ``cv2.resize``'s sampling grid. Distortion
    coefficients are unchanged. See docs/conventions.md.

    Args:
        K: intrinsics at the original size.  # [..., 3, 3]
        sx: horizontal scale factor ``W'/W`` (float or tensor broadcast against K's batch).  # [...]
        sy: vertical scale factor ``H'/H``.  # [...]

    Returns:
        Intrinsics at the new size.  # [..., 3, 3]
    """
    _check_K(K)
    sx = torch.as_tensor(sx, dtype=K.dtype, device=K.device)
    sy = torch.as_tensor(sy, dtype=K.dtype, device=K.device)
    sx, sy = torch.broadcast_tensors(sx, sy)
    zero, one = torch.zeros_like(sx), torch.ones_like(sx)
    S = torch.stack([sx, zero, 0.5 * sx - 0.5,
                     zero, sy, 0.5 * sy - 0.5,
                     zero, zero, one], dim=-1).reshape(*sx.shape, 3, 3)
    return S @ K


@numpy_interop
def projection_matrix(K: torch.Tensor, T_cam_world: torch.Tensor | None = None) -> torch.Tensor:
    """Pinhole projection matrices ``P = K [R | t]`` (for :func:`triangulate_points`).

    Args:
        K: intrinsics.  # [..., 3, 3]
        T_cam_world: pose of the world in the camera, or None for the identity.  # [..., 4, 4]

    Returns:
        Projection matrices.  # [..., 3, 4]
    """
    _check_K(K)
    if T_cam_world is None:
        return torch.cat([K, torch.zeros_like(K[..., :1])], dim=-1)
    check_shape(T_cam_world, "T_cam_world", (4, 4))
    return K @ T_cam_world[..., :3, :]


def project_rigid_np(T: np.ndarray, P: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole pixels ``[..., 2]`` of points ``P [..., 3]`` under ``T [..., 4, 4]`` (broadcast), float64 numpy.

    For the many small least-squares evaluations of the initialisation, where torch's per-call cost
    dominates: depths within 1e-9 of 0 are clamped to 1e-9, so every residual stays finite.
    """
    X = np.einsum("...ij,...j->...i", T[..., :3, :3], P) + T[..., :3, 3]
    z = np.where(np.abs(X[..., 2]) < 1e-9, 1e-9, X[..., 2])
    x = X[..., :2] / z[..., None]
    return x @ K[:2, :2].T + K[:2, 2]
