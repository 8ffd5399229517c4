"""End-to-end perception benchmark: calibration from detections vs from labels, on the same twin videos.

On a twin root the perception model never saw (another seed):

1. ``detect`` on the calibration video (every frame, raw size): keypoints YAML + ``masks_left/``.
2. ``calibrate`` that video twice with the same settings: from the recording's labels and true masks,
   and from the detected keypoints and predicted masks (``--keypoints DIR/keypoints_left.yaml --masks
   DIR/masks_left``); the keypoint-only ``pnp-kabsch`` baseline both ways too (seconds). ``detect`` runs on
   the right video too where the twin has one, so the calibration from detections refines in both views
   from the right detections (never the twin's true right masks), and once left-only (``views: left``)
   beside the same from labels.
3. ``evaluate`` them all on the held-out video(s) with the paper's protocol (tool-tip errors, and on
   the twin the error of T_cam_base against the oracle).

Equivalent commands (what this script runs through the same library calls)::

    surgcalib detect DATA --video 0 --model MODEL.pt --out DET   # DET/000000/: both videos where there are two
    surgcalib calibrate DATA --video 0 --frames 0:150:3 --config CFG.json --out OUT/labels
    surgcalib calibrate DATA --video 0 --frames 0:150:3 --config CFG.json --out OUT/detected_both \
        --keypoints DET/000000/keypoints_left.yaml --masks DET   # takes DET's right view beside them
    surgcalib evaluate DATA -c labels=OUT/labels/calibration.json -c detected=OUT/detected_both/calibration.json \
        --videos 1

On a twin with world variation (``surgcalib synth --vary``, whose lag axis shifts the kinematics against
the images), ``--lag estimate`` first writes the calibration video's lag file as
``benchmarks/robustness.py`` does (estimated from the labels, the best guess as `lag --write` writes it) and evaluates with
each held-out video's true lag; the page also gives the lag estimated from the detections.

Usage (writes ``--results`` .md and .json)::

    nice -n 5 python benchmarks/perception_e2e.py --data TWIN --model MODEL.pt --out out/perception_e2e
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _twin import method_metrics, oracle_metrics  # beside this script
from robustness import set_lag, true_lag

from surgcalib.arms import ARM_NUMBERS
from surgcalib.calib.config import CalibConfig
from surgcalib.calib.run import run_calibration
from surgcalib.cli._options import parse_ids as parse_videos
from surgcalib.cli._options import parse_keypoint_ids
from surgcalib.data import load_recording
from surgcalib.data.lag import estimate_lag
from surgcalib.demo import DEMO_CONFIG
from surgcalib.errors import DataError
from surgcalib.eval.evaluate import compare
from surgcalib.eval.report import format_comparison
from surgcalib.io import atomic_write_json, atomic_write_text
from surgcalib.perception.detect import Detector, detect_views, recording_layout
from surgcalib.perception.io import read_mask
from surgcalib.perception.metrics import MaskIoU, keypoint_errors
from surgcalib.perception.model import load_model


def main() -> None:
    args = _parse_args()
    cmd = "python " + " ".join(sys.argv)
    torch.set_num_threads(args.threads)
    out: Path = args.out
    times: dict[str, float] = {}
    load = {"start": os.getloadavg()[0]}

    det, scores = None, None
    kp_file = str(out / "detections" / "keypoints_left.yaml")
    lag = set_lag(args.data, "estimate", args.video) if args.lag == "estimate" else None
    reused = False
    if not args.labels_only:
        det, reused = _detections(args, times)
        scores = _detector_scores(args, out / "detections")
        if lag is not None:
            lag["from detections"] = _detection_lags(args, kp_file)
    cals, notes, failed = _calibrations(args, kp_file, times, reused)
    if args.labels_only:
        print(json.dumps({"notes": notes, "times_s": times}, indent=2))
        return
    t0 = time.perf_counter()
    eval_lag = None if lag is None else {v: true_lag(args.data, v) for v in parse_videos(args.eval_videos)}
    results = compare(args.data, cals, videos=args.eval_videos, out=out / "report", size=args.size,
                      lag=eval_lag, plots=False)
    times["evaluate"] = time.perf_counter() - t0
    load["end"] = os.getloadavg()[0]
    md = _page(args, cmd, det, times, load, format_comparison(results) + "\n\n" + _ratio_table(results),
               failed, notes, lag, scores)
    args.results.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.results, md)
    js = {"command": cmd, "times_s": times, "load": load, "detector_frames_per_s": det["frames_per_s"],
          "null_fraction": det["null_fraction"], "frames_used": notes, "failed": failed, "lag": lag,
          "detector_scores": scores,
          "metrics": {name: ev.metrics for name, ev in results.items()}}
    atomic_write_json(args.results.with_suffix(".json"), js, indent=2, default=str)
    print(md)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="twin root the model never saw")
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--video", type=int, default=0, help="calibration video")
    ap.add_argument("--eval-videos", default="1")
    ap.add_argument("--frames", default="0:150:3", help="calibration frames start:stop:step")
    ap.add_argument("--threshold", type=float, default=0.3)
    ap.add_argument("--ids", default="tips", help="ids the detector writes: tips (as detect), all, or a list like 3-5,10-12")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--size", default="640x512", help="working size WxH (calibration and evaluation)")
    ap.add_argument("--config", default=json.dumps(DEMO_CONFIG),
                    help="JSON nested CalibConfig overrides (both inputs); default the demo's settings")
    ap.add_argument("--seed", type=int, default=None, help="CalibConfig seed (default its own)")
    ap.add_argument("--lag", choices=("none", "estimate"), default="none",
                    help="estimate: write the calibration video's lag file from its labels (applied where "
                         "confident, as benchmarks/robustness.py) and evaluate at each video's true lag")
    ap.add_argument("--out", type=Path, default=Path("out/perception_e2e"))
    ap.add_argument("--results", type=Path, default=Path("benchmarks/results/perception_e2e/calib_from_detections.md"))
    ap.add_argument("--only", default=None,
                    help="comma list of the calibrations to run, by folder: labels, labels_left, detected_both, detected, "
                         "pnp_labels, pnp_detected (default all); one from labels left by an earlier call is "
                         "still shown")
    ap.add_argument("--labels-only", action="store_true",
                    help="only the two calibrations from labels (they do not need the model); a later run reuses them")
    return ap


def _parse_args() -> argparse.Namespace:
    args = _parser().parse_args()
    args.size = tuple(int(v) for v in args.size.lower().split("x"))
    args.config_overrides = json.loads(args.config)
    args.only = None if args.only is None else [v.strip() for v in args.only.split(",") if v.strip()]
    return args


def _detections(args: argparse.Namespace, times: dict[str, float]) -> tuple[dict, bool]:
    """Detect on the calibration video into ``OUT/detections`` unless a call with the same model, data,
    video, ids and threshold left them there; returns the detector's summary and whether it was reused."""
    path = args.out / "detections" / "e2e_detect.json"
    key = {"model": str(args.model), "data": str(args.data), "video": args.video, "ids": args.ids,
           "threshold": args.threshold}
    if path.is_file():
        prev = json.loads(path.read_text())
        if prev["key"] == key:
            times["detect"] = prev["wall_s"]
            return prev["summary"], True
    t0 = time.perf_counter()
    rec = load_recording(args.data, args.video, size=None)
    ids = parse_keypoint_ids(args.ids, recording_layout(rec).tip_ids)
    detector = Detector(load_model(args.model), threads=args.threads)
    det, _ = detect_views(detector, rec, args.out / "detections", threshold=args.threshold,
                          model_path=str(args.model), ids=ids)
    rec.close()
    times["detect"] = time.perf_counter() - t0
    summary = {"frames_per_s": det.frames_per_s, "n_frames": det.n_frames,
               "null_fraction": {str(i): float(v) for i, v in det.null_fraction.items()}}
    atomic_write_json(path, {"key": key, "summary": summary, "wall_s": times["detect"]})
    return summary, False


