"""The built-in perception network and its saved-model file.

:class:`PerceptionNet` is a small encoder-decoder of depthwise-separable residual blocks (BatchNorm,
ReLU) in pure PyTorch. From an RGB image ``[B, 3, H, W]`` (``H, W`` = :attr:`ModelConfig.input_size`)
it predicts, on a grid of stride :attr:`ModelConfig.head_stride`:

- ``mask``: per-class instrument logits (background / PSM1 / PSM3), upsampled to the input size;
- ``heatmap``: keypoint logits, one channel per entry of :data:`~surgcalib.perception.layout.KEYPOINT_CHANNELS`;
- ``offset``: per-channel sub-cell offsets ``(dx, dy)`` in grid cells, trained on the 3x3 cells around
  each keypoint so that a peak found one cell off still lands on the point.

The model file is ``torch.save`` of a plain dict (no pickled classes)::

    {"format": "surgcalib-perception", "version": 2, "config": {...ModelConfig...},
     "state_dict": {...}, "train_info": {...},
     "tip_refiner": {"config": {...TipRefinerConfig...}, "state_dict": {...}}}   # optional

Version 1 files (before the tip refiner) have no ``tip_refiner`` and still load, and so does a refiner
config that names options since removed, where they are off (:mod:`~surgcalib.perception.removed`).

:func:`load_model` checks every part and raises :class:`~surgcalib.errors.ConfigError` naming the file
and what was wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from surgcalib.dataclass_io import from_dict, to_dict
from surgcalib.errors import ConfigError
from surgcalib.io import atomic_path
from surgcalib.perception.blocks import ResSep, SepConv, UpBlock, bn_act
from surgcalib.perception.layout import N_CHANNELS, N_CLASSES
from surgcalib.perception.tipnet import TipRefiner, saved_refiner_config

FORMAT = "surgcalib-perception"
VERSION = 2


@dataclass
class ModelConfig:
    """Architecture of :class:`PerceptionNet` (stored in the model file)."""

    input_size: tuple[int, int] = (320, 256)
    """Network input (W, H) in pixels; frames are resized to it. Both must be multiples of 32."""
    widths: tuple[int, ...] = (16, 32, 64, 128, 192)
    """Channels of the encoder stages at strides 2, 4, 8, 16, 32: the deep stages are the wide ones because
    their grids are small, where channels cost least (docs/decisions/0010-perception-network-defaults.md).
    Model files keep the widths they were trained with."""
    blocks: tuple[int, ...] = (1, 1, 2, 2, 2)
    """Residual blocks per encoder stage (after the strided one)."""
    decoder_width: int = 32
    """Channels of the decoder output that feeds the heads."""
    head_stride: int = 2
    """Stride of the heatmap/offset grid w.r.t. the input (2 or 4)."""

    def __post_init__(self) -> None:
        self.input_size = tuple(int(v) for v in self.input_size)  # type: ignore[assignment]
        self.widths = tuple(int(v) for v in self.widths)
        self.blocks = tuple(int(v) for v in self.blocks)
        if len(self.input_size) != 2 or any(v % 32 or v <= 0 for v in self.input_size):
            raise ConfigError(f"ModelConfig.input_size must be (W, H), multiples of 32; got {self.input_size}")
        if len(self.widths) != 5 or len(self.blocks) != 5:
            raise ConfigError(f"ModelConfig.widths and .blocks need 5 entries; got {self.widths}, {self.blocks}")
        if self.head_stride not in (2, 4):
            raise ConfigError(f"ModelConfig.head_stride must be 2 or 4; got {self.head_stride}")


class PerceptionOutput(NamedTuple):
    """Raw network outputs (logits), see the module docstring."""

    mask: torch.Tensor  # [B, N_CLASSES, H, W]  (input size)
    heatmap: torch.Tensor  # [B, N_CHANNELS, H/s, W/s]
    offset: torch.Tensor  # [B, N_CHANNELS, 2, H/s, W/s]  (dx, dy) in grid cells


class PerceptionNet(nn.Module):
    """Multi-task encoder-decoder: instrument masks + keypoint heatmaps/offsets.

    Args:
        config: the architecture.

    Input images are float in [0, 1], ``[B, 3, H, W]`` RGB at ``config.input_size``; normalisation
    happens inside.
    """

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config or ModelConfig()
        w, nb = self.config.widths, self.config.blocks
        self.register_buffer("mean", torch.tensor([0.45, 0.35, 0.35]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.25, 0.25, 0.25]).view(1, 3, 1, 1), persistent=False)
        stages = [nn.Sequential(nn.Conv2d(3, w[0], 3, 2, 1, bias=False), *bn_act(w[0]),
                                *[ResSep(w[0]) for _ in range(nb[0])])]
        for i in range(1, 5):
            dil = [1 if (i < 4 or k % 2 == 0) else 2 for k in range(nb[i])]
            stages.append(nn.Sequential(SepConv(w[i - 1], w[i], 2), *[ResSep(w[i], d) for d in dil]))
        self.encoder = nn.ModuleList(stages)
        d = self.config.decoder_width
        n_up = 4 if self.config.head_stride == 2 else 3  # up to stride 2 or 4
        ups, cin = [], w[4]
        for k in range(n_up):
            skip = w[3 - k]
            cout = d if k == n_up - 1 else max(d, skip)
            ups.append(UpBlock(cin, skip, cout))
            cin = cout
        self.decoder = nn.ModuleList(ups)

        # one shared separable 3x3 layer, then a 1x1 projection per task
        self.head = SepConv(d, d)
        self.mask_head = nn.Conv2d(d, N_CLASSES, 1)
        self.heat_head = nn.Conv2d(d, N_CHANNELS, 1)
        self.offset_head = nn.Conv2d(d, 2 * N_CHANNELS, 1)
        # focal-loss prior: start every heatmap near p = 0.01 so early training is stable
        nn.init.constant_(self.heat_head.bias, -math.log(99.0))
        nn.init.zeros_(self.offset_head.weight)
        nn.init.zeros_(self.offset_head.bias)

    def forward(self, image: torch.Tensor) -> PerceptionOutput:
        """Args: image ``[B, 3, H, W]`` float in [0, 1]. Returns :class:`PerceptionOutput` (logits)."""
        x = (image - self.mean) / self.std
        feats = []
        for stage in self.encoder:
            x = stage(x)
            feats.append(x)
        x = feats[-1]
        for k, up in enumerate(self.decoder):
            x = up(x, feats[3 - k])
        x = self.head(x)
        mask = self.mask_head(x)
        mask = F.interpolate(mask, size=image.shape[-2:], mode="bilinear", align_corners=False)
        heat = self.heat_head(x)
        off = self.offset_head(x)
        off = off.view(off.shape[0], N_CHANNELS, 2, *off.shape[-2:])
        return PerceptionOutput(mask, heat, off)


@dataclass
class ModelFile:
    """A loaded model file: the network (eval mode) plus what was stored beside it."""

    model: PerceptionNet
    config: ModelConfig
    train_info: dict[str, Any] = field(default_factory=dict)
    version: int = VERSION
    path: str = ""
    refiner: TipRefiner | None = None
    """The jaw-tip second stage (eval mode), where the file has one."""


def save_model(path: str | Path, model: PerceptionNet, train_info: dict[str, Any] | None = None,
               refiner: TipRefiner | None = None) -> None:
    """Write a model file atomically (temporary file + ``os.replace``).

    Args:
        path: destination (``.pt``).
        model: the network; its :class:`ModelConfig` is stored with it.
        train_info: JSON-like facts about the training (config, wall time, data, losses).
        refiner: the jaw-tip second stage, if trained.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FORMAT,
        "version": VERSION,
        "config": to_dict(model.config),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "train_info": dict(train_info or {}),
    }
    if refiner is not None:
        blob["tip_refiner"] = {"config": to_dict(refiner.config),
                               "state_dict": {k: v.detach().cpu() for k, v in refiner.state_dict().items()}}
    with atomic_path(path) as tmp:
        torch.save(blob, tmp)


