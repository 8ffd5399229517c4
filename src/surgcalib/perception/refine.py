"""Second stage for the jaw tips: a small network on a zoomed window around each arm's jaws.

The main network finds the tips on a stride-2 grid of a 320x256 view of the frame, where a jaw is a
few pixels wide and its apex is blurred into the tissue. :class:`TipRefiner` looks again, per arm, at
a ``crop_size`` x ``crop_size`` window sampled at ``zoom`` times the main network's resolution (for a
640x512 SurgPose frame and the default 320x256 input at the default zoom 1.25: the frame resized to
400x320, a window 205 raw pixels wide), centred on the midpoint of the
main network's two tips, and predicts that arm's two tips there (one two-peak heatmap on a stride-1
grid plus sub-pixel offsets, the same targets and losses as the main network). With
``TipRefinerConfig.arm_mask`` the window has a fourth channel, the arm's mask (the main network's mask
probability for that arm at detection, the labelled mask in training), which tells it which instrument's
tips to find when both are in the window. Its tips and their confidences replace the main network's
(``surgcalib.perception.detect``), and the detection threshold then applies to them.

At detection the refiner can also look at each window mirrored left-right (its one tip channel has no
handedness) and average the two heatmaps (:func:`refiner_outputs`; the detector's default).

Where the refiner sees one tip but the main network saw two well apart (one jaw faint or half hidden
in the window), the second tip is the refiner's strongest local maximum near the main network's far
tip, or that tip itself when the refiner has none there (:func:`refine_tips`). Where both tips are still
on one peak, the jaws are closed or their ends have merged into one blob of the heatmap, and the blob's
elongation says how far apart they are (:func:`split_merged`). :func:`refine_tips` also
returns the refiner's strongest peaks, from which the tips a calibration and the kinematics predict can
choose again (:mod:`~surgcalib.perception.prior`).

Windows are affine maps of the frame (``cv2.warpAffine``): ``crop = A @ [u, v, 1]`` in pixel-centre
coordinates. Training draws the centre around the labelled tips' midpoint with the main network's
typical error, and a random rotation and scale, so that the refiner does not depend on where inside the
window the tips are.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from surgcalib.errors import ConfigError
from surgcalib.io import atomic_path
from surgcalib.perception.augment import AugmentConfig, photometric
from surgcalib.perception.checkpoint import restore_training_state, training_state
from surgcalib.perception.decode import OFFSET_LIMIT, decode_keypoints, local_maxima
from surgcalib.perception.layout import rescale_points
from surgcalib.perception.losses import build_targets, focal_loss, offset_loss
from surgcalib.perception.prior import TipPeaks, peak_candidates
from surgcalib.perception.tipnet import TipRefiner, TipRefinerConfig

#: the refiner's one heatmap channel holds an arm's two tips
REFINE_CHANNELS: tuple[tuple[int, ...], ...] = ((1, 2),)
#: a blob of the refiner's heatmap that holds both tips is measured within this radius (window px: two
#: stds of its training targets, ``RefineTrainConfig.heatmap_sigma``) and above this share of its peak
#: (:func:`split_merged`)
MERGED_RADIUS = 6
MERGED_LEVEL = 0.5
#: a second tip is looked for near the main network's when its two tips are this far apart (window px) ...
GUIDE_MIN_SEPARATION = 10.0
#: ... within this distance of the main network's tip (window px) ...
GUIDE_RADIUS = 8.0
#: ... at a local maximum of at least this probability
GUIDE_MIN_PROBABILITY = 0.05


def window_affine(centre: np.ndarray, scale: float, angle: float, size: int) -> np.ndarray:
    """The 2x3 map frame pixels -> window pixels: ``scale`` window px per frame px, rotated by
    ``angle`` (rad) about ``centre`` (frame px), which lands on the window's centre."""
    c = (size - 1) / 2.0
    R = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    t = np.array([c, c]) - R @ np.asarray(centre, dtype=np.float64)
    return np.concatenate([R, t[:, None]], 1)


def jaw_angle(pivot: np.ndarray | None, centre: np.ndarray) -> float | None:
    """The window rotation (rad, as :func:`window_affine` takes it) that turns the direction from an arm's
    jaw pivot to its tips' centre (frame px) up the window (towards -v), or None where the pivot is
    missing (None or NaN) or on the centre."""
    if pivot is None:
        return None
    d = np.asarray(centre, dtype=np.float64) - np.asarray(pivot, dtype=np.float64)
    if not np.isfinite(d).all() or np.hypot(d[0], d[1]) < 1e-6:
        return None
    return float(-np.pi / 2 - np.arctan2(d[1], d[0]))


