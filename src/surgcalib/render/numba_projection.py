"""EWA projection (3D camera-frame Gaussians -> 2D) in numba, with a hand-written backward.

The numba backend's replacement for the torch-autograd projection of
:mod:`surgcalib.render.projection` (which the torch reference keeps): the same formulas and rules
(:mod:`surgcalib.render.rules`), one Gaussian per parallel iteration, computed in float64 and
written back in the data's dtype. Gradients flow to means, quaternions (through their
normalisation) and scales; opacities only set the extent here (no gradient, as in the torch one).
Geometry: docs/conventions.md (OpenCV camera frame, quaternions x, y, z, w, integer pixel centres).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from torch import Tensor

from surgcalib.render.numba_kernels import _jit
from surgcalib.render.projection import Projected
from surgcalib.render.rules import EPS2D, FOV_MARGIN, SIGMA_MAX


@numba.njit(cache=True)
def _rotation(qx, qy, qz, qw):  # pragma: no cover - compiled
    """Unit quaternion (normalised here), its norm used and the rotation matrix entries (row major)."""
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    nc = max(n, 1e-12)
    x, y, z, w = qx / nc, qy / nc, qz / nc, qw / nc
    R = (
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    )
    return x, y, z, w, n, nc, R


@numba.njit(inline="always", cache=True)
def _affine_jacobian(g, means, cam, n_per_item, width, height, near, far):  # pragma: no cover - compiled
    """The per-Gaussian quantities the forward and the backward share: camera intrinsics, the mean,
    its depth culling (``zs`` = 1 when culled), normalised coordinates, the clamp bounds of the
    Jacobian's evaluation point (``FOV_MARGIN``, as gsplat) and the Jacobian entries."""
    b = g // n_per_item
    fx, fy, cx, cy = cam[b, 0], cam[b, 1], cam[b, 2], cam[b, 3]
    mx, my, mz = np.float64(means[g, 0]), np.float64(means[g, 1]), np.float64(means[g, 2])
    in_depth = (mz >= near) & (mz <= far)
    zs = mz if in_depth else 1.0
    xn, yn = mx / zs, my / zs
    hx, hy = 0.5 * width / fx, 0.5 * height / fy
    lo_x, hi_x = -(cx / fx + FOV_MARGIN * hx), (width - cx) / fx + FOV_MARGIN * hx
    lo_y, hi_y = -(cy / fy + FOV_MARGIN * hy), (height - cy) / fy + FOV_MARGIN * hy
    txn, tyn = min(max(xn, lo_x), hi_x), min(max(yn, lo_y), hi_y)
    j00, j02 = fx / zs, -fx * txn / zs
    j11, j12 = fy / zs, -fy * tyn / zs
    return (fx, fy, cx, cy, mx, my, in_depth, zs, xn, yn, lo_x, hi_x, lo_y, hi_y, txn, tyn,
            j00, j02, j11, j12)


