"""Calibration benchmark (issue 7): twin recordings with realistic kinematic error, calibrate on video 0,
evaluate on the other videos, both arms, several seeds: surgcalib vs pnp-kabsch vs the oracle floor,
plus wall time per stage and render counts. Writes ``benchmarks/results/calib/default.md`` (and a JSON beside).

Full protocol: ``python benchmarks/calib.py --seeds 0,1,2 --videos 5 --frames 1000 --stride 5``.
On the shared 2-core machine a reduced run is what fits; the results file records the exact command.

Only video 0 is rendered (images + masks); videos 1.. are evaluation-only twin videos
(``write_twin(..., images=[0])``: the same labels, kinematics and truth as rendered ones, grey frames),
since the protocol reads only labels and kinematics from them (``--render-eval-videos`` renders them).
``--variants '{"name": {CalibConfig overrides}}'`` adds calibrations with other settings (e.g. the
previous initialisation) beside ``--methods``. Per calibration the load average (1 min, before and
after) and the process CPU time are recorded next to the wall time.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from surgcalib.calib.config import CalibConfig
from surgcalib.dataclass_io import merge
from surgcalib.calib.run import run_calibration
from surgcalib.data.recording import load_recording
from surgcalib.eval.evaluate import compare
from surgcalib.eval.ground_truth import load_truth
from surgcalib.eval.oracle import OracleFit, transform_error
from surgcalib.geometry.registration import kabsch_umeyama

from _twin import KEYS, commit, cpu_s, ensure_twin, method_metrics, oracle_metrics, write_page  # beside this script


def own_floor(root: Path, arm: str, frames: np.ndarray, p_base: np.ndarray, oracle: dict) -> dict:
    """T error (vs the oracle of the evaluation videos) of the rigid fit of the **true** jaw-pivot
    positions of the calibration frames onto their reported ones: what a calibration that recovered every
    calibration-frame pose exactly would score, i.e. how far from achievable a row is (the kinematic error
    is not rigid and differs between trajectories, so this is not 0)."""
    truth = load_truth(load_recording(root, 0, size=None, arms=[arm]))
    ok = np.isfinite(p_base).all(axis=1)
    fit = kabsch_umeyama(p_base[ok], truth.ee[arm][frames[ok]])
    orc = OracleFit(np.asarray(oracle["T_cam_base"]), float(oracle["fit_rms_mm"]),
                    np.asarray(oracle["centroid_base_m"]), int(oracle["n_points"]))
    e = transform_error(np.asarray(fit.T, dtype=np.float64), orc)
    return {"rot_deg": e.rotation_deg, "trans_mm": e.translation_mm, "n": int(ok.sum())}


def pivot_errors(root: Path, r) -> dict:
    """Refined jaw pivots of the fit's inlier frames vs the truth (mm): the mean signed error along the
    viewing ray (depth bias; + = too far) and the RMS of the lateral part."""
    truth = load_truth(load_recording(root, 0, size=None, arms=[r.arm]))
    sel = r.fit.inliers & np.isfinite(r.p_cam).all(axis=1)
    p, t = r.p_cam[sel], truth.ee[r.arm][r.frames[sel]]
    ray = t / np.linalg.norm(t, axis=1, keepdims=True)
    d = p - t
    along = (d * ray).sum(axis=1)
    lat = d - along[:, None] * ray
    return {"depth_bias_mm": float(along.mean() * 1e3), "depth_sd_mm": float(along.std() * 1e3),
            "lateral_rms_mm": float(np.sqrt((lat ** 2).sum(axis=1).mean()) * 1e3)}


def run_seed(seed: int, args, work: Path, cfg_over: dict, variants: dict) -> dict:
    tag = ("" if args.render_eval_videos else "_ev") + f"_{args.markers}"
    root = work / f"twin_seed{seed}_{args.frames}f_{args.fps:g}fps{tag}"
    synth_s = ensure_twin(root, list(range(args.videos)), frames=args.frames, size=(640, 512), seed=seed,
                          noise="realistic", fps=args.fps, images=True if args.render_eval_videos else [0],
                          markers=args.markers)
    frames = f"0:{args.frames}:{args.stride}"
    cals, timing, calib_frames = {}, {}, {}
    runs = {m: {"method": m} for m in args.methods.split(",") if m} | variants
    for name, over in runs.items():
        t0, c0, l0 = time.perf_counter(), cpu_s(), os.getloadavg()[0]
        cfg = CalibConfig(seed=seed).updated(merge(cfg_over, over), "--config/--variants")
        res = run_calibration(root, 0, work / f"seed{seed}_{name}", config=cfg, frames=frames, plots=False)
        cal = json.loads(res.calibration.read_text())
        timing[name] = {"wall_s": time.perf_counter() - t0, "cpu_s": cpu_s() - c0,
                        "load_1min": [l0, os.getloadavg()[0]],
                        "arms": {a: {"stages_s": r.timings, "renders": r.renders,
                                     "frames": int(len(r.frames)), "used": int(r.used.sum()),
                                     "inliers": int(r.fit.inliers.sum()),
                                     "insertion_mm": cal["arms"][a].get("init_insertion_correction_mm"),
                                 "init_rounds": cal["arms"][a].get("init_rounds"),
                                 "pivots": pivot_errors(root, r)}
                                 for a, r in res.result.arms.items()},
                        "failed": res.result.failed}
        cals[name] = res.calibration
        calib_frames.setdefault(name, {a: (r.frames, r.p_base) for a, r in res.result.arms.items()})
    evs = compare(root, cals, videos=list(range(1, args.videos)), out=work / f"seed{seed}_report", plots=False,
                  progress=False)
    out = {"timing": timing, "methods": {}, "oracle": {}, "synth_s": synth_s}
    for name, ev in evs.items():
        m = ev.metrics
        out["methods"][name] = method_metrics(m)
        out["oracle"] = oracle_metrics(m)
        out["own_floor"] = {arm: own_floor(root, arm, *calib_frames[name][arm], m["oracle"][arm])
                            for arm in m["T_error"] if arm in calib_frames[name]}
    return out


def table(per_seed: dict[int, dict]) -> list[str]:
    seeds = sorted(per_seed)
    arms = sorted(next(iter(per_seed.values()))["oracle"])
    methods = list(next(iter(per_seed.values()))["methods"])
    lines = ["| arm | method | 2D px mean | 2D px median | 2D mm mean | 3D mm mean | 3D mm median | "
             "3D vs truth mm | R err deg | t err mm (centroid) |", "|---" * 10 + "|"]

    def cell(vals):
        v = np.array([x for x in vals if x is not None], dtype=float)
        return "–" if v.size == 0 else (f"{v.mean():.2f}" if v.size == 1 else f"{v.mean():.2f} ± {v.std():.2f}")

    for arm in arms:
        for name in methods + ["oracle floor"]:
            src = [per_seed[s]["oracle"][arm] if name == "oracle floor" else per_seed[s]["methods"][name].get(arm)
                   for s in seeds]
            src = [x for x in src if x is not None]
            if not src:
                continue
            row = [arm, name] + [cell([x[k] for x in src]) for k in KEYS[:5]] + [cell([x[KEYS[5]] for x in src])]
            row += ["0", "0"] if name == "oracle floor" else [cell([x["rot_deg"] for x in src]),
                                                              cell([x["trans_mm"] for x in src])]
            lines.append("| " + " | ".join(row) + " |")
        own = [per_seed[s]["own_floor"][arm] for s in seeds if arm in per_seed[s].get("own_floor", {})]
        if own:
            lines.append("| " + " | ".join([arm, "own floor (true poses of the calibration frames)"] + ["–"] * 6
                                          + [cell([x["rot_deg"] for x in own]), cell([x["trans_mm"] for x in own])])
                         + " |")
    return lines


def per_seed_table(per_seed: dict[int, dict]) -> list[str]:
    """T error per arm-seed beside that calibration's own floor, and the depth bias of its refined pivots."""
    lines = ["| seed | arm | method | R err deg | t err mm | own floor R deg / t mm | pivot depth bias mm "
             "(sd) | pivot lateral RMS mm |", "|---" * 8 + "|"]
    for s, r in sorted(per_seed.items()):
        for arm in sorted(r["oracle"]):
            own = r.get("own_floor", {}).get(arm)
            fl = "–" if own is None else f"{own['rot_deg']:.2f} / {own['trans_mm']:.2f}"
            for name, m in r["methods"].items():
                if arm not in m:
                    continue
                pv = r["timing"][name]["arms"].get(arm, {}).get("pivots")
                pvs = ("–", "–") if pv is None else (f"{pv['depth_bias_mm']:+.2f} ({pv['depth_sd_mm']:.2f})",
                                                     f"{pv['lateral_rms_mm']:.2f}")
                lines.append(f"| {s} | {arm} | {name} | {m[arm]['rot_deg']:.2f} | {m[arm]['trans_mm']:.2f} | {fl} | "
                             f"{pvs[0]} | {pvs[1]} |")
    return lines


