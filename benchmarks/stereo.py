"""Stereo benchmark (issue 30): ``calibrate --views left`` against ``--views stereo`` (and other config
variants) on twins, unvaried or of a varied world, scored on held-out videos. Writes a markdown page
(``--out``) and a JSON beside it.

    nice python benchmarks/stereo.py --seeds 11 --vary none,realistic --frames 60 --work /tmp/stereo \\
        --out benchmarks/results/stereo/choose_s11.md

A *case* is one twin ``(seed, vary, frames)`` written as :mod:`robustness` writes it (video 0 rendered for
calibration, videos 1.. evaluation-only). A *cell* is a case and a *variant*: a name and the config
overrides it adds to ``--config`` (``--variants`` JSON; default ``left`` = ``{"views": "left"}``,
``stereo`` = ``{"views": "stereo"}``). Per arm the page gives the mean 3D tip error over the oracle's (the
floor), the T error against the oracle transform, the evaluation's split of the 3D error into its part along
the camera ray through the triangulated labelled tip and the lateral rest, and the *calibration's own* tip
error: the tips the calibration predicts against those the oracle transform predicts from the same
kinematics, split along the ray through the oracle's tip (no label noise, no kinematic error). Cost: the
seconds of the calibration's stages and its renders. ``--work`` is resumable: a cell whose ``cell.json``
exists is read, not recomputed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.run import run_calibration
from surgcalib.data.synth.world import VARY_LEVELS
from surgcalib.dataclass_io import merge
from surgcalib.errors import DataError
from surgcalib.eval.evaluate import parse_videos
from surgcalib.io import atomic_write_json

from _twin import write_page  # beside this script
from robustness import (  # beside this script
    ARMS,
    Case,
    page_head,
    redoing,
    redone,
    redone_line,
    run_cells,
    score,
    set_lag,
    write_case_twin,
)
from stereo_step import section as step_section  # beside this script

DEFAULT_VARIANTS = '{"left": {"views": "left"}, "stereo": {"views": "stereo"}}'
#: goals of issue 30: 3D tip error / floor, along-ray against left-only, T error (deg, mm), cost against left-only
GOAL_RATIO, GOAL_ALONG, GOAL_DEG, GOAL_MM, GOAL_COST = 1.05, 0.5, 0.5, 0.5, 1.6


def variant_config(case: Case, overrides: dict, args) -> CalibConfig:
    """The settings of the case's calibration with ``--config`` and a variant's ``overrides``."""
    return CalibConfig(seed=case.seed).updated(merge(args.config, overrides), "--variants")


def calibrate(case: Case, overrides: dict, root: Path, d: Path, args) -> dict:
    """One calibration of the case with ``--config`` and ``overrides`` (its ``calibration.json`` in ``d``)."""
    cfg = variant_config(case, overrides, args)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        res = run_calibration(root, 0, d, config=cfg, frames=f"0:{case.frames}:1", size=args.size, resume=True,
                              plots=False)
    except DataError as exc:
        return {"wall_s": time.perf_counter() - t0, "failed": {a: str(exc) for a in ARMS}, "arms": {}}
    cpu = time.process_time() - c0  # this process's CPU time (all its threads): the cost on a shared machine
    arms = {a: {"tried": len(r.frames), "used": int(r.used.sum()), "kept": int(r.fit.inliers.sum()),
                "renders": int(r.renders), "views": r.init_summary.get("views", {}).get("views"),
                "stage_s": {k: float(v) for k, v in r.timings.items()}}
            for a, r in res.result.arms.items()}
    return {"wall_s": time.perf_counter() - t0, "cpu_s": cpu, "failed": dict(res.result.failed),
            "arms": arms, "calibration": str(res.calibration)}


def own_tip_error(ev, arm: str) -> dict:
    """Mean along-ray and lateral distance (mm) of the calibration's predicted tips from the oracle
    transform's, over every evaluation frame both evaluate (the ray through the oracle's tip)."""
    along, lateral = [], []
    for v, e in ev.errors[arm].items():
        o = ev.oracle_errors[arm][v]
        _, ie, io = np.intersect1d(e.frames, o.frames, return_indices=True)
        d = e.pred_cam[ie] - o.pred_cam[io]
        ray = o.pred_cam[io] / np.linalg.norm(o.pred_cam[io], axis=-1, keepdims=True)
        a = (d * ray).sum(-1)
        along.append(np.abs(a).ravel())
        lateral.append(np.linalg.norm(d - a[..., None] * ray, axis=-1).ravel())
    return {"own_along_mm": float(np.concatenate(along).mean() * 1e3),
            "own_lateral_mm": float(np.concatenate(lateral).mean() * 1e3)}


def split_figures(ev, arm: str) -> dict:
    """The evaluation's along-ray / lateral split of ``arm``'s 3D tip error, the oracle's along-ray, and the
    calibration's own split (:func:`own_tip_error`), added to each run's figures by ``robustness.score``."""
    overall = ev.metrics[arm]["overall"]
    return {"along_mm": overall["tip_3d_along_ray_mm_mean"], "lateral_mm": overall["tip_3d_lateral_mm_mean"],
            "floor_along_mm": ev.metrics["oracle"][arm]["overall"]["tip_3d_along_ray_mm_mean"],
            **own_tip_error(ev, arm)}


def run_case(case: Case, args, pbar) -> dict[str, dict]:
    """Every cell of ``case`` (read where done, else computed and written atomically); with
    ``--redo-final``, a cell not yet redone at this commit has its final stages recomputed (its times are
    the original run's)."""
    root, cells = args.work / "twins" / case.name, args.work / "cells" / case.name
    done = {m: json.loads((cells / m / "cell.json").read_text()) for m in args.variants
            if (cells / m / "cell.json").is_file()}
    redo = {m: done.pop(m) for m in list(done)
            if redoing(args, done[m], cells / m, variant_config(case, args.variants[m], args).to_dict())}
    todo = [m for m in args.variants if m not in done]
    pbar.update(len(done))
    if not todo:
        return done
    pbar.set_postfix_str(case.name)
    synth_s = write_case_twin(case, args, root)
    lag = set_lag(root, args.lag)
    for m in todo:  # each cell written as soon as it is scored, so that a stopped run keeps what it did
        runs = {m: calibrate(case, args.variants[m], root, cells / m, args)}
        if m in redo:
            runs[m] = redone(runs[m], redo[m])
            for a, r in runs[m]["arms"].items():
                r["stage_s"] = redo[m]["arms"].get(a, {}).get("stage_s", r["stage_s"])
        score(root, runs, args, extra=split_figures)
        cell = {**vars(case), "variant": m, "overrides": args.variants[m], "synth_s": synth_s, "lag": lag, **runs[m]}
        (cells / m).mkdir(parents=True, exist_ok=True)
        atomic_write_json(cells / m / "cell.json", cell, indent=1)
        done[m] = cell
        pbar.update(1)
    return done


# ------------------------------------------------------------------------------------------------- the page
def arm_values(cells: list[dict], variant: str, key: str) -> list[float]:
    """``key`` of every arm of ``variant``'s cells (seeds in order); a failed arm counts as +inf."""
    return [float(c["arms"][a][key]) if a in c["arms"] and key in c["arms"][a] else float("inf")
            for c in cells if c["variant"] == variant for a in ARMS]


def mean_worst(v: list[float]) -> str:
    a = np.asarray(v, dtype=float)
    ok, bad = a[np.isfinite(a)], int((~np.isfinite(a)).sum())
    return ("–" if not ok.size else f"{ok.mean():.2f} ({ok.max():.2f})") + (f", {bad} failed" if bad else "")


COLUMNS = (("ratio", "ratio"), ("T deg", "rot_deg"), ("T mm", "trans_mm"), ("3D mm", "tip_3d_mm"),
           ("along mm", "along_mm"), ("lateral mm", "lateral_mm"), ("own along mm", "own_along_mm"),
           ("own lateral mm", "own_lateral_mm"))


def stage_seconds(cells: list[dict], variant: str) -> float:
    """Mean over ``variant``'s cells of the seconds its calibration's stages took, both arms (kept in the
    checkpoints, so a resumed cell still reports its whole calibration)."""
    return float(np.mean([sum(sum(a["stage_s"].values()) for a in c["arms"].values())
                          for c in cells if c["variant"] == variant]))


def cpu_seconds(cells: list[dict], variant: str) -> float | None:
    """Mean over ``variant``'s cells of its calibration's process CPU seconds, or None where a cell has none
    (a cell computed before the benchmark recorded them)."""
    sel = [c.get("cpu_s") for c in cells if c["variant"] == variant]
    return None if not sel or None in sel else float(np.mean(sel))


def _cpu(v: float | None) -> str:
    return "–" if v is None else f"{v:.0f}"


def table(cells: list[dict], variants: list[str]) -> list[str]:
    lines = ["| variant | " + " | ".join(h for h, _ in COLUMNS) + " | stage s | CPU s | renders |",
             "|---" * (4 + len(COLUMNS)) + "|"]
    for m in variants:
        sel = [c for c in cells if c["variant"] == m]
        if not sel:
            continue
        vals = [mean_worst(arm_values(sel, m, k)) for _, k in COLUMNS]
        renders = [a["renders"] for c in sel for a in c["arms"].values()]
        lines.append(f"| {m} | " + " | ".join(vals) + f" | {stage_seconds(sel, m):.0f} | {_cpu(cpu_seconds(sel, m))} "
                     f"| {np.mean(renders):.0f} |")
    floor = [float(c["arms"][a]["floor_mm"]) for c in cells for a in c["arms"] if "floor_mm" in c["arms"][a]]
    floor_along = [float(c["arms"][a]["floor_along_mm"]) for c in cells for a in c["arms"]
                   if "floor_along_mm" in c["arms"][a]]
    if floor:
        lines += ["", f"Oracle (floor): 3D {np.mean(floor):.2f} mm, along-ray {np.mean(floor_along):.2f} mm "
                  "(mean over the arm-seeds)."]
    return lines


def goals(cells: list[dict], base: str, variant: str) -> list[str]:
    """Per arm-seed, ``variant`` against the issue's goals and against ``base``."""
    def v(m, k):
        return np.asarray(arm_values([c for c in cells if c["variant"] == m], m, k))

    ratio, deg, mm = v(variant, "ratio"), v(variant, "rot_deg"), v(variant, "trans_mm")
    along, along0 = v(variant, "own_along_mm"), v(base, "own_along_mm")
    ev_along, ev_along0 = v(variant, "along_mm"), v(base, "along_mm")
    cpu, cpu0 = cpu_seconds(cells, variant), cpu_seconds(cells, base)
    cost = (f"cost {cpu / cpu0:.2f}x {base}'s CPU seconds" if cpu is not None and cpu0 is not None else
            f"cost {stage_seconds(cells, variant) / stage_seconds(cells, base):.2f}x {base}'s stage seconds")
    renders = np.mean(arm_values([c for c in cells if c["variant"] == variant], variant, "renders"))
    renders0 = np.mean(arm_values([c for c in cells if c["variant"] == base], base, "renders"))
    n = len(ratio)
    return [f"- **{variant}** (against **{base}**): ratio <= {GOAL_RATIO}: {int((ratio <= GOAL_RATIO).sum())}/{n}; "
            f"own along-ray error <= {GOAL_ALONG} x {base}'s: {int((along <= GOAL_ALONG * along0).sum())}/{n} "
            f"(mean {np.mean(along):.2f} vs {np.mean(along0):.2f} mm); evaluation's along-ray: mean "
            f"{np.mean(ev_along):.2f} vs {np.mean(ev_along0):.2f} mm; T within {GOAL_DEG:g} deg / {GOAL_MM:g} mm: "
            f"{int(((deg <= GOAL_DEG) & (mm <= GOAL_MM)).sum())}/{n}; {cost} (goal <= {GOAL_COST}), renders "
            f"{renders / renders0:.2f}x"]


def page(cells: list[dict], args, wall: float) -> list[str]:
    variants = list(args.variants)
    text = page_head("Stereo benchmark (issue 30)", "stereo.py", args, wall) + [
            f"- Twin: {args.size[0]}x{args.size[1]} at {args.fps:g} fps, realistic kinematic error; world variation "
            f"{', '.join(args.vary)}; calibration on video 0 ({', '.join(map(str, args.frames))} frames, labels + "
            f"true masks, both views), evaluation on videos 1-{args.videos - 1} ({args.eval_frames} frames each, "
            f"true lag); lag of video 0: {args.lag}; config {args.config or 'defaults'}; variants {args.variants}",
            *redone_line(cells),
            "- Per arm-seed, mean (worst): ratio = mean 3D tip error / the oracle's; T error vs the oracle transform "
            "(deg, mm at the workspace centroid); along / lateral: the evaluation's split of the 3D error against "
            "the triangulated labels; own along / lateral: the calibration's predicted tips against the oracle "
            "transform's from the same kinematics (what the calibration itself gets wrong). Stage s: the "
            "wall seconds of one calibration's stages, both arms; CPU s: the CPU seconds of the process that ran "
            "the calibration (all its threads; on the shared machine the measure of cost, with the renders).",
            "", "## Goals", ""]
    base = variants[0]
    for f in args.frames:
        for vary in args.vary:
            sel = [c for c in cells if c["frames"] == f and c["level"] == vary]
            text += [f"{f} frames, variation {vary}:"] + [g for m in variants[1:] for g in goals(sel, base, m)] + [""]
    for f in args.frames:
        for vary in args.vary:
            sel = [c for c in cells if c["frames"] == f and c["level"] == vary]
            text += ["", f"## {f}-frame calibration, world variation {vary}", ""] + table(sel, variants)
    failed = [f"- {c['seed']} / {c['level']} / {c['frames']} frames, {c['variant']}, {arm}: {why[:200]}"
              for c in cells for arm, why in sorted(c["failed"].items())]
    return text + (["", "## Failed arms", ""] + failed if failed else [])


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", required=True, help="e.g. 21,22 or 20-22")
    ap.add_argument("--vary", default="none,realistic", help="world variation levels (every axis at once)")
    ap.add_argument("--frames", default="60,200", help="calibration video lengths")
    ap.add_argument("--eval-frames", type=int, default=200, help="frames of each evaluation video")
    ap.add_argument("--videos", type=int, default=3, help="videos per twin: the calibration video and V-1 evaluation")
    ap.add_argument("--fps", type=float, default=6.0)
    ap.add_argument("--size", default="640x512", help="WxH of the twin's images (also the working size)")
    ap.add_argument("--config", default="{}", help="JSON nested CalibConfig overrides (every calibration)")
    ap.add_argument("--variants", default=DEFAULT_VARIANTS,
                    help="JSON {name: overrides}; the first is the baseline the others are compared with")
    ap.add_argument("--lag", default="estimate", choices=("estimate", "truth"), help="video 0's lag")
    ap.add_argument("--role", default="choose", choices=("choose", "report"))
    ap.add_argument("--chosen-on", default="", help="with --role report: the seeds settings were chosen on")
    ap.add_argument("--work", type=Path, required=True, help="resumable scratch folder")
    ap.add_argument("--redo-final", action="store_true",
                    help="recompute the hand-eye, selection and uncertainty stages of the cells in --work from "
                         "their checkpointed per-frame poses, with today's code")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "stereo" / "page.md")
    ap.add_argument("--step-cost", type=Path, nargs="*", default=[],
                    help="benchmarks/stereo_step.py JSON files, each added to the page as a step-cost section")
    args = ap.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    args.seeds_text, args.seeds = args.seeds, parse_videos(args.seeds)
    args.vary = [v.strip() for v in args.vary.split(",") if v.strip()]
    args.frames = [int(v) for v in args.frames.split(",") if v.strip()]
    args.size = tuple(int(v) for v in args.size.lower().split("x"))
    args.work_size = args.size  # robustness.score evaluates at the working size
    args.config, args.variants = json.loads(args.config), json.loads(args.variants)
    bad = [v for v in args.vary if v not in VARY_LEVELS]
    if bad or len(args.size) != 2 or args.videos < 2 or len(args.variants) < 2:
        ap.error(f"unknown --vary {bad}, or --size not WxH, or --videos < 2, or fewer than 2 variants")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    cases = [Case(s, "all", v, f) for f in args.frames for v in args.vary for s in args.seeds]
    cells, wall = run_cells(args, cases, run_case, len(args.variants))
    text = page(cells, args, wall)
    for path in args.step_cost:
        text += step_section(json.loads(path.read_text()))
    write_page(args.out, text, cells)
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
