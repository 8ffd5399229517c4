"""Order-free alpha (``mode="alpha"``) on the CPU: numba kernels with a closed-form backward.

``alpha = 1 - prod_i (1 - alpha_i)`` does not depend on the order of the Gaussians, so this path
needs no depth sort and no tile lists: every Gaussian multiplies its ``(1 - alpha_i)`` into the
pixels it covers (rows of its box, and in each row only the span where its ``sigma`` can be below
the cut-off), and the backward is closed-form per pixel, ``d alpha / d alpha_i = T / (1 - alpha_i)``
with ``T = prod_j (1 - alpha_j)`` the final transmittance. Per-pixel rules: :mod:`surgcalib.render.rules`
(the same ``alpha_i``, cut-offs and ``ALPHA_MAX``), except that there is no transmittance stop: the
result equals ``mode="silhouette"`` with ``transmittance_min=0`` (the torch reference computes it
that way). ``T`` is floored at :data:`~surgcalib.render.rules.TRANSMITTANCE_FLOOR` (no denormals;
alpha is unchanged at float precision).

Work split: the forward runs one (item, band of rows) per parallel iteration and writes only its
band; the backward one Gaussian per iteration, writing only its own gradient rows (no atomics).
A pixel multiplies its factors in Gaussian index order whatever the thread count (deterministic).
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from torch import Tensor

from surgcalib.render.numba_kernels import _exp_coefs, _exp_neg, _jit
from surgcalib.render.projection import Projected
from surgcalib.render.rules import ALPHA_MAX, TRANSMITTANCE_FLOOR

BAND = 16
"""Rows per parallel work unit of the forward."""


def make_alpha_consts(dtype, alpha_min: float) -> np.ndarray:
    """Scalar constants in the data's dtype: 0.5, 1, 0, ALPHA_MAX, alpha_min, T floor."""
    return np.array([0.5, 1.0, 0.0, ALPHA_MAX, alpha_min, TRANSMITTANCE_FLOOR], dtype)


LANES = 16
"""Columns per vector window: each Gaussian row is covered by windows of this many pixels (the
images are padded by as much), a fixed trip count that compiles to a few SIMD instructions."""


@_jit(parallel=True)
def alpha_forward(means2d, conics, opac, log_thr, bbox, visible, consts, n_per_item, band, T):  # pragma: no cover
    """Final transmittance ``T [B, H, W + pad]`` (overwritten; columns from W on are padding) of
    ``G = B * N`` projected Gaussians: one (item, band of rows) per parallel iteration."""
    half, one, zero, amax, amin, floor = consts[0], consts[1], consts[2], consts[3], consts[4], consts[5]
    cf = _exp_coefs(one)
    n_items, height, width_p = T.shape
    n_bands = (height + band - 1) // band
    Tf = T.reshape(-1)  # flat, indexed unsigned: no negative-index wraparound, so the lanes vectorise
    for job in numba.prange(n_items * n_bands):
        b = job // n_bands
        r0 = (job % n_bands) * band
        r1 = min(r0 + band, height) - 1
        for y in range(r0, r1 + 1):
            for x in range(width_p):
                T[b, y, x] = one
        for n in range(n_per_item):
            g = b * n_per_item + n
            if not visible[g]:
                continue
            y0, y1 = max(bbox[g, 2], r0), min(bbox[g, 3], r1)
            if y0 > y1:
                continue
            u0, u1 = bbox[g, 0], bbox[g, 1]
            mx, my = means2d[g, 0], means2d[g, 1]
            ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
            o, thr = opac[g], log_thr[g]
            for y in range(y0, y1 + 1):
                dy = consts.dtype.type(y) - my
                qy = half * cc * dy * dy
                by = cb * dy
                for w0 in range(u0, u1 + 1, LANES):
                    dx0 = consts.dtype.type(w0) - mx
                    n_in = consts.dtype.type(u1 - w0)  # lanes 0 .. n_in are in the box
                    base = np.uint64((b * height + y) * width_p + w0)
                    for j in range(LANES):
                        fj = consts.dtype.type(j)
                        dx = dx0 + fj
                        sig = half * ca * dx * dx + by * dx + qy
                        al = min(amax, o * _exp_neg(sig, one, cf))
                        ok = (sig <= thr) & (sig >= zero) & (al >= amin) & (fj <= n_in)
                        p = base + np.uint64(j)
                        Tf[p] = max(Tf[p] * (one - al), floor) if ok else Tf[p]


