"""Training the jaw-tip refiner (:class:`~surgcalib.perception.tipnet.TipRefiner`) on labelled windows.

Each labelled (frame, arm) pair gives one window per epoch (:func:`sample_window`): centred on the
labelled tips' midpoint moved by the main network's typical error, with a random rotation and scale, so
that the refiner does not depend on where inside the window the tips are; with the arm-mask input, the
labelled mask with its edge moved by a pixel and sometimes erased about the tips, as a predicted mask is.
:func:`train_refiner` runs the epochs (focal heatmap loss and offset loss, the main network's targets on a
stride-1 grid) and checkpoints after each, so that a resumed run ends where an uninterrupted one does.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from surgcalib.dataclass_io import from_dict, to_dict
from surgcalib.errors import ConfigError
from surgcalib.io import atomic_path
from surgcalib.perception.augment import AugmentConfig, photometric
from surgcalib.perception.checkpoint import restore_training_state, training_state
from surgcalib.perception.layout import rescale_points
from surgcalib.perception.losses import build_targets, focal_loss, offset_loss
from surgcalib.perception.removed import REFINER_OPTIONS, TRAINING_OPTIONS, drop_removed
from surgcalib.perception.tipnet import TipRefiner, TipRefinerConfig
from surgcalib.perception.window import apply_affine, crop, mask_window, window_affine


@dataclass
class RefineTrainConfig:
    """Training of the tip refiner (part of :class:`~surgcalib.perception.train.PerceptionTrainConfig`)."""

    refiner: TipRefinerConfig = field(default_factory=TipRefinerConfig)
    """Architecture and window."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Colour, highlight, blur and noise strengths, in window pixels (the geometric fields are unused:
    the window's own centre, rotation and scale below replace them)."""
    epochs: int = 20
    """Passes over the labelled (frame, arm) pairs; 0 trains no refiner."""
    batch_size: int = 16
    """Windows per optimiser step."""
    lr: float = 5e-3
    """Peak AdamW learning rate (one-cycle schedule: 5% warm-up, cosine decay)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    heatmap_sigma: float = 3.0
    """Std of the target Gaussians, in window pixels (docs/decisions/0003-tip-refiner-defaults.md)."""
    centre_sigma: float = 4.0
    """Std of the window centre around the labelled tips' midpoint, in main-input pixels (the main
    network's tips are 1-2 px off there, and further when it merges them)."""
    far_share: float = 0.25
    """Share of windows whose centre is moreover moved uniformly within a disc of ``far_radius``, so that
    the refiner also finds the tips where the main network placed the window badly (merged or wrong tips)."""
    far_radius: float = 24.0
    """Radius of that disc, in main-input pixels."""
    mask_drop: float = 0.3
    """Share of windows whose arm mask is erased in a disc about the labelled tips' midpoint, as where the
    main network gives the jaws to the other arm or to the background, so that the refiner also finds
    them from the image."""
    mask_drop_radius: float = 16.0
    """Largest radius of that disc, in main-input pixels (uniform in [1/4, 1] of it)."""
    rotate_deg: float = 30.0
    """Window rotation, uniform in [-rotate_deg, rotate_deg]."""
    scale: float = 1.2
    """Window zoom factor, log-uniform in [1/scale, scale]."""
    parallel: bool = True
    """Train in a second process (one torch thread) while the main network trains; the result is the
    same as training after it."""

    def __post_init__(self) -> None:
        for name in ("far_share", "mask_drop"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"tip_refiner.{name} is a share: it must be in [0, 1]; got {getattr(self, name)}")


def saved_refine_config(data: dict[str, Any], source: str, prefix: str = "") -> RefineTrainConfig:
    """The :class:`RefineTrainConfig` a checkpoint or a model file's ``train_info`` stores at ``prefix``
    (fields it lacks take their defaults), the removed options dropped at their inert value
    (:mod:`~surgcalib.perception.removed`)."""
    fix = "it was trained with that option: delete the tip-refiner checkpoint to train the refiner afresh"
    data = drop_removed(data, TRAINING_OPTIONS, source, prefix, fix)
    if isinstance(data.get("refiner"), dict):
        data["refiner"] = drop_removed(data["refiner"], REFINER_OPTIONS, source, f"{prefix}refiner.", fix)
    return from_dict(RefineTrainConfig, data, source, prefix)


def _window_centre(rng: np.random.Generator, mid: np.ndarray, cfg: RefineTrainConfig, base_scale: float) -> np.ndarray:
    """A training window's centre (frame px): the tips' midpoint ``mid`` moved by the main network's
    typical error, and with probability ``cfg.far_share`` further within ``cfg.far_radius``."""
    centre = mid + rng.normal(0, cfg.centre_sigma * cfg.refiner.zoom / base_scale, 2)  # input px -> frame px
    if cfg.far_share > 0 and rng.random() < cfg.far_share:
        r, phi = cfg.far_radius * cfg.refiner.zoom / base_scale * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        centre = centre + r * np.array([np.cos(phi), np.sin(phi)])
    return centre


