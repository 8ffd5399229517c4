"""How well the dots stand in for the jaw's points in the initialisation's stereo depth scale.

Where the jaw pivot and the tips' midpoint are labelled in both views on too few frames, the depth scale
of :mod:`surgcalib.calib.stereo_init` is measured on the dots instead: of each pair, the dot labelled in
both views against the pair's camera-facing dot under the pose. This script measures both under the
twin's *true* poses, drawn with the model's dimensions, against the labels triangulated from both views
(what the initialisation compares with). An exact comparison gives a scale of 1. Per world it gives the
scale each set of points measures (with the points that measured it) and the difference between the
two. The worlds vary the instrument's dimensions, the labelling conventions and the labels' noise, so
the difference shows what the dots' comparison costs where a world's instrument or labeller is not the
model's.

Usage: ``python benchmarks/depth_points.py --seeds 11-18 --axes all --levels realistic --frames 60 --fps 30
--work W --out benchmarks/results/depth_points/PAGE.md`` (the twins are those of ``robustness.py`` with the
same seed, axis, level, frame count, fps and size; only their calibration video is written, and a
``robustness.py --work`` folder's twins are read as they are).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from surgcalib.arms import ARM_ID_OFFSETS
from surgcalib.calib.pnp import PnPInit, paper_joints
from surgcalib.calib.stereo_init import N_EXACT, RightLabels, compared_points, depth_scale
from surgcalib.data.recording import load_recording
from surgcalib.data.synth.world import AXES, VARY_LEVELS
from surgcalib.eval.evaluate import parse_videos
from surgcalib.kinematics import PSM

from _twin import ensure_twin, run_lines, true_shaft_frames, write_page  # beside this script
from robustness import Case, twin_kwargs  # beside this script


def true_init(psm: PSM, truth: dict, n: int) -> PnPInit:
    """The first ``n`` true poses and joint angles of one arm (``ground_truth.json``) as an initialisation."""
    q = np.asarray(truth["frames"]["joints"], np.float64)[:n]
    jaw = np.asarray(truth["frames"]["jaw"], np.float64)[:n]
    T = true_shaft_frames(truth, psm, n)
    alpha, theta_l, theta_r = paper_joints(q, jaw)
    k = len(q)
    return PnPInit(T, alpha, theta_l, theta_r, np.ones(k, bool), np.zeros(k), np.full(k, 7), np.full(k, 7),
                   np.zeros(k, bool), np.tile(np.arange(7), (k, 1)))


def world_rows(root: Path, case: Case, psm: PSM) -> list[dict]:
    """Per arm: the scale the exact points and the dots measure under the true poses, and their points."""
    rec = load_recording(root, 0, size=(640, 512), undistort=True)
    truth = json.loads((root / "000000" / "ground_truth.json").read_text())["arms"]
    rows = []
    for arm in rec.arms:
        init = true_init(psm, truth[arm], case.frames)
        off = ARM_ID_OFFSETS[arm]
        n = len(init.ok)
        kp_l, kp_r = rec.kp_left[:n, off:off + 7], rec.kp_right[:n, off:off + 7]
        tri, posed = RightLabels(kp_r, rec.camera).triangulated(kp_l), compared_points(psm, init)
        exact = depth_scale(posed[:, :N_EXACT], tri[:, :N_EXACT])
        dots = depth_scale(posed[:, N_EXACT:], tri[:, N_EXACT:])
        rows.append({"world": case.name, "arm": arm, "exact": exact.scale if exact.applied else None,
                     "exact_points": exact.n_points, "dots": dots.scale if dots.applied else None,
                     "dots_points": dots.n_points})
    return rows


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{(v - 1) * 100:+.2f} %"


def summary(rows: list[dict]) -> str:
    """The dots against the exact points, and the dots against 1, over the arm-worlds that measure them."""
    both = [r for r in rows if r["exact"] is not None and r["dots"] is not None]
    dots = np.array([r["dots"] for r in rows if r["dots"] is not None])
    if not len(dots):
        return "The dots measure no scale on these worlds."
    out = []
    if both:
        diff = np.array([r["dots"] - r["exact"] for r in both]) * 100
        out.append(f"Over the {len(both)} arm-worlds where both measure one, dots minus exact is {diff.mean():+.2f} % "
                   f"on average (standard deviation {diff.std():.2f} %, largest {np.abs(diff).max():.2f} %).")
    out.append(f"The dots alone are {np.abs(dots - 1).mean() * 100:.2f} % from 1 on average over the {len(dots)} "
               f"arm-worlds where they measure one (largest {np.abs(dots - 1).max() * 100:.2f} %).")
    return " ".join(out)


def page(rows: list[dict], args, wall: float) -> list[str]:
    lines = [
        "# The dots in place of the jaw's points: the stereo depth scale under the true poses", "",
        *run_lines("depth_points.py", args.argv, wall),
        (f"- Twins: {args.size[0]}x{args.size[1]} at {args.fps:g} fps, the calibration video (first "
         f"{', '.join(map(str, args.frames))} frames) with labels in both views, as `robustness.py` writes it"),
        ("- Per arm, the depth scale of the true poses (drawn with the model's dimensions) against the labels "
         "triangulated from both views, from the jaw pivot and the tips' midpoint (exact) and from the dots "
         "alone (`surgcalib.calib.stereo_init`), as its offset from 1; a scale needs 10 points."), "",
        summary(rows), "",
        "| world | arm | exact | points | dots | points |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['world']} | {r['arm']} | {_pct(r['exact'])} | {r['exact_points']} | {_pct(r['dots'])} | "
              f"{r['dots_points']} |" for r in rows]
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", required=True, help="e.g. 11-18 or 1,4,7")
    ap.add_argument("--axes", default="all", help=f"variation axes of {', '.join(AXES)}, or all")
    ap.add_argument("--levels", default="realistic")
    ap.add_argument("--frames", default="60", help="calibration video lengths")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--size", default="640x512", help="WxH of the twin's images")
    ap.add_argument("--work", type=Path, required=True, help="where the twins are written (and read when there)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "depth_points" / "page.md")
    args = ap.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    split = lambda s: [v.strip() for v in s.split(",") if v.strip()]  # noqa: E731
    args.frames, args.size = [int(v) for v in split(args.frames)], tuple(int(v) for v in args.size.split("x"))
    axes, levels = split(args.axes), split(args.levels)
    bad = [a for a in axes if a not in AXES + ("all",)] + [lv for lv in levels if lv not in VARY_LEVELS]
    if bad:
        ap.error(f"unknown axes or levels {bad}")
    seeds = parse_videos(args.seeds)
    cases = [Case(s, a, lv, f) for f in args.frames for s in seeds for a in axes for lv in levels]
    psm, rows, t0 = PSM.classic_lnd(), [], time.perf_counter()
    for case in tqdm(cases, desc="worlds", unit="world"):
        root = args.work / "twins" / case.name
        ensure_twin(root, [0], frames=case.frames, images=True, **twin_kwargs(case, args))
        rows += world_rows(root, case, psm)
    write_page(args.out, page(rows, args, time.perf_counter() - t0), rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
