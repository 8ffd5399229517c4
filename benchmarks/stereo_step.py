"""The CPU cost of one phase-1 Adam step per stereo variant (``benchmarks/stereo.py --step-reps``).

A calibration's cost is its optimiser steps, so the step is where the right view's cost shows without the
rest of a run's noise: one Adam step on a batch of ``optim.batch_size`` frames at ``render_size`` with the
pipeline's default Gaussian model, the masks its own silhouette 1.5 mm off (so that the silhouette term and
its gradient are not zero), for each variant's config (``views``, ``stereo.render_scale``; ``stereo.phase1:
false`` measured as its phase 1, without the right render). CPU seconds of this process (all its threads),
each variant measured ``reps`` times in turn, after two warm-up steps.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.observations import render_camera, silhouette_size
from surgcalib.calib.optim import FrameAdam, adam_step
from surgcalib.calib.pipeline import default_model
from surgcalib.calib.problem import N_PARAMS, ArmObservations, ArmProblem
from surgcalib.calib.stereo import RightView, T_right_left
from surgcalib.dataclass_io import merge
from surgcalib.geometry.se3 import so3_exp
from surgcalib.kinematics import PSM

WORK_SIZE = (640, 512)
K_WORK = np.array([[830.0, 0.0, 320.0], [0.0, 830.0, 256.0], [0.0, 0.0, 1.0]])
T_RL = T_right_left(np.eye(3), np.array([-0.0052, 0.0, 0.0]))
STEPS = 10


def _poses(n: int) -> np.ndarray:
    """``[n, 4, 4]`` shaft poses 10-14 cm in front of the camera."""
    rng = np.random.default_rng(0)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = so3_exp(torch.tensor([2.2, 0.3, 0.1]) + torch.tensor(rng.normal(0, 0.2, 3))).numpy()
        T[i, :3, 3] = [rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.10, 0.14)]
    return T


def _problem(cfg: CalibConfig, model) -> ArmProblem:
    """The variant's problem, its masks the model's own silhouettes 1.5 mm off along x."""
    n, (W, H) = cfg.optim.batch_size, cfg.render_size
    cam = render_camera(K_WORK, WORK_SIZE, cfg.render_size)
    kp = torch.full((n, 7, 2), float("nan"), dtype=torch.float64)
    obs = ArmObservations(np.arange(n), torch.as_tensor(_poses(n)), torch.zeros(n, 3, dtype=torch.float64), kp,
                          torch.zeros(n, H, W), torch.ones(n, H, W))
    right = None
    if cfg.views != "left":
        w, h = silhouette_size(cfg.render_size, cfg.stereo.render_scale)
        right = RightView(render_camera(K_WORK, WORK_SIZE, (w, h)), torch.as_tensor(T_RL), kp.clone(),
                          torch.zeros(n, h, w), torch.ones(n, h, w), K_keypoints=torch.as_tensor(cam.K, dtype=torch.float64))
    prob = ArmProblem(model, PSM.classic_lnd(), cam, obs, cfg.loss, right=right)
    idx, off = torch.arange(n), torch.zeros(n, N_PARAMS, dtype=torch.float64)
    off[:, 0] = 0.0015
    with torch.no_grad():
        obs.mask[:] = prob.render(idx, off).alpha.round()
        if right is not None:
            right.mask[:] = prob.render(idx, off, view="right").alpha.round()
    prob.use_right = right is not None and cfg.stereo.phase1
    return prob


def _step_cpu_s(prob: ArmProblem, cfg: CalibConfig) -> float:
    n = len(prob.obs)
    idx, x = torch.arange(n), torch.zeros(n, N_PARAMS, dtype=torch.float64)
    adam = FrameAdam.for_config(n, cfg.optim)
    for _ in range(2):
        adam_step(prob, adam, x, idx)
    c0 = time.process_time()
    for _ in range(STEPS):
        adam_step(prob, adam, x, idx)
    return (time.process_time() - c0) / STEPS


def step_cost(variants: dict[str, dict], config: dict, reps: int) -> list[str]:
    """The page's section: CPU seconds per phase-1 step of each variant, ``reps`` times, and against the first."""
    cfgs = {m: CalibConfig().updated(merge(config, ov), "--variants") for m, ov in variants.items()}
    torch.set_num_threads(next(iter(cfgs.values())).threads)
    model = default_model(next(iter(cfgs.values())))
    probs = {m: _problem(c, model) for m, c in cfgs.items()}
    cpu = {m: [] for m in variants}
    for _ in range(reps):
        for m in variants:
            cpu[m].append(_step_cpu_s(probs[m], cfgs[m]))
    base = np.mean(cpu[next(iter(variants))])
    c0 = next(iter(cfgs.values()))
    lines = ["", "## CPU seconds of one phase-1 step", "",
             f"One Adam step on {c0.optim.batch_size} frames at {c0.render_size[0]}x{c0.render_size[1]}, "
             f"{c0.model.n_gaussians} Gaussians (benchmarks/stereo_step.py); mean of {STEPS} steps, measured "
             f"{reps} times in turn.", "",
             "| variant | CPU s per step | x first |", "|---|---|---|"]
    for m, v in cpu.items():
        lines.append(f"| {m} | {' / '.join(f'{s:.3f}' for s in v)} | {np.mean(v) / base:.2f} |")
    return lines
