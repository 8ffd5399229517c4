"""The one public rendering call: :func:`rasterize` (input checks, batching, backend choice)."""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
from torch import Tensor

from surgcalib.errors import ShapeError, SurgcalibError
from surgcalib.render.projection import project_gaussians
from surgcalib.render.rules import ALPHA_MIN, TRANSMITTANCE_MIN
from surgcalib.render.types import PinholeCamera, RenderOutput

BACKENDS = ("auto", "torch", "numba", "gsplat")


def _numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def pick_backend(backend: str, device: torch.device) -> str:
    """Resolve ``backend`` for tensors on ``device``.

    ``"auto"``: gsplat for CUDA tensors when it is installed, else numba on the CPU, else torch.
    """
    from surgcalib.render.gsplat_backend import gsplat_available

    if backend not in BACKENDS:
        raise SurgcalibError(f"rasterize: backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        if device.type == "cuda" and gsplat_available():
            return "gsplat"
        if device.type == "cpu" and _numba_available():
            return "numba"
        return "torch"
    if backend == "numba" and device.type != "cpu":
        raise SurgcalibError(f"rasterize: backend='numba' needs CPU tensors, got {device}")
    if backend == "gsplat" and device.type != "cuda":
        raise SurgcalibError(f"rasterize: backend='gsplat' needs CUDA tensors (gsplat cannot rasterise "
                             f"on a CPU), got {device}; use 'numba' or 'torch'")
    return backend


def _batched(name: str, x: Tensor, B: int, N: int, tail: tuple[int, ...]) -> Tensor:
    """``x`` as ``[B, N, *tail]`` from ``[N, *tail]`` or ``[B, N, *tail]``."""
    if tuple(x.shape) == (N, *tail):
        return x.expand(B, N, *tail)
    if tuple(x.shape) == (B, N, *tail):
        return x
    raise ShapeError(f"rasterize: {name} must be [N, {', '.join(map(str, tail))}] or [B, N, ...] with "
                     f"B={B}, N={N}; got {list(x.shape)}" if tail else
                     f"rasterize: {name} must be [N] or [B, N] with B={B}, N={N}; got {list(x.shape)}")


def rasterize(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor | None,
              camera: PinholeCamera, labels: Tensor | None = None, n_labels: int | None = None,
              backend: Literal["auto", "torch", "numba", "gsplat"] = "auto",
              mode: Literal["full", "silhouette", "alpha"] = "full", alpha_min: float = ALPHA_MIN,
              transmittance_min: float = TRANSMITTANCE_MIN) -> RenderOutput:
    """Render 3D Gaussians given in the camera frame (differentiable).

    Geometry follows docs/conventions.md: OpenCV camera frame (z forward), quaternions (x, y, z, w),
    pixel centres at integer coordinates. Per-pixel rules (identical in every backend, gsplat's):
    :mod:`surgcalib.render.rules`.

    Args:
        means: ``[B, N, 3]`` or ``[N, 3]`` centres, camera frame, metres.
        quats: ``[B, N, 4]`` or ``[N, 4]`` orientations (x, y, z, w), normalised here.
        scales: ``[N, 3]`` or ``[B, N, 3]`` standard deviations (metres, not log).
        opacities: ``[N]`` or ``[B, N]`` in (0, 1).
        colors: ``[N, C]`` or ``[B, N, C]`` (C = 3 for RGB; any C works on the CPU backends), or None.
        camera: :class:`PinholeCamera` (``K`` ``[3, 3]`` or ``[B, 3, 3]``).
        labels: ``[N]`` int label per Gaussian in ``[0, n_labels)``, or None.
        n_labels: number of label channels L (default ``labels.max() + 1``).
        backend: "auto" (gsplat on CUDA if installed, else numba on the CPU), "torch" (the
            reference), "numba" or "gsplat".
        mode: "full" (rgb, alpha, depth, labels), "silhouette" (alpha and labels only; cheaper) or
            "alpha" (alpha only, order-free: no depth sort, no transmittance stop, labels and colours
            ignored; equal to "silhouette" with ``transmittance_min=0``, see :mod:`.rules`; the
            cheapest, for a silhouette loss). gsplat cannot drop its compiled-in stop: there "alpha"
            renders its silhouette.
        alpha_min: per-pixel alpha cut-off and extent; 0 disables the cut-off (every Gaussian
            covers the whole frame; for exact finite-difference checks).
        transmittance_min: a pixel stops before the Gaussian that would bring its transmittance to
            this or below; 0 disables the early stop (mode "alpha" has none; ignored there).

    Returns:
        :class:`RenderOutput` with ``[B, H, W, ...]`` images, or ``[H, W, ...]`` if ``means`` had no
        batch dim. Gradients flow to means, quats, scales, opacities and colors (autograd).

    Raises:
        ShapeError: inconsistent shapes. SurgcalibError: bad options, or a backend unavailable.

    Example:
        >>> cam = PinholeCamera(torch.tensor([[100., 0, 32], [0, 100., 24], [0, 0, 1]]), 64, 48)
        >>> out = rasterize(torch.tensor([[0., 0, 0.1]]), torch.tensor([[0., 0, 0, 1]]),
        ...                 torch.full((1, 3), 0.002), torch.tensor([0.9]), torch.ones(1, 3), cam)
        >>> out.alpha.shape
        torch.Size([48, 64])
    """
    _check_options(mode, alpha_min, transmittance_min)
    unbatched = means.dim() == 2
    scene = _checked_scene(means[None] if unbatched else means, quats[None] if unbatched else quats, scales,
                           opacities, colors, camera, labels, n_labels)
    name = pick_backend(backend, scene.means.device)
    color, depth_acc, alpha, label = _render(name, scene, camera, mode, alpha_min, transmittance_min)
    depth = None
    if depth_acc is not None:
        covered = alpha > 0
        depth = torch.where(covered, depth_acc / torch.where(covered, alpha, torch.ones_like(alpha)), depth_acc)
    out = RenderOutput(color, alpha, depth, label, name)
    if unbatched:
        out = RenderOutput(*(None if x is None else x[0] for x in out[:4]), name)
    return out


class _Scene(NamedTuple):
    """:func:`rasterize`'s inputs checked and batched: ``[B, N, ...]`` Gaussians, ``K [B, 3, 3]``."""

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    colors: Tensor | None
    K: Tensor
    W: int
    H: int
    labels: Tensor | None
    n_labels: int


def _check_options(mode: str, alpha_min: float, transmittance_min: float) -> None:
    """SurgcalibError for an unknown ``mode`` or a cut-off outside [0, 1)."""
    if mode not in ("full", "silhouette", "alpha"):
        raise SurgcalibError(f"rasterize: mode must be 'full', 'silhouette' or 'alpha', got {mode!r}")
    if not (0.0 <= alpha_min < 1.0) or not (0.0 <= transmittance_min < 1.0):
        raise SurgcalibError(f"rasterize: alpha_min and transmittance_min must be in [0, 1), got "
                             f"{alpha_min}, {transmittance_min}")


def _checked_scene(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor | None,
                   camera: PinholeCamera, labels: Tensor | None, n_labels: int | None) -> _Scene:
    """The inputs, ``means`` and ``quats`` already batched, checked and brought to ``[B, N, ...]`` in
    ``means``' dtype and device."""
    if means.dim() != 3 or means.shape[-1] != 3:
        raise ShapeError(f"rasterize: means must be [N, 3] or [B, N, 3], got {list(means.shape)}")
    B, N = means.shape[:2]
    if tuple(quats.shape) != (B, N, 4):
        raise ShapeError(f"rasterize: quats must be [B, N, 4] like means {list(means.shape)}, got {list(quats.shape)}")
    dt, dev = means.dtype, means.device
    if not dt.is_floating_point:
        raise SurgcalibError(f"rasterize: means must be floating point, got {dt}")
    scales = _batched("scales", scales.to(dt), B, N, (3,))
    opacities = _batched("opacities", opacities.to(dt), B, N, ())
    if colors is not None:
        if colors.dim() not in (2, 3):
            raise ShapeError(f"rasterize: colors must be [N, C] or [B, N, C], got {list(colors.shape)}")
        colors = _batched("colors", colors.to(dt), B, N, (colors.shape[-1],))
    K = camera.K.to(device=dev, dtype=dt)
    if K.shape == (3, 3):
        K = K.expand(B, 3, 3)
    if tuple(K.shape) != (B, 3, 3):
        raise ShapeError(f"rasterize: camera.K must be [3, 3] or [B, 3, 3] with B={B}, got {list(K.shape)}")
    W, H = int(camera.width), int(camera.height)
    if W <= 0 or H <= 0 or not (0 < camera.near < camera.far):
        raise SurgcalibError(f"rasterize: need width, height > 0 and 0 < near < far, got "
                             f"{W}x{H}, near={camera.near}, far={camera.far}")
    labels, n_lab = _checked_labels(labels, n_labels, N, dev)
    return _Scene(means, quats, scales, opacities, colors, K, W, H, labels, n_lab)


def _checked_labels(labels: Tensor | None, n_labels: int | None, N: int,
                    dev: torch.device) -> tuple[Tensor | None, int]:
    """``labels`` as int64 on ``dev`` and the number of label channels (0 without labels)."""
    if labels is None:
        return None, 0
    if labels.shape != (N,) or labels.dtype.is_floating_point:
        raise ShapeError(f"rasterize: labels must be an int [N={N}] tensor, got {labels.dtype} {list(labels.shape)}")
    labels = labels.to(device=dev, dtype=torch.int64)
    if n_labels is None:
        n_labels = int(labels.max()) + 1 if N else 0
    if N and (int(labels.min()) < 0 or int(labels.max()) >= n_labels):
        raise SurgcalibError(f"rasterize: labels must lie in [0, n_labels={n_labels}), got "
                             f"[{int(labels.min())}, {int(labels.max())}]")
    return labels, int(n_labels or 0)


def _render(name: str, s: _Scene, camera: PinholeCamera, mode: str, alpha_min: float,
            transmittance_min: float) -> tuple[Tensor | None, Tensor | None, Tensor, Tensor | None]:
    """``(color, accumulated depth, alpha, label)`` of backend ``name`` (None where ``mode`` leaves it out)."""
    full = mode == "full"
    labels, n_lab, cols = s.labels, s.n_labels, s.colors if full else None
    if mode == "alpha":
        labels, n_lab, cols = None, 0, None
        if name != "gsplat":
            alpha = _order_free_alpha(name, s.means, s.quats, s.scales, s.opacities, s.K, s.W, s.H, camera, alpha_min)
            return None, None, alpha, None
    if name == "gsplat":
        from surgcalib.render.gsplat_backend import rasterize_gsplat

        return rasterize_gsplat(s.means, s.quats, s.scales, s.opacities, cols, labels, n_lab, s.K, s.W, s.H,
                                camera.near, camera.far, alpha_min, transmittance_min, full)
    if name == "numba":
        from surgcalib.render.numba_backend import rasterize_numba
        from surgcalib.render.numba_projection import project_gaussians_numba

        proj = project_gaussians_numba(s.means, s.quats, s.scales, s.opacities, s.K, s.W, s.H, camera.near,
                                       camera.far, alpha_min)
        return rasterize_numba(proj, s.opacities, cols, labels, n_lab, s.W, s.H, alpha_min, transmittance_min, full)
    proj = project_gaussians(s.means, s.quats, s.scales, s.opacities, s.K, s.W, s.H, camera.near, camera.far,
                             alpha_min)
    return _torch_composite(proj, s.opacities, cols, labels, n_lab, s.W, s.H, alpha_min, transmittance_min, full)


def _order_free_alpha(name, means, quats, scales, opacities, K, W, H, camera, alpha_min) -> Tensor:
    """``mode="alpha"`` on the CPU backends: ``1 - prod_i (1 - alpha_i)``, no sort, no stop."""
    if name == "numba":
        from surgcalib.render.numba_alpha import rasterize_alpha_numba
        from surgcalib.render.numba_projection import project_gaussians_numba

        proj = project_gaussians_numba(means, quats, scales, opacities, K, W, H, camera.near, camera.far, alpha_min)
        return rasterize_alpha_numba(proj, opacities, W, H, alpha_min)
    from surgcalib.render.torch_backend import rasterize_torch

    proj = project_gaussians(means, quats, scales, opacities, K, W, H, camera.near, camera.far, alpha_min)
    B, N = proj.depths.shape
    # sum_i alpha_i T_i = 1 - prod_i (1 - alpha_i) whatever the order when nothing stops
    _, alpha = rasterize_torch(proj, opacities, proj.depths.new_zeros(B, N, 0), W, H, alpha_min, 0.0)
    return alpha


def _torch_composite(proj, opacities, colors, labels, n_lab, W, H, alpha_min, transmittance_min, do_depth):
    """The reference backend, composing colour, depth and label one-hots as one feature stack."""
    from surgcalib.render.torch_backend import rasterize_torch

    B, N = proj.depths.shape
    feats = []
    nc = 0
    if colors is not None:
        feats.append(colors)
        nc = colors.shape[-1]
    if do_depth:
        feats.append(proj.depths[..., None])
    if labels is not None:
        feats.append(torch.nn.functional.one_hot(labels, n_lab).to(proj.depths.dtype).expand(B, N, n_lab))
    f = torch.cat(feats, dim=-1) if feats else proj.depths.new_zeros(B, N, 0)
    comp, alpha = rasterize_torch(proj, opacities, f, W, H, alpha_min, transmittance_min)
    color = comp[..., :nc] if colors is not None else None
    depth = comp[..., nc] if do_depth else None
    label = comp[..., nc + int(do_depth):] if labels is not None else None
    return color, depth, alpha, label
