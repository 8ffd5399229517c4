"""The renderer's input camera and its output bundle.

Geometry follows docs/conventions.md: OpenCV camera frame (x right, y down, z forward), intrinsics
``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels, pixel centres at integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from torch import Tensor


@dataclass(frozen=True)
class PinholeCamera:
    """A distortion-free pinhole camera (distortion is removed from the images beforehand).

    Attributes:
        K: intrinsics, ``[3, 3]`` shared by the batch or ``[B, 3, 3]`` one per item. Skew is ignored.
        width: image width in pixels.
        height: image height in pixels.
        near: Gaussians whose centre has camera z below this (metres) are culled.
        far: Gaussians whose centre has camera z above this (metres) are culled.
    """

    K: Tensor
    width: int
    height: int
    near: float = 1e-3
    far: float = 10.0


class RenderOutput(NamedTuple):
    """What :func:`surgcalib.render.rasterize` returns (no batch dim when the inputs had none).

    Attributes:
        rgb: ``[B, H, W, 3]`` colour composited over black (premultiplied: add
            ``(1 - alpha) * background`` for another background); ``None`` in silhouette and alpha
            modes or when no colours were given.
        alpha: ``[B, H, W]`` silhouette ``1 - prod_i (1 - alpha_i)``.
        depth: ``[B, H, W]`` alpha-weighted mean camera z (metres) of the Gaussians composited at
            the pixel, 0 where ``alpha`` is 0; ``None`` in silhouette and alpha modes.
        label_alpha: ``[B, H, W, L]`` visible coverage of each label: the compositing weights of
            the Gaussians of label ``l`` summed (occlusion-aware, so the channels sum to
            ``alpha``); ``None`` when no labels were given, and in alpha mode.
        backend: the backend that rendered ("torch", "numba" or "gsplat").
    """

    rgb: Tensor | None
    alpha: Tensor
    depth: Tensor | None
    label_alpha: Tensor | None
    backend: str