def _mask_channel(rng: np.random.Generator, arm_mask: np.ndarray, mid: np.ndarray, frame_wh: tuple[int, int],
                  cfg: RefineTrainConfig) -> np.ndarray:
    """The arm's mask (0/1 at the main network's input size) as a predicted one looks: its edge eroded or
    dilated by a pixel at random, and with probability ``cfg.mask_drop`` erased in a disc about the tips'
    midpoint ``mid`` (frame px of a ``frame_wh`` frame)."""
    m = np.asarray(arm_mask, dtype=np.uint8)
    edge = rng.integers(3)  # 0 as is, 1 eroded, 2 dilated by one input pixel
    if edge:
        m = (cv2.erode if edge == 1 else cv2.dilate)(m, np.ones((3, 3), np.uint8))
    if cfg.mask_drop > 0 and rng.random() < cfg.mask_drop:
        c = rescale_points(mid, frame_wh, m.shape[::-1])  # frame px -> input px
        r = cfg.mask_drop_radius * rng.uniform(0.25, 1.0)
        disc = cv2.circle(np.zeros_like(m), tuple(int(v) for v in np.round(c)), round(r), 1, -1)
        m = m & (1 - disc)
    return m


def sample_window(rng: np.random.Generator, image: np.ndarray, tips: np.ndarray, cfg: RefineTrainConfig,
                  base_scale: float, arm_mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """One training window around an arm's labelled tips ``[2, 2]`` (frame px, NaN = missing), augmented.

    ``arm_mask`` (``[h, w]`` 0/1 at the main network's input size; needed with ``cfg.refiner.arm_mask``)
    becomes the fourth channel (:func:`_mask_channel`).

    Returns (window uint8 ``[S, S, C]``, tips in window px ``[2, 2]`` NaN outside) or None if no tip
    is labelled.
    """
    ok = np.isfinite(tips).all(1)
    if not ok.any():
        return None
    S = cfg.refiner.crop_size
    mid = tips[ok].mean(0)
    centre = _window_centre(rng, mid, cfg, base_scale)
    s = base_scale * float(np.exp(rng.uniform(-np.log(cfg.scale), np.log(cfg.scale))))
    A = window_affine(centre, s, np.deg2rad(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg)), S)
    win = crop(image, A, S)
    p = apply_affine(A, tips)
    p[~((p > -0.5) & (p < S - 0.5)).all(1)] = np.nan
    win = photometric(rng, win, None, cfg.augment)
    if cfg.refiner.arm_mask:
        if arm_mask is None:
            raise ConfigError("the tip refiner has an arm-mask input (tip_refiner.refiner.arm_mask): it needs masks")
        m = _mask_channel(rng, arm_mask, mid, image.shape[1::-1], cfg)
        win = np.concatenate([win, mask_window(m, A, cfg.refiner.zoom, S, cfg.refiner.mask_blur)[..., None]], -1)
    return win, p.astype(np.float32)


def _training_pairs(tips: np.ndarray, cfg: RefineTrainConfig, masks: np.ndarray | None,
                    has_mask: np.ndarray | None) -> list[tuple[int, int]]:
    """The (frame, arm) pairs with a labelled tip (on frames with a mask for a refiner with the arm-mask input)."""
    if cfg.refiner.arm_mask and masks is None:
        raise ConfigError("the tip refiner has an arm-mask input (tip_refiner.refiner.arm_mask): train it with "
                          "the frames' masks, or set arm_mask: false")
    use = np.asarray(has_mask, bool) if (cfg.refiner.arm_mask and has_mask is not None) else np.ones(len(tips), bool)
    pairs = [(i, a) for i in np.flatnonzero(use) for a in range(tips.shape[1])
             if np.isfinite(tips[i, a]).all(-1).any()]
    if not pairs:
        raise ConfigError("no labelled jaw tips" + (" on frames with masks" if cfg.refiner.arm_mask else "")
                          + " to train the tip refiner on")
    return pairs


@dataclass
class _Run:
    """The state of a refiner training run that a checkpoint holds."""

    net: TipRefiner
    opt: torch.optim.Optimizer
    sched: Any
    rng: np.random.Generator
    steps: int
    history: list[dict[str, float]] = field(default_factory=list)
    elapsed: float = 0.0
    cpu: float = 0.0


