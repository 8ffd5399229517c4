"""The configuration of a perception training run, as given and as a model file stores it, and the
files a run writes beside its model (checkpoints)."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from surgcalib.dataclass_io import from_dict, load_mapping
from surgcalib.perception.augment import AugmentConfig
from surgcalib.perception.model import ModelConfig
from surgcalib.perception.refine_train import RefineTrainConfig, saved_refine_config
from surgcalib.perception.window import frame_size


@dataclass
class PerceptionTrainConfig:
    """Everything that decides a training run (stored in the model file's ``train_info``)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    """Network architecture and input size."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Augmentation strengths."""
    epochs: int = 12
    """Passes over the training frames (docs/decisions/0010-perception-network-defaults.md)."""
    batch_size: int = 8
    """Frames per optimiser step."""
    lr: float = 3e-3
    """Peak AdamW learning rate (after warm-up, then cosine to ``lr * final_lr_fraction``)."""
    final_lr_fraction: float = 0.02
    """Learning rate at the end of the cosine, as a fraction of ``lr``."""
    warmup_steps: int = 100
    """Linear warm-up steps (at most a tenth of all steps, so that short runs still anneal)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    heatmap_sigma: float = 1.5
    """Std of the target Gaussians, in heatmap cells."""
    loss_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Weights of (heatmap focal, offset L1, mask cross-entropy, mask Dice)."""
    mask_tip_weight: float = 1.0
    """Cross-entropy weight of the mask pixels within ``mask_tip_radius`` of a labelled jaw tip (1: none;
    a higher weight trades tip accuracy for the masks, docs/decisions/0010-perception-network-defaults.md)."""
    mask_tip_radius: float = 6.0
    """That radius, in input pixels."""
    frame_step: int = 1
    """Use every ``frame_step``-th frame of each training video (before the ``max_frames_per_video`` cap)."""
    max_frames_per_video: int | None = 150
    """Cap on frames per video, evenly spread over the video (at 30 fps neighbours are near-duplicates:
    150 of a 1000-frame SurgPose video are every ~7th frame); None = no cap."""
    seed: int = 0
    """Seed of initialisation, sample order and augmentation."""
    threads: int = 2
    """torch CPU threads."""
    checkpoint_every: int = 1
    """Write the checkpoint and the model file every this many epochs (and always after the last)."""
    tip_refiner: RefineTrainConfig = field(default_factory=RefineTrainConfig)
    """The jaw-tip second stage, trained after the main network (``epochs: 0`` for none)."""

    @classmethod
    def from_file(cls, path: str | Path) -> PerceptionTrainConfig:
        """Read a YAML or JSON file holding (part of) the config; errors name the file and the field."""
        return from_dict(cls, load_mapping(path), str(path))


def saved_train_config(data: dict[str, Any], source: str) -> PerceptionTrainConfig:
    """The :class:`PerceptionTrainConfig` a model file's ``train_info`` or a checkpoint stores (``source``
    names it in errors), its tip refiner's read by :func:`~surgcalib.perception.refine_train.saved_refine_config`."""
    data = dict(data)
    tip = data.pop("tip_refiner", None)
    config = from_dict(PerceptionTrainConfig, data, source)
    if tip is None:
        return config
    return dataclasses.replace(config, tip_refiner=saved_refine_config(tip, source, "tip_refiner."))


def checkpoint_path(model_path: str | Path) -> Path:
    """The checkpoint beside a model file: ``MODEL.pt`` -> ``MODEL.ckpt``."""
    return Path(model_path).with_suffix(".ckpt")


def tip_checkpoint_path(model_path: str | Path) -> Path:
    """The tip refiner's checkpoint beside a model file: ``MODEL.pt`` -> ``MODEL.tips.ckpt``."""
    return Path(model_path).with_suffix(".tips.ckpt")


def tip_size(config: PerceptionTrainConfig) -> tuple[int, int] | None:
    """The frame size (W, H) the tip refiner trains on (its zoom times the input), or None without one."""
    if config.tip_refiner.epochs <= 0:
        return None
    return frame_size(config.tip_refiner.refiner, config.model.input_size)


def date_stamp() -> str:
    """The current UTC time as ISO 8601 to the second (the ``date`` of a model file's ``train_info``)."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