def _calibrations(args: argparse.Namespace, kp_file: str, times: dict[str, float],
                  detections_reused: bool = False) -> tuple[dict, dict, dict]:
    """``(calibrations, notes, failed)`` by name: the six calibrations (labels or detections, surgcalib or
    pnp-kabsch; surgcalib both ways also left-only), each one's wall time added to ``times``; one from labels is reused where a run with the
    same data, video and frames left it."""
    out: Path = args.out
    det = out / "detections"
    right = (str(det / "keypoints_right.yaml"), det / "masks_right") if (det / "masks_right").is_dir() else None
    runs = {  # name: (method, keypoints, masks, folder, views, the right view's detections or None)
        "surgcalib, labels + true masks": ("surgcalib", "labels", None, "labels", None, None),
        "surgcalib, labels + true masks, left view": ("surgcalib", "labels", None, "labels_left", "left", None),
        "surgcalib, detections + predicted masks": ("surgcalib", kp_file, det / "masks_left", "detected_both",
                                                     None if right else "left", right),
        "surgcalib, detections + predicted masks (left view)": ("surgcalib", kp_file, det / "masks_left", "detected",
                                                                 "left", None),
        "pnp-kabsch, labels": ("pnp-kabsch", "labels", None, "pnp_labels", None, None),
        "pnp-kabsch, detections": ("pnp-kabsch", kp_file, None, "pnp_detected", None, None),
    }
    cals, notes, failed = {}, {}, {}
    for name, (method, kp, masks, sub, views, right_det) in runs.items():
        if args.labels_only and kp != "labels":
            continue
        done = out / sub / "e2e_run.json"
        if args.only is not None and sub not in args.only and not done.is_file():
            continue
        if done.is_file() and (kp == "labels" or detections_reused):  # an earlier call's, with the same settings
            prev = json.loads(done.read_text())
            if (prev["frames"], prev["data"], prev["video"], prev.get("config"), prev.get("views")) == (
                    args.frames, str(args.data), args.video, args.config, views):
                cals[name] = out / sub / "calibration.json"
                notes[name], times[name] = prev["notes"], prev["wall_s"]
                continue
        t0 = time.perf_counter()
        base = CalibConfig() if args.seed is None else CalibConfig(seed=args.seed)
        cfg = base.updated({**args.config_overrides, "method": method, **({"views": views} if views else {})},
                           "--config")
        try:
            kp_right, masks_right = right_det or (None, None)
            res = run_calibration(args.data, args.video, out / sub, keypoints=kp, masks=masks, config=cfg,
                                  size=args.size, frames=args.frames, plots=False, keypoints_right=kp_right,
                                  masks_right=masks_right)
        except DataError as e:  # e.g. pnp-kabsch from the tips alone: EPnP needs more points a frame
            failed[name] = str(e)
            continue
        cals[name] = res.calibration
        notes[name] = {arm: {"frames_used": int(r.used.sum()), "frames": len(r.frames),
                             "inliers": int(r.fit.inliers.sum()), "kabsch_rms_mm": float(r.fit.rms * 1e3),
                             "returned": r.selection.get("returned")}
                       for arm, r in res.result.arms.items()}
        times[name] = time.perf_counter() - t0
        atomic_write_json(done, {"frames": args.frames, "data": str(args.data), "video": args.video,
                                 "config": args.config, "views": views, "notes": notes[name], "wall_s": times[name]})
    return cals, notes, failed


