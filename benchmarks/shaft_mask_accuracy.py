"""How well the mask gives the shaft's image direction: the slices' midpoint line against the band's principal axis.

For each twin given (``robustness.py``'s ``WORK/twins/<case>``) and each arm, on every ``--step``-th frame of
video 0: the true shaft's image direction (the twin's true joints and ``T_cam_rcm``), the direction that
:func:`surgcalib.calib.shaft_mask.mask_shaft_direction` finds in the arm's mask when started ``--start-deg``
off it (at the true pivot), and the principal axis of the same pixels (farther than the wrist radius from
the pivot), the plain estimate that an image border or another arm cutting the band tilts. Errors in
degrees; frames where the mask shows no band of shaft count as such.

Usage: ``python benchmarks/shaft_mask_accuracy.py TWIN [TWIN ...] --out PAGE.md``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from surgcalib.calib.shaft_mask import SHAFT_RADIUS_M, WRIST_RADIUS_M, _model_direction, mask_shaft_direction
from surgcalib.data import load_recording
from surgcalib.eval.ground_truth import GROUND_TRUTH_NAME, load_truth
from surgcalib.io import read_json
from surgcalib.kinematics import PSM

from _twin import run_lines, true_shaft_frames, write_page  # beside this script


def _angle_deg(d: np.ndarray, ref: np.ndarray) -> float:
    """Unsigned angle between two image lines (their directions taken either way)."""
    return float(np.degrees(np.arccos(np.clip(abs(d @ ref), 0.0, 1.0))))


def principal_axis(mask: np.ndarray, pivot_px: np.ndarray, wrist_px: float) -> np.ndarray | None:
    """The principal axis of the mask's pixels farther than ``wrist_px`` from the pivot (None: too few)."""
    v, u = np.nonzero(mask)
    pts = np.stack([u, v], axis=1).astype(np.float64)
    pts = pts[np.linalg.norm(pts - pivot_px, axis=1) > wrist_px]
    if len(pts) < 50:
        return None
    return np.linalg.eigh(np.cov((pts - pts.mean(0)).T))[1][:, 1]


def twin_rows(twin: Path, step: int, start_deg: float) -> list[dict]:
    """One row per arm of ``twin``: the errors of both estimates over its frames (module docstring)."""
    rec = load_recording(twin, 0, size=(640, 512), undistort=True)
    truth = load_truth(rec)
    gt = read_json(twin / "000000" / GROUND_TRUTH_NAME, "ground truth")
    K = np.asarray(rec.camera.K_left, np.float64)
    c, s = np.cos(np.radians(start_deg)), np.sin(np.radians(start_deg))
    turn = np.array([[c, -s], [s, c]])
    rows = []
    for arm in rec.arms:
        T_true = true_shaft_frames(gt["arms"][arm], PSM.classic_lnd())
        lines, axes = [], []
        for f in range(0, rec.n_frames, step):
            p = truth.ee[arm][f]
            pivot_px, px_per_m = (K @ p)[:2] / p[2], K[0, 0] / p[2]
            mask = rec.mask(f) == int(arm[3:])
            true = _model_direction(T_true[f], K)
            d = mask_shaft_direction(mask, pivot_px, turn @ true, WRIST_RADIUS_M * px_per_m,
                                     2 * SHAFT_RADIUS_M * px_per_m)
            lines.append(np.nan if d is None else _angle_deg(d, true))
            a = principal_axis(mask, pivot_px, WRIST_RADIUS_M * px_per_m)
            axes.append(np.nan if a is None else _angle_deg(a, true))
        lines, axes = np.array(lines), np.array(axes)
        found = np.isfinite(lines)
        rows.append({"twin": twin.name, "arm": arm, "frames": len(lines), "found": int(found.sum()),
                     "line_median": float(np.median(lines[found])) if found.any() else None,
                     "line_max": float(lines[found].max()) if found.any() else None,
                     "line_under_0.5": int((lines[found] < 0.5).sum()),
                     "axis_median": float(np.nanmedian(axes)), "axis_max": float(np.nanmax(axes)),
                     "axis_on_found_max": float(np.nanmax(axes[found])) if found.any() else None})
    rec.close()
    return rows


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("twins", type=Path, nargs="+", help="WORK/twins/<case> folders of robustness.py runs")
    ap.add_argument("--step", type=int, default=3, help="every this many frames of video 0")
    ap.add_argument("--start-deg", type=float, default=20.0, help="the start's angle from the true direction")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "shaft_mask" / "page.md")
    args = ap.parse_args(argv)
    argv = list(sys.argv[1:] if argv is None else argv)
    t0 = time.perf_counter()
    rows = [r for twin in args.twins for r in twin_rows(twin, args.step, args.start_deg)]
    lines = ["# The shaft's image direction from the mask: the slices' midpoint line against the principal axis", "",
             *run_lines("shaft_mask_accuracy.py", argv, time.perf_counter() - t0),
             (f"- Errors (deg) against the true shaft's image direction; the line started {args.start_deg:g}° off it. "
              "`found`: frames whose mask shows a band of shaft (the line is taken there, else the pose is kept); "
              "the principal axis on every frame with enough pixels, and its largest error on the found ones."), "",
             ("| twin | arm | frames | found | line median | line max | line < 0.5° | axis median | axis max | "
              "axis max (found) |"), "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['twin']} | {r['arm']} | {r['frames']} | {r['found']} | {_fmt(r['line_median'])} | "
              f"{_fmt(r['line_max'])} | {r['line_under_0.5']} | {_fmt(r['axis_median'])} | {_fmt(r['axis_max'])} | "
              f"{_fmt(r['axis_on_found_max'])} |" for r in rows]
    write_page(args.out, lines, rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
