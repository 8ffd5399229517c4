"""The articulated Gaussian model of one instrument: Gaussians fixed in their rigid part's frame.

An :class:`InstrumentModel` holds N Gaussians, each attached to one of the kinematic parts
``PARTS = (shaft, wrist, jaw_left, jaw_right)`` (frames defined in docs/conventions.md, "Frames
along the instrument"). Posing it with one transform per part (``T_cam_parts [B, 4, 4, 4]``, from
:mod:`surgcalib.kinematics`, see :mod:`surgcalib.instrument.pose`) moves every Gaussian rigidly with
its part; rendering goes through :func:`surgcalib.render.rasterize` with the part (or, for a scene
of several instruments, the arm) as the label channel.

Storage follows 3D Gaussian Splatting, so that a model reads and writes as a standard 3DGS PLY:
scales as natural logs of the standard deviations, opacities as logits, colour as SH coefficients.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import torch
from torch import Tensor

from surgcalib.errors import ShapeError
from surgcalib.instrument.sh import eval_sh, n_sh_coeffs, sh_degree_of
from surgcalib.kinematics import PARTS

__all__ = ["PARTS", "InstrumentModel", "PosedGaussians", "render_scene"]

N_PARTS = len(PARTS)


class PosedGaussians(NamedTuple):
    """Gaussians of a model moved into the camera frame.

    Attributes:
        means: centres in the camera frame, metres.  # [B, N, 3]
        quats: orientations in the camera frame, unit (x, y, z, w).  # [B, N, 4]
    """

    means: Tensor
    quats: Tensor


@dataclass
class InstrumentModel:
    """Gaussians of one instrument, each in the frame of its part.

    Attributes:
        means: centres in the part frame, metres.  # [N, 3]
        quats: orientations in the part frame, (x, y, z, w), unit norm.  # [N, 4]
        log_scales: natural log of the per-axis standard deviations (metres), 3DGS storage.  # [N, 3]
        opacity_logits: logit of the opacity (``opacity = sigmoid(logit)``), 3DGS storage.  # [N]
        sh: colour as real SH coefficients in the part frame, 3DGS convention
            (``rgb = 0.5 + sum_k sh_k Y_k(d)``, see :mod:`surgcalib.instrument.sh`); K = 1, 4, 9 or
            16 for degree 0..3.  # [N, K, 3]
        part_index: index into :data:`PARTS` of each Gaussian's part (int64).  # [N]
        metadata: how the model was made (builder, parameters, source files); saved in the PLY header.

    Built by :func:`~.build.procedural` or :func:`~.build.from_meshes`; read and written by
    :func:`~.ply.load_ply` and :func:`~.ply.save_ply`.

    Example:
        >>> model = procedural(n_gaussians=5000, seed=0)  # surgcalib.instrument.procedural
        >>> posed = model.posed(T_cam_parts)          # T_cam_parts [B, 4, 4, 4]
        >>> out = model.render(T_cam_parts, camera)   # RenderOutput, label_alpha [B, H, W, 4]
    """

    means: Tensor
    quats: Tensor
    log_scales: Tensor
    opacity_logits: Tensor
    sh: Tensor
    part_index: Tensor
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.means.shape[0] if self.means.ndim == 2 else -1
        expect = {"means": (n, 3), "quats": (n, 4), "log_scales": (n, 3), "opacity_logits": (n,),
                  "part_index": (n,)}
        for name, shape in expect.items():
            value = getattr(self, name)
            if not isinstance(value, Tensor) or tuple(value.shape) != shape or n < 0:
                got = list(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ShapeError(f"InstrumentModel.{name}: expected shape {list(shape)} (N = {n}), got {got}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise ShapeError(f"InstrumentModel.sh: expected shape [N, K, 3] with N = {n}, got {list(self.sh.shape)}")
        sh_degree_of(self.sh.shape[1])
        if self.part_index.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8):
            raise ShapeError(f"InstrumentModel.part_index: expected an integer tensor, got {self.part_index.dtype}")
        if n and (int(self.part_index.min()) < 0 or int(self.part_index.max()) >= N_PARTS):
            raise ShapeError(f"InstrumentModel.part_index: expected values in 0..{N_PARTS - 1} "
                             f"(parts {PARTS}), got {int(self.part_index.min())}..{int(self.part_index.max())}")
        self.part_index = self.part_index.to(torch.int64)

    # -- views --------------------------------------------------------------------------------------

    @property
    def n(self) -> int:
        """Number of Gaussians."""
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        """SH degree (0..3) of the colour."""
        return sh_degree_of(self.sh.shape[1])

    @property
    def scales(self) -> Tensor:
        """Standard deviations along the Gaussian's axes, metres.  # [N, 3]"""
        return self.log_scales.exp()

    @property
    def opacities(self) -> Tensor:
        """Opacities in (0, 1).  # [N]"""
        return torch.sigmoid(self.opacity_logits)

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    @property
    def device(self) -> torch.device:
        return self.means.device

    def part_mask(self, part: str) -> Tensor:
        """Boolean mask of the Gaussians of one part (a name from :data:`PARTS`).  # [N]"""
        if part not in PARTS:
            raise ShapeError(f"unknown part {part!r}: expected one of {PARTS}")
        return self.part_index == PARTS.index(part)

    def counts(self) -> dict[str, int]:
        """Number of Gaussians per part."""
        return {p: int((self.part_index == i).sum()) for i, p in enumerate(PARTS)}

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> InstrumentModel:
        """A copy on another device and/or floating dtype (part labels stay int64)."""
        def conv(t: Tensor) -> Tensor:
            return t.to(device=device, dtype=dtype if t.is_floating_point() else None)

        return replace(self, means=conv(self.means), quats=conv(self.quats), log_scales=conv(self.log_scales),
                       opacity_logits=conv(self.opacity_logits), sh=conv(self.sh),
                       part_index=self.part_index.to(device=device), metadata=dict(self.metadata))

    def detach(self) -> InstrumentModel:
        """A copy whose tensors carry no autograd history (e.g. after fitting)."""
        return replace(self, means=self.means.detach().clone(), quats=self.quats.detach().clone(),
                       log_scales=self.log_scales.detach().clone(),
                       opacity_logits=self.opacity_logits.detach().clone(), sh=self.sh.detach().clone(),
                       part_index=self.part_index.clone(), metadata=dict(self.metadata))

    def with_sh_degree(self, degree: int) -> InstrumentModel:
        """A copy with SH of another degree: higher bands added as zeros, or dropped."""
        k = n_sh_coeffs(degree)
        if k <= self.sh.shape[1]:
            sh = self.sh[:, :k].clone()
        else:
            pad = self.sh.new_zeros(self.n, k - self.sh.shape[1], 3)
            sh = torch.cat([self.sh, pad], dim=1)
        return replace(self, sh=sh, metadata=dict(self.metadata))

    def base_colors(self) -> Tensor:
        """View-independent colour (the DC term) of every Gaussian, in [0, inf).  # [N, 3]"""
        return eval_sh(self.sh[:, :1], None)

    # -- posing and rendering -----------------------------------------------------------------------

    def _check_parts(self, T_cam_parts: Tensor) -> tuple[Tensor, bool]:
        if not isinstance(T_cam_parts, Tensor) or T_cam_parts.shape[-3:] != (N_PARTS, 4, 4) \
                or T_cam_parts.ndim not in (3, 4):
            got = list(T_cam_parts.shape) if isinstance(T_cam_parts, Tensor) else type(T_cam_parts).__name__
            raise ShapeError(f"T_cam_parts: expected shape [B, {N_PARTS}, 4, 4] or [{N_PARTS}, 4, 4] "
                             f"(one transform per part {PARTS}), got {got}")
        unbatched = T_cam_parts.ndim == 3
        return (T_cam_parts.unsqueeze(0) if unbatched else T_cam_parts), unbatched

    def posed(self, T_cam_parts: Tensor) -> PosedGaussians:
        """Move every Gaussian with its part into the camera frame (differentiable w.r.t. the transforms).

        ``mean_cam = R_cam_part @ mean + t_cam_part`` and ``quat_cam = quat(R_cam_part) * quat``
        (Hamilton product) for the part of each Gaussian; docs/conventions.md for ``T_a_b``.

        Args:
            T_cam_parts: ``T_cam_part`` per part in :data:`PARTS` order.  # [B, 4, 4, 4] or [4, 4, 4]

        Returns:
            :class:`PosedGaussians` with ``[B, N, ...]`` tensors (no B when the input had none).
        """
        from surgcalib.render.pose import pose_by_parts

        T, unbatched = self._check_parts(T_cam_parts)
        T = T.to(dtype=self.dtype)
        # Per-part quaternions, then per Gaussian (numba on the CPU, torch otherwise; same maths).
        means, quats = pose_by_parts(T, self.means, self.quats, self.part_index)
        if unbatched:
            return PosedGaussians(means[0], quats[0])
        return PosedGaussians(means, quats)

    def colors(self, T_cam_parts: Tensor, means_cam: Tensor | None = None) -> Tensor:
        """Colour of every Gaussian as seen from the camera at the origin of the camera frame.

        With SH degree 0 this is the DC colour ``[N, 3]``; with higher degrees the viewing direction
        (camera centre to the Gaussian's centre) is rotated into the Gaussian's part frame, where the
        coefficients live, and the SH are evaluated per view ``[B, N, 3]``.

        Args:
            T_cam_parts: part transforms.  # [B, 4, 4, 4] or [4, 4, 4]
            means_cam: the posed centres if already computed.  # [B, N, 3]
        """
        if self.sh_degree == 0:
            return self.base_colors()
        T, unbatched = self._check_parts(T_cam_parts)
        T = T.to(dtype=self.dtype)
        if means_cam is None:
            means_cam = self.posed(T).means
        elif unbatched:
            means_cam = means_cam.unsqueeze(0)
        dirs_cam = means_cam / torch.linalg.vector_norm(means_cam, dim=-1, keepdim=True).clamp_min(1e-12)
        R_g = T[:, self.part_index, :3, :3]  # [B, N, 3, 3]
        dirs_part = (R_g.transpose(-1, -2) @ dirs_cam.unsqueeze(-1)).squeeze(-1)
        rgb = eval_sh(self.sh, dirs_part)
        return rgb[0] if unbatched else rgb

    def render(self, T_cam_parts: Tensor, camera: Any, *, backend: str = "auto", mode: str = "full",
               alpha_min: float | None = None, view_dependent: bool = True, label: int | None = None,
               n_labels: int | None = None) -> Any:
        """Render the posed model with the part as the label channel.

        Args:
            T_cam_parts: part transforms.  # [B, 4, 4, 4] or [4, 4, 4]
            camera: :class:`surgcalib.render.PinholeCamera`.
            backend: renderer backend ("auto", "torch", "numba", "gsplat").
            mode: "full" (colour, depth, labels), "silhouette" (alpha and labels only) or "alpha"
                (order-free alpha only, the cheapest; see :func:`surgcalib.render.rasterize`).
            alpha_min: per-pixel alpha cut-off (renderer default when None).
            view_dependent: evaluate the SH per view; False uses the DC colour only.
            label: when given, every Gaussian gets this label (e.g. the arm number) instead of its part.
            n_labels: number of label channels (default: 4 parts, or ``label + 1``).

        Returns:
            :class:`surgcalib.render.RenderOutput`; ``label_alpha[..., k]`` is part ``PARTS[k]``
            (or channel ``label``).
        """
        return render_scene([(self, T_cam_parts, label)], camera, backend=backend, mode=mode,
                            alpha_min=alpha_min, view_dependent=view_dependent, n_labels=n_labels)