@_jit(parallel=True)
def project_forward(
    means, quats, scales, opac, cam, n_per_item, width, height, near, far, alpha_min,
    means2d, conics, depths, log_thr, bbox, visible,
):  # pragma: no cover - compiled
    """Project ``G = B * N`` Gaussians; writes the ``[G, ...]`` outputs (see :class:`Projected`).

    Args:
        means: ``[G, 3]``; quats: ``[G, 4]`` (x, y, z, w); scales: ``[G, 3]``; opac: ``[G]``.
        cam: ``[B, 4]`` float64 (fx, fy, cx, cy) per item; n_per_item: N.
    """
    eps2d, smax = EPS2D, SIGMA_MAX
    for g in numba.prange(means.shape[0]):
        (fx, fy, cx, cy, _, _, in_depth, zs, xn, yn, _, _, _, _, _, _,
         j00, j02, j11, j12) = _affine_jacobian(g, means, cam, n_per_item, width, height, near, far)
        _, _, _, _, _, _, R = _rotation(np.float64(quats[g, 0]), np.float64(quats[g, 1]),
                                        np.float64(quats[g, 2]), np.float64(quats[g, 3]))
        ca, cb, cc = eps2d, 0.0, eps2d
        for k in range(3):
            s = np.float64(scales[g, k])
            m0 = (j00 * R[k] + j02 * R[6 + k]) * s
            m1 = (j11 * R[3 + k] + j12 * R[6 + k]) * s
            ca += m0 * m0
            cb += m0 * m1
            cc += m1 * m1
        det = ca * cc - cb * cb
        u, v = fx * xn + cx, fy * yn + cy
        means2d[g, 0], means2d[g, 1] = u, v
        conics[g, 0], conics[g, 1], conics[g, 2] = cc / det, -cb / det, ca / det
        depths[g] = zs
        if alpha_min > 0:
            lt = min(math.log(max(np.float64(opac[g]), 1e-30) / alpha_min), smax)
        else:
            lt = smax
        log_thr[g] = lt
        t = math.sqrt(2.0 * max(lt, 0.0))
        rx, ry = t * math.sqrt(ca), t * math.sqrt(cc)
        u0, u1 = math.ceil(u - rx), math.floor(u + rx)
        v0, v1 = math.ceil(v - ry), math.floor(v + ry)
        u0 = width if math.isnan(u0) else min(max(u0, -1.0), width)
        u1 = -1.0 if math.isnan(u1) else min(max(u1, -1.0), width)
        v0 = height if math.isnan(v0) else min(max(v0, -1.0), height)
        v1 = -1.0 if math.isnan(v1) else min(max(v1, -1.0), height)
        visible[g] = (
            in_depth & (lt >= 0) & (det > 0) & (u0 <= width - 1) & (u1 >= 0) & (v0 <= height - 1) & (v1 >= 0)
            & (u0 <= u1) & (v0 <= v1)
        )
        bbox[g, 0] = np.int64(min(max(u0, 0.0), width - 1))
        bbox[g, 1] = np.int64(min(max(u1, 0.0), width - 1))
        bbox[g, 2] = np.int64(min(max(v0, 0.0), height - 1))
        bbox[g, 3] = np.int64(min(max(v1, 0.0), height - 1))


@numba.njit(inline="always", cache=True)
def _quat_backward(gR0, gR1, gR2, gR3, gR4, gR5, gR6, gR7, gR8, x, y, z, w, qn, qnc):  # pragma: no cover - compiled
    """Chain rule of :func:`_rotation`: gradients of the rotation's entries (row-major) -> the normalised
    quaternion ``(x, y, z, w)`` -> the raw quaternion of norm ``qn`` (``qnc``: the clamped norm of a
    near-zero one)."""
    dx = 2.0 * (gR1 * y + gR2 * z + gR3 * y - 2.0 * gR4 * x - gR5 * w + gR6 * z + gR7 * w - 2.0 * gR8 * x)
    dy = 2.0 * (-2.0 * gR0 * y + gR1 * x + gR2 * w + gR3 * x + gR5 * z - gR6 * w + gR7 * z - 2.0 * gR8 * y)
    dz = 2.0 * (-2.0 * gR0 * z - gR1 * w + gR2 * x + gR3 * w - 2.0 * gR4 * z + gR5 * y + gR6 * x + gR7 * y)
    dw = 2.0 * (-gR1 * z + gR2 * y + gR3 * z - gR5 * x - gR6 * y + gR7 * x)
    if qn > 1e-12:
        dot = dx * x + dy * y + dz * z + dw * w
        return (dx - x * dot) / qn, (dy - y * dot) / qn, (dz - z * dot) / qn, (dw - w * dot) / qn
    return dx / qnc, dy / qnc, dz / qnc, dw / qnc


