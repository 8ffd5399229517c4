"""Appearance fitting ("texture learning"): colours/SH of a model from posed frames, geometry fixed.

Given images of the instrument, the part transforms of every frame (true poses on twin recordings,
or reported kinematics mapped by a calibration) and instrument masks, Adam minimises the mean L1
colour error over the pixels that are inside the mask *and* covered by the rendered model
(``alpha > 0.5``, held fixed per step): pixels where pose or geometry disagree with the mask carry no
colour information and would only pull colours towards the background. Optionally the opacities are
fitted too, with an L1 silhouette term that keeps them from fading out.

:func:`photometric_error` measures a model on frames (e.g. held-out ones) with the same masked L1.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from surgcalib.errors import ShapeError, SurgcalibError
from surgcalib.instrument.model import InstrumentModel, render_scene

__all__ = ["FitConfig", "FitResult", "fit_appearance", "photometric_error"]


@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_appearance`.

    Attributes:
        iters: Adam steps.
        batch_size: frames rendered per step (drawn at random without replacement per epoch).
        lr: learning rate of the SH coefficients (3DGS uses 2.5e-3 for DC on long schedules; a short
            fit from a flat colour converges faster with a larger one).
        lr_rest_factor: the higher SH bands learn this much slower than the DC term (3DGS: 1/20).
        sh_degree: SH degree of the fitted colour (0 = view-independent, 1..3 view-dependent).
        fit_opacity: also fit the opacities.
        lr_opacity: learning rate of the opacity logits.
        silhouette_weight: weight of the L1 silhouette term (only used with ``fit_opacity``).
        coverage: rendered alpha above which a masked pixel counts in the colour loss.
        backend: renderer backend.
        seed: seed of the frame sampling.
    """

    iters: int = 200
    batch_size: int = 4
    lr: float = 0.05
    lr_rest_factor: float = 0.05
    sh_degree: int = 1
    fit_opacity: bool = False
    lr_opacity: float = 0.05
    silhouette_weight: float = 1.0
    coverage: float = 0.5
    backend: str = "auto"
    seed: int = 0


@dataclass
class FitResult:
    """Outcome of :func:`fit_appearance`.

    Attributes:
        model: the fitted model (detached, float32).
        history: training loss of every step.
        initial_error: mean masked L1 error of the input model on the training frames (per frame).
        final_error: the same for the fitted model.
        config: the settings used.
    """

    model: InstrumentModel
    history: list[float]
    initial_error: Tensor
    final_error: Tensor
    config: FitConfig = field(default_factory=FitConfig)


def _as_images(images: Tensor | np.ndarray) -> Tensor:
    t = torch.as_tensor(np.asarray(images)) if isinstance(images, np.ndarray) else images
    if t.ndim != 4 or t.shape[-1] != 3:
        raise ShapeError(f"images: expected [F, H, W, 3] RGB, got {list(t.shape)}")
    return t


def _float_images(images: Tensor, dtype: torch.dtype) -> Tensor:
    if images.dtype == torch.uint8:
        return images.to(dtype) / 255.0
    return images.to(dtype)


def _check_inputs(model: InstrumentModel, images: Tensor, T_cam_parts: Tensor, masks: Tensor,
                  camera: object) -> None:
    F, H, W = images.shape[:3]
    if T_cam_parts.ndim != 4 or T_cam_parts.shape[0] != F:
        raise ShapeError(f"T_cam_parts: expected [F={F}, 4, 4, 4] (one set of part poses per frame), "
                         f"got {list(T_cam_parts.shape)}")
    if tuple(masks.shape) != (F, H, W):
        raise ShapeError(f"masks: expected [F={F}, H={H}, W={W}] like the images, got {list(masks.shape)}")
    if (getattr(camera, "width", W), getattr(camera, "height", H)) != (W, H):
        raise ShapeError(f"camera: is {camera.width}x{camera.height}, the images are {W}x{H}")  # type: ignore[attr-defined]


