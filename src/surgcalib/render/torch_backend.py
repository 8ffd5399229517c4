"""Pure-PyTorch reference rasteriser: plain tensor ops and autograd, the backend tests trust.

Per-pixel rules: :mod:`surgcalib.render.rules`. Work is organised in square pixel tiles only to bound
memory: each tile composites, in depth order, every Gaussian whose extent box touches it; the maths
per pixel is the dense formula (``alpha``, exclusive ``cumprod`` for the transmittance, weighted sum).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from surgcalib.render.projection import Projected
from surgcalib.render.rules import ALPHA_MAX

TILE = 16
"""Tile side (pixels) of the reference backend."""

CHUNK_ELEMENTS = 1 << 22
"""Upper bound on (tiles x Gaussians x pixels) evaluated at once."""


def tile_pairs(proj: Projected, width: int, height: int, tile: int) -> tuple[Tensor, Tensor, int, int]:
    """(tile, Gaussian) pairs, sorted by tile then by the Gaussian's depth.

    Args:
        proj: projected Gaussians, ``[B, N, ...]``.
        width, height: image size.
        tile: tile side in pixels.

    Returns:
        ``(tile_ids [M], gauss_ids [M], n_tiles_x, n_tiles_y)``; tile ids run over the batch
        (``b * n_tiles + ty * n_tiles_x + tx``), Gaussian ids index the flattened ``[B * N]``.
    """
    B, N = proj.depths.shape
    ntx, nty = -(-width // tile), -(-height // tile)
    depth = torch.where(proj.visible, proj.depths.detach(), torch.full_like(proj.depths, float("inf")))
    order = torch.argsort(depth, dim=1, stable=True)  # [B, N]
    vis_sorted = torch.gather(proj.visible, 1, order)
    gid = (order + torch.arange(B, device=order.device)[:, None] * N)[vis_sorted]  # depth order per item
    bbox = proj.bbox.reshape(B * N, 4)[gid]
    b = gid // N
    tx0, tx1 = bbox[:, 0] // tile, bbox[:, 1] // tile
    ty0, ty1 = bbox[:, 2] // tile, bbox[:, 3] // tile
    nx = tx1 - tx0 + 1
    counts = nx * (ty1 - ty0 + 1)
    src = torch.repeat_interleave(torch.arange(gid.numel(), device=gid.device), counts)
    local = torch.arange(src.numel(), device=gid.device) - (torch.cumsum(counts, 0) - counts)[src]
    tx = tx0[src] + local % nx[src]
    ty = ty0[src] + local // nx[src]
    tile_ids = b[src] * (ntx * nty) + ty * ntx + tx
    tile_ids, perm = torch.sort(tile_ids, stable=True)  # keeps depth order inside a tile
    return tile_ids, gid[src[perm]], ntx, nty


def rasterize_torch(
    proj: Projected,
    opacities: Tensor,  # [B, N]
    features: Tensor,  # [B, N, F]
    width: int,
    height: int,
    alpha_min: float,
    transmittance_min: float,
) -> tuple[Tensor, Tensor]:
    """Composite per-Gaussian features front to back.

    Args:
        proj: projected Gaussians (:func:`surgcalib.render.projection.project_gaussians`).
        opacities: ``[B, N]``.
        features: ``[B, N, F]`` what is composited (colour, depth, label one-hots).
        width, height: image size.
        alpha_min: per-pixel alpha cut-off.
        transmittance_min: stop threshold (0 disables).

    Returns:
        ``(composite [B, H, W, F], alpha [B, H, W])``.
    """
    B, N = proj.depths.shape
    F = features.shape[-1]
    dev, dt = features.device, features.dtype
    tile_ids, gauss_ids, ntx, nty = tile_pairs(proj, width, height, TILE)
    n_tiles = B * ntx * nty
    P = TILE * TILE
    out = torch.zeros(n_tiles, P, F + 1, device=dev, dtype=dt)
    if tile_ids.numel() == 0:  # nothing visible: zeros, still attached to the graph (zero gradients)
        link = proj.means2d.sum() + proj.conics.sum() + opacities.sum() + features.sum()
        return _untile(out + 0.0 * link, B, ntx, nty, width, height)

    uniq, counts = torch.unique_consecutive(tile_ids, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    by_count = torch.argsort(counts, descending=True)  # chunks of similar length, little padding
    flat = _Flat(proj.means2d.reshape(B * N, 2), proj.conics.reshape(B * N, 3), opacities.reshape(B * N),
                 proj.log_thresh.reshape(B * N), features.reshape(B * N, F))
    results, done_tiles = [], []
    i = 0
    counts_l = counts[by_count].tolist()
    while i < len(counts_l):
        k_max = counts_l[i]
        c = max(1, min(len(counts_l) - i, CHUNK_ELEMENTS // (k_max * P)))
        sel = by_count[i : i + c]
        i += c
        k = torch.arange(k_max, device=dev)
        valid = k[None, :] < counts[sel][:, None]  # [c, K]
        idx = gauss_ids[(starts[sel][:, None] + k[None, :]).clamp_max(gauss_ids.numel() - 1)]
        results.append(_composite_tiles(flat, uniq[sel] % (ntx * nty), idx, valid, ntx, alpha_min, transmittance_min))
        done_tiles.append(uniq[sel])
    out = out.index_copy(0, torch.cat(done_tiles), torch.cat(results))
    return _untile(out, B, ntx, nty, width, height)


class _Flat(NamedTuple):
    """The projected Gaussians of the whole batch, flattened to ``[B * N, ...]``."""

    mean2d: Tensor
    conic: Tensor
    opac: Tensor
    log_thr: Tensor
    feat: Tensor


def _composite_tiles(g: _Flat, r: Tensor, idx: Tensor, valid: Tensor, ntx: int, alpha_min: float,
                     transmittance_min: float) -> Tensor:
    """``[c, P, F + 1]`` (features, alpha) of ``c`` tiles (``r``: their index within an image) from their
    depth-sorted Gaussians ``idx [c, K]`` (``valid`` marks the real ones of a shorter list)."""
    dt = g.feat.dtype
    pix = torch.arange(TILE * TILE, device=g.feat.device)
    px = (r % ntx * TILE).to(dt)[:, None] + (pix % TILE).to(dt)[None, :]  # [c, P]
    py = (r // ntx * TILE).to(dt)[:, None] + (pix // TILE).to(dt)[None, :]
    dx = px[:, None, :] - g.mean2d[idx, 0][:, :, None]  # [c, K, P]
    dy = py[:, None, :] - g.mean2d[idx, 1][:, :, None]
    a, b, cc = (g.conic[idx, j][:, :, None] for j in range(3))
    sigma = 0.5 * (a * dx * dx + cc * dy * dy) + b * dx * dy
    alpha = (g.opac[idx][:, :, None] * torch.exp(-sigma)).clamp(max=ALPHA_MAX)
    keep = valid[:, :, None] & (alpha >= alpha_min) & (sigma <= g.log_thr[idx][:, :, None])
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    one_minus = 1.0 - alpha
    T = torch.cat([torch.ones_like(one_minus[:, :1]), torch.cumprod(one_minus, dim=1)[:, :-1]], dim=1)
    w = alpha * T
    if transmittance_min > 0:
        w = torch.where(T * one_minus > transmittance_min, w, torch.zeros_like(w))
    comp = torch.einsum("ckp,ckf->cpf", w, g.feat[idx])
    return torch.cat([comp, w.sum(1)[:, :, None]], dim=-1)


def _untile(out: Tensor, B: int, ntx: int, nty: int, width: int, height: int) -> tuple[Tensor, Tensor]:
    """``[B * tiles, P, F + 1]`` -> ``([B, H, W, F], [B, H, W])``."""
    F1 = out.shape[-1]
    img = out.reshape(B, nty, ntx, TILE, TILE, F1).permute(0, 1, 3, 2, 4, 5)
    img = img.reshape(B, nty * TILE, ntx * TILE, F1)[:, :height, :width]
    return img[..., :-1], img[..., -1]
