"""Training the perception network from recordings.

Two stages: the main network (:class:`~surgcalib.perception.model.PerceptionNet`) and, when
``tip_refiner.epochs > 0``, the jaw-tip refiner on the tips' windows (:mod:`~surgcalib.perception.train_tips`:
in a second process alongside the main network with ``tip_refiner.parallel``, so that a run takes about as
long as the longer of the two; otherwise, and in a call that stops before the main stage ends
(``stop_after``, ``time_limit_s``), after it).

One epoch is one pass over the training frames in a seeded random order. Each sample is augmented
(:mod:`~surgcalib.perception.augment`), the batch loss is :func:`~surgcalib.perception.losses.perception_loss`,
the optimiser AdamW with a linear warm-up and a cosine decay over all steps. After every epoch the
trainer writes, atomically, a checkpoint ``MODEL.ckpt`` (weights, optimiser, scheduler, random states,
history, wall time so far) and the model file itself, so a killed run leaves a usable model and
``resume=True`` continues where it stopped with the same result as an uninterrupted run.
"""

from __future__ import annotations

import multiprocessing
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from surgcalib.dataclass_io import from_dict, to_dict
from surgcalib.errors import ConfigError
from surgcalib.io import atomic_path
from surgcalib.perception.augment import augment
from surgcalib.perception.checkpoint import restore_training_state, training_state
from surgcalib.perception.dataset import FrameSet
from surgcalib.perception.losses import perception_loss
from surgcalib.perception.model import ModelFile, PerceptionNet, load_model, save_model
from surgcalib.perception.train_config import (
    PerceptionTrainConfig,
    checkpoint_path,
    date_stamp,
    saved_train_config,
    tip_checkpoint_path,
    tip_size,
)
from surgcalib.perception.train_tips import (
    check_tip_frames,
    fit_refiner,
    join_refiner,
    refiner_alongside,
    refiner_process,
    train_tip_stage,
)

__all__ = ["PerceptionTrainConfig", "TrainResult", "checkpoint_path", "fit_refiner", "saved_train_config",
           "tip_checkpoint_path", "tip_size", "train_perception"]


@dataclass
class TrainResult:
    """What a training run produced."""

    model_path: Path
    checkpoint_path: Path
    epochs_done: int
    wall_time_s: float
    history: list[dict[str, float]]


def _batch(frames: FrameSet, idx: np.ndarray, rng: np.random.Generator, cfg: PerceptionTrainConfig):
    imgs, masks, peaks = [], [], []
    for i in idx:
        m = frames.masks[i] if frames.has_mask[i] else None
        img, m, p = augment(rng, frames.images[i], m, frames.peaks[i], cfg.augment)
        imgs.append(img)
        masks.append(m if m is not None else np.zeros(img.shape[:2], np.uint8))
        peaks.append(p)
    x = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float().div_(255.0)
    return (x, torch.from_numpy(np.stack(peaks)), torch.from_numpy(np.stack(masks)).long(),
            torch.from_numpy(frames.has_mask[idx].copy()))