def _masked_l1(rgb: Tensor, alpha: Tensor, target: Tensor, mask: Tensor, coverage: float) -> Tensor:
    """Per-frame mean |rgb - target| over mask & (alpha > coverage).  # -> [B]"""
    valid = (mask & (alpha.detach() > coverage)).to(rgb.dtype)  # [B, H, W]
    err = (rgb - target).abs().mean(dim=-1)
    return (err * valid).sum(dim=(-1, -2)) / valid.sum(dim=(-1, -2)).clamp_min(1.0)


@torch.no_grad()
def photometric_error(model: InstrumentModel, images: Tensor | np.ndarray, T_cam_parts: Tensor,
                      masks: Tensor | np.ndarray, camera: object, *, batch_size: int = 4,
                      coverage: float = 0.5, backend: str = "auto") -> Tensor:
    """Mean L1 colour error (0..1 scale) per frame, inside the mask where the model covers the image.

    Args:
        model: the model.
        images: RGB frames, uint8 or float in [0, 1].  # [F, H, W, 3]
        T_cam_parts: part poses per frame.  # [F, 4, 4, 4]
        masks: instrument masks (bool, or non-zero = instrument).  # [F, H, W]
        camera: :class:`surgcalib.render.PinholeCamera` of the images.
        batch_size: frames per render call.
        coverage: alpha threshold of the pixels that count.
        backend: renderer backend.

    Returns:
        Error per frame.  # [F]
    """
    images = _as_images(images)
    masks = torch.as_tensor(np.asarray(masks)) if isinstance(masks, np.ndarray) else masks
    _check_inputs(model, images, T_cam_parts, masks, camera)
    out = []
    for s in range(0, images.shape[0], batch_size):
        sl = slice(s, s + batch_size)
        r = render_scene([(model, T_cam_parts[sl].to(model.dtype), None)], camera, backend=backend)
        out.append(_masked_l1(r.rgb, r.alpha, _float_images(images[sl], model.dtype), masks[sl].bool(), coverage))
    return torch.cat(out)


def _parameters(start: InstrumentModel, cfg: FitConfig) -> tuple[Tensor, Tensor, Tensor, torch.optim.Optimizer]:
    """``(sh_dc, sh_rest, opacity logits, Adam)``: the fitted tensors from ``start``, each with its learning
    rate (the logits fixed unless ``cfg.fit_opacity``)."""
    sh_dc = start.sh[:, :1].clone().requires_grad_(True)
    sh_rest = start.sh[:, 1:].clone().requires_grad_(True)
    logits = start.opacity_logits.clone().requires_grad_(cfg.fit_opacity)
    groups: list[dict] = [{"params": [sh_dc], "lr": cfg.lr}]
    if sh_rest.shape[1]:
        groups.append({"params": [sh_rest], "lr": cfg.lr * cfg.lr_rest_factor})
    if cfg.fit_opacity:
        groups.append({"params": [logits], "lr": cfg.lr_opacity})
    return sh_dc, sh_rest, logits, torch.optim.Adam(groups, eps=1e-15)


