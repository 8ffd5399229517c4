"""Renderer benchmark: forward+backward time and peak memory on an instrument-like scene.

The scene is an 8 mm cylinder of surface Gaussians (a shaft with a distal "wrist" and two "jaws")
seen at ~5 cm, covering ~20% of the frame. The timed step is what the calibration does per frame:
apply a 6-DoF pose and 3 joint-like rotations (moving the distal subsets) to the Gaussians, render,
take an MSE loss against a fixed target and back-propagate to those 9 parameters.

Every configuration (backend x mode x size x N) runs in its own subprocess so that its peak RSS
(``resource.getrusage``, minus the RSS before the first render) is its own; the time is the median of
``--runs`` steps after warm-up (numba's compile is excluded, it is cached on disk).

    nice python benchmarks/render.py                       # full grid -> benchmarks/results/render/forward_backward.md
    python benchmarks/render.py --backends numba --counts 20000 --sizes 320x256 --out -
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from machine import machine  # benchmarks/machine.py, beside this script

from surgcalib.io import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results" / "render" / "forward_backward.md"


def build_scene(n: int, width: int, height: int, seed: int = 0):
    """The instrument-like cylinder scene and its camera (see module docstring)."""
    import roma
    import torch

    from surgcalib.render import PinholeCamera

    g = torch.Generator().manual_seed(seed)
    f = 300.0 * width / 320.0
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    radius, length = 0.004, 0.06
    s = torch.rand(n, generator=g) * length  # along the axis
    phi = torch.rand(n, generator=g) * 2 * torch.pi
    local = torch.stack([radius * torch.cos(phi), radius * torch.sin(phi), s - length / 2], 1)
    # tangent frame: z' along the normal (thin), x' along phi, y' along the axis
    normal = torch.stack([torch.cos(phi), torch.sin(phi), torch.zeros(n)], 1)
    tangent = torch.stack([-torch.sin(phi), torch.cos(phi), torch.zeros(n)], 1)
    axis = torch.tensor([0.0, 0.0, 1.0]).expand(n, 3)
    R_local = torch.stack([tangent, axis, normal], dim=2)
    spacing = (2 * torch.pi * radius * length / n) ** 0.5
    scales = torch.stack([torch.full((n,), 0.7 * spacing), torch.full((n,), 0.7 * spacing), torch.full((n,), 2e-4)], 1)
    # place: axis tilted in the image plane (diagonal) and towards the camera
    R_place = roma.rotvec_to_rotmat(torch.tensor([0.35, 1.0, 0.0]) * 1.05)
    means = local @ R_place.T + torch.tensor([0.0, 0.0, 0.055])
    quats = roma.rotmat_to_unitquat(R_place @ R_local)
    opac = 0.75 + 0.2 * torch.rand(n, generator=g)
    colors = 0.3 + 0.4 * torch.rand(n, 3, generator=g)
    parts = torch.zeros(n, dtype=torch.long)
    parts[s > 0.8 * length] = 1  # "wrist"
    parts[(s > 0.9 * length) & (phi < torch.pi)] = 2  # "jaw left"
    parts[(s > 0.9 * length) & (phi >= torch.pi)] = 3  # "jaw right"
    pivot = (torch.tensor([0.0, 0.0, 0.3 * length]) @ R_place.T) + torch.tensor([0.0, 0.0, 0.055])
    cam = PinholeCamera(K, width, height, near=0.005, far=1.0)
    return dict(means=means, quats=quats, scales=scales, opac=opac, colors=colors, parts=parts, pivot=pivot,
                axis=R_place[:, 0], camera=cam)


def part_transforms(sc, params):
    """``T [B, 4, 4, 4]`` per part from ``params [B, 9]``: the 6-DoF pose (translation, rotation vector
    about ``pivot``) and, for parts 1-3, a joint-like rotation about ``axis`` through ``pivot`` first."""
    import roma
    import torch

    B = params.shape[0]
    c = sc["pivot"].to(params.dtype)
    rv = torch.cat([params[:, None, 3:6], sc["axis"].to(params.dtype) * params[:, 6:9, None]], 1)  # [B, 4, 3]
    Rv = roma.rotvec_to_rotmat(rv)  # pose, then the 3 joints (one batched call)
    Rp, Rj = Rv[:, :1], Rv[:, 1:]
    R = torch.cat([Rp, Rp @ Rj], 1)  # [B, 4, 3, 3]
    t0 = c + params[:, :3] - (Rp[:, 0] @ c[:, None])[..., 0]  # [B, 3]
    tj = (Rp @ (c - (Rj @ c[:, None])[..., 0])[..., None])[..., 0] + t0[:, None]  # [B, 3, 3]
    T = torch.zeros(B, 4, 4, 4, dtype=params.dtype)
    T[:, :, :3, :3] = R
    T[:, :, :3, 3] = torch.cat([t0[:, None], tj], 1)
    T[:, :, 3, 3] = 1.0
    return T


def posed(sc, params, backend="numba"):
    """Gaussians posed by :func:`part_transforms` (``params [B, 9]`` -> ``[B, N, 3]``, ``[B, N, 4]``),
    as the calibration poses its model (one rigid transform per part)."""
    from surgcalib.render.pose import pose_by_parts, pose_by_parts_torch

    fn = pose_by_parts_torch if backend == "torch" else pose_by_parts
    return fn(part_transforms(sc, params), sc["means"], sc["quats"], sc["parts"])


def child(cfg: dict) -> dict:
    """Run one configuration in this process; return its timings and memory."""
    import numba
    import torch

    # numba_kernels picks the threading layer (workqueue) before set_num_threads starts the pool
    from surgcalib.render import numba_kernels, rasterize  # noqa: F401

    torch.set_num_threads(cfg.get("torch_threads", cfg["threads"]))
    numba.set_num_threads(cfg["threads"])
    sc = build_scene(cfg["n"], cfg["width"], cfg["height"])
    full = cfg["mode"] == "full"

    B = cfg.get("batch", 1)
    offsets = torch.linspace(-1.0, 1.0, B)[:, None] * torch.tensor([2e-4, 1e-4, -2e-4, 2e-3, 1e-3, -1e-3, 0.01, 0.02, -0.02])

    def render(params):
        m, q = posed(sc, params, cfg["backend"])
        return rasterize(m, q, sc["scales"], sc["opac"], sc["colors"] if full else None, sc["camera"],
                         labels=sc["parts"], n_labels=4, backend=cfg["backend"], mode=cfg["mode"])

    with torch.no_grad():
        target = render(torch.tensor([0.001, -0.001, 0.002, 0.02, -0.01, 0.01, 0.1, 0.2, -0.2]) + offsets)
    params0 = offsets.clone()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times, cpu = [], []
    for i in range(cfg["warmup"] + cfg["runs"]):
        p = params0.clone().requires_grad_(True)
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = render(p)
        loss = ((out.alpha - target.alpha) ** 2).mean()
        if full:
            loss = loss + ((out.rgb - target.rgb) ** 2).mean()
        loss.backward()
        dt = time.perf_counter() - t0
        if i >= cfg["warmup"]:
            times.append(dt * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return dict(cfg, batch=B, ms_median=statistics.median(times), ms_min=min(times), cpu_ms=statistics.median(cpu),
                load=os.getloadavg()[0], coverage=float((target.alpha > 0.5).float().mean()),
                peak_rss_mb=rss1 / 1024, render_rss_mb=(rss1 - rss0) / 1024, grad_norm=float(p.grad.norm()))


def main() -> None:
    args = _parser().parse_args()
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return
    text = _page(args, _run_configs(_configs(args), args.timeout))
    print(text)
    if args.out != "-":
        atomic_write_text(Path(args.out), text)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backends", default="numba,torch", help="comma list; gsplat is added when importable with CUDA")
    ap.add_argument("--modes", default="full,silhouette,alpha")
    ap.add_argument("--sizes", default="320x256,640x512")
    ap.add_argument("--counts", default="5000,20000,50000")
    ap.add_argument("--runs", type=int, default=11)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch", type=int, default=1, help="frames rendered per step (the calibration uses 8)")
    ap.add_argument("--threads", type=int, default=2, help="numba threads (and torch's for the torch backend)")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="torch threads with the numba backend (its tensors are small; 1 avoids two spinning pools)")
    ap.add_argument("--torch-runs", type=int, default=1, help="runs for the (slow) torch backend (no warm-up)")
    ap.add_argument("--timeout", type=int, default=300, help="seconds per configuration")
    ap.add_argument("--out", default=str(RESULTS), help="results markdown, or - for stdout only")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    return ap


def _configs(args: argparse.Namespace) -> list[dict]:
    """One configuration per size, count, backend and mode (gsplat added where it runs)."""
    backends = args.backends.split(",")
    try:
        import gsplat  # noqa: F401
        import torch

        if torch.cuda.is_available() and "gsplat" not in backends:
            backends.append("gsplat")
    except ImportError:
        pass
    cfgs = [
        dict(backend=b, mode=m, batch=args.batch, width=int(s.split("x")[0]), height=int(s.split("x")[1]), n=int(n), threads=args.threads,
             torch_threads=args.threads if b == "torch" else args.torch_threads,
             runs=args.torch_runs if b == "torch" else args.runs, warmup=0 if b == "torch" else args.warmup)
        for s in args.sizes.split(",") for n in args.counts.split(",") for b in backends for m in args.modes.split(",")
    ]
    return cfgs


def _run_configs(cfgs: list[dict], timeout: int) -> list[dict]:
    """Each configuration timed in a fresh process; a row per configuration (``error`` where it failed)."""
    from tqdm import tqdm

    rows = []
    for cfg in tqdm(cfgs, desc="render benchmark"):
        try:
            r = subprocess.run([sys.executable, __file__, "--child", json.dumps(cfg)], capture_output=True, text=True,
                               timeout=timeout)
        except subprocess.TimeoutExpired:
            rows.append(dict(cfg, error=f"over {timeout} s"))
            tqdm.write(json.dumps(rows[-1]))
            continue
        if r.returncode != 0:
            rows.append(dict(cfg, error=r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"rc {r.returncode}"))
        else:
            rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
        tqdm.write(json.dumps(rows[-1]))
    return rows


def _page(args: argparse.Namespace, rows: list[dict]) -> str:
    """The results page in markdown."""
    lines = [
        "# Renderer benchmark (forward + backward w.r.t. a 6-DoF pose + 3 joints)",
        "",
        f"- Date: {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC",
        f"- Machine: {machine()}; shared with other jobs, so times are medians of {args.runs} runs "
        f"({args.torch_runs} for torch) after warm-up; numba {args.threads} threads, torch {args.torch_threads} "
        f"around it ({args.threads} for the torch backend); numba threading layer "
        f"{os.environ.get('NUMBA_THREADING_LAYER', 'workqueue (the renderer default)')}.",
        "- Times are per step (all frames of the step; divide by frames/step for a frame).",
        f"- Command: `python benchmarks/render.py {' '.join(sys.argv[1:])}`".rstrip() + "",
        "- Scene: cylinder of surface Gaussians (8 mm x 60 mm at ~5 cm), 4 parts, ~20% of the frame; "
        "loss: MSE on alpha (+ rgb in full mode) against a render at another pose.",
        "- Peak memory: process peak RSS; 'render' = growth of the peak during the timed steps.",
        "- CPU ms: process CPU time per step summed over threads (less sensitive to other jobs than wall "
        "time); load: 1-min load average when the configuration finished.",
        "",
        "| backend | mode | size | N | frames/step | coverage | fwd+bwd median ms | min ms | CPU ms (all threads) "
        "| load | peak RSS MB | render MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        size = f"{r['width']}x{r['height']}"
        if "error" in r:
            lines.append(f"| {r['backend']} | {r['mode']} | {size} | {r['n']} | {r.get('batch', 1)} | "
                         f"failed: {r['error']} | | | | | | |")
        else:
            lines.append(f"| {r['backend']} | {r['mode']} | {size} | {r['n']} | {r['batch']} | {r['coverage']:.0%} | "
                         f"{r['ms_median']:.1f} | {r['ms_min']:.1f} | {r['cpu_ms']:.1f} | {r['load']:.1f} | "
                         f"{r['peak_rss_mb']:.0f} | {r['render_rss_mb']:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
