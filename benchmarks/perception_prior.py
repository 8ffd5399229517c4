"""Two-pass detection: detect, calibrate from the detections, detect again with that calibration.

Per video of a twin root the model never saw, with the video's own data only (no labels, no truth):

1. ``detect`` every frame (pass 1, the plain detector, writing the tips as ``detect`` does by default);
2. ``calibrate`` from those keypoints and masks (frames ``--frames``, the demo's settings);
3. ``detect --from`` pass 1 with that calibration (pass 2, without the network): each arm's tips are
   chosen from the refiner's peaks that pass 1 kept, with the tips the calibration and the kinematics
   predict (``surgcalib.perception.prior``);
4. score both passes against the labels: tips PCK at 3/5/10 px (matched order-free, a null counts as a
   miss), and the predicted tips alone (``kinematic_tips``) for reference.

With ``--move-mm D`` / ``--turn-deg A``, every first calibration is moved before pass 2, in the camera
frame: ``D`` mm along the camera's x axis (sideways in the image) and ``A`` degrees about its y axis (a
turn about the camera centre), to see how wrong a calibration the prior stands. With ``--calibrate-again``, step 2 is repeated from the pass-2 detections and both calibrations are
evaluated on ``--eval-videos`` (tool-tip errors, paper protocol); that only makes sense on a root whose
videos are one session (same hand-eye). Equivalent commands::

    surgcalib detect DATA --video V --model MODEL.pt --out OUT/V/pass1
    surgcalib calibrate DATA --video V --frames 0:150:3 --config DEMO.json --out OUT/V/cal1 \\
        --keypoints OUT/V/pass1/keypoints_left.yaml --masks OUT/V/pass1/masks_left
    surgcalib detect DATA --video V --from OUT/V/pass1 --out OUT/V/pass2_sigmaS_relR_gateG_mergeM \\
        --prior-sigma S --prior-sigma-rel R --calibration OUT/V/cal1/calibration.json

Finished steps are kept and skipped on a rerun with the same ``--out`` (a pass 2 per prior setting, a
fraction of a second each). Usage (writes ``--results`` .md and .json)::

    nice python benchmarks/perception_prior.py --data TWIN --videos 0-1 --model MODEL.pt --out out/prior
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from machine import machine  # benchmarks/machine.py, beside this script

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.run import run_calibration
from surgcalib.cli._options import parse_ids as parse_videos
from surgcalib.data import Calibration, load_recording, read_calibration
from surgcalib.demo import DEMO_CONFIG
from surgcalib.eval.evaluate import compare
from surgcalib.eval.report import format_comparison
from surgcalib.geometry.se3 import make_T
from surgcalib.io import atomic_write_json, atomic_write_text
from surgcalib.perception.detect import Detector, detect_recording, recording_layout, redetect_recording
from surgcalib.perception.io import read_keypoints_yaml
from surgcalib.perception.layout import ARMS, TIP_IDS
from surgcalib.perception.metrics import keypoint_errors
from surgcalib.perception.model import load_model
from surgcalib.perception.prior import PriorConfig, kinematic_tips

TIPS = np.array(TIP_IDS).ravel() - 1
THRESHOLDS = (3.0, 5.0, 10.0)


def tip_errors_px(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """The labelled tips' errors (px, +inf for a null detection), matched order-free."""
    e = keypoint_errors(pred, gt)[:, TIPS].ravel()
    return e[~np.isnan(e)]


def pck(e: np.ndarray) -> dict[str, float]:
    return {f"@{t:g}": float((e <= t).mean()) for t in THRESHOLDS} | {"n": int(e.size)}


def detect_once(detector: Detector, data: Path, video: int, out: Path, model: Path) -> Path:
    """Detect as ``surgcalib detect`` does by default (the tips), or reuse a finished detection in
    ``out``, and return its keypoint file."""
    if not (out / "detect.json").is_file():
        rec = load_recording(data, video, size=None)
        detect_recording(detector, rec, out, model_path=str(model), ids=recording_layout(rec).tip_ids)
        rec.close()
    return out / "keypoints_left.yaml"


