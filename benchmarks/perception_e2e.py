"""End-to-end perception benchmark: calibration from detections vs from labels, on the same twin videos.

On a twin root the perception model never saw (another seed):

1. ``detect`` on the calibration video (every frame, raw size): keypoints YAML + ``masks_left/``.
2. ``calibrate`` that video twice with the same settings: from the recording's labels and true masks,
   and from the detected keypoints and predicted masks (``--keypoints DIR/keypoints_left.yaml --masks
   DIR/masks_left``); the keypoint-only ``pnp-kabsch`` baseline both ways too (seconds).
3. ``evaluate`` all four on the held-out video(s) with the paper's protocol (tool-tip errors, and on
   the twin the error of T_cam_base against the oracle).

Equivalent commands (what this script runs through the same library calls)::

    surgcalib detect DATA --video 0 --model MODEL.pt --out OUT/detections
    surgcalib calibrate DATA --video 0 --frames 0:150:3 --config CFG.json --out OUT/labels
    surgcalib calibrate DATA --video 0 --frames 0:150:3 --config CFG.json --out OUT/detected \\
        --keypoints OUT/detections/keypoints_left.yaml --masks OUT/detections/masks_left
    surgcalib evaluate DATA -c labels=OUT/labels/calibration.json -c detected=OUT/detected/calibration.json \\
        --videos 1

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

import torch

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.run import run_calibration
from surgcalib.cli._options import parse_keypoint_ids
from surgcalib.data import load_recording
from surgcalib.demo import DEMO_CONFIG
from surgcalib.errors import DataError
from surgcalib.eval.evaluate import compare
from surgcalib.eval.report import format_comparison
from surgcalib.io import atomic_write_json, atomic_write_text
from surgcalib.perception.detect import Detector, detect_recording
from surgcalib.perception.model import load_model


def main() -> None:
    args = _parser().parse_args()
    cmd = "python " + " ".join(sys.argv)
    torch.set_num_threads(args.threads)
    out: Path = args.out
    times: dict[str, float] = {}
    load = {"start": os.getloadavg()[0]}

    det = None
    ids = parse_keypoint_ids(args.ids)
    kp_file = str(out / "detections" / "keypoints_left.yaml")
    if not args.labels_only:
        t0 = time.perf_counter()
        rec = load_recording(args.data, args.video, size=None)
        det = detect_recording(Detector(load_model(args.model), threads=args.threads), rec, out / "detections",
                               threshold=args.threshold, model_path=str(args.model), ids=ids)
        rec.close()
        times["detect"] = time.perf_counter() - t0
    cals, notes, failed = _calibrations(args, kp_file, times)
    if args.labels_only:
        print(json.dumps({"notes": notes, "times_s": times}, indent=2))
        return
    t0 = time.perf_counter()
    results = compare(args.data, cals, videos=args.eval_videos, out=out / "report", plots=False)
    times["evaluate"] = time.perf_counter() - t0
    load["end"] = os.getloadavg()[0]
    md = _page(args, cmd, det, times, load, format_comparison(results), failed, notes)
    args.results.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.results, md)
    js = {"command": cmd, "times_s": times, "load": load, "detector_frames_per_s": det.frames_per_s,
          "null_fraction": det.null_fraction, "frames_used": notes, "failed": failed,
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
    ap.add_argument("--out", type=Path, default=Path("out/perception_e2e"))
    ap.add_argument("--results", type=Path, default=Path("benchmarks/results/perception_e2e/calib_from_detections.md"))
    ap.add_argument("--labels-only", action="store_true",
                    help="only the two calibrations from labels (they do not need the model); a later run reuses them")
    return ap


def _calibrations(args: argparse.Namespace, kp_file: str, times: dict[str, float]) -> tuple[dict, dict, dict]:
    """``(calibrations, notes, failed)`` by name: the four calibrations (labels or detections, surgcalib or
    pnp-kabsch), each one's wall time added to ``times``; one from labels is reused where a run with the
    same data, video and frames left it."""
    out: Path = args.out
    runs = {
        "surgcalib, labels + true masks": ("surgcalib", "labels", None, "labels"),
        "surgcalib, detections + predicted masks": ("surgcalib", kp_file, out / "detections" / "masks_left", "detected"),
        "pnp-kabsch, labels": ("pnp-kabsch", "labels", None, "pnp_labels"),
        "pnp-kabsch, detections": ("pnp-kabsch", kp_file, None, "pnp_detected"),
    }
    cals, notes, failed = {}, {}, {}
    for name, (method, kp, masks, sub) in runs.items():
        if args.labels_only and kp != "labels":
            continue
        done = out / sub / "e2e_run.json"
        if kp == "labels" and done.is_file():  # from an earlier --labels-only call with the same settings
            prev = json.loads(done.read_text())
            if prev["frames"] == args.frames and prev["data"] == str(args.data) and prev["video"] == args.video:
                cals[name] = out / sub / "calibration.json"
                notes[name], times[name] = prev["notes"], prev["wall_s"]
                continue
        t0 = time.perf_counter()
        cfg = CalibConfig(method=method, **DEMO_CONFIG)
        try:
            res = run_calibration(args.data, args.video, out / sub, keypoints=kp, masks=masks, config=cfg,
                                  frames=args.frames, plots=False)
        except DataError as e:  # e.g. pnp-kabsch from the tips alone: EPnP needs more points a frame
            failed[name] = str(e)
            continue
        cals[name] = res.calibration
        notes[name] = {arm: {"frames_used": int(r.used.sum()), "frames": len(r.frames),
                             "inliers": int(r.fit.inliers.sum()), "kabsch_rms_mm": float(r.fit.rms * 1e3)}
                       for arm, r in res.result.arms.items()}
        times[name] = time.perf_counter() - t0
        atomic_write_json(done, {"frames": args.frames, "data": str(args.data), "video": args.video,
                                 "notes": notes[name], "wall_s": times[name]})
    return cals, notes, failed


def _page(args: argparse.Namespace, cmd: str, det, times: dict[str, float], load: dict[str, float], table: str,
          failed: dict[str, str], notes: dict) -> str:
    """The results page in markdown."""
    L = ["# Perception end to end: calibration from detections vs from labels (digital twin)", "",
         f"- Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; 2-core CPU shared with other jobs "
         f"(load average {load['start']:.1f} at the start, {load['end']:.1f} at the end)",
         f"- Command: `{cmd}`",
         f"- Data: `{args.data}` (never seen by the model), calibration on video {args.video} frames "
         f"{args.frames}, evaluation on video(s) {args.eval_videos}",
         f"- Model: `{args.model}`; detection threshold {args.threshold}; ids written {args.ids}; detector "
         f"{det.frames_per_s:.2f} frames/s on {det.n_frames} frames; nulls per id "
         + ", ".join(f"{i}: {v:.2f}" for i, v in det.null_fraction.items()),
         f"- Calibration settings: `CalibConfig(method, **DEMO_CONFIG)` = {DEMO_CONFIG}, identical for both inputs",
         "- Wall time: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()), "",
         "## Tool-tip errors on the held-out video(s) (paper protocol)", "", table, ""]
    L += [f"- {name}: no calibration ({why})" for name, why in failed.items()] + ([""] if failed else [])
    L += ["## Frames used per calibration", "",
          "| calibration | arm | frames used | hand-eye inliers | Kabsch rms mm |", "|---|---|---|---|---|"]
    for name, arms in notes.items():
        for arm, n in arms.items():
            L.append(f"| {name} | {arm} | {n['frames_used']}/{n['frames']} | {n['inliers']} | {n['kabsch_rms_mm']:.2f} |")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()
