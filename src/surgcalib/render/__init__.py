"""Differentiable Gaussian rasteriser with swappable backends.

- :func:`rasterize` (the one call), :class:`PinholeCamera`, :class:`RenderOutput`.
- Backends: ``torch`` (pure-PyTorch reference, :mod:`.torch_backend`), ``numba`` (fast CPU, tile
  kernels with a hand-written backward, :mod:`.numba_backend`), ``gsplat`` (CUDA, optional extra,
  :mod:`.gsplat_backend`). All follow the same per-pixel rules, :mod:`.rules`.
- Geometry: docs/conventions.md (OpenCV camera frame, xyzw quaternions, integer pixel centres).
"""

from surgcalib.render.rasterize import BACKENDS, pick_backend, rasterize
from surgcalib.render.types import PinholeCamera, RenderOutput

__all__ = ["BACKENDS", "PinholeCamera", "RenderOutput", "pick_backend", "rasterize"]
