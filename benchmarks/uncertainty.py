"""Coverage of the calibration's uncertainty (issue 30): over many twin seeds, how often the oracle
``T_cam_base`` lies inside the 95 % interval each calibration claims, rotation and translation separately,
per arm and method. Writes a markdown page (``--out``) and a JSON beside it.

    nice python benchmarks/uncertainty.py --seeds 100-104 --role choose --work /tmp/unc \\
        --out benchmarks/results/uncertainty/choose.md

A case is one seed: video 0 is the rendered calibration video (``--frames`` frames, labels + true masks,
its true lag), videos 1.. are evaluation-only. The oracle is the one of ``surgcalib evaluate``
(:func:`surgcalib.eval.oracle.fit_oracle` of the true jaw pivots of the evaluation videos on the reported
ones); the *own floor* is the same fit on the calibration video's own frames: the best a calibration from
that video could do, so the calibration's distance to it is its estimation error, and the own floor's
distance to the oracle is the part of the error no resampling of the calibration video can see. The
bootstrap is re-run on the stored hand-eye inputs for each ``--blocks`` length (the calibration itself ran
with the config's). ``--work`` is resumable: a cell whose JSON exists is read, not recomputed.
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
from surgcalib.calib.run import run_calibration
from surgcalib.calib.uncertainty import SharedError, bootstrap, delta
from surgcalib.data.recording import load_recording
from surgcalib.dataclass_io import merge
from surgcalib.errors import DataError
from surgcalib.eval.evaluate import parse_videos
from surgcalib.eval.ground_truth import load_truth
from surgcalib.eval.oracle import fit_oracle
from surgcalib.io import atomic_write_json

from _twin import commit, write_page  # beside this script
from machine import machine  # beside this script
from robustness import (  # beside this script
    Case,
    redoing,
    redone,
    redone_line,
    set_lag,
    true_lag,
    write_case_twin,
)

ARMS = ("PSM1", "PSM3")
LEVEL = 0.95
GOAL = (0.90, 0.99)


def rigid_fits(root: Path, videos: list[int]) -> dict[str, np.ndarray]:
    """Per arm, the rigid fit of the true jaw pivots of ``videos`` (their true lag) on the reported ones."""
    src: dict[str, list] = {a: [] for a in ARMS}
    dst: dict[str, list] = {a: [] for a in ARMS}
    for v in videos:
        rec = load_recording(root, v, size=None, lag=true_lag(root, v))
        truth = load_truth(rec)
        for a in rec.arms:
            ok = np.asarray(rec.valid[a], bool)
            src[a].append(np.asarray(rec.cp[a])[ok, :3, 3])
            dst[a].append(truth.ee[a][ok])
        rec.close()
    return {a: fit_oracle(np.concatenate(src[a]), np.concatenate(dst[a])).T_cam_base for a in ARMS if src[a]}


def arm_figures(r, oracle: np.ndarray, own: np.ndarray, blocks: list[int], n_boot: int, seed: int) -> dict:
    """One arm's claimed intervals (per block length) and its errors against the oracle and its own floor."""
    u = r.uncertainty
    rot, trans = u.error(oracle)
    own_rot, own_trans = u.error(own)
    d = delta(own, oracle, u.centroid_base)
    floor_rot, floor_trans = float(np.degrees(np.linalg.norm(d[:3]))), float(np.linalg.norm(d[3:]) * 1e3)
    out = {"rot_deg": rot, "trans_mm": trans, "own_rot_deg": own_rot, "own_trans_mm": own_trans,
           "floor_rot_deg": floor_rot, "floor_trans_mm": floor_trans, "returned": r.selection.get("returned"),
           "kabsch_rms_mm": r.fit.rms * 1e3, "inliers": int(r.fit.inliers.sum()), "boot_s": u.seconds,
           "tip_rms_mm": u.tip_error_mm(), "blocks": {}}
    for b in blocks:
        out["blocks"][str(b)] = interval(bootstrap(u.problem, r.fit, n_boot, b, seed))
    return out