def render_scene(instruments: Sequence[tuple[InstrumentModel, Tensor, int | None]], camera: Any, *,
                 backend: str = "auto", mode: str = "full", alpha_min: float | None = None,
                 view_dependent: bool = True, n_labels: int | None = None) -> Any:
    """Render several posed instruments in one rasterisation, so they occlude each other correctly.

    Args:
        instruments: ``(model, T_cam_parts [B, 4, 4, 4] or [4, 4, 4], label)`` per instrument. ``label``
            is the label channel of all its Gaussians, e.g. the arm number (1 for PSM1, 3 for PSM3,
            matching the mask values of docs/conventions.md); ``None`` labels by part (0..3), which only
            makes sense for one instrument. All must share the batch size, dtype and device.
        camera: :class:`surgcalib.render.PinholeCamera`.
        backend, mode, alpha_min, view_dependent: as in :meth:`InstrumentModel.render`.
        n_labels: label channels (default: ``max(label) + 1``, or 4 when labelled by part).

    Returns:
        :class:`surgcalib.render.RenderOutput` of the whole scene.
    """
    from surgcalib.render import rasterize

    if not instruments:
        raise ShapeError("render_scene: expected at least one (model, T_cam_parts, label) entry, got none")
    means, quats, scales, opac, cols, labels = [], [], [], [], [], []
    batch: tuple[int, bool] | None = None
    want_color = mode == "full"  # "silhouette" and "alpha" composite no colour
    for k, (model, T, label) in enumerate(instruments):
        T, unbatched = model._check_parts(T)
        if batch is None:
            batch = (T.shape[0], unbatched)
        elif batch != (T.shape[0], unbatched):
            raise ShapeError(f"render_scene: instrument {k} has T_cam_parts of batch {T.shape[0]}, "
                             f"expected {batch[0]} like the first one")
        posed = model.posed(T)
        means.append(posed.means)
        quats.append(posed.quats)
        scales.append(model.scales)
        opac.append(model.opacities)
        if want_color:
            c = model.colors(T, posed.means) if view_dependent else model.base_colors()
            cols.append(c.expand(T.shape[0], -1, -1) if c.ndim == 2 else c)
        if label is None and len(instruments) > 1:
            raise ShapeError("render_scene: give every instrument a label (its arm number) when there are several")
        labels.append(model.part_index if label is None else
                      torch.full((model.n,), int(label), dtype=torch.int64, device=model.device))
    lab = torch.cat(labels)
    if n_labels is None:
        n_labels = N_PARTS if instruments[0][2] is None else int(lab.max()) + 1
    colors = torch.cat(cols, dim=1) if want_color else None
    if colors is not None and (colors.shape[0] == 1 or not view_dependent
                               or all(m.sh_degree == 0 for m, _, _ in instruments)):
        colors = colors[0]  # one colour per Gaussian for every view
    kwargs: dict[str, Any] = dict(camera=camera, labels=lab, n_labels=n_labels, backend=backend, mode=mode)
    if alpha_min is not None:
        kwargs["alpha_min"] = alpha_min
    out = rasterize(torch.cat(means, dim=1), torch.cat(quats, dim=1), torch.cat(scales), torch.cat(opac),
                    colors, **kwargs)
    if batch[1]:
        out = type(out)(*(v[0] if isinstance(v, Tensor) else v for v in out))
    return out

