"""CUDA backend: an adapter onto ``gsplat.rasterization`` (optional extra ``surgcalib[cuda]``).

gsplat is imported lazily and only for CUDA tensors; nothing else in surgcalib needs it. The adapter
maps our conventions onto gsplat's: quaternions (x, y, z, w) -> (w, x, y, z); means already in the
camera frame -> identity view matrices; our pixel centres at integer coordinates -> gsplat's at
``+0.5`` (``cx, cy`` shifted by 0.5); labels rendered as extra one-hot colour channels; accumulated
depth from ``render_mode="RGB+D"``; ``eps2d`` 0.3, ``packed=False``, ``rasterize_mode="classic"``.

gsplat's per-pixel alpha cut-off (1/255) and stop (T <= 1e-4) are compiled into its CUDA kernels:
``alpha_min`` cannot be passed on, so results differ slightly from the CPU backends when
``alpha_min`` != 1/255 (a warning says so).
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

from surgcalib.errors import SurgcalibError
from surgcalib.render.rules import EPS2D

GSPLAT_ALPHA_MIN = 1.0 / 255.0
"""The alpha cut-off compiled into gsplat's kernels."""

GSPLAT_TRANSMITTANCE_MIN = 1e-4
"""The transmittance stop compiled into gsplat's kernels."""


def import_gsplat():
    """Import gsplat or raise a :class:`SurgcalibError` saying how to install it."""
    try:
        import gsplat
    except ImportError as err:
        raise SurgcalibError(
            "backend='gsplat' needs the optional gsplat package (CUDA only): "
            "pip install 'surgcalib[cuda]'; on a CPU use backend='numba' or 'torch'"
        ) from err
    return gsplat


def gsplat_available() -> bool:
    """Whether gsplat can be imported."""
    try:
        import_gsplat()
    except SurgcalibError:
        return False
    return True


def rasterize_gsplat(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor | None,
                     labels: Tensor | None, n_labels: int, K: Tensor, width: int, height: int, near: float, far: float,
                     alpha_min: float, transmittance_min: float,
                     do_depth: bool) -> tuple[Tensor | None, Tensor | None, Tensor, Tensor | None]:
    """Render with gsplat, one call per batch item (the caller checks that tensors are on CUDA).

    Gaussians ``[B, N, ...]`` (quaternions x, y, z, w), ``colors [B, N, C]``, ``labels [N]`` and ``K [B, 3, 3]``
    as :func:`surgcalib.render.projection.project_gaussians` and :func:`surgcalib.render.rasterize` take them.

    Returns:
        ``(color [B,H,W,C] | None, depth_acc [B,H,W] | None, alpha [B,H,W], label [B,H,W,L] | None)``.
    """
    if abs(alpha_min - GSPLAT_ALPHA_MIN) > 1e-9 or transmittance_min != GSPLAT_TRANSMITTANCE_MIN:
        warnings.warn(
            f"gsplat uses its fixed alpha cut-off 1/255 and stop T <= 1e-4; alpha_min={alpha_min}, "
            f"transmittance_min={transmittance_min} are ignored on this backend",
            stacklevel=3,
        )
    gsplat = import_gsplat()
    B, N = means.shape[:2]
    feats = []
    if colors is not None:
        feats.append(colors)
    if labels is not None:
        onehot = torch.nn.functional.one_hot(labels, n_labels).to(means.dtype)
        feats.append(onehot.expand(B, N, n_labels))
    if not feats:
        feats.append(means.new_zeros(B, N, 1))
    feats = torch.cat(feats, dim=-1)
    quats_wxyz = quats[..., [3, 0, 1, 2]]
    Kg = K.clone()
    Kg[:, 0, 2] += 0.5
    Kg[:, 1, 2] += 0.5
    viewmat = torch.eye(4, device=means.device, dtype=means.dtype)[None]
    outs, alphas = [], []
    for b in range(B):
        img, alpha, _ = gsplat.rasterization(
            means=means[b], quats=quats_wxyz[b], scales=scales[b], opacities=opacities[b],
            colors=feats[b], viewmats=viewmat, Ks=Kg[b][None], width=width, height=height,
            near_plane=near, far_plane=far, eps2d=EPS2D, packed=False, rasterize_mode="classic",
            render_mode="RGB+D" if do_depth else "RGB", sh_degree=None,
        )
        outs.append(img[0])
        alphas.append(alpha[0, ..., 0])
    img, alpha = torch.stack(outs), torch.stack(alphas)
    nc = 0 if colors is None else colors.shape[-1]
    color = img[..., :nc] if colors is not None else None
    label = img[..., nc : nc + n_labels] if labels is not None else None
    depth = img[..., -1] if do_depth else None
    return color, depth, alpha, label