def redetect_once(data: Path, video: int, pass1: Path, out: Path, calibration, prior: PriorConfig) -> Path:
    """Pass 2 from pass 1's detections (``surgcalib detect --from``), or reuse it in ``out``."""
    if not (out / "detect.json").is_file():
        rec = load_recording(data, video, size=None)
        redetect_recording(rec, pass1, out, calibration=calibration, prior=prior, ids=recording_layout(rec).tip_ids)
        rec.close()
    return out / "keypoints_left.yaml"


def moved(calibration: Calibration, move_mm: float, turn_deg: float) -> Calibration:
    """``calibration`` with every arm's ``T_cam_base`` moved in the camera frame (module docstring)."""
    a = np.radians(turn_deg)
    delta = make_T(np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]),
                   np.array([move_mm / 1000, 0.0, 0.0]))
    return Calibration.from_transforms({arm: delta @ c.T_cam_base for arm, c in calibration.arms.items()},
                                       method="moved")


def calibrate_once(data: Path, video: int, det_dir: Path, out: Path, frames: str) -> Path:
    """Calibrate from a detection folder (or reuse a finished calibration in ``out``)."""
    path = out / "calibration.json"
    if not path.is_file():
        run_calibration(data, video, out, keypoints=str(det_dir / "keypoints_left.yaml"), masks=det_dir / "masks_left",
                        config=CalibConfig(method="surgcalib", **DEMO_CONFIG), frames=frames, plots=False)
    return path


def main() -> None:
    args = _parser().parse_args()
    cmd = "python " + " ".join(sys.argv)
    torch.set_num_threads(args.threads)
    t_start, load0 = time.perf_counter(), os.getloadavg()[0]
    trust = PriorConfig(args.sigma, args.sigma_rel, not args.no_place, args.gate, args.merge)
    detector = Detector(load_model(args.model), threads=args.threads)
    move = bool(args.move_mm or args.turn_deg)
    tag = (f"sigma{trust.sigma:g}_rel{trust.sigma_rel:g}_gate{trust.gate:g}_merge{trust.merge:g}"
           + ("" if trust.place else "_noplace") + (f"_moved{args.move_mm:g}mm{args.turn_deg:g}deg"
                                                    if move else ""))
    rows, errs = {}, {"pass 1": [], "pass 2": [], "predicted tips alone": []}
    cals = {}
    for v in parse_videos(args.videos):
        per, cal1, pass2 = _video_errors(args, detector, v, trust, tag, move)
        rows[v] = {k: pck(e) for k, e in per.items()}
        for k, e in per.items():
            errs[k].append(e)
        if args.calibrate_again:
            cals[f"video {v}, from pass 1"] = cal1
            cals[f"video {v}, from pass 2"] = calibrate_once(args.data, v, pass2, pass2.with_name(f"cal2_{tag}"),
                                                             args.frames)
        print(f"video {v}: " + "; ".join(f"{k} PCK@5 {r['@5']:.3f}" for k, r in rows[v].items()), flush=True)
    total = {k: pck(np.concatenate(e)) for k, e in errs.items()}
    wall = time.perf_counter() - t_start
    L = _page(args, cmd, trust, move, rows, total, load0, wall)
    if cals:
        results = compare(args.data, cals, videos=args.eval_videos, out=args.out / "report", plots=False)
        L += ["", f"## Calibrations from each pass, evaluated on video(s) {args.eval_videos}", "",
              format_comparison(results)]
    atomic_write_text(args.results, "\n".join(L) + "\n")
    atomic_write_json(args.results.with_suffix(".json"),
                      {"command": cmd, "machine": machine(), "prior": dataclasses.asdict(trust), "arms": list(ARMS),
                       "per_video": {str(k): r for k, r in rows.items()}, "all": total, "wall_s": wall})
    print("\n".join(L))


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="twin root the model never saw")
    ap.add_argument("--videos", default="0-1")
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--frames", default="0:150:3", help="calibration frames start:stop:step")
    ap.add_argument("--sigma", type=float, default=PriorConfig.sigma, help="the prior's midpoint error (px)")
    ap.add_argument("--sigma-rel", type=float, default=PriorConfig.sigma_rel, help="its tip-to-tip vector error (px)")
    ap.add_argument("--gate", type=float, default=PriorConfig.gate, help="use the prior only within this of a tip (px)")
    ap.add_argument("--merge", type=float, default=PriorConfig.merge,
                    help="split one peak chosen for both tips predicted within this (px); 0: never")
    ap.add_argument("--no-place", action="store_true", help="never place a tip from the kinematics")
    ap.add_argument("--move-mm", type=float, default=0.0, help="move the first calibrations by this (mm)")
    ap.add_argument("--turn-deg", type=float, default=0.0, help="turn the first calibrations by this (degrees)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--calibrate-again", action="store_true", help="also calibrate from pass 2 and evaluate both")
    ap.add_argument("--eval-videos", default="1")
    ap.add_argument("--out", type=Path, default=Path("out/perception_prior"))
    ap.add_argument("--results", type=Path, default=Path("out/perception_prior/perception_prior.md"))
    return ap


