"""The tip refiner's network and its architecture config (the second stage of :mod:`surgcalib.perception.refine`).

:class:`TipRefiner` is a small encoder-decoder like :class:`~surgcalib.perception.model.PerceptionNet`
with a stride-1 stem, so that its heads see the window at full resolution: a window
``[B, C, S, S]`` (float in [0, 1]: RGB and, with ``arm_mask``, a fourth channel, the probability that a
pixel belongs to the arm whose tips are sought) gives one heatmap channel holding that arm's two jaw tips
``[B, 1, S, S]`` (logits) and their sub-pixel offsets ``[B, 1, 2, S, S]`` (window pixels).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from surgcalib.dataclass_io import from_dict
from surgcalib.errors import ConfigError
from surgcalib.perception.blocks import ResSep, SepConv, UpBlock, bn_act
from surgcalib.perception.removed import REFINER_OPTIONS, drop_removed


@dataclass
class TipRefinerConfig:
    """Architecture and window of :class:`TipRefiner` (stored in the model file)."""

    crop_size: int = 128
    """Window side in window pixels (a multiple of 16)."""
    zoom: float = 1.25
    """Window pixels per pixel of the main network's input: a 640x512 frame behind a 320x256 input is
    resized to 400x320, and the 128 px window spans 205 raw pixels: it sees the jaws with enough of the
    instrument around them (docs/decisions/0003-tip-refiner-defaults.md)."""
    widths: tuple[int, ...] = (16, 24, 48, 96, 128)
    """Channels at strides 1 (stem), 2, 4, 8, 16 of the window: wide where the grid is small, which costs
    little."""
    decoder_width: int = 24
    """Channels of the stride-1 decoder output that feeds the heads."""
    arm_mask: bool = True
    """Take the arm's mask as a fourth input channel (the main network's mask probability at detection,
    the labelled mask in training), so that in a window holding both instruments the refiner finds the
    tips of the arm it is asked for."""
    mask_blur: float = 4.0
    """Std (main-input pixels) of the Gaussian blur applied to the arm mask before it is windowed, in
    training and detection alike: trained on sharp labelled masks, the refiner would read the tips off the
    mask's outline, which a predicted mask does not draw as well."""

    def __post_init__(self) -> None:
        self.widths = tuple(int(v) for v in self.widths)
        self.crop_size = int(self.crop_size)
        if self.crop_size % 16 or self.crop_size <= 0:
            raise ConfigError(f"TipRefinerConfig.crop_size must be a positive multiple of 16; got {self.crop_size}")
        if len(self.widths) != 5:
            raise ConfigError(f"TipRefinerConfig.widths needs 5 entries; got {self.widths}")
        if self.mask_blur < 0:
            raise ConfigError(f"TipRefinerConfig.mask_blur must be >= 0; got {self.mask_blur}")
        if not self.zoom > 0:
            raise ConfigError(f"TipRefinerConfig.zoom must be > 0; got {self.zoom}")


def saved_refiner_config(data: dict[str, Any], source: str) -> TipRefinerConfig:
    """The :class:`TipRefinerConfig` a model file stores (``source`` names it in errors): one saved before
    the arm-mask input has none, and the removed options are dropped at their inert value
    (:mod:`~surgcalib.perception.removed`)."""
    fix = ("its refiner needs that option: retrain the refiner with the defaults (train-perception --resume "
           "from the run's MODEL.ckpt trains the refiner stage only)")
    data = drop_removed({"arm_mask": False, **data}, REFINER_OPTIONS, source, "tip_refiner.config.", fix)
    return from_dict(TipRefinerConfig, data, source, "tip_refiner.config.")


class TipRefiner(nn.Module):
    """Window ``[B, C, S, S]`` float in [0, 1] (C = 3, 4 with ``arm_mask``) -> (heatmap logits
    ``[B, 1, S, S]``, offsets ``[B, 1, 2, S, S]``)."""

    def __init__(self, config: TipRefinerConfig | None = None):
        super().__init__()
        self.config = config or TipRefinerConfig()
        w = self.config.widths
        c = self.in_channels  # normalisation of RGB and of the masks (0/1 -> -1/1)
        mean, std = [0.45, 0.35, 0.35, 0.5], [0.25, 0.25, 0.25, 0.5]
        self.register_buffer("mean", torch.tensor(mean[:c]).view(1, c, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std[:c]).view(1, c, 1, 1), persistent=False)
        self.stem = nn.Sequential(nn.Conv2d(c, w[0], 3, 1, 1, bias=False), *bn_act(w[0]))
        blocks = (1, 1, 2, 2)
        self.encoder = nn.ModuleList(
            nn.Sequential(SepConv(w[i], w[i + 1], 2), *[ResSep(w[i + 1], 2 if (i == 3 and k) else 1)
                                                         for k in range(blocks[i])])
            for i in range(4))
        d = self.config.decoder_width
        ups, cin = [], w[4]
        for k in range(4):
            skip = w[3 - k]
            cout = d if k == 3 else max(d, skip)
            ups.append(UpBlock(cin, skip, cout))
            cin = cout
        self.decoder = nn.ModuleList(ups)
        self.head = SepConv(d, d)
        self.heat_head = nn.Conv2d(d, 1, 1)
        self.offset_head = nn.Conv2d(d, 2, 1)
        nn.init.constant_(self.heat_head.bias, -4.6)  # p ~ 0.01 at the start (focal-loss prior)
        nn.init.zeros_(self.offset_head.weight)
        nn.init.zeros_(self.offset_head.bias)

    @property
    def in_channels(self) -> int:
        """Input channels: RGB, plus the arm mask with ``config.arm_mask``."""
        return 3 + int(self.config.arm_mask)

    def forward(self, window: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.stem((window - self.mean) / self.std)
        feats = [x]
        for stage in self.encoder:
            x = stage(x)
            feats.append(x)
        for k, up in enumerate(self.decoder):
            x = up(x, feats[3 - k])
        x = self.head(x)
        off = self.offset_head(x)
        return self.heat_head(x), off.view(off.shape[0], 1, 2, *off.shape[-2:])