@_jit(parallel=True)
def alpha_backward(means2d, conics, opac, log_thr, bbox, visible, consts, n_per_item, Q,
                   g_mean, g_conic, g_opac):  # pragma: no cover - compiled
    """Per-Gaussian gradients (``g_*``, overwritten) from ``Q [B, H, W + pad] = dL/dalpha * T``
    (zero in the padding): one Gaussian per parallel iteration."""
    half, one, zero, amax, amin = consts[0], consts[1], consts[2], consts[3], consts[4]
    cf = _exp_coefs(one)
    height, width_p = Q.shape[1], Q.shape[2]
    Qf = Q.reshape(-1)
    for g in numba.prange(means2d.shape[0]):
        acc = np.zeros((6, LANES), consts.dtype)  # per-lane sums: no horizontal reduction per window
        if visible[g]:
            b = g // n_per_item
            u0, u1 = bbox[g, 0], bbox[g, 1]
            mx, my = means2d[g, 0], means2d[g, 1]
            ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
            o, thr = opac[g], log_thr[g]
            for y in range(bbox[g, 2], bbox[g, 3] + 1):
                dy = consts.dtype.type(y) - my
                qy = half * cc * dy * dy
                by = cb * dy
                for w0 in range(u0, u1 + 1, LANES):
                    dx0 = consts.dtype.type(w0) - mx
                    n_in = consts.dtype.type(u1 - w0)
                    base = np.uint64((b * height + y) * width_p + w0)
                    for j in range(LANES):
                        fj = consts.dtype.type(j)
                        dx = dx0 + fj
                        sig = half * ca * dx * dx + by * dx + qy
                        G = _exp_neg(sig, one, cf)
                        raw = o * G
                        al = min(amax, raw)
                        ok = (sig <= thr) & (sig >= zero) & (al >= amin) & (raw < amax) & (fj <= n_in)
                        d_al = Qf[base + np.uint64(j)] / (one - al) if ok else zero
                        d_sig = -d_al * al
                        acc[0, j] -= d_sig * (ca * dx + cb * dy)
                        acc[1, j] -= d_sig * (cb * dx + cc * dy)
                        acc[2, j] += d_sig * half * dx * dx
                        acc[3, j] += d_sig * dx * dy
                        acc[4, j] += d_sig * half * dy * dy
                        acc[5, j] += d_al * G
        s_mx = zero
        s_my = zero
        s_a = zero
        s_b = zero
        s_c = zero
        s_o = zero
        for j in range(LANES):
            s_mx += acc[0, j]
            s_my += acc[1, j]
            s_a += acc[2, j]
            s_b += acc[3, j]
            s_c += acc[4, j]
            s_o += acc[5, j]
        g_mean[g, 0] = s_mx
        g_mean[g, 1] = s_my
        g_conic[g, 0] = s_a
        g_conic[g, 1] = s_b
        g_conic[g, 2] = s_c
        g_opac[g] = s_o


def _np(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().numpy())


class _AlphaRaster(torch.autograd.Function):
    """``(means2d [G,2], conics [G,3], opac [G]) -> alpha [B,H,W]`` (order-free)."""

    @staticmethod
    def forward(ctx, means2d, conics, opac, log_thr, bbox, visible, shape, alpha_min):  # noqa: D102
        B, H, W = shape
        m2, con, op = _np(means2d), _np(conics), _np(opac)
        dt = m2.dtype
        lt = np.ascontiguousarray(log_thr.numpy().astype(dt, copy=False))
        bb, vis = np.ascontiguousarray(bbox.numpy()), np.ascontiguousarray(visible.numpy())
        consts = make_alpha_consts(dt, alpha_min)
        T = np.empty((B, H, W + LANES), dt)
        alpha_forward(m2, con, op, lt, bb, vis, consts, m2.shape[0] // B, BAND, T)
        ctx.saved = (m2, con, op, lt, bb, vis, consts, T)
        return torch.from_numpy(1.0 - T[:, :, :W])

    @staticmethod
    def backward(ctx, g_alpha):  # noqa: D102
        m2, con, op, lt, bb, vis, consts, T = ctx.saved
        G, B = m2.shape[0], T.shape[0]
        W = T.shape[2] - LANES
        Q = np.zeros_like(T)
        np.multiply(g_alpha.detach().numpy(), T[:, :, :W], out=Q[:, :, :W])
        gm, gc, go = np.empty_like(m2), np.empty_like(con), np.empty_like(op)
        alpha_backward(m2, con, op, lt, bb, vis, consts, G // B, Q, gm, gc, go)
        return torch.from_numpy(gm), torch.from_numpy(gc), torch.from_numpy(go), None, None, None, None, None


def rasterize_alpha_numba(proj: Projected, opacities: Tensor, width: int, height: int, alpha_min: float) -> Tensor:
    """Order-free alpha ``[B, H, W]`` of projected Gaussians (differentiable w.r.t. means2d, conics, opacities)."""
    B, N = proj.depths.shape
    G = B * N
    return _AlphaRaster.apply(
        proj.means2d.reshape(G, 2), proj.conics.reshape(G, 3), opacities.reshape(G),
        proj.log_thresh.reshape(G), proj.bbox.reshape(G, 4), proj.visible.reshape(G), (B, height, width),
        float(alpha_min),
    )