def _lr_lambda(cfg: PerceptionTrainConfig, total_steps: int):
    warm = max(1, min(cfg.warmup_steps, total_steps // 10))

    def f(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        t = (step - warm) / max(1, total_steps - warm)
        lo = cfg.final_lr_fraction
        return float(lo + (1 - lo) * 0.5 * (1 + np.cos(np.pi * min(1.0, t))))
    return f


def train_perception(frames: FrameSet, config: PerceptionTrainConfig, out: str | Path, resume: bool = False,
                     init_from: str | Path | None = None, data_info: dict[str, Any] | None = None,
                     stop_after: int | None = None, time_limit_s: float | None = None,
                     progress: bool = True) -> TrainResult:
    """Train (or continue training) a :class:`PerceptionNet` and write the model file.

    Where the refiner trains alongside (``config.tip_refiner.parallel``), its process imports the
    caller's main module afresh, as every ``spawn`` start does: a script that calls this must keep its
    work under ``if __name__ == "__main__":``.

    Args:
        frames: training frames at ``config.model.input_size``.
        config: the run's configuration.
        out: model file to write (the checkpoint goes beside it, see :func:`checkpoint_path`).
        resume: continue from the checkpoint beside ``out`` (must exist and match ``config``).
        init_from: start from the weights of this model file (same architecture) instead of scratch.
        data_info: facts about the data (videos, frame counts) stored in ``train_info``.
        stop_after: stop after this many epochs in this call (a later ``resume=True`` call goes on).
        time_limit_s: stop after the epoch during which this call's training time passed the limit.
        progress: show tqdm bars.

    Returns:
        :class:`TrainResult`.
    """
    out = Path(out)
    ck, start = _checked_start(frames, config, checkpoint_path(out), resume, init_from)
    worker = None
    if refiner_alongside(config, stop_after, time_limit_s):
        check_tip_frames(frames, config)
        worker = multiprocessing.get_context("spawn").Process(
            target=refiner_process, args=(frames, config, out, resume, progress), name="surgcalib-tip-refiner")
        worker.start()
    try:  # from here on, a failure stops the refiner process too
        torch.set_num_threads(max(1, int(config.threads) - (worker is not None)))
        run = _main_run(frames, config, ck, start)
        info_base = {"config": to_dict(config), "data": data_info or {}, "n_frames": len(frames),
                     "n_frames_with_mask": int(frames.has_mask.sum()), "torch": str(torch.__version__),
                     "machine": f"{platform.machine()} {platform.processor()} threads={config.threads}",
                     "init_from": str(init_from) if init_from else None}
        out_of_time = _train_main(frames, config, out, run, info_base, stop_after, time_limit_s, progress)
    except BaseException:
        if worker is not None:  # do not leave the refiner training on its own
            worker.terminate()
            worker.join()
        raise
    waited = None if worker is None else join_refiner(worker, out)
    if len(run.history) == config.epochs and config.tip_refiner.epochs > 0 and not out_of_time:
        run.elapsed, run.cpu = train_tip_stage(frames, config, run.model, out, resume or worker is not None, progress,
                                                {**info_base, "epochs_done": len(run.history), "history": run.history},
                                                run.elapsed, run.cpu, waited)
    return TrainResult(out, checkpoint_path(out), len(run.history), run.elapsed, run.history)


def _checked_start(frames: FrameSet, config: PerceptionTrainConfig, ckpt_path: Path, resume: bool,
                   init_from: str | Path | None) -> tuple[dict[str, Any] | None, ModelFile | None]:
    """The checkpoint to resume from and the model file to start from, each checked against ``config``
    and ``frames`` (before the refiner process starts, so that a refusal does not leave it running)."""
    if len(frames) == 0:
        raise ConfigError("no training frames: the recordings have no labelled keypoints or masks")
    if frames.images.shape[1:3] != (config.model.input_size[1], config.model.input_size[0]):
        raise ConfigError(f"frames are {frames.images.shape[2]}x{frames.images.shape[1]}, the model input is "
                          f"{config.model.input_size[0]}x{config.model.input_size[1]}")
    ck = None
    if resume:
        if not ckpt_path.is_file():
            raise ConfigError(f"{ckpt_path}: no checkpoint to resume from")
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if _main_stage(ck.get("config"), str(ckpt_path)) != _main_stage(to_dict(config), "config") \
                or ck.get("n_frames") != len(frames):
            raise ConfigError(f"{ckpt_path}: the checkpoint was made with another config or data "
                              f"({ck.get('n_frames')} frames); resume with the same settings")
    start = None
    if init_from is not None:
        start = load_model(init_from)
        if start.config != config.model:
            raise ConfigError(f"{init_from}: its architecture {start.config} differs from the config's {config.model}")
    return ck, start


@dataclass
class _MainRun:
    """The state of the main network's training that its checkpoint holds."""

    model: PerceptionNet
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    rng: np.random.Generator
    steps: int
    history: list[dict[str, float]] = field(default_factory=list)
    epoch0: int = 0
    elapsed: float = 0.0
    cpu: float = 0.0


def _main_run(frames: FrameSet, config: PerceptionTrainConfig, ck: dict[str, Any] | None,
              start: ModelFile | None) -> _MainRun:
    """A fresh run seeded by ``config.seed`` (from ``start``'s weights where given), or the one in ``ck``."""
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    model = PerceptionNet(config.model)
    if start is not None:
        model.load_state_dict(start.model.state_dict())
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    steps = int(np.ceil(len(frames) / config.batch_size))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(config, steps * config.epochs))
    run = _MainRun(model, opt, sched, rng, steps)
    if ck is not None:
        restore_training_state(ck, model, opt, sched, rng)
        run.epoch0, run.elapsed, run.history = ck["epoch"], ck["wall_time_s"], ck["history"]
        run.cpu = float(ck.get("cpu_time_s", 0.0))
    return run


def _main_epoch(run: _MainRun, frames: FrameSet, config: PerceptionTrainConfig, epoch: int,
                progress: bool) -> dict[str, float]:
    """One pass over ``frames`` in a random order; returns the mean loss terms."""
    run.model.train()
    order = run.rng.permutation(len(frames))
    sums = {"loss": 0.0, "heat": 0.0, "offset": 0.0, "ce": 0.0, "dice": 0.0}
    bar = tqdm(range(run.steps), desc=f"epoch {epoch + 1}/{config.epochs}", disable=not progress)
    for s in bar:
        idx = order[s * config.batch_size:(s + 1) * config.batch_size]
        x, peaks, classes, has = _batch(frames, idx, run.rng, config)
        outp = run.model(x)
        terms = perception_loss(outp, peaks, classes, has, config.model.head_stride, config.heatmap_sigma,
                                config.loss_weights, config.mask_tip_weight, config.mask_tip_radius)
        run.opt.zero_grad(set_to_none=True)
        terms.total.backward()
        run.opt.step()
        run.sched.step()
        for k, v in zip(sums, terms):
            sums[k] += float(v.detach())
        bar.set_postfix(loss=f"{sums['loss'] / (s + 1):.3f}")
    return {k: v / run.steps for k, v in sums.items()}


def _train_main(frames: FrameSet, config: PerceptionTrainConfig, out: Path, run: _MainRun, info: dict[str, Any],
                stop_after: int | None, time_limit_s: float | None, progress: bool) -> bool:
    """The main network's epochs from where ``run`` stands, the model file and checkpoint written every
    ``config.checkpoint_every`` epochs and at the end; returns whether this call ran out of ``time_limit_s``."""
    t_call = 0.0
    last_epoch = config.epochs if stop_after is None else min(config.epochs, run.epoch0 + int(stop_after))
    for epoch in range(run.epoch0, last_epoch):
        if time_limit_s is not None and t_call >= time_limit_s and epoch > run.epoch0:
            break  # at least one epoch per call
        t0, c0 = time.perf_counter(), time.process_time()
        losses = _main_epoch(run, frames, config, epoch, progress)
        dt = time.perf_counter() - t0
        run.elapsed += dt
        run.cpu += time.process_time() - c0
        t_call += dt
        run.history.append({"epoch": epoch + 1, **losses, "lr": float(run.sched.get_last_lr()[0]),
                            "wall_time_s": run.elapsed, "cpu_time_s": run.cpu})
        done = epoch + 1 == config.epochs
        stopping = epoch + 1 == last_epoch or (time_limit_s is not None and t_call >= time_limit_s)
        if done or stopping or (epoch + 1) % max(1, config.checkpoint_every) == 0:
            save_model(out, run.model, {**info, "epochs_done": epoch + 1,
                                        "complete": done and config.tip_refiner.epochs <= 0,
                                        "train_wall_time_s": run.elapsed, "train_cpu_time_s": run.cpu,
                                        "history": run.history, "date": date_stamp()})
            with atomic_path(checkpoint_path(out)) as tmp:
                torch.save({"config": to_dict(config), "n_frames": len(frames), "epoch": epoch + 1,
                            **training_state(run.model, run.opt, run.sched, run.rng), "wall_time_s": run.elapsed,
                            "cpu_time_s": run.cpu, "history": run.history}, tmp)
    return time_limit_s is not None and t_call >= time_limit_s


def _main_stage(config: dict[str, Any] | None, source: str) -> dict[str, Any] | None:
    """The fields of a config dict that decide the main network's training (all but the tip refiner's,
    which its own checkpoint checks, and the thread count), with the defaults of fields it lacks (a
    checkpoint from before an option existed): a finished main stage can be resumed to add or retrain a
    refiner, and a run can go on with another number of threads."""
    if config is None:
        return None
    full = to_dict(from_dict(PerceptionTrainConfig, {k: v for k, v in config.items() if k != "tip_refiner"}, source))
    return {k: v for k, v in full.items() if k not in ("tip_refiner", "threads")}