def apply_affine(A: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Points ``[..., 2]`` through a 2x3 affine."""
    return uv @ A[:, :2].T + A[:, 2]


def invert_affine(A: np.ndarray) -> np.ndarray:
    """The inverse of a 2x3 affine."""
    Ri = np.linalg.inv(A[:, :2])
    return np.concatenate([Ri, (-Ri @ A[:, 2])[:, None]], 1)


def crop(image: np.ndarray, A: np.ndarray, size: int) -> np.ndarray:
    """The window of ``image`` under ``A`` (bilinear, black outside the frame)."""
    return cv2.warpAffine(image, A, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def mask_window(arm_mask: np.ndarray, A: np.ndarray, zoom: float, size: int, blur: float = 0.0) -> np.ndarray:
    """The window under ``A`` (a map of the refiner's frame) of an arm's mask ``[h, w]`` in [0, 1] given
    at the main network's input size, i.e. ``zoom`` times smaller than that frame, after a Gaussian blur
    of std ``blur`` input px; ``uint8 [S, S]``."""
    # input px -> frame px under the pixel-centre rule: u_f = zoom * u + (zoom - 1) / 2
    up = np.array([[zoom, 0.0, (zoom - 1) / 2], [0.0, zoom, (zoom - 1) / 2], [0.0, 0.0, 1.0]])
    m = np.asarray(arm_mask, dtype=np.float32)
    if blur > 0:
        m = cv2.GaussianBlur(m, (0, 0), blur, borderType=cv2.BORDER_CONSTANT)
    m = crop(m, A @ up, size)
    return np.clip(np.rint(m * 255.0), 0, 255).astype(np.uint8)


def frame_size(config: TipRefinerConfig, input_size: tuple[int, int]) -> tuple[int, int]:
    """The frame size (W, H) the refiner works on: its zoom times the main network's input size."""
    return round(input_size[0] * config.zoom), round(input_size[1] * config.zoom)


def frame_scale(config: TipRefinerConfig, input_width: int, frame_width: int) -> float:
    """Window pixels per frame pixel for a frame ``frame_width`` wide behind a main input ``input_width`` wide."""
    return config.zoom * input_width / frame_width


@dataclass
class RefineTrainConfig:
    """Training of the tip refiner (part of :class:`~surgcalib.perception.train.PerceptionTrainConfig`)."""

    refiner: TipRefinerConfig = field(default_factory=TipRefinerConfig)
    """Architecture and window."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Colour, highlight, blur and noise strengths, in window pixels (the geometric fields are unused:
    the window's own centre, rotation and scale below replace them)."""
    epochs: int = 20
    """Passes over the labelled (frame, arm) pairs; 0 trains no refiner (20, alongside the main network: the
    longer stage, 48 min for the whole training; 25 was within noise; ``benchmarks/results/perception.md``)."""
    batch_size: int = 16
    """Windows per optimiser step."""
    lr: float = 5e-3
    """Peak AdamW learning rate (one-cycle schedule: 5% warm-up, cosine decay)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    heatmap_sigma: float = 3.0
    """Std of the target Gaussians, in window pixels (3: tips PCK@5px 0.815, 2: 0.583;
    ``benchmarks/results/perception.md``)."""
    centre_sigma: float = 4.0
    """Std of the window centre around the labelled tips' midpoint, in main-input pixels (the main
    network's tips are 1-2 px off there, and further when it merges them)."""
    far_share: float = 0.25
    """Share of windows whose centre is moreover moved uniformly within a disc of ``far_radius``, so that
    the refiner also finds the tips where the main network placed the window badly (merged or wrong
    tips). Alone it did not help (tips PCK@5px 0.863 against 0.867); with ``mask_drop`` it is the default
    (0.885; ``benchmarks/results/perception.md``)."""
    far_radius: float = 24.0
    """Radius of that disc, in main-input pixels."""
    mask_drop: float = 0.3
    """Share of windows whose arm mask is erased in a disc about the labelled tips' midpoint, as where the
    main network gives the jaws to the other arm or to the background (most of the tips the refiner
    missed), so that the refiner also finds them from the image (with ``far_share``: tips PCK@5px 0.885
    against 0.867 without either, 0.861 with 0.5; ``benchmarks/results/perception.md``)."""
    mask_drop_radius: float = 16.0
    """Largest radius of that disc, in main-input pixels (uniform in [1/4, 1] of it)."""
    mask_swap: float = 0.5
    """With the other instruments' mask as an input (``refiner.other_mask``), the share of those erased
    discs whose part of the arm goes to the other instruments' mask instead, as where the main network
    gives the jaws to the other arm."""
    rotate_deg: float = 30.0
    """Window rotation, uniform in [-rotate_deg, rotate_deg] (about the jaw axis with ``refiner.orient``)."""
    scale: float = 1.2
    """Window zoom factor, log-uniform in [1/scale, scale]."""
    mirror: float = 0.0
    """Probability of mirroring a window left-right (its one tip channel has no handedness); 0.5 was not
    better than 0 (tips PCK@5px 0.857 vs 0.867 with the default detector; ``benchmarks/results/perception.md``)."""
    hard_share: float = 0.0
    """Share of each epoch's windows drawn (with replacement) from the (frame, arm) pairs in proportion to
    their heatmap loss when last seen (a running mean over epochs); the others go through the pairs in
    random order as without it, so that an epoch keeps its length and cost. The first epoch measures
    every pair. 0.5 was not better: tips PCK@5px 0.879 / 0.881 on two unseen test sets against the
    default's 0.887 / 0.880, and 0.878 / 0.869 for the default with another seed
    (``benchmarks/results/perception.md``, eighteenth session)."""
    parallel: bool = True
    """Train in a second process (one torch thread) while the main network trains; the result is the
    same as training after it."""

    def __post_init__(self) -> None:
        for name in ("far_share", "mask_drop", "mask_swap", "mirror", "hard_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"tip_refiner.{name} is a share: it must be in [0, 1]; got {getattr(self, name)}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-python dict (JSON-able)."""
        d = dataclasses.asdict(self)
        d["refiner"] = self.refiner.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "config") -> RefineTrainConfig:
        """Build from a (possibly partial) dict; unknown keys raise :class:`ConfigError`."""
        d = dict(d)
        names = {f.name for f in dataclasses.fields(cls)}
        if set(d) - names:
            raise ConfigError(f"{source}: unknown tip_refiner keys {sorted(set(d) - names)}; expected some of {sorted(names)}")
        refiner = TipRefinerConfig.from_dict(d.pop("refiner", {}) or {}, source=f"{source} [refiner]")
        augment = AugmentConfig.from_dict(d.pop("augment", None), source=f"{source} [augment]")
        try:
            return cls(refiner=refiner, augment=augment, **d)
        except TypeError as exc:
            raise ConfigError(f"{source}: {exc}") from exc


def sample_window(rng: np.random.Generator, image: np.ndarray, tips: np.ndarray, cfg: RefineTrainConfig,
                  base_scale: float, arm_mask: np.ndarray | None = None,
                  pivot: np.ndarray | None = None,
                  other_mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """One training window around an arm's labelled tips ``[2, 2]`` (NaN = missing), augmented.

    With ``cfg.refiner.orient`` the window's rotation is about the jaw axis from the labelled ``pivot``
    ``[2]`` (frame px) to the tips' midpoint (:func:`jaw_angle`), and uniform where the pivot is missing.

    ``arm_mask`` (``[h, w]`` 0/1 at the main network's input size; needed with ``cfg.refiner.arm_mask``)
    becomes the fourth channel, eroded or dilated by a pixel at random like a predicted mask's edge, and
    with probability ``cfg.mask_drop`` erased in a disc about the tips. ``other_mask`` (the same, of the
    other instruments; needed with ``cfg.refiner.other_mask``) becomes the fifth, its edge moved alike, and
    takes the erased part of the arm with probability ``cfg.mask_swap``. With probability ``cfg.far_share``
    the window's centre is moved within ``cfg.far_radius``; with probability ``cfg.mirror`` the window
    (mask included) and its tips are mirrored left-right.

    Returns (window uint8 ``[S, S, C]``, tips in window px ``[2, 2]`` NaN outside) or None if no tip
    is labelled.
    """
    ok = np.isfinite(tips).all(1)
    if not ok.any():
        return None
    S = cfg.refiner.crop_size
    mid = tips[ok].mean(0)
    centre = mid + rng.normal(0, cfg.centre_sigma * cfg.refiner.zoom / base_scale, 2)
    if cfg.far_share > 0 and rng.random() < cfg.far_share:
        r, phi = cfg.far_radius * cfg.refiner.zoom / base_scale * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        centre = centre + r * np.array([np.cos(phi), np.sin(phi)])
    s = base_scale * float(np.exp(rng.uniform(-np.log(cfg.scale), np.log(cfg.scale))))
    angle = np.deg2rad(rng.uniform(-cfg.rotate_deg, cfg.rotate_deg))
    if cfg.refiner.orient:
        up = jaw_angle(pivot, mid)
        angle += rng.uniform(-np.pi, np.pi) if up is None else up
    A = window_affine(centre, s, angle, S)
    win = crop(image, A, S)
    p = apply_affine(A, tips)
    p[~((p > -0.5) & (p < S - 0.5)).all(1)] = np.nan
    win = photometric(rng, win, None, cfg.augment)
    if cfg.refiner.arm_mask:
        if arm_mask is None:
            raise ConfigError("the tip refiner has an arm-mask input (tip_refiner.refiner.arm_mask): it needs masks")
        if cfg.refiner.other_mask and other_mask is None:
            raise ConfigError("the tip refiner has an other-instruments input (tip_refiner.refiner.other_mask): "
                              "it needs masks")
        chans = [np.asarray(arm_mask, dtype=np.uint8)]
        if cfg.refiner.other_mask:
            chans.append(np.asarray(other_mask, dtype=np.uint8))
        edge = rng.integers(3)  # 0 as is, 1 eroded, 2 dilated by one input pixel
        if edge:
            chans = [(cv2.erode if edge == 1 else cv2.dilate)(m, np.ones((3, 3), np.uint8)) for m in chans]
        if cfg.mask_drop > 0 and rng.random() < cfg.mask_drop:
            c = rescale_points(mid, image.shape[1::-1], chans[0].shape[::-1])  # frame px -> input px
            r = cfg.mask_drop_radius * rng.uniform(0.25, 1.0)
            disc = cv2.circle(np.zeros_like(chans[0]), tuple(int(v) for v in np.round(c)), round(r), 1, -1)
            if cfg.refiner.other_mask and rng.random() < cfg.mask_swap:
                chans[1] = chans[1] | (chans[0] & disc)
            chans[0] = chans[0] & (1 - disc)
        win = np.concatenate([win] + [mask_window(m, A, cfg.refiner.zoom, S, cfg.refiner.mask_blur)[..., None]
                                      for m in chans], -1)
    if cfg.mirror > 0 and rng.random() < cfg.mirror:
        win, p = np.ascontiguousarray(win[:, ::-1]), np.stack([S - 1 - p[:, 0], p[:, 1]], 1)
    return win, p.astype(np.float32)


def train_refiner(images: np.ndarray, tips: np.ndarray, cfg: RefineTrainConfig, base_scale: float, seed: int = 0,
                  checkpoint: str | Path | None = None, resume: bool = False, stop_after: int | None = None,
                  progress: bool = True, masks: np.ndarray | None = None,
                  has_mask: np.ndarray | None = None, pivots: np.ndarray | None = None,
                  position: int = 0) -> tuple[TipRefiner, list[dict[str, float]]]:
    """Train a :class:`TipRefiner`; with ``checkpoint``, write it atomically after every epoch.

    Args:
        images: ``uint8 [N, H, W, 3]`` frames.
        tips: ``[N, A, 2, 2]`` per frame and arm the two tips (frame px, NaN = missing).
        base_scale: window px per frame px (:func:`frame_scale`).
        seed: seed of initialisation, sample order and augmentation.
        checkpoint: file for the per-epoch state (weights, optimiser, schedule, random states, history).
        resume: continue from ``checkpoint`` (made with the same config and data) where it exists.
        stop_after: stop after this many epochs in this call (a later ``resume=True`` call goes on).
        progress: show a tqdm bar.
        masks: ``uint8 [N, h, w]`` class masks (0 background, arm ``a`` = class ``a + 1``) at the main
            network's input size; needed with ``cfg.refiner.arm_mask``, which trains on the frames
            ``has_mask`` (``[N]`` bool, default all) marks.
        pivots: ``[N, A, 2]`` per frame and arm the labelled jaw pivot (frame px, NaN = missing); needed
            with ``cfg.refiner.orient``.
        position: line of the progress bar (1 below another bar).

    Returns:
        (the network in eval mode, the per-epoch history).
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if cfg.refiner.arm_mask and masks is None:
        raise ConfigError("the tip refiner has an arm-mask input (tip_refiner.refiner.arm_mask): train it with "
                          "the frames' masks, or set arm_mask: false")
    if cfg.refiner.orient and pivots is None:
        raise ConfigError("the tip refiner turns its windows along the jaw axis (tip_refiner.refiner.orient): "
                          "train it with the frames' jaw pivots, or set orient: false")
    use = np.asarray(has_mask, bool) if (cfg.refiner.arm_mask and has_mask is not None) else np.ones(len(images), bool)
    pairs = [(i, a) for i in np.flatnonzero(use) for a in range(tips.shape[1])
             if np.isfinite(tips[i, a]).all(-1).any()]
    if not pairs:
        raise ConfigError("no labelled jaw tips" + (" on frames with masks" if cfg.refiner.arm_mask else "")
                          + " to train the tip refiner on")
    net = TipRefiner(cfg.refiner)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = int(np.ceil(len(pairs) / cfg.batch_size))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=steps * cfg.epochs, pct_start=0.05)
    history: list[dict[str, float]] = []
    elapsed, cpu = 0.0, 0.0
    hardness = np.full(len(pairs), np.nan)  # per pair its heatmap loss, running mean over epochs (NaN: not seen)
    if resume and checkpoint is not None and Path(checkpoint).is_file():
        ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
        if _outcome(ck.get("config")) != _outcome(cfg.to_dict()) or ck.get("n_pairs") != len(pairs):
            raise ConfigError(f"{checkpoint}: the tip-refiner checkpoint was made with another config or data; "
                              "resume with the same settings, or delete it to train the refiner afresh")
        restore_training_state(ck, net, opt, sched, rng)
        history, elapsed, cpu = ck["history"], ck["wall_time_s"], ck["cpu_time_s"]
        hardness = ck.get("hardness", hardness)
    S = cfg.refiner.crop_size
    last = cfg.epochs if stop_after is None else min(cfg.epochs, len(history) + int(stop_after))
    for epoch in range(len(history), last):
        t0, c0 = time.perf_counter(), time.process_time()
        net.train()
        order = epoch_order(rng, hardness, cfg.hard_share)
        sums = [0.0, 0.0]
        bar = tqdm(range(steps), desc=f"tip refiner epoch {epoch + 1}/{cfg.epochs}", disable=not progress,
                   position=position, leave=position == 0)
        for s in bar:
            wins, pts = [], []
            batch = order[s * cfg.batch_size:(s + 1) * cfg.batch_size]
            for k in batch:
                i, a = pairs[k]
                m = (masks[i] == a + 1) if cfg.refiner.arm_mask else None
                other = ((masks[i] > 0) & (masks[i] != a + 1)) if cfg.refiner.other_mask else None
                w, p = sample_window(rng, images[i], tips[i, a], cfg, base_scale, m,
                                     None if pivots is None else pivots[i, a], other)
                wins.append(w)
                pts.append(p)
            x = torch.from_numpy(np.stack(wins)).permute(0, 3, 1, 2).float().div_(255.0)
            heat, off = net(x)
            t = build_targets(torch.from_numpy(np.stack(pts))[:, None], (S, S), 1, cfg.heatmap_sigma)
            lh, lo = focal_loss(heat, t.heat, t.pos), offset_loss(off, t)
            if cfg.hard_share > 0:
                seen = focal_loss(heat.detach(), t.heat, t.pos, per_sample=True).numpy()
                for k, v in zip(batch, seen):  # a pair drawn twice in a batch keeps its last value
                    hardness[k] = v if np.isnan(hardness[k]) else 0.5 * (hardness[k] + v)
            opt.zero_grad(set_to_none=True)
            (lh + lo).backward()
            opt.step()
            sched.step()
            sums[0] += float(lh.detach())
            sums[1] += float(lo.detach())
            bar.set_postfix(heat=f"{sums[0] / (s + 1):.3f}", off=f"{sums[1] / (s + 1):.3f}")
        elapsed += time.perf_counter() - t0
        cpu += time.process_time() - c0
        history.append({"epoch": epoch + 1, "heat": sums[0] / steps, "offset": sums[1] / steps,
                        "wall_time_s": elapsed, "cpu_time_s": cpu})
        if checkpoint is not None:
            with atomic_path(Path(checkpoint)) as tmp:
                torch.save({"config": cfg.to_dict(), "n_pairs": len(pairs), **training_state(net, opt, sched, rng),
                            "history": history, "wall_time_s": elapsed, "cpu_time_s": cpu, "hardness": hardness}, tmp)
    return net.eval(), history


def epoch_order(rng: np.random.Generator, hardness: np.ndarray, hard_share: float) -> np.ndarray:
    """The pair indices of one epoch, ``len(hardness)`` of them: a random permutation, of which the last
    ``hard_share`` are replaced by draws in proportion to ``hardness`` (per pair, NaN = not yet seen: the
    mean of the seen ones), and the whole shuffled; the permutation alone before any pair was seen."""
    n = len(hardness)
    order = rng.permutation(n)
    k = int(round(hard_share * n))
    seen = np.isfinite(hardness)
    if k == 0 or not seen.any():
        return order
    w = np.clip(np.where(seen, hardness, hardness[seen].mean()), 0.0, None)
    if w.sum() <= 0:
        return order
    drawn = rng.choice(n, size=k, p=w / w.sum())
    return rng.permutation(np.concatenate([order[:n - k], drawn]))


def _outcome(config: dict[str, Any] | None) -> dict[str, Any] | None:
    """The fields of a refiner training config that decide its result (all but where it runs), with the
    defaults of fields it lacks (a checkpoint from before an option existed)."""
    if config is None:
        return None
    return {k: v for k, v in RefineTrainConfig.from_dict(config).to_dict().items() if k != "parallel"}


@torch.no_grad()
def refine_tips(net: TipRefiner, image: np.ndarray, tips: np.ndarray, base_scale: float,
                arm_masks: np.ndarray | None = None, confidence: np.ndarray | None = None,
                second_peak: float = 0.3, mirror: bool = False, pivots: np.ndarray | None = None,
                other_masks: np.ndarray | None = None,
                device: str | torch.device = "cpu") -> tuple[np.ndarray, np.ndarray, TipPeaks]:
    """Look for each arm's tips again in a window centred on the midpoint of its first estimates.

    Args:
        net: the refiner (eval mode).
        image: ``uint8 [H, W, 3]`` RGB frame at the refiner's frame size.
        tips: ``[A, 2, 2]`` per arm the two tips (frame px) from the main network.
        base_scale: window px per frame px (:func:`frame_scale`).
        arm_masks: ``[A, h, w]`` per arm its mask probability at the main network's input size (needed
            when the refiner has an arm-mask input).
        confidence: ``[A, 2]`` the main network's confidences of ``tips``; with them, an arm the refiner
            sees one tip of while the main network has both above ``second_peak`` and
            ``GUIDE_MIN_SEPARATION`` apart gets its second tip near the main network's far tip.
        second_peak: as in :func:`~surgcalib.perception.decode.decode_keypoints`.
        mirror: also look at each window mirrored left-right and average (:func:`refiner_outputs`).
        pivots: ``[A, 2]`` per arm its jaw pivot (frame px, NaN = not seen): a refiner with
            ``config.orient`` turns each window along the jaw axis (:func:`jaw_angle`), or leaves it
            upright where the pivot is missing.
        other_masks: ``[A, h, w]`` per arm the mask of the other instruments (:func:`other_instruments`),
            needed when the refiner takes it.

    Returns:
        (tips ``[A, 2, 2]`` frame px, confidence ``[A, 2]``, the refiner's peaks in frame px for a kinematic
        prior to choose from, :mod:`~surgcalib.perception.prior`), the two tips of an arm ordered by
        confidence (a second tip taken from the main network last).
    """
    S = net.config.crop_size
    As = []
    for a, mid in enumerate(np.asarray(tips, dtype=np.float64).mean(1)):
        angle = jaw_angle(pivots[a], mid) if net.config.orient and pivots is not None else None
        As.append(window_affine(mid, base_scale, 0.0 if angle is None else angle, S))
    wins = np.stack([crop(image, A, S) for A in As])
    if net.config.arm_mask:
        if arm_masks is None:
            raise ConfigError("this tip refiner takes the arm's mask as an input: pass arm_masks")
        chans = [arm_masks]
        if net.config.other_mask:
            if other_masks is None:
                raise ConfigError("this tip refiner takes the other instruments' mask as an input: pass other_masks")
            chans.append(other_masks)
        masks = np.stack([np.stack([mask_window(m[a], A, net.config.zoom, S, net.config.mask_blur) for m in chans], -1)
                          for a, A in enumerate(As)])  # [A, S, S, channels]
        wins = np.concatenate([wins, masks], -1)
    x = torch.from_numpy(wins).to(device)
    heat, off = refiner_outputs(net, x.permute(0, 3, 1, 2).float().div_(255.0), mirror)
    kp = decode_keypoints(heat, off, 1, second_peak=second_peak, channels=REFINE_CHANNELS)
    uv = kp.uv.cpu().numpy().astype(np.float64)
    conf = kp.confidence.cpu().numpy().astype(np.float64)
    back = [invert_affine(A) for A in As]
    out = np.stack([apply_affine(B, uv[a]) for a, B in enumerate(back)])
    prob = heat[:, 0].sigmoid()
    peaks = local_maxima(prob[:, None])[:, 0].cpu().numpy()
    prob, off = prob.cpu().numpy(), off[:, 0].clamp(-OFFSET_LIMIT, OFFSET_LIMIT).cpu().numpy()
    cand = np.stack([peak_candidates(prob[a], peaks[a], off[a]) for a in range(len(As))])
    cand[..., :2] = np.stack([apply_affine(B, cand[a, :, :2]) for a, B in enumerate(back)])
    seen = TipPeaks(out.copy(), cand)
    if confidence is not None:
        for a, A in enumerate(As):
            if np.linalg.norm(uv[a, 0] - uv[a, 1]) > 1e-9 or not (np.asarray(confidence[a]) >= second_peak).all():
                continue
            main = apply_affine(A, np.asarray(tips[a], dtype=np.float64))
            far = int(np.argmax(np.linalg.norm(main - uv[a, 0], axis=1)))
            if np.linalg.norm(main[0] - main[1]) < GUIDE_MIN_SEPARATION \
                    or np.linalg.norm(main[far] - uv[a, 0]) < GUIDE_MIN_SEPARATION:
                continue
            near = _local_max_near(prob[a], peaks[a], off[a], main[far])
            out[a, 1] = tips[a][far] if near is None else apply_affine(back[a], near)
            conf[a, 1] = confidence[a][far]
    for a in range(len(As)):  # both tips still on one peak: split it by its shape
        if np.linalg.norm(out[a, 0] - out[a, 1]) < 1e-9:
            out[a] = apply_affine(back[a], split_merged(prob[a], uv[a, 0]))
    return out, conf, seen


def other_instruments(arm_masks: np.ndarray) -> np.ndarray:
    """Per arm the mask of the other arms' instruments: ``[A, h, w]`` from the arms' mask probabilities
    ``[A, h, w]`` (their sum without the arm's own, at most 1)."""
    m = np.asarray(arm_masks, dtype=np.float32)
    return np.clip(m.sum(0, keepdims=True) - m, 0.0, 1.0)


def refiner_outputs(net: TipRefiner, windows: torch.Tensor, mirror: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The refiner's (heatmap logits ``[B, 1, S, S]``, offsets ``[B, 1, 2, S, S]``) for ``windows``
    ``[B, C, S, S]``; with ``mirror``, the mean of those and of the left-right mirrored windows' outputs
    mirrored back (x offsets negated), which is exactly mirror-equivariant."""
    if not mirror:
        return net(windows)
    n = windows.shape[0]
    heat, off = net(torch.cat([windows, windows.flip(-1)]))
    back = off[n:].flip(-1)
    back = torch.stack([-back[:, :, 0], back[:, :, 1]], 2)
    return (heat[:n] + heat[n:].flip(-1)) / 2, (off[:n] + back) / 2


def split_merged(prob: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The two tips ``[2, 2]`` (window px) of one blob of a stride-1 heatmap ``prob [S, S]`` that holds both,
    either side of its peak ``centre [2]``.

    Two blobs of one std at ``±d/2`` make one whose variance along their axis exceeds the variance
    across it by ``d²/4``. So the tips are put at ``centre ∓ sqrt(λ1 - λ2) e1``, where ``λ1 >= λ2``
    and ``e1`` are the eigenvalues and major axis of the blob's second moments (its pixels within
    :data:`MERGED_RADIUS` of the peak and above :data:`MERGED_LEVEL` of its value). A round blob
    (closed jaws) leaves both at the peak.
    """
    centre = np.asarray(centre, np.float64)
    S = prob.shape[0]
    x0, y0 = np.clip(np.round(centre).astype(int), 0, S - 1)
    ys, xs = np.mgrid[max(0, y0 - MERGED_RADIUS):min(S, y0 + MERGED_RADIUS + 1),
                      max(0, x0 - MERGED_RADIUS):min(S, x0 + MERGED_RADIUS + 1)]
    w = prob[ys, xs].astype(np.float64)
    w = np.where(w >= MERGED_LEVEL * prob[y0, x0], w, 0.0)
    if not w.sum() > 0:
        return np.stack([centre, centre])
    d = np.stack([xs - (w * xs).sum() / w.sum(), ys - (w * ys).sum() / w.sum()])  # [2, h, w]
    lam, vec = np.linalg.eigh(np.einsum("ihw,jhw,hw->ij", d, d, w) / w.sum())
    half = np.sqrt(max(lam[1] - lam[0], 0.0)) * vec[:, 1]
    return np.stack([centre - half, centre + half])


def _local_max_near(prob: np.ndarray, peaks: np.ndarray, off: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
    """The strongest local maximum of a stride-1 heatmap ``prob [S, S]`` within ``GUIDE_RADIUS`` of ``uv``
    and of at least ``GUIDE_MIN_PROBABILITY``, with its offset ``off [2, S, S]`` (window px), or None."""
    ys, xs = np.nonzero(peaks & (prob >= GUIDE_MIN_PROBABILITY))
    near = np.hypot(xs - uv[0], ys - uv[1]) < GUIDE_RADIUS
    if not near.any():
        return None
    k = np.argmax(np.where(near, prob[ys, xs], -1.0))
    y, x = ys[k], xs[k]
    return np.array([x + off[0, y, x], y + off[1, y, x]], dtype=np.float64)


def refine_frame_tips(net: TipRefiner, image: np.ndarray, tips: np.ndarray, input_size: tuple[int, int],
                      arm_masks: np.ndarray | None = None, confidence: np.ndarray | None = None,
                      second_peak: float = 0.3, mirror: bool = False, pivots: np.ndarray | None = None,
                      other_masks: np.ndarray | None = None,
                      device: str | torch.device = "cpu") -> tuple[np.ndarray, np.ndarray, TipPeaks]:
    """:func:`refine_tips` on a frame of any size: the frame is resized to :func:`frame_size` (when it
    differs) and the tips are mapped there and back.

    Args:
        image: ``uint8 [H, W, 3]`` RGB frame.
        tips: ``[A, 2, 2]`` per arm the two tips, in ``image``'s pixels.
        input_size: the main network's input (W, H).
        arm_masks, confidence, second_peak, mirror, other_masks: as in :func:`refine_tips` (masks at
            ``input_size``).
        pivots: ``[A, 2]`` per arm its jaw pivot in ``image``'s pixels (NaN = not seen), as in :func:`refine_tips`.

    Returns:
        (tips ``[A, 2, 2]``, confidence ``[A, 2]``, the refiner's peaks), in ``image``'s pixels.
    """
    size = frame_size(net.config, input_size)
    h, w = image.shape[:2]
    big = image if (w, h) == size else cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    pivots = None if pivots is None else rescale_points(np.asarray(pivots, dtype=np.float64), (w, h), size)
    uv, conf, seen = refine_tips(net, big, rescale_points(np.asarray(tips, dtype=np.float64), (w, h), size),
                                 frame_scale(net.config, input_size[0], size[0]), arm_masks=arm_masks,
                                 confidence=confidence, second_peak=second_peak, mirror=mirror,
                                 other_masks=other_masks, device=device, pivots=pivots)

    def to_image(q: np.ndarray) -> np.ndarray:
        return rescale_points(q, size, (w, h))

    return to_image(uv), conf, seen.mapped(to_image)