def load_model(path: str | Path, map_location: str | torch.device = "cpu") -> ModelFile:
    """Read and validate a model file written by :func:`save_model`.

    Raises:
        ConfigError: missing/unreadable file, wrong format tag, newer version, bad config, or a
            state dict that does not fit the stored architecture; the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: model file not found")
    try:
        blob = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt/foreign file
        raise ConfigError(f"{path}: not a readable torch file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        got = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise ConfigError(f"{path}: not a surgcalib perception model (format {got!r}, expected {FORMAT!r})")
    version = blob.get("version")
    if not isinstance(version, int) or version > VERSION or version < 1:
        raise ConfigError(f"{path}: model file version {version!r}; this surgcalib reads versions 1..{VERSION}")
    for key in ("config", "state_dict"):
        if not isinstance(blob.get(key), dict):
            raise ConfigError(f"{path}: model file lacks a '{key}' dict")
    config = from_dict(ModelConfig, blob["config"], str(path), "config.")
    model = PerceptionNet(config)
    try:
        model.load_state_dict(blob["state_dict"], strict=True)
    except RuntimeError as exc:
        raise ConfigError(f"{path}: weights do not match the stored architecture: {exc}") from exc
    model.eval()
    refiner = None
    if blob.get("tip_refiner") is not None:
        part = blob["tip_refiner"]
        if not isinstance(part, dict) or not isinstance(part.get("config"), dict) \
                or not isinstance(part.get("state_dict"), dict):
            raise ConfigError(f"{path}: 'tip_refiner' must hold a 'config' and a 'state_dict' dict")
        refiner = TipRefiner(saved_refiner_config(part["config"], str(path)))
        try:
            refiner.load_state_dict(part["state_dict"], strict=True)
        except RuntimeError as exc:
            raise ConfigError(f"{path}: tip-refiner weights do not match its stored architecture: {exc}") from exc
        refiner.eval()
    return ModelFile(model, config, dict(blob.get("train_info") or {}), version, str(path), refiner)