def fit_appearance(model: InstrumentModel, images: Tensor | np.ndarray, T_cam_parts: Tensor,
                   masks: Tensor | np.ndarray, camera: object, config: FitConfig | None = None, *,
                   progress: bool = True) -> FitResult:
    """Fit the colours (SH) of ``model`` to posed frames, geometry fixed.

    Args:
        model: the starting model (its geometry is kept; its SH are raised to ``config.sh_degree``).
        images: RGB frames, uint8 or float in [0, 1] (undistorted, like the renderer's pinhole).  # [F, H, W, 3]
        T_cam_parts: part poses of the instrument in each frame (see :mod:`surgcalib.instrument.pose`).  # [F, 4, 4, 4]
        masks: the instrument's mask per frame (bool or non-zero = this instrument).  # [F, H, W]
        camera: :class:`surgcalib.render.PinholeCamera` of the images.
        config: :class:`FitConfig`.
        progress: show a tqdm bar.

    Returns:
        :class:`FitResult` with the fitted model and the loss history.

    Example:
        >>> res = fit_appearance(model, frames, T_cam_parts, masks, camera, FitConfig(iters=100))
        >>> res.final_error.mean() < res.initial_error.mean()
    """
    cfg = config or FitConfig()
    images, masks, T_cam_parts = _fit_inputs(model, images, T_cam_parts, masks, camera)
    start = model.detach().with_sh_degree(cfg.sh_degree)
    initial = photometric_error(start, images, T_cam_parts, masks, camera, coverage=cfg.coverage,
                                backend=cfg.backend)
    sh_dc, sh_rest, logits, opt = _parameters(start, cfg)
    history: list[float] = []
    bar = tqdm(range(cfg.iters), desc="fit appearance", unit="it", disable=not progress)
    for _, idx in zip(bar, _batch_order(images.shape[0], cfg.batch_size, cfg.seed)):
        current = replace(start, sh=torch.cat([sh_dc, sh_rest], dim=1), opacity_logits=logits)
        loss = _batch_loss(current, images[idx], T_cam_parts[idx], masks[idx], camera, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
        bar.set_postfix(loss=f"{history[-1]:.4f}")
    fit = {"iters": cfg.iters, "frames": images.shape[0], "sh_degree": cfg.sh_degree, "fit_opacity": cfg.fit_opacity}
    fitted = replace(start, sh=torch.cat([sh_dc, sh_rest], dim=1).detach(), opacity_logits=logits.detach().clone(),
                     metadata={**start.metadata, "appearance_fit": fit})
    final = photometric_error(fitted, images, T_cam_parts, masks, camera, coverage=cfg.coverage,
                              backend=cfg.backend)
    return FitResult(fitted, history, initial, final, cfg)


def _fit_inputs(model: InstrumentModel, images: Tensor | np.ndarray, T_cam_parts: Tensor, masks: Tensor | np.ndarray,
                camera: object) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`fit_appearance`'s frames checked: ``(images, bool masks, detached poses in the model's dtype)``."""
    images = _as_images(images)
    masks = (torch.as_tensor(np.asarray(masks)) if isinstance(masks, np.ndarray) else masks).bool()
    _check_inputs(model, images, T_cam_parts, masks, camera)
    if images.shape[0] == 0:
        raise SurgcalibError("fit_appearance: no frames given")
    if int(masks.sum()) == 0:
        raise SurgcalibError("fit_appearance: every mask is empty; nothing to fit")
    return images, masks, T_cam_parts.detach().to(model.dtype)


def _batch_order(n: int, batch_size: int, seed: int) -> Iterator[Tensor]:
    """The frames of each step: a random order of the ``n`` frames, drawn again when it runs out."""
    gen = torch.Generator().manual_seed(seed)
    order, pos = torch.randperm(n, generator=gen), 0
    while True:
        if pos + batch_size > n:
            order, pos = torch.randperm(n, generator=gen), 0
        yield order[pos:pos + batch_size]
        pos += batch_size


def _batch_loss(current: InstrumentModel, images: Tensor, T_cam_parts: Tensor, masks: Tensor, camera: object,
                cfg: FitConfig) -> Tensor:
    """One step's loss: the masked L1 colour error, plus the silhouette term when fitting opacities."""
    r = render_scene([(current, T_cam_parts, None)], camera, backend=cfg.backend)
    loss = _masked_l1(r.rgb, r.alpha, _float_images(images, current.sh.dtype), masks, cfg.coverage).mean()
    if cfg.fit_opacity:
        loss = loss + cfg.silhouette_weight * (r.alpha - masks.to(r.alpha.dtype)).abs().mean()
    return loss