@_jit(parallel=True)
def project_backward(
    means, quats, scales, cam, n_per_item, width, height, near, far,
    g_means2d, g_conics, g_depths, g_means, g_quats, g_scales,
):  # pragma: no cover - compiled
    """Chain rule of :func:`project_forward` from the gradients of (means2d, conics, depths).

    Matches torch autograd of :func:`surgcalib.render.projection.project_gaussians`: culled depths
    pass no gradient to z, the clamped Jacobian none to the clamped coordinate.
    """
    eps2d = EPS2D
    for g in numba.prange(means.shape[0]):
        (fx, fy, _, _, mx, my, in_depth, zs, xn, yn, lo_x, hi_x, lo_y, hi_y, txn, tyn,
         j00, j02, j11, j12) = _affine_jacobian(g, means, cam, n_per_item, width, height, near, far)
        qx, qy, qz, qw, qn, qnc, R = _rotation(np.float64(quats[g, 0]), np.float64(quats[g, 1]),
                                               np.float64(quats[g, 2]), np.float64(quats[g, 3]))
        s0, s1, s2 = np.float64(scales[g, 0]), np.float64(scales[g, 1]), np.float64(scales[g, 2])
        # M = J R S (2 x 3), scalars only: no per-Gaussian heap arrays
        M00, M01, M02 = (j00 * R[0] + j02 * R[6]) * s0, (j00 * R[1] + j02 * R[7]) * s1, (j00 * R[2] + j02 * R[8]) * s2
        M10, M11, M12 = (j11 * R[3] + j12 * R[6]) * s0, (j11 * R[4] + j12 * R[7]) * s1, (j11 * R[5] + j12 * R[8]) * s2
        ca = eps2d + M00 * M00 + M01 * M01 + M02 * M02
        cb = M00 * M10 + M01 * M11 + M02 * M12
        cc = eps2d + M10 * M10 + M11 * M11 + M12 * M12
        det = ca * cc - cb * cb
        d2 = det * det
        gA, gB, gC = np.float64(g_conics[g, 0]), np.float64(g_conics[g, 1]), np.float64(g_conics[g, 2])
        # conic (A, B, C) = (cc, -cb, ca) / det
        g_ca = gA * (-cc * cc / d2) + gB * (cb * cc / d2) + gC * (1.0 / det - ca * cc / d2)
        g_cc = gA * (1.0 / det - cc * ca / d2) + gB * (cb * ca / d2) + gC * (-ca * ca / d2)
        g_cb = gA * (2.0 * cb * cc / d2) + gB * (-1.0 / det - 2.0 * cb * cb / d2) + gC * (2.0 * cb * ca / d2)
        # M0k = (j00 R0k + j02 R2k) s_k ; M1k = (j11 R1k + j12 R2k) s_k
        gm00, gm10 = 2.0 * g_ca * M00 + g_cb * M10, 2.0 * g_cc * M10 + g_cb * M00
        gm01, gm11 = 2.0 * g_ca * M01 + g_cb * M11, 2.0 * g_cc * M11 + g_cb * M01
        gm02, gm12 = 2.0 * g_ca * M02 + g_cb * M12, 2.0 * g_cc * M12 + g_cb * M02
        g00 = (gm00 * R[0] * s0 + gm01 * R[1] * s1 + gm02 * R[2] * s2)
        g02 = (gm00 * R[6] * s0 + gm01 * R[7] * s1 + gm02 * R[8] * s2)
        g11 = (gm10 * R[3] * s0 + gm11 * R[4] * s1 + gm12 * R[5] * s2)
        g12 = (gm10 * R[6] * s0 + gm11 * R[7] * s1 + gm12 * R[8] * s2)
        gR0, gR1, gR2 = gm00 * j00 * s0, gm01 * j00 * s1, gm02 * j00 * s2
        gR3, gR4, gR5 = gm10 * j11 * s0, gm11 * j11 * s1, gm12 * j11 * s2
        gR6 = (gm00 * j02 + gm10 * j12) * s0
        gR7 = (gm01 * j02 + gm11 * j12) * s1
        gR8 = (gm02 * j02 + gm12 * j12) * s2
        g_scales[g, 0] = gm00 * (j00 * R[0] + j02 * R[6]) + gm10 * (j11 * R[3] + j12 * R[6])
        g_scales[g, 1] = gm01 * (j00 * R[1] + j02 * R[7]) + gm11 * (j11 * R[4] + j12 * R[7])
        g_scales[g, 2] = gm02 * (j00 * R[2] + j02 * R[8]) + gm12 * (j11 * R[5] + j12 * R[8])
        # J entries -> zs, txn, tyn
        g_zs = (-g00 * fx + g02 * fx * txn - g11 * fy + g12 * fy * tyn) / (zs * zs)
        g_xn = g_means2d[g, 0] * fx + ((-g02 * fx / zs) if (xn > lo_x) & (xn < hi_x) else 0.0)
        g_yn = g_means2d[g, 1] * fy + ((-g12 * fy / zs) if (yn > lo_y) & (yn < hi_y) else 0.0)
        g_zs += g_depths[g] - (g_xn * mx + g_yn * my) / (zs * zs)
        g_means[g, 0] = g_xn / zs
        g_means[g, 1] = g_yn / zs
        g_means[g, 2] = g_zs if in_depth else 0.0
        g_quats[g, 0], g_quats[g, 1], g_quats[g, 2], g_quats[g, 3] = _quat_backward(
            gR0, gR1, gR2, gR3, gR4, gR5, gR6, gR7, gR8, qx, qy, qz, qw, qn, qnc)


