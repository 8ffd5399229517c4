"""The CPU cost of one phase-1 Adam step per stereo variant (its JSON read by ``benchmarks/stereo.py --step-cost``).

    nice python benchmarks/stereo_step.py --variants '{"left": {"views": "left"}, "stereo": {"views": "stereo"}}' \\
        --reps 2 --out /tmp/stereo/step.json

A calibration's cost is its optimiser steps, so the step is where the right view's cost shows without the
rest of a run's noise: one Adam step on a batch of ``optim.batch_size`` frames at ``render_size`` with the
pipeline's default Gaussian model, the masks its own silhouette 1.5 mm off (so that the silhouette term and
its gradient are not zero), for each variant's config (``views``, ``stereo.render_scale``; ``stereo.phase1:
false`` measured as its phase 1, without the right render). CPU seconds of this process (all its threads),
each variant measured ``reps`` times in turn, after two warm-up steps.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import shlex
import sys
import time
from pathlib import Path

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
from surgcalib.io import atomic_write_json
from surgcalib.kinematics import PSM

from _twin import commit  # beside this script
from machine import machine  # beside this script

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


def measure(variants: dict[str, dict], config: dict, reps: int) -> dict[str, list[float]]:
    """CPU seconds per phase-1 step ``{variant: [reps]}``, the variants measured in turn."""
    cfgs = {m: CalibConfig().updated(merge(config, ov), "--variants") for m, ov in variants.items()}
    first = next(iter(cfgs.values()))
    torch.set_num_threads(first.threads)
    model = default_model(first)
    probs = {m: _problem(c, model) for m, c in cfgs.items()}
    cpu: dict[str, list[float]] = {m: [] for m in variants}
    for _ in range(reps):
        for m in variants:
            cpu[m].append(_step_cpu_s(probs[m], cfgs[m]))
    return cpu


def section(data: dict) -> list[str]:
    """The stereo page's section on a :func:`main` measurement (``data``: its JSON)."""
    cpu = data["cpu_s"]
    base = float(np.mean(next(iter(cpu.values()))))
    lines = ["", "## CPU seconds of one phase-1 step", "",
             f"- Command: `python benchmarks/stereo_step.py {data['command']}`",
             f"- Machine: {data['machine']}; {data['date']} UTC; commit {data['commit']}",
             f"- One Adam step on {data['batch']} frames at {data['size'][0]}x{data['size'][1]}, {data['gaussians']} "
             f"Gaussians, {data['threads']} torch threads (benchmarks/stereo_step.py); mean of {STEPS} steps, "
             f"measured {len(next(iter(cpu.values())))} times in turn.", "",
             "| variant | CPU s per step | x first |", "|---|---|---|"]
    for m, v in cpu.items():
        lines.append(f"| {m} | {' / '.join(f'{s:.3f}' for s in v)} | {np.mean(v) / base:.2f} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", required=True, help="JSON {name: CalibConfig overrides}; the first is the base")
    ap.add_argument("--config", default="{}", help="JSON CalibConfig overrides of every variant")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--out", type=Path, required=True, help="JSON of the measurement (benchmarks/stereo.py --step-cost)")
    args = ap.parse_args(argv)
    variants, config = json.loads(args.variants), json.loads(args.config)
    cfg = CalibConfig().updated(merge(config, next(iter(variants.values()))), "--variants")
    data = {"command": shlex.join(sys.argv[1:] if argv is None else argv), "machine": machine(),
            "date": f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M}", "commit": commit(),
            "batch": cfg.optim.batch_size, "size": list(cfg.render_size), "gaussians": cfg.model.n_gaussians,
            "threads": cfg.threads, "cpu_s": measure(variants, config, args.reps)}
    atomic_write_json(args.out, data, indent=1)
    print("\n".join(section(data)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
