"""``surgcalib check`` benchmark (issue 30): does it flag a calibration perturbed by 2 deg or 3 mm on a new
video of the same rig, and pass the correct one? Writes a markdown page (``--out``) and a JSON beside it.

    nice python benchmarks/check.py --seeds 21-24 --work /tmp/check_bench \\
        --out benchmarks/results/check/realistic_200f.md

Per seed: a twin of the world drawn at ``--vary`` (video 0, ``--frames`` frames, rendered when a method
needs images; videos 1-2 the new recordings, labels and kinematics only); each video's lag file written from the truth
(``--lag truth``, the default: the check's own behaviour) or estimated as a user would (``--lag estimate``:
``surgcalib lag --write``: the best guess, confident or not). Video 0 is calibrated with each method (labels,
true masks), which records its own band in ``calibration.json``. Each calibration, as made and perturbed,
is then checked on videos 1 and 2 with their labels. Perturbations of ``T_cam_base`` (``--draws`` random
axes each, drawn from the seed):

- ``rot2_cam``: 2 deg about an axis through the camera centre (the endoscope turned in its holder);
- ``rot2_rcm``: 2 deg about an axis through the arm's remote centre of motion (the set-up joints moved);
- ``rot2_centroid``: 2 deg about an axis through the workspace centroid (the smallest effect a 2 deg
  error can have on the tips);
- ``trans3``: 3 mm along a random direction; ``trans3_lateral`` / ``trans3_ray``: 3 mm perpendicular to /
  along the viewing ray through the workspace centroid.

Beside each check's verdict the page gives the mean 3D displacement of the tips that the perturbation
causes on the new video (what a user would get wrong). ``--work`` is resumable: a twin or calibration on
disk is read, not recomputed.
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
from _twin import commit, ensure_twin, write_page  # beside this script
from machine import machine  # beside this script
from robustness import set_lag  # beside this script
from scipy.spatial.transform import Rotation

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.reprojection import calibration_band
from surgcalib.calib.run import run_calibration
from surgcalib.data.calibration_file import (
    ArmCalibration,
    Calibration,
    read_calibration,
    write_calibration,
)
from surgcalib.data.recording import load_recording
from surgcalib.dataclass_io import merge
from surgcalib.eval.evaluate import parse_videos
from surgcalib.eval.ground_truth import load_truth
from surgcalib.eval.oracle import fit_oracle
from surgcalib.kinematics.tips import predict_tips

NEW_VIDEOS = (1, 2)
PERTURBATIONS = ("rot2_cam", "rot2_rcm", "rot2_centroid", "trans3", "trans3_lateral", "trans3_ray")
FAST = '{"phase1":{"epochs":2,"steps":8},"phase2":{"max_iters":12,"patience":4}}'


def write_oracle(root: Path, path: Path) -> None:
    """The best rigid ``T_cam_base`` of video 0 (reported onto true end-effector positions) with its band
    measured as ``calibrate`` measures its own (labels, every frame): a calibration that is right."""
    rec = load_recording(root, 0, size=(640, 512), undistort=True)
    truth = load_truth(rec)
    Ts = {}
    for a in rec.arms:
        v = rec.valid[a]
        Ts[a] = fit_oracle(rec.cp[a][v, :3, 3], truth.ee[a][v]).T_cam_base
    cal = Calibration.from_transforms(Ts, method="oracle")
    for a in rec.arms:
        cal.arms[a].extra["reprojection"] = calibration_band(rec, a, Ts[a], np.arange(rec.n_frames))
    cal.extra["data"] = {"root": str(root), "video": 0, "lag": {a: int(rec.lag[a]) for a in rec.arms}}
    write_calibration(path, cal)
    rec.close()


def prepare(seed: int, args, work: Path) -> tuple[Path, dict[str, Calibration], dict]:
    """The seed's twin, lag files and calibrations (module docstring)."""
    root = work / f"s{seed}" / "data"
    common = {"size": (640, 512), "seed": seed, "noise": "realistic", "fps": args.fps, "progress": False, "vary": args.vary}
    ensure_twin(root, [0], frames=args.frames, images="surgcalib" in args.methods, **common)
    ensure_twin(root, list(NEW_VIDEOS), frames=args.frames, images=False, **common)
    lags = {v: set_lag(root, args.lag, v) for v in (0, *NEW_VIDEOS)}
    cals, wall = {}, {}
    for method in args.methods:
        out = work / f"s{seed}" / method
        if method == "oracle" and not (out / "calibration.json").is_file():
            write_oracle(root, out / "calibration.json")
        elif not (out / "calibration.json").is_file():
            overrides = json.loads(args.config) if method == "surgcalib" else {}
            cfg = CalibConfig(seed=seed).updated(merge(overrides, {"method": method}), "--config")
            t0 = time.perf_counter()
            run_calibration(root, 0, out, config=cfg, plots=False)
            wall[method] = time.perf_counter() - t0
        cals[method] = read_calibration(out / "calibration.json")
    return root, cals, {"lags": lags, "calibration_wall_s": wall}


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def perturbation(kind: str, c: np.ndarray, rcm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``[4, 4]`` the left-multiplied change ``P`` (``T' = P T``, camera frame) of one perturbation, with the
    workspace centroid ``c`` and the arm's RCM ``rcm`` in the camera (m)."""
    P = np.eye(4)
    if kind.startswith("rot2"):
        R = Rotation.from_rotvec(_unit(rng.normal(size=3)) * np.radians(2.0)).as_matrix()
        pivot = {"rot2_cam": np.zeros(3), "rot2_centroid": c, "rot2_rcm": rcm}[kind]
        P[:3, :3] = R
        P[:3, 3] = pivot - R @ pivot
        return P
    ray = _unit(c)
    d = _unit(rng.normal(size=3))
    if kind == "trans3_ray":
        d = ray * rng.choice([-1.0, 1.0])
    elif kind == "trans3_lateral":
        d = _unit(d - (d @ ray) * ray)
    P[:3, 3] = d * 3e-3
    return P


def tip_shift_mm(rec, arm: str, T: np.ndarray, T2: np.ndarray) -> float:
    """Mean 3D displacement (mm) of the predicted tips between ``T`` and ``T2`` on ``rec``'s paired frames."""
    v = rec.valid[arm]
    a = predict_tips(T, rec.cp[arm][v], None if rec.jaw[arm] is None else rec.jaw[arm][v])
    b = predict_tips(T2, rec.cp[arm][v], None if rec.jaw[arm] is None else rec.jaw[arm][v])
    return float(np.linalg.norm(a - b, axis=-1).mean() * 1e3)


def perturbed(cal: Calibration, arm: str, P: np.ndarray) -> Calibration:
    """``cal`` with ``arm``'s ``T_cam_base`` replaced by ``P @ T`` (its band and every other key kept)."""
    arms = dict(cal.arms)
    arms[arm] = ArmCalibration(P @ cal.arms[arm].T_cam_base, dict(cal.arms[arm].extra))
    return Calibration(arms=arms, method=cal.method, camera=cal.camera, extra=dict(cal.extra), path=cal.path)


def run_seed(seed: int, args, work: Path) -> list[dict]:
    """Every check of one seed: rows ``{seed, method, video, arm, case, draw, holds, ...}``."""
    from surgcalib.eval.check import check_loaded, load_check_recording

    root, cals, info = prepare(seed, args, work)
    rng = np.random.default_rng(seed)
    rows = []
    for v in NEW_VIDEOS:
        for method, cal in cals.items():
            rec = load_check_recording(root, v, cal)
            truth = json.loads((rec.folder / "ground_truth.json").read_text())
            for arm in cal.arms:
                if arm not in rec.arms:
                    continue
                T = cal.arms[arm].T_cam_base
                c = T[:3, :3] @ np.nanmean(rec.cp[arm][rec.valid[arm], :3, 3], axis=0) + T[:3, 3]
                rcm = np.asarray(truth["arms"][arm]["T_cam_rcm"])[:3, 3]
                cases = [("as calibrated", 0, np.eye(4))]
                cases += [(k, d, perturbation(k, c, rcm, rng)) for k in PERTURBATIONS for d in range(args.draws)]
                for case, draw, P in cases:
                    t0 = time.perf_counter()
                    res = check_loaded(rec, perturbed(cal, arm, P), arms=[arm])
                    seconds = time.perf_counter() - t0
                    a = res.arms[arm]
                    rows.append({"seed": seed, "method": method, "video": v, "arm": arm, "case": case, "draw": draw,
                                 "holds": a.holds, "level_px": a.level_px, "limit_px": a.limit_px,
                                 "over_level": a.level_px is not None and a.level_px > a.limit_px,
                                 "band_p50_px": a.band["p50_px"], "tip_shift_mm": tip_shift_mm(rec, arm, T, P @ T),
                                 "verdict": a.verdict, "lag": info["lags"][v], "check_s": seconds,
                                 "views": a.views, "bias_z": {k: b["z"] for k, b in a.bias.items()},
                                 "bias_sd": {k: b["shift_sd"] for k, b in a.bias.items()},
                                 "joint_chi2": None if a.joint is None else a.joint["chi2"],
                                 "joint_flagged": bool(a.joint and a.joint["flagged"])})
            rec.close()
    return rows


def _biased(row: dict, comps: tuple[str, ...]) -> bool:
    """Whether one of ``comps`` of the check in ``row`` was beyond its bias limit."""
    from surgcalib.eval.check_bias import BIAS_Z

    return any(abs(row["bias_z"].get(k, 0.0)) > BIAS_Z[k] for k in comps)


def _summary(rows: list[dict], methods: list[str]) -> list[str]:
    head = ("| calibration | case | checks | flagged | level over band p95 | left bias | left bias at the poses | "
            "disparity bias | joint bias | mean level px (band p95) | mean tip shift mm (min) |")
    lines = [head, "|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in methods:
        for case in ("as calibrated", *PERTURBATIONS):
            sel = [r for r in rows if r["method"] == m and r["case"] == case]
            if not sel:
                continue
            flagged = sum(r["holds"] is False for r in sel)
            shift = [r["tip_shift_mm"] for r in sel]
            by = [sum(_biased(r, comps) for r in sel)
                  for comps in (("left_x", "left_y"), ("left_x_pose", "left_y_pose"), ("disparity_x",))]
            lines.append(f"| {m} | {case} | {len(sel)} | {flagged} ({100 * flagged / len(sel):.0f} %) | "
                         f"{sum(r['over_level'] for r in sel)} | {by[0]} | {by[1]} | {by[2]} | "
                         f"{sum(r.get('joint_flagged', False) for r in sel)} | "
                         f"{np.mean([r['level_px'] for r in sel]):.1f} ({np.mean([r['limit_px'] for r in sel]):.1f}) | "
                         f"{np.mean(shift):.2f} ({np.min(shift):.2f}) |")
    return lines


def _per_seed(rows: list[dict], methods: list[str]) -> list[str]:
    """Flagged / checks per seed and case, with the band (median / 95 % px, mean over arms) of each seed."""
    cases = ("as calibrated", *PERTURBATIONS)
    lines = []
    for m in methods:
        lines += [f"{m}, per seed (flagged / checks):", "",
                  "| seed | band p50 / p95 px | " + " | ".join(cases) + " |", "|---" * (len(cases) + 2) + "|"]
        for seed in sorted({r["seed"] for r in rows if r["method"] == m}):
            sel = [r for r in rows if r["method"] == m and r["seed"] == seed]
            cells = [f"{sum(r['holds'] is False for r in sel if r['case'] == c)} / {sum(r['case'] == c for r in sel)}"
                     for c in cases]
            band = f"{np.mean([r['band_p50_px'] for r in sel]):.1f} / {np.mean([r['limit_px'] for r in sel]):.1f}"
            lines.append(f"| {seed} | {band} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="21-24")
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--fps", type=float, default=6.0)
    p.add_argument("--vary", default="realistic")
    p.add_argument("--methods", default="oracle,surgcalib,pnp-kabsch",
                   help="oracle: the true rigid transform of video 0 (a calibration that is right)")
    p.add_argument("--config", default=FAST, help="CalibConfig overrides of the surgcalib calibrations (JSON).")
    p.add_argument("--draws", type=int, default=3, help="random axes/directions per perturbation")
    p.add_argument("--lag", choices=("truth", "estimate"), default="truth",
                   help="every video's lag file: the true lag, or estimated as `surgcalib lag --write` would")
    p.add_argument("--role", choices=("choose", "report"), default="report")
    p.add_argument("--chosen-on", default="11-16", help="seeds the check's limits were chosen on")
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    args.methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    t0 = time.perf_counter()
    rows = [r for s in parse_videos(args.seeds) for r in run_seed(s, args, args.work)]
    cmd = "python benchmarks/check.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    lines = ["# `surgcalib check`: perturbed calibrations on new videos of the same rig (issue 30)", "",
             f"- Command: `{cmd}`",
             (f"- Machine: {machine()}; {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC; commit {commit()}; "
             f"wall time {(time.perf_counter() - t0) / 60:.1f} min (twins and calibrations in --work are read)"),
             (f"- Twin: 640x512 at {args.fps:g} fps, world variation `{args.vary}`, realistic kinematic error; "
             f"calibration on video 0 ({args.frames} frames, labels, true masks), checks on videos "
             f"{', '.join(map(str, NEW_VIDEOS))} ({args.frames} frames each, labels); every video's lag file: "
             f"{'the true lag' if args.lag == 'truth' else 'estimated (`surgcalib lag --write`)'}; surgcalib config overrides `{args.config}`"),
             (f"- Role: {args.role}; the check's limits (`surgcalib.eval.check_bias.BIAS_Z`, `JOINT_ALPHA`) chosen on "
              f"seeds {args.chosen_on}"),
             (f"- Perturbations ({args.draws} random draws each per arm, video and calibration): see the "
             "docstring of `benchmarks/check.py`. flagged = `check` says recalibrate (exit 3); it is flagged when the "
              "level is over the band's 95 % value (or a change point), or a mean signed residual is beyond its "
              "limit (left view x/y; left view x/y minus what the calibration's pose model predicts at the new "
              "poses; disparity), or those at the poses and the disparity are beyond their joint limit (the "
              "columns count each)."), "",
             *_summary(rows, args.methods), "", *_per_seed(rows, args.methods),
             (f"One check (one arm, {args.frames} frames, the recording loaded): "
             f"{np.mean([r['check_s'] for r in rows]) * 1e3:.0f} ms on average."), "",
             "Lag per seed and video (true -> applied by the estimate): " + "; ".join(
                 sorted({f"s{r['seed']} v{r['video']} {r['lag']['true']} -> {r['lag']['applied']}" for r in rows})), "",
             "Per check (seed, calibration, video, arm, case: level px / limit px, verdict):", ""]
    lines += [f"- s{r['seed']} {r['method']} v{r['video']} {r['arm']} {r['case']}#{r['draw']}: "
              f"{r['level_px']:.1f} / {r['limit_px']:.1f} px, tips moved {r['tip_shift_mm']:.2f} mm: {r['verdict']}"
              for r in rows if r["draw"] == 0]
    write_page(args.out, lines, {"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows})
    print("\n".join(_summary(rows, args.methods)))


if __name__ == "__main__":
    main()
