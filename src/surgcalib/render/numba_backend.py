"""Fast CPU backend: numba tile kernels with a hand-written backward behind a torch autograd Function.

The projection (3D -> 2D means, conics, depths) comes from :mod:`surgcalib.render.numba_projection`
(numba, hand-written backward; the same rules as the torch one); this module bins the 2D Gaussians into square tiles in depth
order (one global sort, then a stable counting sort by tile) and composites them with
:mod:`surgcalib.render.numba_kernels`. Per-pixel rules: :mod:`surgcalib.render.rules`.

Threads: numba's own pool (``numba.set_num_threads``, default all cores); tiles run in parallel.
The torch ops around it (projection, poses) act on small tensors; on a busy machine one torch thread
(``torch.set_num_threads(1)``) avoids two OpenMP pools spinning against each other (measured: 2.4 s
instead of 0.4 s per step with 2 + 2 threads on an oversubscribed 2-core machine), and
``NUMBA_THREADING_LAYER=workqueue`` (no spinning) used ~15% less CPU than OpenMP there (and 2.5x
less in the alpha mode at load ~14): :mod:`.numba_kernels` makes workqueue the default unless
``NUMBA_THREADING_LAYER`` is set. ``mode="alpha"`` (order-free, no sort, no tiles) runs in
:mod:`.numba_alpha` instead of here.
Compilation: the first call per dtype compiles (~25 s of CPU for float32); the result is cached on
disk (next to the package, or in the user cache dir if that is read-only, or ``NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from surgcalib.render import numba_kernels as nk
from surgcalib.render.projection import Projected

TILE = 8
"""Tile side (pixels) of the numba backend (8 measured faster than 16 on instrument scenes)."""


@dataclass
class TilePlan:
    """Tile lists and the fixed (non-differentiable) inputs of one render.

    Attributes:
        starts: ``[B * n_tiles + 1]`` offsets into ``ids``.
        ids: ``[M]`` flat Gaussian ids, per tile in depth order.
        log_thr: ``[G]`` per-pixel skip threshold on ``sigma``.
        labels: ``[G]`` int64 label per Gaussian (zeros when there are no labels).
        bbox: ``[G, 4]`` int64 pixel boxes (u0, u1, v0, v1); the kernels visit only the box's rows.
        shape: ``(B, H, W)``; n_labels: L; tile: side; ntx, nty: tile counts; alpha_min, t_min: cut-offs.
    """

    starts: np.ndarray
    ids: np.ndarray
    log_thr: np.ndarray
    labels: np.ndarray
    bbox: np.ndarray
    shape: tuple[int, int, int]
    n_labels: int
    tile: int
    ntx: int
    nty: int
    alpha_min: float
    t_min: float
    do_depth: bool


def make_plan(proj: Projected, labels: Tensor | None, n_labels: int, width: int, height: int, alpha_min: float,
              transmittance_min: float, do_depth: bool, tile: int = TILE) -> TilePlan:
    """Sort the visible Gaussians by depth and bin them into tiles (``labels [N]``: :func:`rasterize_numba`'s)."""
    B, N = proj.depths.shape
    depth = np.where(proj.visible.numpy(), proj.depths.detach().numpy(), np.inf)
    order = np.argsort(depth, axis=1, kind="stable")
    vis = np.take_along_axis(proj.visible.numpy(), order, axis=1)
    flat = (order + np.arange(B)[:, None] * N)[vis].astype(np.int64)
    ntx, nty = -(-width // tile), -(-height // tile)
    bbox = np.ascontiguousarray(proj.bbox.reshape(B * N, 4).numpy())
    starts, ids = nk.bin_gaussians(
        flat, bbox, _np(proj.means2d.reshape(B * N, 2)), _np(proj.conics.reshape(B * N, 3)),
        np.ascontiguousarray(proj.log_thresh.reshape(-1).numpy()), N, tile, ntx, nty, B,
    )
    lab = np.zeros(B * N, np.int64) if labels is None else np.tile(labels.numpy().astype(np.int64), B)
    return TilePlan(
        starts, ids, np.ascontiguousarray(proj.log_thresh.reshape(-1).numpy()), lab, bbox, (B, height, width),
        n_labels, tile, ntx, nty, float(alpha_min), float(transmittance_min), do_depth,
    )


def _np(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().numpy())


class _Rasterize(torch.autograd.Function):
    """``(means2d [G,2], conics [G,3], opac [G], colors [G,C], depths [G]) -> images``."""

    @staticmethod
    def forward(ctx, means2d, conics, opac, colors, depths, plan: TilePlan):  # noqa: D102
        B, H, W = plan.shape
        dt = means2d.detach().numpy().dtype
        nc = colors.shape[1]
        arrs = [_np(means2d), _np(conics), _np(opac), plan.log_thr.astype(dt, copy=False), _np(colors), _np(depths)]
        consts = nk.make_consts(dt, plan.alpha_min, plan.t_min)
        out_color = np.zeros((B, H, W, nc), dt)
        out_depth = np.zeros((B, H, W) if plan.do_depth else (1, 1, 1), dt)
        out_alpha = np.zeros((B, H, W), dt)
        out_label = np.zeros((B, H, W, plan.n_labels), dt)
        out_last = np.zeros((B, H, W), np.int32)
        nk.forward_kernel(
            plan.starts, plan.ids, *arrs, plan.labels, plan.bbox, consts, plan.tile, plan.ntx, plan.nty, plan.do_depth,
            out_color, out_depth, out_alpha, out_label, out_last,
        )
        ctx.plan, ctx.arrs, ctx.consts = plan, arrs, consts
        ctx.outs = (out_color, out_depth, out_alpha, out_label, out_last)
        return tuple(torch.from_numpy(a) for a in (out_color, out_depth, out_alpha, out_label))

    @staticmethod
    def backward(ctx, g_color, g_depth, g_alpha, g_label):  # noqa: D102
        plan, arrs = ctx.plan, ctx.arrs
        dt = arrs[0].dtype
        M, G, nc = plan.ids.shape[0], arrs[0].shape[0], arrs[4].shape[1]
        e = [np.zeros((M, 2), dt), np.zeros((M, 3), dt), np.zeros(M, dt), np.zeros((M, nc), dt), np.zeros(M, dt)]
        nk.backward_kernel(
            plan.starts, plan.ids, *arrs, plan.labels, plan.bbox, ctx.consts, plan.tile, plan.ntx, plan.nty, plan.do_depth,
            *ctx.outs,
            _np(g_color).astype(dt, copy=False), _np(g_depth).astype(dt, copy=False),
            _np(g_alpha).astype(dt, copy=False), _np(g_label).astype(dt, copy=False),
            *e,
        )
        g = [np.zeros((G, 2), dt), np.zeros((G, 3), dt), np.zeros(G, dt), np.zeros((G, nc), dt), np.zeros(G, dt)]
        nk.reduce_entries(plan.ids, *e, *g)
        return tuple(torch.from_numpy(a) for a in g) + (None,)


def rasterize_numba(
    proj: Projected,
    opacities: Tensor,  # [B, N]
    colors: Tensor | None,  # [B, N, C]
    labels: Tensor | None,  # [N]
    n_labels: int,
    width: int,
    height: int,
    alpha_min: float,
    transmittance_min: float,
    do_depth: bool,
) -> tuple[Tensor | None, Tensor | None, Tensor, Tensor | None]:
    """Composite on the CPU with numba.

    Returns:
        ``(color [B,H,W,C] | None, depth_acc [B,H,W] | None, alpha [B,H,W], label [B,H,W,L] | None)``
        where ``depth_acc`` is the weight-summed depth (not yet divided by alpha).
    """
    B, N = proj.depths.shape
    plan = make_plan(proj, labels, n_labels, width, height, alpha_min, transmittance_min, do_depth)
    G = B * N
    cols = colors.reshape(G, colors.shape[-1]) if colors is not None else proj.depths.new_zeros(G, 0)
    color, depth, alpha, label = _Rasterize.apply(
        proj.means2d.reshape(G, 2), proj.conics.reshape(G, 3), opacities.reshape(G),
        cols, proj.depths.reshape(G), plan,
    )
    return (
        color if colors is not None else None,
        depth if do_depth else None,
        alpha,
        label if labels is not None else None,
    )
