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

from surgcalib.render.numba_kernels import _FASTMATH, _jit
from surgcalib.render.numba_math import exp_neg
from surgcalib.render.projection import Projected
from surgcalib.render.rules import ALPHA_MAX, TRANSMITTANCE_FLOOR

BAND = 16
"""Rows per parallel work unit of the forward."""


def make_alpha_consts(dtype, alpha_min: float) -> np.ndarray:
    """Scalar constants in the data's dtype: 0.5, 1, 0, ALPHA_MAX, alpha_min, T floor."""
    return np.array([0.5, 1.0, 0.0, ALPHA_MAX, alpha_min, TRANSMITTANCE_FLOOR], dtype)


LANES = 16
"""Columns per vector window: each Gaussian row is covered by windows of this many pixels, or by one
of half as many when its box is that narrow (the images are padded by as much); fixed trip counts
that compile to one or two SIMD vectors."""


def _leaf(fn):
    """A serial kernel piece called from a parallel loop, compiled on its own (``inline="never"``)."""
    return numba.njit(inline="never", fastmath=_FASTMATH, cache=True, error_model="numpy")(fn)


@_jit(parallel=False)
def bin_bands(bbox, visible, n_per_item, n_items, n_bands, band):  # pragma: no cover - compiled
    """Per (item, band of rows) lists of the visible Gaussians whose box meets the band, each in
    Gaussian index order: ``(starts [n_items * n_bands + 1], ids [M])``."""
    starts = np.zeros(n_items * n_bands + 1, np.int64)
    for g in range(bbox.shape[0]):
        if visible[g]:
            base = (g // n_per_item) * n_bands
            for k in range(bbox[g, 2] // band, bbox[g, 3] // band + 1):
                starts[base + k + 1] += 1
    for k in range(n_items * n_bands):
        starts[k + 1] += starts[k]
    fill = starts[:-1].copy()
    ids = np.empty(starts[-1], np.int64)
    for g in range(bbox.shape[0]):
        if visible[g]:
            base = (g // n_per_item) * n_bands
            for k in range(bbox[g, 2] // band, bbox[g, 3] // band + 1):
                ids[fill[base + k]] = g
                fill[base + k] += 1
    return starts, ids


@numba.njit(inline="always", fastmath=_FASTMATH, cache=True, error_model="numpy")
def _fwd_window(nl, w0, u1, b, y, height, width_p, mx, ca, by, qy, o, thr, consts, Tf):  # pragma: no cover
    """``T *= 1 - alpha_i`` over the ``nl`` pixels from column ``w0`` of row ``y`` (those up to ``u1``
    and passing the cut-offs); ``nl`` is a constant at each call, so the loop compiles to fixed SIMD."""
    half, one, zero, amax, amin, floor = consts[0], consts[1], consts[2], consts[3], consts[4], consts[5]
    dx0 = consts.dtype.type(w0) - mx
    n_in = consts.dtype.type(u1 - w0)  # lanes 0 .. n_in are in the box
    base = np.uint64((b * height + y) * width_p + w0)
    for j in range(nl):
        fj = consts.dtype.type(j)
        dx = dx0 + fj
        sig = half * ca * dx * dx + by * dx + qy
        al = min(amax, o * exp_neg(sig))
        ok = (sig <= thr) & (sig >= zero) & (al >= amin) & (fj <= n_in)
        p = base + np.uint64(j)
        # unconditional store (a masked one stalls the next Gaussian's load of it)
        Tf[p] = max(Tf[p] * (one - al if ok else one), floor)


@_leaf
def _fwd_band(job, means2d, conics, opac, log_thr, bbox, starts, ids, consts, band, T, Tf):  # pragma: no cover
    """One (item, band of rows) of :func:`alpha_forward` (compiled on its own: inside the parallel
    loop's body LLVM vectorises the pixel loop ~2x worse, measured)."""
    half, one = consts[0], consts[1]
    n_items, height, width_p = T.shape
    n_bands = (height + band - 1) // band
    b = job // n_bands
    r0 = (job % n_bands) * band
    r1 = min(r0 + band, height) - 1
    for y in range(r0, r1 + 1):
        for x in range(width_p):
            T[b, y, x] = one
    for k in range(starts[job], starts[job + 1]):
        g = ids[k]
        y0, y1 = max(bbox[g, 2], r0), min(bbox[g, 3], r1)
        u0, u1 = bbox[g, 0], bbox[g, 1]
        mx, my = means2d[g, 0], means2d[g, 1]
        ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
        o, thr = opac[g], log_thr[g]
        for y in range(y0, y1 + 1):
            dy = consts.dtype.type(y) - my
            qy = half * cc * dy * dy
            by = cb * dy
            if u1 - u0 < LANES // 2:  # a narrow box: one half-width window (fewer lanes)
                _fwd_window(LANES // 2, u0, u1, b, y, height, width_p, mx, ca, by, qy, o, thr, consts, Tf)
            else:
                for w0 in range(u0, u1 + 1, LANES):
                    _fwd_window(LANES, w0, u1, b, y, height, width_p, mx, ca, by, qy, o, thr, consts, Tf)


@_jit(parallel=True)
def alpha_forward(means2d, conics, opac, log_thr, bbox, starts, ids, consts, band, T):  # pragma: no cover
    """Final transmittance ``T [B, H, W + pad]`` (overwritten; columns from W on are padding) of
    projected Gaussians binned by :func:`bin_bands`: one (item, band of rows) per parallel iteration."""
    n_items, height = T.shape[0], T.shape[1]
    n_bands = (height + band - 1) // band
    Tf = T.reshape(-1)  # flat, indexed unsigned: no negative-index wraparound, so the lanes vectorise
    for job in numba.prange(n_items * n_bands):
        _fwd_band(job, means2d, conics, opac, log_thr, bbox, starts, ids, consts, band, T, Tf)


@numba.njit(inline="always", fastmath=_FASTMATH, cache=True, error_model="numpy")
def _bwd_window(nl, w0, u1, b, y, height, width_p, mx, ca, by, qy, o, thr, consts, Qf):  # pragma: no cover
    """Sums over one window (see :func:`_fwd_window`): ``d_sigma``, ``d_sigma dx``, ``d_sigma dx^2``,
    ``d_alpha G``."""
    half, one, zero, amax, amin = consts[0], consts[1], consts[2], consts[3], consts[4]
    dx0 = consts.dtype.type(w0) - mx
    n_in = consts.dtype.type(u1 - w0)
    base = np.uint64((b * height + y) * width_p + w0)
    r0 = zero
    r1 = zero
    r2 = zero
    r3 = zero
    for j in range(nl):
        fj = consts.dtype.type(j)
        dx = dx0 + fj
        sig = half * ca * dx * dx + by * dx + qy
        G = exp_neg(sig)
        raw = o * G
        al = min(amax, raw)
        ok = (sig <= thr) & (sig >= zero) & (al >= amin) & (raw < amax) & (fj <= n_in)
        d_al = Qf[base + np.uint64(j)] / (one - al) if ok else zero
        d_sig = -d_al * al
        r0 += d_sig
        r1 += d_sig * dx
        r2 += d_sig * dx * dx
        r3 += d_al * G
    return r0, r1, r2, r3


@_leaf
def _bwd_gauss(g, b, means2d, conics, opac, log_thr, bbox, consts, Qf, height, width_p):  # pragma: no cover
    """Gaussian g's gradient sums (mean x, y, conic a, b, c, opacity) over its box.

    Deliberate kernel variant of :func:`surgcalib.render.numba_kernels._bwd_gauss` for the order-free alpha
    mode: per Gaussian over its box in row windows (no tiles, no transmittance order), same gradient sums.

    Per row (``dy`` fixed) only ``sum d_sigma``, ``sum d_sigma dx``, ``sum d_sigma dx^2`` and
    ``sum d_alpha G`` run over the pixels; the row's terms follow from them (measured ~1.7x faster
    than six per-pixel sums).
    """
    half, zero = consts[0], consts[2]
    u0, u1 = bbox[g, 0], bbox[g, 1]
    mx, my = means2d[g, 0], means2d[g, 1]
    ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
    o, thr = opac[g], log_thr[g]
    s_mx = zero
    s_my = zero
    s_a = zero
    s_b = zero
    s_c = zero
    s_o = zero
    for y in range(bbox[g, 2], bbox[g, 3] + 1):
        dy = consts.dtype.type(y) - my
        qy = half * cc * dy * dy
        by = cb * dy
        r0 = zero
        r1 = zero
        r2 = zero
        r3 = zero
        if u1 - u0 < LANES // 2:  # a narrow box: one half-width window
            r0, r1, r2, r3 = _bwd_window(LANES // 2, u0, u1, b, y, height, width_p, mx, ca, by, qy, o, thr, consts, Qf)
        else:
            for w0 in range(u0, u1 + 1, LANES):
                q = _bwd_window(LANES, w0, u1, b, y, height, width_p, mx, ca, by, qy, o, thr, consts, Qf)
                r0 += q[0]
                r1 += q[1]
                r2 += q[2]
                r3 += q[3]
        # sigma = 0.5 (a dx^2 + c dy^2) + b dx dy; d sigma / d mean = -(a dx + b dy, b dx + c dy)
        s_mx -= ca * r1 + cb * dy * r0
        s_my -= cb * r1 + cc * dy * r0
        s_a += half * r2
        s_b += dy * r1
        s_c += half * dy * dy * r0
        s_o += r3
    return s_mx, s_my, s_a, s_b, s_c, s_o


@_jit(parallel=True)
def alpha_backward(means2d, conics, opac, log_thr, bbox, visible, consts, n_per_item, Q,
                   g_mean, g_conic, g_opac):  # pragma: no cover - compiled
    """Per-Gaussian gradients (``g_*``, overwritten) from ``Q [B, H, W + pad] = dL/dalpha * T``
    (zero in the padding): chunks of Gaussians in parallel, each writing its own rows."""
    zero = consts[2]
    height, width_p = Q.shape[1], Q.shape[2]
    Qf = Q.reshape(-1)
    G = means2d.shape[0]
    n_chunks = min(G, 64)
    for c in numba.prange(n_chunks):
        for g in range((c * G) // n_chunks, ((c + 1) * G) // n_chunks):
            r = (zero, zero, zero, zero, zero, zero)
            if visible[g]:
                r = _bwd_gauss(g, g // n_per_item, means2d, conics, opac, log_thr, bbox, consts, Qf, height, width_p)
            g_mean[g, 0] = r[0]
            g_mean[g, 1] = r[1]
            g_conic[g, 0] = r[2]
            g_conic[g, 1] = r[3]
            g_conic[g, 2] = r[4]
            g_opac[g] = r[5]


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
        n_bands = -(-H // BAND)
        starts, ids = bin_bands(bb, vis, m2.shape[0] // B, B, n_bands, BAND)
        alpha_forward(m2, con, op, lt, bb, starts, ids, consts, BAND, T)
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