def _video_errors(args: argparse.Namespace, detector: Detector, v: int, trust: PriorConfig, tag: str,
                  move: bool) -> tuple[dict[str, np.ndarray], Path, Path]:
    """``(tip errors by pass, pass 1's calibration, pass 2's folder)`` of video ``v``: pass 1, its
    calibration (moved where asked), pass 2 with that calibration's prior, and the prior's tips alone."""
    base = args.out / f"{v:06d}"
    kp1 = detect_once(detector, args.data, v, base / "pass1", args.model)
    cal1 = calibrate_once(args.data, v, base / "pass1", base / "cal1", args.frames)
    calibration = read_calibration(cal1)
    if move:
        calibration = moved(calibration, args.move_mm, args.turn_deg)
    pass2 = base / f"pass2_{tag}"
    kp2 = redetect_once(args.data, v, base / "pass1", pass2, calibration, trust)
    rec = load_recording(args.data, v, size=None)
    gt = rec.kp_left
    pred_prior = np.full_like(gt, np.nan)
    prior = kinematic_tips(rec, {a: c.T_cam_base for a, c in calibration.arms.items()})
    for a, ids in enumerate(TIP_IDS):
        pred_prior[:, np.array(ids) - 1] = prior[:, a]
    rec.close()
    per = {"pass 1": tip_errors_px(read_keypoints_yaml(kp1, len(gt)), gt),
           "pass 2": tip_errors_px(read_keypoints_yaml(kp2, len(gt)), gt),
           "predicted tips alone": tip_errors_px(pred_prior, gt)}
    return per, cal1, pass2


def _page(args: argparse.Namespace, cmd: str, trust: PriorConfig, move: bool, rows: dict, total: dict, load0: float,
          wall: float) -> list[str]:
    """The results page's lines: the settings and the PCK table per video and over all."""
    L = ["# Two-pass detection: the tips with a calibration's kinematic prior (digital twin)", "",
         f"- Command: `{cmd}`",
         f"- Machine: {machine()}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; load average "
         f"{load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end; {wall / 60:.1f} min",
         f"- Model: `{args.model}`; prior {trust}; calibration per video from its own pass-1 "
         f"detections, frames {args.frames}, `CalibConfig(**DEMO_CONFIG)` = {DEMO_CONFIG}"
         + (f"; moved {args.move_mm:g} mm and turned {args.turn_deg:g} degrees before pass 2"
            if move else ""), "",
         "| video | tips | pass 1 PCK@3 / @5 / @10 | pass 2 (with the prior) PCK@3 / @5 / @10 "
         "| predicted tips alone PCK@3 / @5 / @10 |", "|---|---|---|---|---|"]

    def cells(r):
        return " / ".join(f"{r[f'@{t:g}']:.3f}" for t in THRESHOLDS)

    for v, r in list(rows.items()) + [("all", total)]:
        L.append(f"| {v} | {r['pass 1']['n']} | {cells(r['pass 1'])} | {cells(r['pass 2'])} | "
                 f"{cells(r['predicted tips alone'])} |")
    return L


if __name__ == "__main__":
    main()
