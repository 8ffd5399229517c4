"""numba kernels of the CPU backend: tile binning, forward compositing and its hand-written backward.

Imported lazily (only when the numba backend runs). The kernels work on flattened Gaussians
(``G = B * N``, id ``b * N + n``) and images ``[B, H, W, ...]``; tile ``t`` of item ``b`` is
``b * n_tiles + ty * n_tiles_x + tx``. Per-pixel rules: :mod:`surgcalib.render.rules`.

Backward (per pixel, front to back, no division by transmittances): with ``w_i = alpha_i T_i``,
``v_i`` the upstream gradient dotted with Gaussian i's features (colour, depth, 1 for alpha, its
label's one-hot) and ``V = sum_i w_i v_i`` (read from the forward outputs),
``dL/dalpha_i = T_i v_i - (V - sum_{j<=i} w_j v_j) / (1 - alpha_i)``.
"""

from __future__ import annotations

import os
import warnings

import numba
import numpy as np

from surgcalib.render.numba_math import exp_neg
from surgcalib.render.rules import ALPHA_MAX

if "NUMBA_THREADING_LAYER" not in os.environ:
    # numba's default picks OpenMP, whose threads spin while waiting: on the shared 2-core machine the
    # alpha-mode step took 56-58 CPU-ms (140-148 ms wall) with it against 20-23 CPU-ms (51-59 ms wall)
    # with workqueue (2026-12-13, load ~14). Only applies if no numba parallel pool started yet;
    # NUMBA_THREADING_LAYER overrides it.
    numba.config.THREADING_LAYER = "workqueue"

_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}  # reassoc: vectorised sums; IEEE nan/inf kept


def _jit(parallel: bool):
    """``numba.njit`` with an on-disk cache; compiles uncached (with a warning) if none is writable.

    numba caches next to this file, or in the user cache dir when the package folder is read-only
    (or in ``NUMBA_CACHE_DIR`` when set).
    """

    def wrap(fn):
        try:
            return numba.njit(parallel=parallel, cache=True, fastmath=_FASTMATH, error_model="numpy")(fn)
        except RuntimeError as err:  # no writable cache locator
            warnings.warn(f"numba cache unavailable ({err}); compiling {fn.__name__} on every start")
            return numba.njit(parallel=parallel, cache=False, fastmath=_FASTMATH, error_model="numpy")(fn)

    return wrap


@numba.njit(cache=True)
def _touches(means2d, conics, log_thr, g, x0, x1, y0, y1):  # pragma: no cover - compiled
    """Whether Gaussian g's ``sigma <= log_thr`` ellipse meets the pixel-centre rectangle
    ``[x0, x1] x [y0, y1]``: the minimum of ``sigma`` over the rectangle (at its inside, else on one of
    its edges, each a 1D quadratic) against the threshold, with a margin for float32 rounding."""
    mx, my = np.float64(means2d[g, 0]), np.float64(means2d[g, 1])
    a, b, c = np.float64(conics[g, 0]), np.float64(conics[g, 1]), np.float64(conics[g, 2])
    X0, X1, Y0, Y1 = x0 - mx, x1 - mx, y0 - my, y1 - my
    if X0 <= 0.0 <= X1 and Y0 <= 0.0 <= Y1:
        return True
    best = np.inf
    for Y in (Y0, Y1):
        dx = min(max(-b * Y / a, X0), X1)
        best = min(best, 0.5 * (a * dx * dx + c * Y * Y) + b * dx * Y)
    for X in (X0, X1):
        dy = min(max(-b * X / c, Y0), Y1)
        best = min(best, 0.5 * (a * X * X + c * dy * dy) + b * X * dy)
    thr = np.float64(log_thr[g])
    return best <= thr + 1e-2 + 1e-4 * thr