def _detector_scores(args: argparse.Namespace, det_dir: Path) -> dict:
    """The written detections of the calibration video against its labels and true masks, as
    ``benchmarks/perception.py`` scores them: jaw-tip PCK at 3/5/10 raw px (tips matched order-free, a null
    a miss), the fraction detected, their mean error, and the mask IoU per arm pooled over frames."""
    rec = load_recording(args.data, args.video, size=None, lag=0)
    tips = list(recording_layout(rec).tip_ids)
    err = keypoint_errors(rec.read_keypoints(det_dir / "keypoints_left.yaml"), rec.kp_left)[:, [i - 1 for i in tips]]
    err = err[~np.isnan(err)]
    iou = MaskIoU(tuple(ARM_NUMBERS[a] for a in rec.arms))
    for n in range(rec.n_frames):
        gt, pred = rec.mask(n), read_mask(det_dir / "masks_left", n)
        if gt is not None and pred is not None:
            iou.add(pred, gt)
    rec.close()
    ok = err[np.isfinite(err)]
    return {"tips_n": int(err.size), "pck": {t: float((err <= t).mean()) for t in (3.0, 5.0, 10.0)},
            "detected": float(np.isfinite(err).mean()), "mean_px": float(ok.mean()) if ok.size else None,
            "iou": {a: iou.iou()[ARM_NUMBERS[a]] for a in rec.arms}}


