"""The jaw-tip refiner's stage of a perception training run (:mod:`~surgcalib.perception.train`).

The refiner trains on labelled windows, not on the main network's output, so it can train in a second
process while the main network trains (``tip_refiner.parallel``): a fresh interpreter (``spawn``) that
gets a copy of the frames through a pipe, not a fork, because a forked child of a process that runs other
threads (tqdm's monitor, a test runner's) inherits every lock they held at that instant, held for ever.
Otherwise it trains after the main network. Either way it checkpoints after each of its epochs to
``MODEL.tips.ckpt`` and the model file is written once more with both networks.
"""

from __future__ import annotations

import multiprocessing
import time
from pathlib import Path
from typing import Any

import torch

from surgcalib.errors import ConfigError
from surgcalib.perception.dataset import FrameSet
from surgcalib.perception.model import PerceptionNet, save_model
from surgcalib.perception.refine_train import train_refiner
from surgcalib.perception.train_config import (
    PerceptionTrainConfig,
    date_stamp,
    tip_checkpoint_path,
    tip_size,
)
from surgcalib.perception.window import frame_scale
from surgcalib.runtime import retain_freed_memory


def join_refiner(worker: multiprocessing.process.BaseProcess, out: Path) -> float:
    """Wait for the refiner process; returns the seconds waited, or raises where it failed."""
    t0 = time.perf_counter()
    worker.join()
    if worker.exitcode != 0:
        raise RuntimeError(f"the tip-refiner process failed (exit code {worker.exitcode}; its error is above); "
                           f"the main network is saved in {out} and {tip_checkpoint_path(out)} holds the "
                           "refiner's finished epochs: run again with resume to go on")
    return time.perf_counter() - t0


def refiner_alongside(config: PerceptionTrainConfig, stop_after: int | None, time_limit_s: float | None) -> bool:
    """Whether this call trains the tip refiner in a second process while the main network trains."""
    return config.tip_refiner.epochs > 0 and config.tip_refiner.parallel and stop_after is None and time_limit_s is None


def refiner_process(frames: FrameSet, config: PerceptionTrainConfig, out: Path, resume: bool, progress: bool) -> None:
    """The second process's work: train the refiner, leaving it in its checkpoint beside ``out``."""
    torch.set_num_threads(1)
    fit_refiner(frames, config, out, resume, progress, position=1)


def check_tip_frames(frames: FrameSet, config: PerceptionTrainConfig) -> None:
    """Refuse ``frames`` without the tip refiner's frames at :func:`tip_size` (a clear error before any training)."""
    size = tip_size(config)
    if frames.tip_images is None or frames.tip_points is None or frames.tip_images.shape[1:3] != (size[1], size[0]):
        got = None if frames.tip_images is None else f"{frames.tip_images.shape[2]}x{frames.tip_images.shape[1]}"
        raise ConfigError(f"the tip refiner trains on frames at {size[0]}x{size[1]} (got {got}): collect them with "
                          f"frames_from_recordings(..., tip_size={size}), or set tip_refiner.epochs: 0")


def fit_refiner(frames: FrameSet, config: PerceptionTrainConfig, out: Path, resume: bool, progress: bool,
                position: int = 0):
    """:func:`~surgcalib.perception.refine_train.train_refiner` on ``frames`` (collected with
    ``tip_size=tip_size(config)``) by ``config.tip_refiner``, seeded by ``config.seed``, with its checkpoint
    beside ``out`` (:func:`tip_checkpoint_path`); returns (the refiner, its per-epoch history)."""
    check_tip_frames(frames, config)
    retain_freed_memory()
    base = frame_scale(config.tip_refiner.refiner, config.model.input_size[0], tip_size(config)[0])
    return train_refiner(frames.tip_images, frames.tip_points, config.tip_refiner, base, seed=config.seed,
                         checkpoint=tip_checkpoint_path(out), resume=resume, progress=progress,
                         masks=frames.masks, has_mask=frames.has_mask, position=position)


def train_tip_stage(frames: FrameSet, config: PerceptionTrainConfig, model: PerceptionNet, out: Path, resume: bool,
                     progress: bool, info: dict[str, Any], wall: float, cpu: float,
                     waited: float | None = None) -> tuple[float, float]:
    """Train the tip refiner after the main network (or, ``waited`` seconds after the main network
    finished, collect the one a second process trained alongside it) and write the model file with both;
    returns the total (wall, CPU) training seconds."""
    refiner, hist = fit_refiner(frames, config, out, resume, progress)
    wall += hist[-1]["wall_time_s"] if waited is None else waited
    cpu += hist[-1]["cpu_time_s"]
    save_model(out, model, {**info, "complete": True, "tip_refiner_history": hist, "train_wall_time_s": wall,
                            "train_cpu_time_s": cpu, "tip_refiner_alongside": waited is not None,
                            "date": date_stamp()}, refiner)
    return wall, cpu