def interval(u) -> dict:
    """The claimed 68 % / 95 % intervals and predicted tip error of one :class:`Uncertainty`."""
    return {"rot68": u.rotation_deg(0.6827), "rot95": u.rotation_deg(LEVEL), "trans68": u.translation_mm(0.6827),
            "trans95": u.translation_mm(LEVEL), "tip_rms_mm": u.tip_error_mm()}


def grid_keys(args) -> list[tuple[int, float, float, SharedError, str]]:
    """The ``(segments, scale, inflation, shared sizes, key)`` settings of the claimed interval's grid."""
    return [(k, sc, inf, SharedError(o, w, a), f"{k}/{sc:g}/{inf:g}/{o:g}/{w:g}/{a:g}") for k in args.segments
            for sc in args.scales for inf in args.inflations for o in args.shared_offset for w in args.shared_warp
            for a in args.shared_axis]


def default_shared() -> SharedError:
    """The shared term's sizes of today's defaults."""
    unc = CalibConfig().uncertainty
    return SharedError(unc.shared_offset_mm, unc.shared_warp_mm, unc.shared_axis_deg)


def systematic_figures(problem, fit, args, unc) -> dict:
    """Per setting of the grid (:func:`grid_keys`), the intervals of the bootstrap (the config's block) times
    the inflation plus the segments' systematic and the shared terms; with the CPU seconds of the default
    setting."""
    out, fits = {}, {}
    for k, sc, inf, shared, key in grid_keys(args):
        if k not in fits:
            fits[k] = bootstrap(problem, fit, unc.n_boot, unc.block, unc.seed, k, 0.0)
            if k == unc.segments:
                out["cpu_s"] = fits[k].seconds
        out[key] = interval(fits[k].with_scale(sc, inf, shared))
    return out


def add_systematic(cell: dict, args) -> bool:
    """Score the systematic grid of every arm of ``cell`` from its calibration's checkpoints (the stored
    hand-eye inputs and fit), where missing or made with another grid; whether anything was added."""
    unc = CalibConfig().uncertainty
    keys = {key for *_, key in grid_keys(args)}
    added = False
    for arm, fig in cell["arms"].items():
        if keys <= set(fig.get("systematic", {})):
            continue
        ck = args.work / "cells" / f"s{cell['seed']}" / cell["method"] / "checkpoint" / f"{arm}.pt"
        st = torch.load(ck, map_location="cpu", weights_only=False)["state"]
        fig["systematic"] = systematic_figures(st.uncertainty.problem, st.fit, args, unc)
        added = True
    return added


def run_cell(seed: int, method: str, args) -> dict:
    """Calibrate seed's video 0 with ``method`` and score its intervals (read from ``--work`` when done)."""
    path = args.work / "cells" / f"s{seed}" / f"{method}.json"
    cfg = CalibConfig(seed=seed).updated(merge(args.config, {"method": method}), "--config")
    old = json.loads(path.read_text()) if path.is_file() else None
    redo = old is not None and method == "surgcalib" and redoing(args, old, path.parent / method, cfg.to_dict())
    if old is not None and not redo:
        if add_systematic(old, args):
            atomic_write_json(path, old, indent=1)
        return old
    case = Case(seed, "all", args.vary, args.frames)
    root = args.work / "twins" / case.name
    write_case_twin(case, args, root)
    set_lag(root, "truth")
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        res = run_calibration(root, 0, path.parent / method, config=cfg, frames=f"0:{args.frames}:1",
                              size=args.size, resume=True, plots=False)
    except DataError as exc:
        cell = {"seed": seed, "method": method, "failed": str(exc), "arms": {}}
    else:
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        oracle, own = rigid_fits(root, list(range(1, args.videos))), rigid_fits(root, [0])
        arms = {a: arm_figures(r, oracle[a], own[a], args.blocks, cfg.uncertainty.n_boot, cfg.uncertainty.seed)
                for a, r in res.result.arms.items()}
        cell = {"seed": seed, "method": method, "wall_s": wall, "cpu_s": cpu, "block": cfg.uncertainty.block,
                "uncertainty_cpu_s": {a: r.uncertainty.seconds for a, r in res.result.arms.items()},
                "arms": arms, "failed": dict(res.result.failed)}
        if redo:
            cell = redone(cell, old)
        add_systematic(cell, args)
    atomic_write_json(path, cell, indent=1)
    return cell


