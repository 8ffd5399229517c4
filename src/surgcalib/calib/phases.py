"""Steps 3 and 4 of the method: phase 1 (global, p_rcm re-estimated per epoch) and phase 2 (per
frame, p_rcm frozen, RCM loss, early stop), on one arm's :class:`~surgcalib.calib.problem.ArmProblem`.

Phase 1 runs ``M = phase1.epochs`` passes over all frames in batches, ``phase1.steps`` optimiser steps
per batch, with λ_s L_silh + λ_p L_px + λ_k L_kpt (+ the weak joint prior); after each epoch p_rcm is
re-estimated from the current shaft lines with outlier rejection. Phase 2 freezes p_rcm, adds
λ_r L_rcm and iterates all still-active frames together; a frame stops after ``phase2.patience`` (K)
iterations without a relative improvement of ``phase2.min_delta`` and keeps its best parameters.
With a right view (``views: stereo``) both phases compare both images, phase 1 only when
``stereo.phase1``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm.auto import tqdm

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.optim import FrameAdam, adam_step, batches, lm_step
from surgcalib.calib.problem import ArmProblem
from surgcalib.calib.rcm import RCMEstimate, estimate_rcm


@dataclass
class PhaseResult:
    """Parameters after a phase and what happened on the way.

    Attributes:
        x: ``[N, 9]`` per-frame parameters.
        rcm: the RCM estimate (phase 1: the last re-estimate; phase 2: the frozen one).
        history: one dict per epoch (phase 1) or iteration (phase 2): mean loss, RCM, active frames.
        iterations: ``[N]`` iterations each frame ran (phase 2) or steps (phase 1).
    """

    x: torch.Tensor
    rcm: RCMEstimate
    history: list[dict] = field(default_factory=list)
    iterations: np.ndarray | None = None


def final_terms(problem: ArmProblem, x: torch.Tensor, p_rcm: torch.Tensor | None,
                batch_size: int) -> dict[str, np.ndarray]:
    """Per-frame loss terms and mask IoU ``{name: [N]}`` at ``x`` (no gradients)."""
    out: dict[str, list[np.ndarray]] = {}
    with torch.no_grad():
        for b in batches(np.arange(len(problem.obs)), batch_size):
            for k, v in problem.losses(b, x[b], p_rcm, with_iou=True).items():
                out.setdefault(k, []).append(v.numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def run_phase1(problem: ArmProblem, x: torch.Tensor, cfg: CalibConfig, rcm: RCMEstimate,
               start_epoch: int = 0, adam_state: dict | None = None,
               on_epoch: Callable[[int, torch.Tensor, RCMEstimate, FrameAdam, list], None] | None = None,
               history: list[dict] | None = None, desc: str = "phase 1") -> PhaseResult:
    """Phase 1 from ``start_epoch`` (resume) to ``cfg.phase1.epochs``; ``x`` is updated in place."""
    n = len(problem.obs)
    problem.use_right = problem.right is not None and cfg.stereo.phase1
    adam = FrameAdam.for_config(n, cfg.optim)
    if adam_state is not None:
        adam.load_state_dict(adam_state)
    mu = torch.full((n,), cfg.optim.lm_damping, dtype=torch.float64)
    history = list(history or [])
    for epoch in range(start_epoch, cfg.phase1.epochs):
        losses = np.zeros(n)
        bar = tqdm(batches(np.arange(n), cfg.optim.batch_size), desc=f"{desc} epoch {epoch + 1}/"
                   f"{cfg.phase1.epochs}", leave=False, unit="batch")
        for b in bar:
            for _ in range(cfg.phase1.steps):
                if cfg.optim.optimiser == "adam":
                    cost = adam_step(problem, adam, x, b)["total"]
                else:
                    cost = lm_step(problem, x, b, mu, cfg.optim.lm_fd_step)
            losses[b.numpy()] = cost.numpy()
        rcm = estimate_rcm(problem.shaft_poses(x), threshold=cfg.rcm.threshold, max_iters=cfg.rcm.max_iters)
        history.append({"epoch": epoch + 1, "mean_loss": float(losses.mean()),
                        "rcm_cam_m": rcm.point.tolist(), "rcm_inliers": int(rcm.inliers.sum()),
                        "rcm_median_residual_mm": float(np.median(rcm.residuals) * 1e3),
                        "renders": problem.n_renders})
        if on_epoch is not None:
            on_epoch(epoch + 1, x, rcm, adam, history)
    return PhaseResult(x, rcm, history, np.full(n, cfg.phase1.epochs * cfg.phase1.steps))


def run_phase2(problem: ArmProblem, x: torch.Tensor, cfg: CalibConfig, rcm: RCMEstimate,
               desc: str = "phase 2") -> PhaseResult:
    """Phase 2: per-frame refinement with the frozen p_rcm, vectorised over frames with stop flags."""
    n = len(problem.obs)
    problem.use_right = problem.right is not None
    p = torch.as_tensor(rcm.point, dtype=torch.float64)
    adam = FrameAdam.for_config(n, cfg.optim)
    mu = torch.full((n,), cfg.optim.lm_damping, dtype=torch.float64)
    best = torch.full((n,), float("inf"), dtype=torch.float64)
    best_x = x.clone()
    bad = np.zeros(n, int)
    iters = np.zeros(n, int)
    active = np.ones(n, bool)
    history = []
    bar = tqdm(range(cfg.phase2.max_iters), desc=desc, leave=False, unit="it")
    for it in bar:
        act = np.flatnonzero(active)
        if len(act) == 0:
            break
        for b in batches(act, cfg.optim.batch_size):
            if cfg.optim.optimiser == "adam":
                x_eval = x[b].clone()
                cost = adam_step(problem, adam, x, b, p)["total"]
            else:
                cost = lm_step(problem, x, b, mu, cfg.optim.lm_fd_step, p)
                x_eval = x[b].clone()
            improved = cost < best[b] * (1 - cfg.phase2.min_delta)
            best_x[b] = torch.where(improved[:, None], x_eval, best_x[b])
            best[b] = torch.where(improved, cost, best[b])
            bi = b.numpy()
            bad[bi] = np.where(improved.numpy(), 0, bad[bi] + 1)
            iters[bi] += 1
        active &= bad < cfg.phase2.patience
        history.append({"iteration": it + 1, "active": int(active.sum()),
                        "mean_best_loss": float(best[torch.isfinite(best)].mean()),
                        "renders": problem.n_renders})
        bar.set_postfix(active=int(active.sum()), loss=f"{history[-1]['mean_best_loss']:.4f}")
    x.copy_(best_x)
    return PhaseResult(x, rcm, history, iters)