def _detection_lags(args: argparse.Namespace, kp_file: str) -> dict:
    """Per arm, the lag estimated from the detected keypoints instead of the labels (what a user without
    labels would apply): ``{arm: {"lag", "confident"}}``, or the error where too few frames have detections."""
    rec = load_recording(args.data, args.video, size=None, lag=0)
    rec = rec.with_keypoints(rec.read_keypoints(kp_file))
    out = {}
    for arm in rec.arms:
        try:
            e = estimate_lag(rec, arm)
            out[arm] = {"lag": int(e.lag), "confident": bool(e.confident)}
        except DataError as exc:
            out[arm] = {"error": str(exc)}
    rec.close()
    return out


def _ratio_table(results: dict) -> str:
    """Per calibration and arm: mean 3D tip error / the rigid-oracle floor, and T_cam_base's error."""
    L = ["| calibration | arm | 3D tip mm (mean) | oracle floor mm | ratio to floor | T err deg / mm |",
         "|---|---|---|---|---|---|"]
    for name, ev in results.items():
        got, floor = method_metrics(ev.metrics), oracle_metrics(ev.metrics)
        for arm, g in got.items():
            tip, fl = g["tip_3d_mm_mean"], floor[arm]["tip_3d_mm_mean"]
            ratio = "–" if tip is None else f"**{tip / fl:.2f}x**"
            tip_s = "–" if tip is None else f"{tip:.2f}"
            L.append(f"| {name} | {arm} | {tip_s} | {fl:.2f} | {ratio} | {g['rot_deg']:.2f} / {g['trans_mm']:.2f} |")
    return "\n".join(L)


def _page(args: argparse.Namespace, cmd: str, det, times: dict[str, float], load: dict[str, float], table: str,
          failed: dict[str, str], notes: dict, lag: dict | None, scores: dict) -> str:
    """The results page in markdown."""
    L = ["# Perception end to end: calibration from detections vs from labels (digital twin)", "",
         (f"- Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; 2-core CPU shared with other jobs "
         f"(load average {load['start']:.1f} at the start, {load['end']:.1f} at the end)"),
         f"- Command: `{cmd}`",
         (f"- Data: `{args.data}` (never seen by the model), calibration on video {args.video} frames "
         f"{args.frames}, evaluation on video(s) {args.eval_videos}"),
         f"- Model: `{args.model}`; detection threshold {args.threshold}; ids written {args.ids}; detector "
         f"{det['frames_per_s']:.2f} frames/s on {det['n_frames']} frames; nulls per id "
         + ", ".join(f"{i}: {v:.2f}" for i, v in det["null_fraction"].items()),
         (f"- Calibration settings: `CalibConfig(seed={args.seed}).updated({args.config} + method)` at working size "
         f"{args.size[0]}x{args.size[1]}, identical for both inputs"),
         "- Lag: " + ("none applied" if lag is None else
                      f"true {lag['true']}, applied from the labels {lag['applied']}, estimated from the detections "
                      f"{lag.get('from detections')}; held-out videos evaluated at their true lags"),
         ("- Detector on the calibration video (raw pixels): jaw tips PCK@3/5/10 px "
          + "/".join(f"{v:.3f}" for v in scores["pck"].values())
          + f", detected {scores['detected']:.3f}, mean error "
          + ("–" if scores["mean_px"] is None else f"{scores['mean_px']:.2f}") + f" px ({scores['tips_n']} tips); "
          f"mask IoU " + ", ".join(f"{a} {v:.3f}" for a, v in scores["iou"].items())),
         "- Wall time: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()), "",
         "## Tool-tip errors on the held-out video(s) (paper protocol)", "", table, ""]
    L += [f"- {name}: no calibration ({why})" for name, why in failed.items()] + ([""] if failed else [])
    L += ["## Frames used per calibration", "",
          "| calibration | arm | frames used | hand-eye inliers | Kabsch rms mm | estimate returned |",
          "|---|---|---|---|---|---|"]
    for name, arms in notes.items():
        for arm, n in arms.items():
            L.append(f"| {name} | {arm} | {n['frames_used']}/{n['frames']} | {n['inliers']} | "
                     f"{n['kabsch_rms_mm']:.2f} | {n.get('returned')} |")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()
