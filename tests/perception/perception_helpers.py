"""Helpers of the perception tests: tiny model configs and a drawn stand-in for a Recording."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from surgcalib.data.working import WorkingGeometry
from surgcalib.perception.augment import AugmentConfig
from surgcalib.perception.model import ModelConfig, ModelFile, PerceptionNet
from surgcalib.perception.refine_train import RefineTrainConfig
from surgcalib.perception.tipnet import TipRefiner, TipRefinerConfig

TINY = dict(input_size=(64, 64), widths=(8, 8, 12, 16, 16), blocks=(0, 0, 1, 1, 1), decoder_width=8)
NO_AUG = AugmentConfig(scale=1.0, rotate_deg=0, translate=0, brightness=0, contrast=0, saturation=0, hue_deg=0,
                       white_balance=0, specular_prob=0, blur_prob=0, noise_std=0)
TINY_REFINER = TipRefinerConfig(crop_size=32, zoom=2.0, widths=(8, 8, 8, 12, 12), decoder_width=8)
NO_REFINER = RefineTrainConfig(epochs=0)


class PeakRefiner(TipRefiner):
    """A tip refiner whose heatmap ignores the window: peaks at fixed window pixels ``(x, y)``, with
    the given logits (default 3 and 1), zero offsets; it checks the window's channel count."""

    def __init__(self, peaks, config: TipRefinerConfig = TINY_REFINER, logits=(3.0, 1.0)):
        super().__init__(config)
        self.peaks, self.logits = peaks, logits

    def forward(self, window):
        s = self.config.crop_size
        assert window.shape[1:] == (self.in_channels, s, s)
        heat = torch.full((window.shape[0], 1, s, s), -10.0)
        for (x, y), v in zip(self.peaks, self.logits):
            heat[:, 0, y, x] = v
        return heat, torch.zeros(window.shape[0], 1, 2, s, s)


def constant_model(heat_bias: list[float], mask_class: int = 1) -> ModelFile:
    """A model whose heads ignore the image: constant heatmaps ``heat_bias`` (one logit per channel), zero
    offsets, one mask class."""
    cfg = ModelConfig(**TINY)
    net = PerceptionNet(cfg).eval()
    with torch.no_grad():
        for head in (net.heat_head, net.offset_head, net.mask_head):
            head.weight.zero_()
            head.bias.zero_()
        net.heat_head.bias.copy_(torch.tensor(heat_bias))
        net.mask_head.bias[mask_class] = 5.0
    return ModelFile(net, cfg)


def draw_scene(rng: np.random.Generator, size: tuple[int, int]):
    """A frame with two bar-shaped 'instruments': image, mask (0/1/3), keypoints [14, 2] (NaN missing)."""
    w, h = size
    img = np.empty((h, w, 3), np.uint8)
    img[...] = (150, 70, 60)
    img = np.clip(img + rng.normal(0, 8, img.shape), 0, 255).astype(np.uint8)
    mask = np.zeros((h, w), np.uint8)
    kp = np.full((14, 2), np.nan)
    for arm, (x_edge, colour, base) in {1: (w - 1, (210, 210, 220), 0), 3: (0, (60, 60, 70), 7)}.items():
        pivot = np.array([w * (0.62 if arm == 1 else 0.38) + rng.uniform(-3, 3), h * 0.5 + rng.uniform(-6, 6)])
        start = np.array([x_edge, h * rng.uniform(0.1, 0.3)])
        d = (pivot - start) / np.linalg.norm(pivot - start)
        thick = max(2, w // 16)
        cv2.line(img, tuple(start.astype(int)), tuple(pivot.astype(int)), colour, thick)
        cv2.line(mask, tuple(start.astype(int)), tuple(pivot.astype(int)), arm, thick)
        n = np.array([-d[1], d[0]])
        tips = [pivot + d * w * 0.08 + n * w * 0.03, pivot + d * w * 0.08 - n * w * 0.03]
        for t in tips:
            cv2.line(img, tuple(pivot.astype(int)), tuple(t.astype(int)), colour, 2)
            cv2.line(mask, tuple(pivot.astype(int)), tuple(t.astype(int)), arm, 2)
        kp[base + 0] = pivot - d * w * 0.12
        kp[base + 1] = pivot - d * w * 0.05
        kp[base + 2] = pivot
        kp[base + 3], kp[base + 4] = tips
    return img, mask, np.round(kp)


class DrawnRecording:
    """The part of :class:`surgcalib.data.Recording` that perception uses, drawn in memory."""

    def __init__(self, n_frames: int = 6, size: tuple[int, int] = (96, 80), seed: int = 0, video: int = 7,
                 folder: Path | None = None, masks: bool = True):
        rng = np.random.default_rng(seed)
        self.video, self.n_frames, self.size, self.raw_size = video, n_frames, size, size
        self.folder = folder or Path(f"/drawn/{video:06d}")
        self.arms = ("PSM1", "PSM3")
        scenes = [draw_scene(rng, size) for _ in range(n_frames)]
        self.images = [s[0] for s in scenes]
        self.masks = [s[1] for s in scenes] if masks else None
        self.kp_left = np.stack([s[2] for s in scenes])
        self.geometry = WorkingGeometry(native_size=size, size=size, undistort=False, intrinsics={})

    def frame(self, n: int, side: str = "left") -> np.ndarray:
        return self.images[n]

    def iter_frames(self, indices=None, side: str = "left"):
        for n in range(self.n_frames) if indices is None else indices:
            yield int(n), self.images[int(n)]

    def mask(self, n: int, side: str = "left"):
        return None if self.masks is None else self.masks[n]

    def close(self) -> None:
        pass