def _start(cfg: RefineTrainConfig, n_pairs: int, seed: int, checkpoint: str | Path | None, resume: bool) -> _Run:
    """A fresh run seeded by ``seed``, or the one in ``checkpoint`` with ``resume`` where it exists."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = TipRefiner(cfg.refiner)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = int(np.ceil(n_pairs / cfg.batch_size))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=steps * cfg.epochs, pct_start=0.05)
    run = _Run(net, opt, sched, rng, steps)
    if resume and checkpoint is not None and Path(checkpoint).is_file():
        ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
        saved = ck.get("config")
        if _outcome(saved, str(checkpoint)) != _outcome(to_dict(cfg), "config") or ck.get("n_pairs") != n_pairs:
            raise ConfigError(f"{checkpoint}: the tip-refiner checkpoint was made with another config or data; "
                              "resume with the same settings, or delete it to train the refiner afresh")
        restore_training_state(ck, net, opt, sched, rng)
        run.history, run.elapsed, run.cpu = ck["history"], ck["wall_time_s"], ck["cpu_time_s"]
    return run


def _outcome(config: dict[str, Any] | None, source: str) -> dict[str, Any] | None:
    """The fields of a refiner training config that decide its result (all but where it runs), with the
    defaults of fields it lacks."""
    if config is None:
        return None
    return {k: v for k, v in to_dict(saved_refine_config(config, source)).items() if k != "parallel"}


def _epoch(run: _Run, images: np.ndarray, tips: np.ndarray, masks: np.ndarray | None, pairs: list[tuple[int, int]],
           cfg: RefineTrainConfig, base_scale: float, bar: tqdm) -> tuple[float, float]:
    """One pass over ``pairs`` in a random order; returns the mean (heatmap, offset) losses."""
    run.net.train()
    order = run.rng.permutation(len(pairs))
    S = cfg.refiner.crop_size
    sums = [0.0, 0.0]
    for s in bar:
        wins, pts = [], []
        for k in order[s * cfg.batch_size:(s + 1) * cfg.batch_size]:
            i, a = pairs[k]
            w, p = sample_window(run.rng, images[i], tips[i, a], cfg, base_scale,
                                 (masks[i] == a + 1) if cfg.refiner.arm_mask else None)
            wins.append(w)
            pts.append(p)
        x = torch.from_numpy(np.stack(wins)).permute(0, 3, 1, 2).float().div_(255.0)
        heat, off = run.net(x)
        t = build_targets(torch.from_numpy(np.stack(pts))[:, None], (S, S), 1, cfg.heatmap_sigma)
        lh, lo = focal_loss(heat, t.heat, t.pos), offset_loss(off, t)
        run.opt.zero_grad(set_to_none=True)
        (lh + lo).backward()
        run.opt.step()
        run.sched.step()
        sums[0] += float(lh.detach())
        sums[1] += float(lo.detach())
        bar.set_postfix(heat=f"{sums[0] / (s + 1):.3f}", off=f"{sums[1] / (s + 1):.3f}")
    return sums[0] / run.steps, sums[1] / run.steps


def train_refiner(images: np.ndarray, tips: np.ndarray, cfg: RefineTrainConfig, base_scale: float, seed: int = 0,
                  checkpoint: str | Path | None = None, resume: bool = False, stop_after: int | None = None,
                  progress: bool = True, masks: np.ndarray | None = None,
                  has_mask: np.ndarray | None = None, position: int = 0) -> tuple[TipRefiner, list[dict[str, float]]]:
    """Train a :class:`TipRefiner`; with ``checkpoint``, write it atomically after every epoch.

    Args:
        images: ``uint8 [N, H, W, 3]`` frames.
        tips: ``[N, A, 2, 2]`` per frame and arm the two tips (frame px, NaN = missing).
        base_scale: window px per frame px (:func:`~surgcalib.perception.window.frame_scale`).
        seed: seed of initialisation, sample order and augmentation.
        checkpoint: file for the per-epoch state (weights, optimiser, schedule, random states, history).
        resume: continue from ``checkpoint`` (made with the same config and data) where it exists.
        stop_after: stop after this many epochs in this call (a later ``resume=True`` call goes on).
        progress: show a tqdm bar.
        masks: ``uint8 [N, h, w]`` class masks (0 background, arm ``a`` = class ``a + 1``) at the main
            network's input size; needed with ``cfg.refiner.arm_mask``, which trains on the frames
            ``has_mask`` (``[N]`` bool, default all) marks.
        position: line of the progress bar (1 below another bar).

    Returns:
        (the network in eval mode, the per-epoch history).
    """
    pairs = _training_pairs(tips, cfg, masks, has_mask)
    run = _start(cfg, len(pairs), seed, checkpoint, resume)
    last = cfg.epochs if stop_after is None else min(cfg.epochs, len(run.history) + int(stop_after))
    for epoch in range(len(run.history), last):
        t0, c0 = time.perf_counter(), time.process_time()
        bar = tqdm(range(run.steps), desc=f"tip refiner epoch {epoch + 1}/{cfg.epochs}", disable=not progress,
                   position=position, leave=position == 0)
        heat, offset = _epoch(run, images, tips, masks, pairs, cfg, base_scale, bar)
        run.elapsed += time.perf_counter() - t0
        run.cpu += time.process_time() - c0
        run.history.append({"epoch": epoch + 1, "heat": heat, "offset": offset,
                            "wall_time_s": run.elapsed, "cpu_time_s": run.cpu})
        if checkpoint is not None:
            with atomic_path(Path(checkpoint)) as tmp:
                torch.save({"config": to_dict(cfg), "n_pairs": len(pairs),
                            **training_state(run.net, run.opt, run.sched, run.rng), "history": run.history,
                            "wall_time_s": run.elapsed, "cpu_time_s": run.cpu}, tmp)
    return run.net.eval(), run.history
