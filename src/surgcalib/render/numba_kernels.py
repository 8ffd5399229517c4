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

import math
import warnings

import numba
import numpy as np

from surgcalib.render.rules import ALPHA_MAX

_FASTMATH = {"nsz", "arcp", "contract", "afn"}  # no nnan/ninf: inf thresholds must compare right


def _jit(parallel: bool):
    """``numba.njit`` with an on-disk cache; compiles uncached (with a warning) if none is writable.

    numba caches next to this file, or in the user cache dir when the package folder is read-only
    (or in ``NUMBA_CACHE_DIR`` when set).
    """

    def wrap(fn):
        try:
            return numba.njit(parallel=parallel, cache=True, fastmath=_FASTMATH)(fn)
        except RuntimeError as err:  # no writable cache locator
            warnings.warn(f"numba cache unavailable ({err}); compiling {fn.__name__} on every start")
            return numba.njit(parallel=parallel, cache=False, fastmath=_FASTMATH)(fn)

    return wrap


@_jit(parallel=False)
def bin_gaussians(order, bbox, n_per_item, tile, ntx, nty, n_items):  # pragma: no cover - compiled
    """Per-tile lists of Gaussians, each in the order given (depth order).

    Args:
        order: ``[V]`` int64 flat Gaussian ids, visible only, sorted by (item, depth).
        bbox: ``[G, 4]`` int64 inclusive pixel box (u0, u1, v0, v1), clipped to the frame.
        n_per_item: N; tile, ntx, nty: tile side and counts; n_items: B.

    Returns:
        ``(starts [B * ntx * nty + 1], ids [M])``: tile t's Gaussians are ``ids[starts[t]:starts[t+1]]``.
    """
    n_tiles = ntx * nty
    starts = np.zeros(n_items * n_tiles + 1, np.int64)
    for i in range(order.shape[0]):
        g = order[i]
        base = (g // n_per_item) * n_tiles
        for ty in range(bbox[g, 2] // tile, bbox[g, 3] // tile + 1):
            for tx in range(bbox[g, 0] // tile, bbox[g, 1] // tile + 1):
                starts[base + ty * ntx + tx + 1] += 1
    for t in range(n_items * n_tiles):
        starts[t + 1] += starts[t]
    fill = starts[:-1].copy()
    ids = np.empty(starts[-1], np.int64)
    for i in range(order.shape[0]):
        g = order[i]
        base = (g // n_per_item) * n_tiles
        for ty in range(bbox[g, 2] // tile, bbox[g, 3] // tile + 1):
            for tx in range(bbox[g, 0] // tile, bbox[g, 1] // tile + 1):
                t = base + ty * ntx + tx
                ids[fill[t]] = g
                fill[t] += 1
    return starts, ids


@_jit(parallel=True)
def forward_kernel(
    starts, ids, means2d, conics, opac, log_thr, colors, depths, labels,
    tile, ntx, nty, alpha_min, t_min, do_depth,
    out_color, out_depth, out_alpha, out_label, out_last,
):  # pragma: no cover - compiled
    """Front-to-back compositing, one tile per parallel iteration; writes the ``out_*`` images.

    ``out_last[b, y, x]`` is the end (exclusive) of the pixel's walk in ``ids`` for the backward.
    """
    n_tiles = ntx * nty
    height, width = out_alpha.shape[1], out_alpha.shape[2]
    nc = colors.shape[1]
    n_lab = out_label.shape[3]
    for t in numba.prange(starts.shape[0] - 1):
        s, e = starts[t], starts[t + 1]
        if s == e:
            continue
        b = t // n_tiles
        ty = (t % n_tiles) // ntx
        tx = (t % n_tiles) % ntx
        for py in range(ty * tile, min((ty + 1) * tile, height)):
            for px in range(tx * tile, min((tx + 1) * tile, width)):
                T = 1.0
                acc = 0.0  # sum of weights: alpha, exact also where it is tiny (1 - T is not)
                last = s
                for k in range(s, e):
                    g = ids[k]
                    dx = px - means2d[g, 0]
                    dy = py - means2d[g, 1]
                    sig = 0.5 * (conics[g, 0] * dx * dx + conics[g, 2] * dy * dy) + conics[g, 1] * dx * dy
                    if sig > log_thr[g] or sig < 0.0:
                        continue
                    al = min(ALPHA_MAX, opac[g] * math.exp(-sig))
                    if al < alpha_min:
                        continue
                    nT = T * (1.0 - al)
                    if nT <= t_min:
                        break
                    w = al * T
                    for ch in range(nc):
                        out_color[b, py, px, ch] += w * colors[g, ch]
                    if do_depth:
                        out_depth[b, py, px] += w * depths[g]
                    if n_lab > 0 and labels[g] >= 0:
                        out_label[b, py, px, labels[g]] += w
                    acc += w
                    T = nT
                    last = k + 1
                out_alpha[b, py, px] = acc
                out_last[b, py, px] = last


@_jit(parallel=True)
def backward_kernel(
    starts, ids, means2d, conics, opac, log_thr, colors, depths, labels,
    tile, ntx, nty, alpha_min, do_depth,
    out_color, out_depth, out_alpha, out_label, out_last,
    g_color, g_depth, g_alpha, g_label,
    e_mean, e_conic, e_opac, e_color, e_depth,
):  # pragma: no cover - compiled
    """Gradients per (tile, Gaussian) entry ``e_*[k]`` from the image gradients ``g_*``.

    Each entry belongs to one tile, so parallel tiles never write the same memory.
    """
    n_tiles = ntx * nty
    height, width = out_alpha.shape[1], out_alpha.shape[2]
    nc = colors.shape[1]
    n_lab = out_label.shape[3]
    for t in numba.prange(starts.shape[0] - 1):
        s, e = starts[t], starts[t + 1]
        if s == e:
            continue
        b = t // n_tiles
        ty = (t % n_tiles) // ntx
        tx = (t % n_tiles) % ntx
        for py in range(ty * tile, min((ty + 1) * tile, height)):
            for px in range(tx * tile, min((tx + 1) * tile, width)):
                last = out_last[b, py, px]
                if last == s:
                    continue
                gA = g_alpha[b, py, px]
                gD = g_depth[b, py, px] if do_depth else 0.0
                V = gA * out_alpha[b, py, px]
                for ch in range(nc):
                    V += g_color[b, py, px, ch] * out_color[b, py, px, ch]
                if do_depth:
                    V += gD * out_depth[b, py, px]
                for lab in range(n_lab):
                    V += g_label[b, py, px, lab] * out_label[b, py, px, lab]
                T = 1.0
                acc = 0.0
                for k in range(s, last):
                    g = ids[k]
                    dx = px - means2d[g, 0]
                    dy = py - means2d[g, 1]
                    ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
                    sig = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                    if sig > log_thr[g] or sig < 0.0:
                        continue
                    G = math.exp(-sig)
                    raw = opac[g] * G
                    al = min(ALPHA_MAX, raw)
                    if al < alpha_min:
                        continue
                    w = al * T
                    v = gA
                    for ch in range(nc):
                        gc = g_color[b, py, px, ch]
                        v += gc * colors[g, ch]
                        e_color[k, ch] += gc * w
                    if do_depth:
                        v += gD * depths[g]
                        e_depth[k] += gD * w
                    if n_lab > 0 and labels[g] >= 0:
                        v += g_label[b, py, px, labels[g]]
                    acc += w * v
                    if raw < ALPHA_MAX:
                        d_al = T * v - (V - acc) / (1.0 - al)
                        e_opac[k] += d_al * G
                        d_sig = -d_al * al
                        e_conic[k, 0] += d_sig * 0.5 * dx * dx
                        e_conic[k, 1] += d_sig * dx * dy
                        e_conic[k, 2] += d_sig * 0.5 * dy * dy
                        e_mean[k, 0] -= d_sig * (ca * dx + cb * dy)
                        e_mean[k, 1] -= d_sig * (cb * dx + cc * dy)
                    T *= 1.0 - al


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
