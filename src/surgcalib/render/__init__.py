"""Differentiable Gaussian rasteriser with swappable backends.

- :func:`rasterize` (the one call), :class:`PinholeCamera`, :class:`RenderOutput`.
- Backends: ``torch`` (pure-PyTorch reference, :mod:`.torch_backend`), ``numba`` (fast CPU, tile
  kernels with a hand-written backward, :mod:`.numba_backend`), ``gsplat`` (CUDA, optional extra,
  :mod:`.gsplat_backend`). All follow the same per-pixel rules, :mod:`.rules`.
- Modes: "full", "silhouette" (ordered, 1e-4 stop) and "alpha" (order-free alpha only: no sort, no stop;
  the numba one in :mod:`.numba_alpha`, the cheapest for a silhouette loss).
- :func:`pose_by_parts`: rigid per-part posing (numba on the CPU), what ``InstrumentModel.posed`` uses.
- Geometry: docs/conventions.md (OpenCV camera frame, xyzw quaternions, integer pixel centres).
"""

from surgcalib.render.pose import pose_by_parts
from surgcalib.render.rasterize import BACKENDS, pick_backend, rasterize
from surgcalib.render.types import PinholeCamera, RenderOutput

__all__ = ["BACKENDS", "PinholeCamera", "RenderOutput", "pick_backend", "pose_by_parts", "rasterize"]