def _np(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().numpy())


class _Project(torch.autograd.Function):
    """``(means [G,3], quats [G,4], scales [G,3], ...) -> (means2d, conics, depths, log_thr, bbox, visible)``.

    Only the first three carry gradients (back to means, quats, scales)."""

    @staticmethod
    def forward(ctx, means, quats, scales, opac, cam, n_per_item, width, height, near, far, alpha_min):
        G = means.shape[0]
        m, q, s = _np(means), _np(quats), _np(scales)
        dt = m.dtype
        means2d, conics = np.empty((G, 2), dt), np.empty((G, 3), dt)
        depths, log_thr = np.empty(G, dt), np.empty(G, dt)
        bbox, visible = np.empty((G, 4), np.int64), np.empty(G, np.bool_)
        project_forward(m, q, s, _np(opac), cam, n_per_item, width, height, near, far, alpha_min,
                        means2d, conics, depths, log_thr, bbox, visible)
        ctx.saved = (m, q, s, cam, n_per_item, width, height, near, far)
        extent = (torch.from_numpy(log_thr), torch.from_numpy(bbox), torch.from_numpy(visible))
        ctx.mark_non_differentiable(*extent)
        return (torch.from_numpy(means2d), torch.from_numpy(conics), torch.from_numpy(depths)) + extent

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_depths, *_):
        m, q, s, cam, n_per_item, width, height, near, far = ctx.saved
        dt = m.dtype
        gm, gq, gs = np.empty_like(m), np.empty_like(q), np.empty_like(s)
        G = m.shape[0]
        zeros = np.zeros
        g2 = zeros((G, 2), dt) if g_means2d is None else _np(g_means2d).astype(dt, copy=False)
        gc = zeros((G, 3), dt) if g_conics is None else _np(g_conics).astype(dt, copy=False)
        gz = zeros(G, dt) if g_depths is None else _np(g_depths).astype(dt, copy=False)
        project_backward(m, q, s, cam, n_per_item, width, height, near, far, g2, gc, gz, gm, gq, gs)
        return (torch.from_numpy(gm), torch.from_numpy(gq), torch.from_numpy(gs)) + (None,) * 8


def project_gaussians_numba(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, K: Tensor, width: int,
                            height: int, near: float, far: float, alpha_min: float) -> Projected:
    """:func:`surgcalib.render.projection.project_gaussians` computed by the numba kernels.

    Same arguments and result; differentiable (hand-written backward) w.r.t. means, quats, scales.
    """
    B, N = means.shape[:2]
    G = B * N
    Kd = K.detach().to(torch.float64)
    cam = np.ascontiguousarray(torch.stack([Kd[:, 0, 0], Kd[:, 1, 1], Kd[:, 0, 2], Kd[:, 1, 2]], 1).numpy())
    m2, con, dep, log_thr, bbox, visible = _Project.apply(
        means.reshape(G, 3), quats.reshape(G, 4), scales.reshape(G, 3), opacities.reshape(G), cam, N,
        int(width), int(height), float(near), float(far), float(alpha_min),
    )
    return Projected(
        m2.reshape(B, N, 2), con.reshape(B, N, 3), dep.reshape(B, N), log_thr.reshape(B, N),
        bbox.reshape(B, N, 4), visible.reshape(B, N),
    )