# ------------------------------------------------------------------------------------------------- the page
def coverage(cells: list[dict], method: str, arm: str | None, block: str) -> tuple[str, str, int]:
    """``(rotation, translation)`` coverage of the 95 % interval as ``k/n (share)``, and n."""
    rows = [c["arms"][a] for c in cells if c["method"] == method for a in ARMS
            if a in c["arms"] and (arm is None or a == arm)]
    n = len(rows)
    if not n:
        return "–", "–", 0
    rot = sum(r["rot_deg"] <= r["blocks"][block]["rot95"] for r in rows)
    tr = sum(r["trans_mm"] <= r["blocks"][block]["trans95"] for r in rows)
    return f"{rot}/{n} ({rot / n:.2f})", f"{tr}/{n} ({tr / n:.2f})", n


def _mean(rows: list[dict], key: str, block: str | None = None) -> float:
    return float(np.mean([r["blocks"][block][key] if block else r[key] for r in rows])) if rows else float("nan")


def coverage_table(cells: list[dict], methods: list[str], blocks: list[str]) -> list[str]:
    lines = ["| method | arm | block | rotation covered | translation covered | mean error deg / mm "
             "| mean 95 % interval deg / mm | mean tip error predicted (RMS) mm |", "|---" * 8 + "|"]
    for m in methods:
        for arm in list(ARMS) + [None]:
            for b in blocks:
                rot, tr, n = coverage(cells, m, arm, b)
                rows = [c["arms"][a] for c in cells if c["method"] == m for a in ARMS
                        if a in c["arms"] and (arm is None or a == arm)]
                lines.append(f"| {m} | {arm or 'both'} | {b} | {rot} | {tr} | {_mean(rows, 'rot_deg'):.2f} / "
                             f"{_mean(rows, 'trans_mm'):.2f} | {_mean(rows, 'rot95', b):.2f} / "
                             f"{_mean(rows, 'trans95', b):.2f} | {_mean(rows, 'tip_rms_mm', b):.2f} |")
    return lines


def floor_table(cells: list[dict], methods: list[str], block: str) -> list[str]:
    """What resampling cannot see: the own floor's distance to the oracle, and coverage of the own floor."""
    lines = ["| method | own floor vs oracle deg / mm (mean) | error vs own floor deg / mm | own floor inside "
             "the 95 % interval, rotation / translation |", "|---" * 4 + "|"]
    for m in methods:
        rows = [c["arms"][a] for c in cells if c["method"] == m for a in c["arms"]]
        if not rows:
            continue
        rot = sum(r["own_rot_deg"] <= r["blocks"][block]["rot95"] for r in rows)
        tr = sum(r["own_trans_mm"] <= r["blocks"][block]["trans95"] for r in rows)
        lines.append(f"| {m} | {_mean(rows, 'floor_rot_deg'):.2f} / {_mean(rows, 'floor_trans_mm'):.2f} | "
                     f"{_mean(rows, 'own_rot_deg'):.2f} / {_mean(rows, 'own_trans_mm'):.2f} | "
                     f"{rot}/{len(rows)} / {tr}/{len(rows)} |")
    return lines


