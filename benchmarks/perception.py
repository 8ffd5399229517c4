"""Perception benchmark: train the built-in network on twin recordings, measure it on unseen ones.

Measures, on twin videos of another seed than the training ones (other camera, tissue, arm set-up and
trajectories): keypoint PCK at 3/5/10 px, detection rate and mean/median error per SurgPose id
(tips matched order-free; a null detection counts as a miss), mask IoU per arm (pooled over frames),
detector frames/s on this machine, and the training wall time. Ground truth = the twin's labels
(true projections + ~0.5-1 px label noise, rounded) and its ``masks_left/``.

Usage (writes ``benchmarks/results/perception/detector.md`` and ``.json``)::

    nice python benchmarks/perception.py --train-root TRAIN --train-videos 0-3 \\
        --test-root TEST --test-videos 0-1 --epochs 6 --out out/perception_bench/model.pt

``--synth`` first writes the two twin roots (train seed 0, test seed 1) if they are missing.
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

from surgcalib.arms import N_KEYPOINT_IDS
from surgcalib.cli._options import parse_ids as parse_videos
from surgcalib.data import load_recording
from surgcalib.io import atomic_write_json, atomic_write_text
from surgcalib.perception.dataset import frames_from_recordings
from surgcalib.perception.detect import Detector
from surgcalib.perception.layout import DETECTED_IDS
from surgcalib.perception.metrics import MaskIoU, keypoint_errors, keypoint_report
from surgcalib.perception.model import load_model
from surgcalib.perception.train import PerceptionTrainConfig, saved_train_config, tip_size, train_perception

TIPS = (4, 5, 11, 12)


def evaluate(model_path: Path, root: Path, videos: list[int], threshold: float, threads: int,
             **detector: bool) -> dict:
    """Detect on every frame of ``videos`` (raw size) with ``Detector(**detector)`` and score against labels
    and masks."""
    det = Detector(load_model(model_path), threads=threads, **detector)
    preds, gts = [], []
    iou = MaskIoU()
    n_frames, t_det = 0, 0.0
    for v in videos:
        rec = load_recording(root, v, size=None)
        pred = np.full((rec.n_frames, N_KEYPOINT_IDS, 2), np.nan)
        t0 = time.perf_counter()
        for d in det.run(rec.iter_frames(), batch_size=4):
            t_det += time.perf_counter() - t0
            ok = d.confidence >= threshold
            for k, i in enumerate(DETECTED_IDS):
                if ok[k]:
                    pred[d.frame, i - 1] = d.uv[k]
            gt_mask = rec.mask(d.frame)
            if gt_mask is not None:
                iou.add(d.mask, gt_mask)
            t0 = time.perf_counter()
        preds.append(pred)
        gts.append(rec.kp_left)
        n_frames += rec.n_frames
        rec.close()
    pred, gt = np.concatenate(preds), np.concatenate(gts)
    rep = keypoint_report(pred, gt, list(DETECTED_IDS))
    err = keypoint_errors(pred, gt)[:, [i - 1 for i in TIPS]].ravel()
    err = err[~np.isnan(err)]
    tips = {"n": int(err.size), "pck": {t: float((err <= t).mean()) for t in (3.0, 5.0, 10.0)},
            "detected": float(np.isfinite(err).mean()), "mean_px": float(err[np.isfinite(err)].mean())}
    return {"ids": rep, "tips": tips, "iou": iou.iou(), "frames": n_frames,
            "frames_per_s": n_frames / t_det, "threads": torch.get_num_threads()}


def _tips_row(name: str, t: dict) -> str:
    return (f"| {name} | {t['n']} | {t['detected']:.3f} | {t['pck'][3.0]:.3f} | {t['pck'][5.0]:.3f} | "
            f"{t['pck'][10.0]:.3f} | {t['mean_px']:.2f} | |")


#: the detector's variants scored beside it where the model file has a refiner: (key, Detector options, what)
VARIANTS = (("not_mirrored", {"mirror_tips": False}, "the refiner without the mirrored windows"),
            ("main_network", {"refine": False}, "the main network alone (no refiner)"))


def _md(args, cfg, info, ev, cmd, variants: dict) -> str:
    rep = ev["ids"]
    refiner = info.get("tip_refiner_history")
    L = ["# Perception benchmark (built-in network on the digital twin)", "",
         f"- Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
         f"- Machine: {machine()}, shared with other jobs "
         f"(load average at the end {os.getloadavg()[0]:.1f}); torch {torch.__version__}, {ev['threads']} threads",
         f"- Command: `{cmd}`",
         f"- Training data: `{args.train_root}` videos {parse_videos(args.train_videos)} "
         f"({info.get('n_frames')} frames, {info.get('n_frames_with_mask')} with masks)",
         f"- Test data (never seen in training, another twin seed): `{args.test_root}` videos "
         f"{parse_videos(args.test_videos)}, {ev['frames']} frames at the raw 640x512",
         f"- Training: {info.get('epochs_done')}/{cfg.epochs} epochs, wall time "
         f"**{info.get('train_wall_time_s', float('nan')) / 60:.1f} min** (process CPU time "
         f"{info.get('train_cpu_time_s', float('nan')) / 60:.1f} min); input {cfg.model.input_size}, "
         f"batch {cfg.batch_size}, lr {cfg.lr}, {cfg.threads} torch thread(s)" + (
             f"; the tip refiner {len(refiner)} epochs, {refiner[-1]['wall_time_s'] / 60:.1f} min wall "
             + ("in a second process alongside the main network" if info.get("tip_refiner_alongside")
                else "after the main network")
             if refiner else "; no tip refiner"),
         f"- Detector speed: **{ev['frames_per_s']:.2f} frames/s** (decode + resize + network + post-processing, "
         f"batch 4, CPU, {ev['threads']} threads)" + (
             "; " + ", ".join(f"{variants[key]['frames_per_s']:.2f} with {what}" for key, _, what in VARIANTS)
             if variants else ""),
         f"- Confidence threshold {args.threshold} (below -> null, counted as a miss)", "",
         "## Goals", "", "| goal | target | measured | met |", "|---|---|---|---|"]
    tip5 = ev["tips"]["pck"][5.0]
    ious = ev["iou"]
    train_min = info.get("train_wall_time_s", float("nan")) / 60
    L.append(f"| tips PCK@5px | >= 0.90 | {tip5:.3f} | {'yes' if tip5 >= 0.9 else 'no'} |")
    for v, name in ((1, "PSM1"), (3, "PSM3")):
        L.append(f"| mask IoU {name} | >= 0.90 | {ious[v]:.3f} | {'yes' if ious[v] >= 0.9 else 'no'} |")
    L.append(f"| training time (this run) | <= 60 min on 2 cores | {train_min:.1f} min | "
             f"{'yes' if train_min <= 60 else 'no'} |")
    L += ["", "## Keypoints per SurgPose id (px at 640x512; tips matched order-free)", "",
          "| id | labelled | detected | PCK@3 | PCK@5 | PCK@10 | mean err | median err |",
          "|---|---|---|---|---|---|---|---|"]
    for i in rep.ids:
        p = rep.pck[i]
        L.append(f"| {i} | {rep.n_labelled[i]} | {rep.detected[i]:.3f} | {p[3.0]:.3f} | {p[5.0]:.3f} | "
                 f"{p[10.0]:.3f} | {rep.mean_px[i]:.2f} | {rep.median_px[i]:.2f} |")
    L.append(_tips_row("tips (4,5,11,12)", ev["tips"]))
    for key, _, what in VARIANTS if variants else ():
        L.append(_tips_row(f"tips, {what}", variants[key]["tips"]))
    L += ["", "## Masks", "", "| arm | IoU (pooled over frames) |", "|---|---|",
          f"| PSM1 | {ious[1]:.3f} |", f"| PSM3 | {ious[3]:.3f} |", ""]
    if info.get("history"):
        L += ["## Training loss per epoch", "", "| epoch | loss | heatmap | offset | CE | Dice | wall (min) |",
              "|---|---|---|---|---|---|---|"]
        for h in info["history"]:
            L.append(f"| {h['epoch']} | {h['loss']:.3f} | {h['heat']:.3f} | {h['offset']:.3f} | {h['ce']:.3f} | "
                     f"{h['dice']:.3f} | {h['wall_time_s'] / 60:.1f} |")
    if refiner:
        L += ["", "## Tip refiner loss per epoch", "", "| epoch | heatmap | offset | wall (min) |", "|---|---|---|---|"]
        L += [f"| {h['epoch']} | {h['heat']:.3f} | {h['offset']:.3f} | {h['wall_time_s'] / 60:.1f} |" for h in refiner]
    return "\n".join(L) + "\n"


def main() -> None:
    args = _parser().parse_args()
    cmd = "python " + " ".join(sys.argv)
    torch.set_num_threads(args.threads)
    if args.synth:
        _write_missing_twins(args)
    cfg = PerceptionTrainConfig.from_file(args.config) if args.config else PerceptionTrainConfig()
    over = {k: v for k, v in {"epochs": args.epochs, "frame_step": args.frame_step, "threads": args.threads}.items()
            if v is not None}
    cfg = dataclasses.replace(cfg, **over)
    if not args.skip_train:
        recs = [load_recording(args.train_root, v, size=None) for v in parse_videos(args.train_videos)]
        frames = frames_from_recordings(recs, cfg.model.input_size, None, cfg.frame_step, cfg.max_frames_per_video,
                                        tip_size=tip_size(cfg))
        train_perception(frames, cfg, args.out, resume=args.resume, init_from=args.init,
                         time_limit_s=None if args.time_limit is None else 60 * args.time_limit,
                         data_info={"root": str(args.train_root), "videos": parse_videos(args.train_videos)})
    mf = load_model(args.out)
    info = mf.train_info
    cfg = saved_train_config(info["config"], str(args.out))
    ev = evaluate(args.out, args.test_root, parse_videos(args.test_videos), args.threshold, args.threads)
    variants = {}
    if mf.refiner is not None and not args.no_variants:
        variants = {key: evaluate(args.out, args.test_root, parse_videos(args.test_videos), args.threshold,
                                  args.threads, **options) for key, options, _ in VARIANTS}
    args.results.parent.mkdir(parents=True, exist_ok=True)
    md = _md(args, cfg, info, ev, cmd, variants)
    atomic_write_text(args.results, md)
    atomic_write_json(args.results.with_suffix(".json"), _summary(cmd, info, ev, variants), indent=2, default=str)
    print(md)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--train-root", type=Path, required=True)
    ap.add_argument("--train-videos", default="0-3")
    ap.add_argument("--test-root", type=Path, required=True)
    ap.add_argument("--test-videos", default="0-1")
    ap.add_argument("--synth", action="store_true", help="write missing twin roots (train seed 0, test seed 1)")
    ap.add_argument("--synth-frames", type=int, default=250)
    ap.add_argument("--config", type=Path, default=None, help="PerceptionTrainConfig YAML/JSON")
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--frame-step", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--threshold", type=float, default=0.3)
    ap.add_argument("--out", type=Path, default=Path("out/perception_bench/model.pt"))
    ap.add_argument("--skip-train", action="store_true", help="evaluate an existing --out model")
    ap.add_argument("--no-variants", action="store_true", help="score only the default detector, not its variants")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--init", type=Path, default=None, help="start from this model file's weights (same architecture)")
    ap.add_argument("--time-limit", type=float, default=None, help="minutes of training (stops after that epoch)")
    ap.add_argument("--results", type=Path, default=Path("benchmarks/results/perception/detector.md"))
    return ap


def _write_missing_twins(args: argparse.Namespace) -> None:
    """The twin videos the train and test roots lack (train seed 0, test seed 1)."""
    from surgcalib.data.synth import write_twin

    for root, vids, seed in ((args.train_root, args.train_videos, 0), (args.test_root, args.test_videos, 1)):
        missing = [v for v in parse_videos(vids) if not (root / f"{v:06d}").is_dir()]
        if missing:
            write_twin(root, videos=missing, frames=args.synth_frames, size=(640, 512), seed=seed)


def _summary(cmd: str, info: dict, ev: dict, variants: dict) -> dict:
    """The page's figures as JSON (beside the markdown)."""
    rep = ev["ids"]
    return {"command": cmd, "train_wall_time_s": info.get("train_wall_time_s"), "epochs_done": info.get("epochs_done"),
            "config": info["config"], "frames_per_s": ev["frames_per_s"],
            "mask_iou": {str(k): v for k, v in ev["iou"].items()}, "tips": ev["tips"],
            **{f"{field}_{key}": variants[key][field] if key in variants else None
               for field in ("tips", "frames_per_s") for key, _, _ in VARIANTS},
            "per_id": {str(i): {"pck": rep.pck[i], "detected": rep.detected[i], "mean_px": rep.mean_px[i],
                                "median_px": rep.median_px[i], "n": rep.n_labelled[i]} for i in rep.ids}}


if __name__ == "__main__":
    main()