def timing_table(per_seed: dict[int, dict]) -> list[str]:
    lines = ["| seed | method | arm | frames (used / inliers) | renders | stage seconds | insertion corr. mm "
             "(init rounds) | calibration wall / CPU s, load (1 min) before-after |", "|---" * 8 + "|"]
    for s, r in sorted(per_seed.items()):
        for method, t in r["timing"].items():
            run = (f"{t['wall_s']:.0f} / {t.get('cpu_s', float('nan')):.0f}, "
                   f"{t.get('load_1min', [float('nan')] * 2)[0]:.1f}-{t.get('load_1min', [float('nan')] * 2)[1]:.1f}")
            for arm, a in t["arms"].items():
                st = ", ".join(f"{k} {v:.0f}" for k, v in a["stages_s"].items() if v >= 0.5) or "< 1 s"
                ins, nr = a.get("insertion_mm"), a.get("init_rounds")
                ins_s = ("-" if ins is None else f"{ins:+.1f}") + ("" if nr is None else f" ({nr})")
                lines.append(f"| {s} | {method} | {arm} | {a['frames']} ({a['used']} / {a['inliers']}) | "
                             f"{a['renders']} | {st} | {ins_s} | {run} |")
            for arm, why in t["failed"].items():
                lines.append(f"| {s} | {method} | {arm} | failed: {why} | | | | |")
        if r.get("synth_s"):
            lines.append(f"| {s} | (twin writing) | | | | {r['synth_s']:.0f} | | |")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--videos", type=int, default=5)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--stride", type=int, default=5)
    ap.add_argument("--fps", type=float, default=30.0, help="twin frame rate (motion is defined in seconds)")
    ap.add_argument("--markers", default="uv", choices=("uv", "visible"),
                    help="twin keypoint markers: none in the images (SurgPose's UV paint), or visible dots")
    ap.add_argument("--methods", default="surgcalib,pnp-kabsch")
    ap.add_argument("--config", default="{}", help="JSON CalibConfig overrides (every calibration)")
    ap.add_argument("--variants", default="{}", help="JSON {name: CalibConfig overrides}: extra calibrations")
    ap.add_argument("--render-eval-videos", action="store_true",
                    help="render videos 1.. too (default: evaluation-only twin videos, no images)")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temp dir)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "calib" / "default.md")
    args = ap.parse_args()
    cfg_over = json.loads(args.config)
    variants = json.loads(args.variants)
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_calib_"))
    per_seed = {}
    tag = commit()
    t0 = time.perf_counter()
    for s in (int(v) for v in args.seeds.split(",")):
        per_seed[s] = run_seed(s, args, work, cfg_over, variants)
    wall = time.perf_counter() - t0
    cmd = "python benchmarks/calib.py " + " ".join(sys.argv[1:])
    text = ["# Calibration benchmark (issue 7)", "",
            f"- Command: `{cmd}`", f"- Machine: 2-core CPU, no GPU (shared with other jobs: wall times are "
            f"upper bounds); started {dt.datetime.now(dt.timezone.utc) - dt.timedelta(seconds=wall):%Y-%m-%d %H:%M} UTC; "
            f"commit {tag}",
            f"- Twin: {args.videos} videos x {args.frames} frames at 640x512, realistic kinematic error, "
            f"{args.markers} keypoint markers; "
            f"calibrate on video 0 (every {args.stride}th frame), evaluate on videos 1-{args.videos - 1}; "
            f"seeds {args.seeds}; config overrides {cfg_over or 'none'}; variants {variants or 'none'}",
            "- Keypoints: the twin's labels of video 0; masks: the twin's masks_left. Evaluation videos: "
            + ("rendered" if args.render_eval_videos else "evaluation-only (labels, kinematics, truth; no images)"),
            f"- Total wall time {wall / 60:.1f} min, CPU {cpu_s() / 60:.1f} min; load (1/5/15 min) at the end "
            f"{' / '.join(f'{v:.1f}' for v in os.getloadavg())}; {os.cpu_count()} cores", "",
            "## Accuracy (mean ± std over seeds; evaluation videos pooled per seed)", ""] + table(per_seed)
    text += ["", "## Per arm-seed: T error, its own floor, the refined pivots vs the truth", "",
             "Own floor: the T error of the rigid fit of the twin's *true* jaw-pivot positions of the calibration "
             "frames onto the reported ones (vs the oracle of the evaluation videos). Pivots: the fit's inlier "
             "frames, error along the viewing ray (mean, + = too far; sd) and the RMS of the lateral part.", ""]
    text += per_seed_table(per_seed)
    text += ["", "## Time per stage", ""] + timing_table(per_seed)
    write_page(args.out, text, per_seed)
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