def systematic_table(cells: list[dict], methods: list[str], args) -> list[str]:
    """Coverage of the bootstrap (times the inflation) plus the segments' systematic and the shared terms,
    per method (both arms) and setting of the grid."""
    lines = ["| method | segments | scale | inflation | shared offset mm / warp mm / axis deg | rotation covered | "
             "translation covered | mean 95 % interval deg / mm | mean tip error predicted (RMS) mm |", "|---" * 9 + "|"]
    unc = CalibConfig().uncertainty
    default = (unc.segments, unc.scale, unc.inflation, default_shared())
    for m in methods:
        rows = [c["arms"][a] for c in cells if c["method"] == m for a in ARMS if a in c["arms"]]
        for k, sc, inf, shared, key in grid_keys(args) if rows else []:
            n, mark = len(rows), " (default)" if (k, sc, inf, shared) == default else ""
            rot = sum(r["rot_deg"] <= r["systematic"][key]["rot95"] for r in rows)
            tr = sum(r["trans_mm"] <= r["systematic"][key]["trans95"] for r in rows)
            mean = {q: float(np.mean([r["systematic"][key][q] for r in rows])) for q in ("rot95", "trans95",
                                                                                           "tip_rms_mm")}
            lines.append(f"| {m}{mark} | {k} | {sc:g} | {inf:g} | {shared.offset_mm:g} / {shared.warp_mm:g} / "
                         f"{shared.axis_deg:g} | {rot}/{n} ({rot / n:.2f}) | {tr}/{n} ({tr / n:.2f}) | "
                         f"{mean['rot95']:.2f} / {mean['trans95']:.2f} | {mean['tip_rms_mm']:.2f} |")
    return lines


def timing_lines(cells: list[dict], methods: list[str]) -> list[str]:
    """The uncertainty's CPU time against the calibration's (process time), where the cell measured it."""
    out = []
    for m in methods:
        sel = [c for c in cells if c["method"] == m and c["arms"] and "cpu_s" in c]
        if not sel:
            continue
        unc = sum(sum(c["uncertainty_cpu_s"].values()) for c in sel)
        cpu = sum(c["cpu_s"] for c in sel)
        out.append(f"- **{m}**: the uncertainty stage {unc:.1f} s of {cpu:.1f} s calibration CPU time over "
                   f"{len(sel)} calibrations: {100 * unc / max(cpu - unc, 1e-9):.0f} % extra")
    return out or ["- no cell of this page measured CPU time (cells computed before it was recorded)"]