@_jit(parallel=False)
def bin_gaussians(order, bbox, means2d, conics, log_thr, n_per_item, tile, ntx, nty, n_items):  # pragma: no cover
    """Per-tile lists of Gaussians, each in the order given (depth order).

    A Gaussian goes to the tiles of its box that its ``sigma <= log_thr`` ellipse touches (the other
    tiles would skip every pixel).

    Args:
        order: ``[V]`` int64 flat Gaussian ids, visible only, sorted by (item, depth).
        bbox: ``[G, 4]`` int64 inclusive pixel box (u0, u1, v0, v1), clipped to the frame.
        means2d, conics, log_thr: ``[G, 2]``, ``[G, 3]``, ``[G]`` the projected Gaussians.
        n_per_item: N; tile, ntx, nty: tile side and counts; n_items: B.

    Returns:
        ``(starts [B * ntx * nty + 1], ids [M])``: tile t's Gaussians are ``ids[starts[t]:starts[t+1]]``.
    """
    n_tiles = ntx * nty
    starts = np.zeros(n_items * n_tiles + 1, np.int64)
    n_hits = 0
    for i in range(order.shape[0]):
        g = order[i]
        for ty in range(bbox[g, 2] // tile, bbox[g, 3] // tile + 1):
            for tx in range(bbox[g, 0] // tile, bbox[g, 1] // tile + 1):
                n_hits += 1
    hit_t = np.empty(n_hits, np.int64)
    hit_g = np.empty(n_hits, np.int64)
    m = 0
    for i in range(order.shape[0]):
        g = order[i]
        base = (g // n_per_item) * n_tiles
        for ty in range(bbox[g, 2] // tile, bbox[g, 3] // tile + 1):
            y0, y1 = max(ty * tile, bbox[g, 2]), min(ty * tile + tile - 1, bbox[g, 3])
            for tx in range(bbox[g, 0] // tile, bbox[g, 1] // tile + 1):
                x0, x1 = max(tx * tile, bbox[g, 0]), min(tx * tile + tile - 1, bbox[g, 1])
                if _touches(means2d, conics, log_thr, g, x0, x1, y0, y1):
                    t = base + ty * ntx + tx
                    hit_t[m] = t
                    hit_g[m] = g
                    starts[t + 1] += 1
                    m += 1
    for t in range(n_items * n_tiles):
        starts[t + 1] += starts[t]
    fill = starts[:-1].copy()
    ids = np.empty(m, np.int64)
    for j in range(m):  # in the given (depth) order: stable counting sort by tile
        t = hit_t[j]
        ids[fill[t]] = hit_g[j]
        fill[t] += 1
    return starts, ids


def make_consts(dtype, alpha_min: float, t_min: float) -> np.ndarray:
    """The kernels' scalar constants in the data's dtype (a float64 literal would promote float32
    maths and stop the pixel loops from vectorising): 0.5, 1, 0, ALPHA_MAX, alpha_min, t_min."""
    return np.array([0.5, 1.0, 0.0, ALPHA_MAX, alpha_min, t_min], dtype)


def _leaf(inline: str):
    """A small per-Gaussian pixel loop. Measured: the forward ones vectorise only when compiled on
    their own (``"never"``), the backward ones run faster inlined into the tile loop (``"always"``)."""

    def wrap(fn):
        return numba.njit(inline=inline, fastmath=_FASTMATH, cache=True, error_model="numpy")(fn)

    return wrap


@_leaf("never")
def _fwd_gauss(p0, p1, xs, ys, T, W, A, active, last, mx, my, ca, cb, cc, o, thr, k1, consts):  # pragma: no cover
    """Composite one Gaussian over a tile's pixels; returns how many pixels stopped.

    Deliberate kernel variant: the any-channel path (colours added by :func:`_axpy` after it); the 3-colour
    path is :func:`_fwd_gauss_rgb`, because numba vectorises a pixel loop only over scalar accumulators."""
    half, one, zero, amax, amin, tmin = consts[0], consts[1], consts[2], consts[3], consts[4], consts[5]
    n_stop = zero
    for i in range(p0, p1):
        p = np.uint64(i)  # unsigned: no negative-index wraparound, so the loop vectorises
        dx = xs[p] - mx
        dy = ys[p] - my
        sig = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
        al = min(amax, o * exp_neg(sig))
        ok = (active[p] > zero) & (sig <= thr) & (sig >= zero) & (al >= amin)
        nT = T[p] * (one - al)
        use = ok & (nT > tmin)
        stop = ok & (nT <= tmin)
        w = al * T[p] if use else zero
        W[p] = w
        A[p] += w
        T[p] = nT if use else T[p]
        last[p] = k1 if use else last[p]
        active[p] = zero if stop else active[p]
        n_stop += one if stop else zero
    return n_stop


@_leaf("never")
def _fwd_gauss_rgb(p0, p1, xs, ys, T, W, A, D, C0, C1, C2, L, lab, active, last, mx, my, ca, cb, cc, o, thr, k1, z, c0, c1,
                   c2, lw, consts):  # pragma: no cover - compiled
    """:func:`_fwd_gauss` fused with the depth, 3 colour and label row ``lab`` of ``L`` (weight ``lw``)
    accumulations.

    Deliberate kernel variant of :func:`_fwd_gauss`: one scalar accumulator per channel in one pixel loop
    (numba vectorises only that form), for the RGB renders the calibration runs."""
    half, one, zero, amax, amin, tmin = consts[0], consts[1], consts[2], consts[3], consts[4], consts[5]
    n_stop = zero
    for i in range(p0, p1):
        p = np.uint64(i)  # unsigned: no negative-index wraparound, so the loop vectorises
        dx = xs[p] - mx
        dy = ys[p] - my
        sig = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
        al = min(amax, o * exp_neg(sig))
        ok = (active[p] > zero) & (sig <= thr) & (sig >= zero) & (al >= amin)
        nT = T[p] * (one - al)
        use = ok & (nT > tmin)
        stop = ok & (nT <= tmin)
        w = al * T[p] if use else zero
        A[p] += w
        D[p] += w * z
        C0[p] += w * c0
        C1[p] += w * c1
        C2[p] += w * c2
        L[lab, p] += w * lw
        T[p] = nT if use else T[p]
        last[p] = k1 if use else last[p]
        active[p] = zero if stop else active[p]
        n_stop += one if stop else zero
    return n_stop


@_leaf("always")
def _bwd_gauss_rgb(p0, p1, xs, ys, T, acc, V, gA, gD, gC0, gC1, gC2, gLr, last, mx, my, ca, cb, cc, o, thr, k32, z, c0,
                   c1, c2, consts):  # pragma: no cover - compiled
    """:func:`_bwd_gauss` for 3 colour channels, depth and a label row, fused in one pixel loop.

    Deliberate kernel variant of :func:`_bwd_gauss`: scalar per-channel sums in the one loop (numba
    vectorises only that form) instead of its per-pixel ``vc`` array and :func:`_dot` per channel.

    Returns the sums (mean x, y, conic a, b, c, opacity, depth, colour r, g, b).
    """
    half, one, zero, amax, amin = consts[0], consts[1], consts[2], consts[3], consts[4]
    s_mx = zero
    s_my = zero
    s_a = zero
    s_b = zero
    s_c = zero
    s_o = zero
    s_z = zero
    s_r = zero
    s_g = zero
    s_bl = zero
    for i in range(p0, p1):
        p = np.uint64(i)  # unsigned: no negative-index wraparound, so the loop vectorises
        dx = xs[p] - mx
        dy = ys[p] - my
        sig = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
        G = exp_neg(sig)
        raw = o * G
        al = min(amax, raw)
        ok = (k32 < last[p]) & (sig <= thr) & (sig >= zero) & (al >= amin)
        w = al * T[p] if ok else zero
        v = gA[p] + gD[p] * z + gLr[p] + gC0[p] * c0 + gC1[p] * c1 + gC2[p] * c2
        acc[p] += w * v
        d_al = T[p] * v - (V[p] - acc[p]) / (one - al)
        d_al = d_al if ok & (raw < amax) else zero
        s_o += d_al * G
        d_sig = -d_al * al
        s_a += d_sig * half * dx * dx
        s_b += d_sig * dx * dy
        s_c += d_sig * half * dy * dy
        s_mx -= d_sig * (ca * dx + cb * dy)
        s_my -= d_sig * (cb * dx + cc * dy)
        s_z += gD[p] * w
        s_r += gC0[p] * w
        s_g += gC1[p] * w
        s_bl += gC2[p] * w
        T[p] = T[p] * (one - al) if ok else T[p]
    return s_mx, s_my, s_a, s_b, s_c, s_o, s_z, s_r, s_g, s_bl


@_leaf("never")
def _axpy(p0, p1, Y, X, a):  # pragma: no cover - compiled
    """``Y[p0:p1] += a X[p0:p1]``."""
    for i in range(p0, p1):
        p = np.uint64(i)
        Y[p] += a * X[p]


@_leaf("always")
def _dot(p0, p1, X, Y, zero):  # pragma: no cover - compiled
    """``sum X[p0:p1] Y[p0:p1]``."""
    acc = zero
    for i in range(p0, p1):
        p = np.uint64(i)
        acc += X[p] * Y[p]
    return acc


@_leaf("always")
def _bwd_init(vc, gA, gD, z, gL):  # pragma: no cover - compiled
    """``vc = gA + gD z + gL``: the pixels' upstream gradient dotted with the Gaussian's features."""
    for p in range(vc.shape[0]):
        vc[p] = gA[p] + gD[p] * z + gL[p]


@_leaf("always")
def _bwd_gauss(p0, p1, xs, ys, T, W, acc, vc, V, gD, last, mx, my, ca, cb, cc, o, thr, k32, consts):  # pragma: no cover
    """One Gaussian's gradient summed over a tile's pixels: (mean x, y, conic a, b, c, opacity, depth).

    Deliberate kernel variant: the any-channel path (``vc`` prepared by :func:`_bwd_init` and :func:`_axpy`,
    colour gradients by :func:`_dot` from ``W``); the 3-colour path is the fused :func:`_bwd_gauss_rgb`."""
    half, one, zero, amax, amin = consts[0], consts[1], consts[2], consts[3], consts[4]
    s_mx = zero
    s_my = zero
    s_a = zero
    s_b = zero
    s_c = zero
    s_o = zero
    s_z = zero
    for i in range(p0, p1):
        p = np.uint64(i)  # unsigned: no negative-index wraparound, so the loop vectorises
        dx = xs[p] - mx
        dy = ys[p] - my
        sig = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
        G = exp_neg(sig)
        raw = o * G
        al = min(amax, raw)
        ok = (k32 < last[p]) & (sig <= thr) & (sig >= zero) & (al >= amin)
        w = al * T[p] if ok else zero
        W[p] = w
        acc[p] += w * vc[p]
        d_al = T[p] * vc[p] - (V[p] - acc[p]) / (one - al)
        d_al = d_al if ok & (raw < amax) else zero
        s_o += d_al * G
        d_sig = -d_al * al
        s_a += d_sig * half * dx * dx
        s_b += d_sig * dx * dy
        s_c += d_sig * half * dy * dy
        s_mx -= d_sig * (ca * dx + cb * dy)
        s_my -= d_sig * (cb * dx + cc * dy)
        s_z += gD[p] * w
        T[p] = T[p] * (one - al) if ok else T[p]
    return s_mx, s_my, s_a, s_b, s_c, s_o, s_z


@numba.njit(inline="always", cache=True)
def _row_range(bbox, g, ty, tile):  # pragma: no cover - compiled
    """The tile's pixel range ``[p0, p1)`` of the rows Gaussian g's box covers (rows outside it have
    ``sigma`` above the threshold, so skipping them changes nothing)."""
    r0 = max(bbox[g, 2] - ty * tile, 0)
    r1 = min(bbox[g, 3] - ty * tile, tile - 1)
    return r0 * tile, (r1 + 1) * tile


@_leaf("always")
def _tile_pixels(tx, ty, tile, width, height, consts):  # pragma: no cover - compiled
    """``(xs, ys, active, n_active)``: the pixel coordinates of tile ``(tx, ty)``, a float mask of those
    inside the image (a float keeps the pixel loops vectorised) and their count."""
    one, zero = consts[1], consts[2]
    P = tile * tile
    xs = np.empty(P, consts.dtype)
    ys = np.empty(P, consts.dtype)
    active = np.zeros(P, consts.dtype)
    n_active = zero
    for p in range(P):
        x, y = tx * tile + p % tile, ty * tile + p // tile
        xs[p], ys[p] = x, y
        if x < width and y < height:
            active[p] = one
            n_active += one
    return xs, ys, active, n_active


@_leaf("always")
def _write_tile(b, tx, ty, tile, A, last, D, C, L, nc, n_lab, do_depth, out_color, out_depth, out_alpha, out_label,
                out_last):  # pragma: no cover - compiled
    """Copy one tile's composited pixels into image ``b`` of the ``out_*`` images."""
    height, width = out_alpha.shape[1], out_alpha.shape[2]
    for p in range(tile * tile):
        x, y = tx * tile + p % tile, ty * tile + p // tile
        if x < width and y < height:
            out_alpha[b, y, x] = A[p]
            out_last[b, y, x] = last[p]
            if do_depth:
                out_depth[b, y, x] = D[p]
            for ch in range(nc):
                out_color[b, y, x, ch] = C[ch, p]
            for lab in range(n_lab):
                out_label[b, y, x, lab] = L[lab, p]


@_leaf("always")
def _read_tile(b, tx, ty, tile, s, nc, n_lab, do_depth, out_color, out_depth, out_alpha, out_label, out_last,
               g_color, g_depth, g_alpha, g_label, consts):  # pragma: no cover - compiled
    """One tile's pixels for the backward: ``(xs, ys, last, V, gA, gD, gC, gL, k_end)`` with each pixel's
    end of walk, ``V`` = its upstream gradient dotted with its composited values, the gradients per
    channel and the end of the longest walk (from ``s``, the tile's first entry)."""
    P = tile * tile
    height, width = out_alpha.shape[1], out_alpha.shape[2]
    xs = np.empty(P, consts.dtype)
    ys = np.empty(P, consts.dtype)
    last = np.full(P, np.int32(s), np.int32)
    V = np.zeros(P, consts.dtype)
    gA = np.zeros(P, consts.dtype)
    gD = np.zeros(P, consts.dtype)
    gC = np.zeros((max(nc, 1), P), consts.dtype)
    gL = np.zeros((max(n_lab, 1), P), consts.dtype)
    k_end = s
    for p in range(P):
        x, y = tx * tile + p % tile, ty * tile + p // tile
        xs[p], ys[p] = x, y
        if x < width and y < height:
            last[p] = out_last[b, y, x]
            k_end = max(k_end, out_last[b, y, x])
            gA[p] = g_alpha[b, y, x]
            V[p] = gA[p] * out_alpha[b, y, x]
            if do_depth:
                gD[p] = g_depth[b, y, x]
                V[p] += gD[p] * out_depth[b, y, x]
            for ch in range(nc):
                gC[ch, p] = g_color[b, y, x, ch]
                V[p] += gC[ch, p] * out_color[b, y, x, ch]
            for lab in range(n_lab):
                gL[lab, p] = g_label[b, y, x, lab]
                V[p] += gL[lab, p] * out_label[b, y, x, lab]
    return xs, ys, last, V, gA, gD, gC, gL, k_end


@_jit(parallel=True)
def forward_kernel(
    starts, ids, means2d, conics, opac, log_thr, colors, depths, labels, bbox, consts,
    tile, ntx, nty, do_depth,
    out_color, out_depth, out_alpha, out_label, out_last,
):  # pragma: no cover - compiled
    """Front-to-back compositing, one tile per parallel iteration; writes the ``out_*`` images.

    Inside a tile the loop runs over its Gaussians in depth order and, for each, over the tile's
    pixels in the rows of its box (vectorised); the tile stops once every pixel has stopped. ``out_last[b, y, x]`` is the
    end (exclusive) of the pixel's walk in ``ids``, for the backward.
    """
    one, zero = consts[1], consts[2]
    n_tiles = ntx * nty
    height, width = out_alpha.shape[1], out_alpha.shape[2]
    nc = colors.shape[1]
    n_lab = out_label.shape[3]
    P = tile * tile
    for t in numba.prange(starts.shape[0] - 1):
        s, e = starts[t], starts[t + 1]
        if s == e:
            continue
        b = t // n_tiles
        ty = (t % n_tiles) // ntx
        tx = (t % n_tiles) % ntx
        xs, ys, active, n_active = _tile_pixels(tx, ty, tile, width, height, consts)
        T = np.ones(P, consts.dtype)
        W = np.empty(P, consts.dtype)
        A = np.zeros(P, consts.dtype)
        D = np.zeros(P, consts.dtype)
        C = np.zeros((max(nc, 1), P), consts.dtype)
        L = np.zeros((max(n_lab, 1), P), consts.dtype)  # one zero-weight row when there are no labels
        last = np.full(P, np.int32(s), np.int32)
        C0, C1, C2 = C[0 % max(nc, 1)], C[1 % max(nc, 1)], C[2 % max(nc, 1)]  # views made once per tile
        for k in range(s, e):
            g = ids[k]
            p0, p1 = _row_range(bbox, g, ty, tile)
            if nc == 3:  # the common case, one fused pixel loop
                n_active -= _fwd_gauss_rgb(
                    p0, p1, xs, ys, T, W, A, D, C0, C1, C2, L, labels[g] if n_lab > 0 else 0, active, last,
                    means2d[g, 0], means2d[g, 1], conics[g, 0], conics[g, 1], conics[g, 2], opac[g], log_thr[g],
                    np.int32(k + 1), depths[g], colors[g, 0], colors[g, 1], colors[g, 2],
                    one if n_lab > 0 else zero, consts,
                )
                if n_active <= zero:
                    break
                continue
            n_active -= _fwd_gauss(
                p0, p1, xs, ys, T, W, A, active, last, means2d[g, 0], means2d[g, 1], conics[g, 0], conics[g, 1],
                conics[g, 2], opac[g], log_thr[g], np.int32(k + 1), consts,
            )
            if do_depth:
                _axpy(p0, p1, D, W, depths[g])
            for ch in range(nc):
                _axpy(p0, p1, C[ch], W, colors[g, ch])
            if n_lab > 0:
                _axpy(p0, p1, L[labels[g]], W, one)
            if n_active <= zero:
                break
        _write_tile(b, tx, ty, tile, A, last, D, C, L, nc, n_lab, do_depth, out_color, out_depth, out_alpha, out_label,
                    out_last)


@_jit(parallel=True)
def backward_kernel(
    starts, ids, means2d, conics, opac, log_thr, colors, depths, labels, bbox, consts,
    tile, ntx, nty, do_depth,
    out_color, out_depth, out_alpha, out_label, out_last,
    g_color, g_depth, g_alpha, g_label,
    e_mean, e_conic, e_opac, e_color, e_depth,
):  # pragma: no cover - compiled
    """Gradients per (tile, Gaussian) entry ``e_*[k]`` from the image gradients ``g_*``.

    Front to back again (vectorised over the tile's pixels, summed over them per Gaussian); each
    entry belongs to one tile, so parallel tiles never write the same memory.
    """
    zero = consts[2]
    n_tiles = ntx * nty
    nc = colors.shape[1]
    n_lab = out_label.shape[3]
    P = tile * tile
    for t in numba.prange(starts.shape[0] - 1):
        s, e = starts[t], starts[t + 1]
        if s == e:
            continue
        b = t // n_tiles
        ty = (t % n_tiles) // ntx
        tx = (t % n_tiles) % ntx
        xs, ys, last, V, gA, gD, gC, gL, k_end = _read_tile(
            b, tx, ty, tile, s, nc, n_lab, do_depth, out_color, out_depth, out_alpha, out_label, out_last,
            g_color, g_depth, g_alpha, g_label, consts)
        T = np.ones(P, consts.dtype)
        acc = np.zeros(P, consts.dtype)
        W = np.empty(P, consts.dtype)
        vc = np.empty(P, consts.dtype)
        gC0, gC1, gC2 = gC[0 % max(nc, 1)], gC[1 % max(nc, 1)], gC[2 % max(nc, 1)]  # views made once per tile
        for k in range(s, k_end):
            g = ids[k]
            p0, p1 = _row_range(bbox, g, ty, tile)
            if nc == 3:
                r = _bwd_gauss_rgb(
                    p0, p1, xs, ys, T, acc, V, gA, gD, gC0, gC1, gC2, gL[labels[g] if n_lab > 0 else 0], last,
                    means2d[g, 0], means2d[g, 1], conics[g, 0], conics[g, 1], conics[g, 2], opac[g], log_thr[g],
                    np.int32(k), depths[g], colors[g, 0], colors[g, 1], colors[g, 2], consts,
                )
                e_mean[k, 0], e_mean[k, 1] = r[0], r[1]
                e_conic[k, 0], e_conic[k, 1], e_conic[k, 2] = r[2], r[3], r[4]
                e_opac[k], e_depth[k] = r[5], r[6]
                e_color[k, 0], e_color[k, 1], e_color[k, 2] = r[7], r[8], r[9]
                continue
            _bwd_init(vc, gA, gD, depths[g], gL[labels[g] if n_lab > 0 else 0])
            for ch in range(nc):
                _axpy(p0, p1, vc, gC[ch], colors[g, ch])
            s_mx, s_my, s_a, s_b, s_c, s_o, s_z = _bwd_gauss(
                p0, p1, xs, ys, T, W, acc, vc, V, gD, last, means2d[g, 0], means2d[g, 1], conics[g, 0],
                conics[g, 1], conics[g, 2], opac[g], log_thr[g], np.int32(k), consts,
            )
            e_mean[k, 0], e_mean[k, 1] = s_mx, s_my
            e_conic[k, 0], e_conic[k, 1], e_conic[k, 2] = s_a, s_b, s_c
            e_opac[k], e_depth[k] = s_o, s_z
            for ch in range(nc):
                e_color[k, ch] = _dot(p0, p1, gC[ch], W, zero)


@_jit(parallel=False)
def reduce_entries(ids, e_mean, e_conic, e_opac, e_color, e_depth, g_mean, g_conic, g_opac, g_color, g_depth):  # pragma: no cover
    """Sum the per-entry gradients into per-Gaussian ones (``g_*`` must be zeroed)."""
    nc = e_color.shape[1]
    for k in range(ids.shape[0]):
        g = ids[k]
        g_mean[g, 0] += e_mean[k, 0]
        g_mean[g, 1] += e_mean[k, 1]
        g_conic[g, 0] += e_conic[k, 0]
        g_conic[g, 1] += e_conic[k, 1]
        g_conic[g, 2] += e_conic[k, 2]
        g_opac[g] += e_opac[k]
        g_depth[g] += e_depth[k]
        for ch in range(nc):
            g_color[g, ch] += e_color[k, ch]
