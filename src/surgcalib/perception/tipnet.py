"""The tip refiner's network and its architecture config (the second stage of :mod:`surgcalib.perception.refine`).

:class:`TipRefiner` is a small encoder-decoder like :class:`~surgcalib.perception.model.PerceptionNet`
with a stride-1 stem, so that its heads see the window at full resolution: a window
``[B, C, S, S]`` (float in [0, 1]: RGB, with ``arm_mask`` a fourth channel, the probability that a
pixel belongs to the arm whose tips are sought, and with ``other_mask`` a fifth, that it belongs to
another arm) gives one heatmap channel holding that arm's two jaw tips
``[B, 1, S, S]`` (logits) and their sub-pixel offsets ``[B, 1, 2, S, S]`` (window pixels).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from surgcalib.errors import ConfigError
from surgcalib.perception.blocks import ResSep, SepConv, UpBlock, bn_act


@dataclass
class TipRefinerConfig:
    """Architecture and window of :class:`TipRefiner` (stored in the model file)."""

    crop_size: int = 128
    """Window side in window pixels (a multiple of 16)."""
    zoom: float = 1.25
    """Window pixels per pixel of the main network's input: 1.25 (a 640x512 frame behind a 320x256 input
    is resized to 400x320, so that the window spans 205 raw pixels). Windows of the raw pixels (2, the
    default before 2026-12-18) see less of the instrument around the jaws: tips PCK@5px 0.866 / 0.871 on
    two unseen test sets, against 0.879 / 0.882 at 1.5 and 0.880 / 0.886 at 1.25, behind the same main
    network (``benchmarks/results/perception.md``, twelfth session). Finer over the same field, 1.6 with a
    160 px window, was worse on unmarked frames too (0.875 / 0.875 against 0.887 / 0.880; seventeenth)."""
    widths: tuple[int, ...] = (16, 24, 48, 96, 128)
    """Channels at strides 1 (stem), 2, 4, 8, 16 of the window: wide where the grid is small, which costs
    little (the default before 2026-12-19 was (16, 24, 32, 48, 64), for about a fifth less training time;
    ``benchmarks/results/perception.md``, fourteenth session)."""
    decoder_width: int = 24
    """Channels of the stride-1 decoder output that feeds the heads."""
    arm_mask: bool = True
    """Take the arm's mask as a fourth input channel (the main network's mask probability at detection,
    the labelled mask in training), so that in a window holding both instruments the refiner finds the
    tips of the arm it is asked for (``benchmarks/results/perception.md``). Model files made before
    this field have refiners without it."""
    orient: bool = False
    """Turn each window so that the jaw axis (from the arm's jaw pivot, id 3 / 10, to the midpoint of its
    tips) points up: the main network's pivot at detection (where it is confident; otherwise the window
    stays upright), the labelled one in training (where it is unlabelled, a random angle). The refiner then
    sees the two jaws either side of the window's vertical axis. Off by default: it placed tips more closely
    but missed more where the main network's axis was missing or off (tips PCK@5px 0.845 / 0.872 against
    0.866 / 0.871; ``benchmarks/results/perception.md``). Model files made before this field have upright
    windows."""
    other_mask: bool = False
    """With ``arm_mask``, take as a fifth channel the mask of the other instruments (the sum of the other
    arms' mask probabilities at detection, their labelled masks in training), so that the refiner sees
    which metal in the window belongs to another arm. Off: tips PCK@5px 0.885 / 0.874 on two unseen
    test sets against the default's 0.887 / 0.880 (another seed of the default: 0.878 / 0.869;
    ``benchmarks/results/perception.md``, eighteenth session). Model files made before this field have
    refiners without it."""
    mask_blur: float = 4.0
    """Std (main-input pixels) of the Gaussian blur applied to the arm mask before it is windowed, in
    training and detection alike: trained on sharp labelled masks, the refiner reads the tips off the
    mask's outline, which a predicted mask does not draw as well (``benchmarks/results/perception.md``)."""

    def __post_init__(self) -> None:
        self.widths = tuple(int(v) for v in self.widths)
        self.crop_size = int(self.crop_size)
        if self.crop_size % 16 or self.crop_size <= 0:
            raise ConfigError(f"TipRefinerConfig.crop_size must be a positive multiple of 16; got {self.crop_size}")
        if len(self.widths) != 5:
            raise ConfigError(f"TipRefinerConfig.widths needs 5 entries; got {self.widths}")
        if self.mask_blur < 0:
            raise ConfigError(f"TipRefinerConfig.mask_blur must be >= 0; got {self.mask_blur}")
        if self.other_mask and not self.arm_mask:
            raise ConfigError("TipRefinerConfig.other_mask needs arm_mask: the other instruments' mask is a fifth channel")
        if not self.zoom > 0:
            raise ConfigError(f"TipRefinerConfig.zoom must be > 0; got {self.zoom}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-python dict (lists, ints) for saving."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "config") -> TipRefinerConfig:
        """Build from a dict; unknown keys raise :class:`ConfigError` naming ``source``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(f"{source}: unknown tip-refiner keys {sorted(unknown)}; expected some of {sorted(names)}")
        return cls(**d)


class TipRefiner(nn.Module):
    """Window ``[B, C, S, S]`` float in [0, 1] (C = 3, 4 with ``arm_mask``, 5 with ``other_mask``) -> (heatmap logits
    ``[B, 1, S, S]``, offsets ``[B, 1, 2, S, S]``)."""

    def __init__(self, config: TipRefinerConfig | None = None):
        super().__init__()
        self.config = config or TipRefinerConfig()
        w = self.config.widths
        c = self.in_channels  # normalisation of RGB and of the masks (0/1 -> -1/1)
        mean, std = [0.45, 0.35, 0.35, 0.5, 0.5], [0.25, 0.25, 0.25, 0.5, 0.5]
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
        """Input channels: RGB, plus the arm mask with ``config.arm_mask`` and the other instruments' with
        ``config.other_mask``."""
        return 3 + int(self.config.arm_mask) + int(self.config.other_mask)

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