def page(cells: list[dict], args, wall: float) -> list[str]:
    role = (f"**choose**: seeds {args.seeds_text} were used to choose the settings" if args.role == "choose"
            else f"**report**: seeds {args.seeds_text} were never used to choose settings"
            + (f" (chosen on seeds {args.chosen_on})" if args.chosen_on else ""))
    blocks = [str(b) for b in args.blocks]
    default = str(CalibConfig().uncertainty.block)
    failed = [f"- seed {c['seed']}, {c['method']}: {c['failed']}" for c in cells if c["failed"]]
    return ["# Uncertainty coverage (issue 30)", "",
            f"- Command: `python benchmarks/uncertainty.py {shlex.join(args.argv)}`",
            f"- Machine: {machine()}; {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC; commit {commit()}; "
            f"wall time of this run {wall / 60:.1f} min (cells already in --work are read)",
            f"- Role: {role}",
            f"- Twin: {args.size[0]}x{args.size[1]} at {args.fps:g} fps, realistic kinematic error, world variation "
            f"{args.vary}; calibration on video 0 ({args.frames} frames, labels + true masks, true lag), oracle "
            f"from videos 1-{args.videos - 1} ({args.eval_frames} frames each); config overrides "
            f"{args.config or 'none'}",
            *redone_line(cells),
            f"- Covered: the oracle's rotation angle / centroid displacement from the estimate is within the "
            f"claimed 95 % interval. Block: frames per bootstrap block ({default} is the default). Defaults of "
            f"the uncertainty: {CalibConfig().uncertainty.segments} segments, scale "
            f"{CalibConfig().uncertainty.scale:g}, inflation {CalibConfig().uncertainty.inflation:g}, shared error "
            f"{default_shared()}.", "",
            f"## The bootstrap alone, per block: coverage of the 95 % interval (goal {GOAL[0]}-{GOAL[1]})", ""] \
        + coverage_table(cells, args.methods, blocks) \
        + ["", f"## What resampling cannot see (block {default})", ""] + floor_table(cells, args.methods, default) \
        + ["", "## The claimed interval: the bootstrap times the inflation, plus the segments' and the shared "
              "terms", ""] \
        + systematic_table(cells, args.methods, args) \
        + ["", "## CPU time of the uncertainty", ""] + timing_lines(cells, args.methods) \
        + (["", "## Failed", ""] + failed if failed else []) \
        + (["", args.notes.read_text().rstrip()] if args.notes else [])


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", required=True, help="e.g. 100-119")
    ap.add_argument("--frames", type=int, default=60, help="calibration video length")
    ap.add_argument("--eval-frames", type=int, default=200)
    ap.add_argument("--videos", type=int, default=3, help="the calibration video and V-1 oracle videos")
    ap.add_argument("--fps", type=float, default=6.0)
    ap.add_argument("--size", default="640x512")
    ap.add_argument("--vary", default="none", help="world variation level of every axis (none, low, realistic)")
    ap.add_argument("--methods", default="pnp-kabsch,surgcalib")
    ap.add_argument("--blocks", default="1,5,10,20", help="bootstrap block lengths to score")
    ap.add_argument("--segments", default="3", help="segment counts of the systematic term to score")
    ap.add_argument("--scales", default="0,1", help="factors of the systematic term to score")
    ap.add_argument("--inflations", default="1,1.5", help="factors of the bootstrap's spread to score")
    ap.add_argument("--shared-offset", default="0,1", help="shared shifts of the centroid (mm per axis) to score")
    ap.add_argument("--shared-warp", default="0,0.1", help="shared warps at the pivots (mm per axis) to score")
    ap.add_argument("--shared-axis", default="3", help="shared errors of the frame axes (deg) to score")
    ap.add_argument("--config", default="{}", help="JSON nested CalibConfig overrides")
    ap.add_argument("--role", default="choose", choices=("choose", "report"))
    ap.add_argument("--chosen-on", default="")
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--only-done", action="store_true", help="write the page from the cells already in --work")
    ap.add_argument("--redo-final", action="store_true",
                    help="recompute the hand-eye, selection and uncertainty stages of the surgcalib cells in "
                         "--work from their checkpointed per-frame poses, with today's code")
    ap.add_argument("--notes", type=Path, help="a markdown file appended to the page (its reading)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "uncertainty" / "page.md")
    args = ap.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    args.seeds_text, args.seeds = args.seeds, parse_videos(args.seeds)
    args.methods = [m for m in args.methods.split(",") if m]
    args.blocks = [int(b) for b in args.blocks.split(",") if b]
    args.segments = [int(k) for k in args.segments.split(",") if k]
    args.scales = [float(v) for v in args.scales.split(",") if v]
    args.inflations = [float(v) for v in args.inflations.split(",") if v]
    for name in ("shared_offset", "shared_warp", "shared_axis"):
        setattr(args, name, [float(v) for v in getattr(args, name).split(",") if v])
    args.size = tuple(int(v) for v in args.size.lower().split("x"))
    args.config = json.loads(args.config)
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(2)
    t0 = time.perf_counter()
    cells = []
    for seed in args.seeds:
        for m in args.methods:
            if args.only_done and not (args.work / "cells" / f"s{seed}" / f"{m}.json").is_file():
                continue
            cells.append(run_cell(seed, m, args))
            write_page(args.out, page(cells, args, time.perf_counter() - t0), cells)
    print(args.out)


if __name__ == "__main__":
    main()
