"""``surgcalib train-perception``, ``detect`` and ``segment``: the perception commands.

Thin wrappers over :mod:`surgcalib.perception` (design: ``docs/perception.md``).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from surgcalib.cli import app
from surgcalib.cli._errors import reported_errors
from surgcalib.cli._options import (
    DataArg,
    FramesOpt,
    MasksOpt,
    ProgressOpt,
    VideoOpt,
    VideosOpt,
    mask_folder,
    out_option,
    parse_frames,
    parse_ids,
    parse_keypoint_ids,
)
from surgcalib.errors import ConfigError

OUT_ROOT_HELP = ("Output root laid out as a data root: this video's files go to OUT/<video:06d>/ ({}), so "
                 "that OUT serves as --masks of calibrate and train-perception.")


@app.command("train-perception")
def train_perception_cmd(
    data: DataArg,
    videos: VideosOpt,
    out: Annotated[Path, out_option("Model file to write (MODEL.pt; the checkpoint goes to MODEL.ckpt).")],
    config: Annotated[Optional[Path], typer.Option(help="YAML/JSON file with PerceptionTrainConfig fields.")] = None,
    epochs: Annotated[Optional[int], typer.Option(help="Override the config's epochs.")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Override the config's seed.")] = None,
    threads: Annotated[Optional[int], typer.Option(help="Override the config's torch threads.")] = None,
    max_frames: Annotated[Optional[int], typer.Option(help="At most this many frames per video.")] = None,
    masks: MasksOpt = None,
    init: Annotated[Optional[Path], typer.Option(help="Start from this model file's weights (same architecture).")] = None,
    resume: Annotated[bool, typer.Option(help="Continue from the checkpoint beside --out.")] = False,
    time_limit: Annotated[Optional[float], typer.Option(
        help="Stop after the epoch that passes this many minutes of training (resume later with --resume).")] = None,
    progress: ProgressOpt = True,
) -> None:
    """Train the built-in mask + keypoint network on recordings (labels + masks_left/)."""
    from surgcalib.data import load_recording
    from surgcalib.perception.dataset import frames_from_recordings
    from surgcalib.perception.train import PerceptionTrainConfig, tip_size, train_perception

    vids = parse_ids(videos)
    with reported_errors():
        cfg = PerceptionTrainConfig.from_file(config) if config else PerceptionTrainConfig()
        over = {k: v for k, v in {"epochs": epochs, "seed": seed, "threads": threads,
                                   "max_frames_per_video": max_frames}.items() if v is not None}
        cfg = dataclasses.replace(cfg, **over)
        t0 = time.perf_counter()
        recs = [load_recording(data, v, size=None) for v in vids]  # raw: the tip refiner trains on its zoom
        mask_dirs = {v: mask_folder(masks, v) for v in vids} if masks else None
        frames = frames_from_recordings(recs, cfg.model.input_size, mask_dirs, cfg.frame_step,
                                        cfg.max_frames_per_video, progress, tip_size=tip_size(cfg))
        for r in recs:
            r.close()
        t_data = time.perf_counter() - t0
        typer.echo(f"{len(frames)} training frames from videos {vids} ({int(frames.has_mask.sum())} with masks), "
                   f"read in {t_data:.0f} s")
        res = train_perception(frames, cfg, out, resume=resume, init_from=init, progress=progress,
                               time_limit_s=None if time_limit is None else 60.0 * time_limit,
                               data_info={"root": str(data), "videos": vids, "data_load_s": t_data,
                                          "masks": str(masks) if masks else None})
    last = res.history[-1] if res.history else {}
    typer.echo(f"wrote {res.model_path} after {res.epochs_done}/{cfg.epochs} epochs, training wall time "
               f"{res.wall_time_s / 60:.1f} min" + (f", last loss {last['loss']:.3f}" if last else ""))


#: Views ``detect`` runs on.
DetectViews = Literal["auto", "left", "stereo"]


@app.command("detect")
def detect_cmd(
    data: DataArg,
    video: VideoOpt,
    out: Annotated[Path, out_option(OUT_ROOT_HELP.format("keypoints_left.yaml, confidences, detections.npz, "
                                                         "masks_left/"))],
    model: Annotated[Optional[Path], typer.Option(help="Model file from train-perception.")] = None,
    from_dir: Annotated[Optional[Path], typer.Option(
        "--from", help="Instead of --model: an earlier detect's --out root, written again without the network "
                       "(its detections.npz) with --calibration, another threshold or ids.")] = None,
    threshold: Annotated[float, typer.Option(help="Confidence below which a point is written as null.")] = 0.3,
    ids: Annotated[str, typer.Option(
        help="Ids written (the others as null): 'tips' (each arm's jaw tips, e.g. 4, 5, 11, 12; best on unmarked "
             "instruments, docs/perception.md), 'all' (1-5 and 8-12 or 15-19) or a list like '3-5,10-12'.")] = "tips",
    frames: FramesOpt = None,
    write_masks: Annotated[bool, typer.Option("--write-masks/--no-write-masks", help="Also write masks_left/.")] = True,
    views: Annotated[DetectViews, typer.Option(
        help="'left', 'stereo' (the right video too: keypoints_right.yaml, masks_right/, for calibrate's "
             "right view) or 'auto' (stereo where the recording has a right video; --from: left).")] = "auto",
    batch: Annotated[int, typer.Option(help="Frames per network call.")] = 4,
    mirror_tips: Annotated[bool, typer.Option(
        "--mirror-tips/--no-mirror-tips",
        help="The tip refiner also looks at each window mirrored and averages (twice its cost).")] = True,
    calibration: Annotated[Optional[Path], typer.Option(
        help="calibration.json of this camera (e.g. from a first pass of detections): the tip refiner "
             "chooses each calibrated arm's tips with the tips it and the kinematics predict.")] = None,
    prior_sigma: Annotated[Optional[float], typer.Option(
        help="Expected error of those predicted tips' midpoint, px of a 640-px-wide image, scaled with "
             "the recording's width (default 15).")] = None,
    prior_sigma_rel: Annotated[Optional[float], typer.Option(
        help="Expected error of the vector between them, px (default 8).")] = None,
    threads: Annotated[Optional[int], typer.Option(help="torch CPU threads.")] = None,
    device: Annotated[str, typer.Option(help="torch device.")] = "cpu",
    progress: ProgressOpt = True,
) -> None:
    """Detect keypoints (SurgPose YAML + confidences) and instrument masks (masks_left/) on a video, and
    on its right video too where it has one (keypoints_right.yaml, masks_right/; --views).

    The network's right-hand and left-hand instruments are written as the recording's arms there: PSM1,
    and PSM3 or PSM2 (ids 15-21, mask value 2)."""
    from surgcalib.data import load_recording
    from surgcalib.perception.detect import Detector, detect_views, redetect_recording
    from surgcalib.perception.model import load_model

    with reported_errors():
        if (model is None) == (from_dir is None):
            raise ConfigError("give --model (detect) or --from (write an earlier detection again), one of them")
        if from_dir is not None and views == "stereo":
            raise ConfigError("detect --from writes the left view again; --views stereo needs --model")
        rec = load_recording(data, video, size=None)
        common = _detect_writing(rec, frames, threshold, write_masks, ids, calibration,
                                 (prior_sigma, prior_sigma_rel))
        out_dir = out / f"{video:06d}"
        if from_dir is not None:
            res, right = redetect_recording(rec, from_dir / f"{video:06d}", out_dir, **common), None
        else:
            det = Detector(load_model(model, map_location=device), threads=threads, device=device,
                           mirror_tips=mirror_tips)
            res, right = detect_views(det, rec, out_dir, views, batch_size=batch, model_path=str(model),
                                      progress=progress, **common)
    typer.echo(_detect_summary(res, redetected=from_dir is not None, right=right))


def _detect_writing(rec, frames: str | None, threshold: float, write_masks: bool, ids: str,
                    calibration: Path | None, trust: tuple) -> dict:
    """The arguments that detecting and writing an earlier detection again share: what is written and how
    (``trust``: the tip prior's ``(sigma, sigma_rel)``, None for the default)."""
    from surgcalib.data.calibration_file import read_calibration
    from surgcalib.perception.detect import recording_layout
    from surgcalib.perception.prior import PriorConfig

    prior = PriorConfig(**{k: v for k, v in zip(("sigma", "sigma_rel"), trust) if v is not None})
    cal = None if calibration is None else read_calibration(calibration)
    return dict(frames=None if frames is None else parse_frames(frames, rec.n_frames), threshold=threshold,
                write_masks=write_masks, ids=parse_keypoint_ids(ids, recording_layout(rec).tip_ids),
                calibration=cal, prior=prior)


def _detect_summary(res, redetected: bool, right=None) -> str:
    """One line per view: frames and speed, the files written and the id most often written as null."""
    worst = max(((i, res.null_fraction[i]) for i in res.ids), key=lambda kv: kv[1])
    speed = f" (detected at {res.frames_per_s:.1f} frames/s)" if redetected else \
        f" at {res.frames_per_s:.1f} frames/s"
    line = (f"{res.n_frames} frames{speed}; wrote {res.keypoints_path}, "
            f"{res.confidence_path}" + (f", {res.masks_dir}/" if res.masks_dir else "")
            + f"; most nulls: id {worst[0]} ({100 * worst[1]:.0f}%)")
    return line if right is None else line + "\nright view: " + _detect_summary(right, redetected=False)


#: Segmentation back-ends.
Backend = Literal["sam2"]


@app.command("segment")
def segment_cmd(
    data: DataArg,
    video: VideoOpt,
    out: Annotated[Path, out_option(OUT_ROOT_HELP.format("masks_left/ and a summary"))],
    checkpoint: Annotated[Path, typer.Option(help="SAM 2 checkpoint file (never downloaded).")],
    backend: Annotated[Backend, typer.Option(help="Segmentation back-end.")] = "sam2",
    model_cfg: Annotated[Optional[str], typer.Option(
        help="SAM 2 config matching the checkpoint, e.g. configs/sam2.1/sam2.1_hiera_l.yaml "
             "(default: from the checkpoint's released file name).")] = None,
    prompts: Annotated[str, typer.Option(
        help="'labels' (the video's keypoints_left.yaml) or a SurgPose-format YAML (e.g. detect's output).")] = "labels",
    every: Annotated[int, typer.Option(help="Re-prompt every N frames (0 = once).")] = 0,
    min_area: Annotated[int, typer.Option(help="Drop mask components under this many pixels.")] = 50,
    device: Annotated[str, typer.Option(help="torch device for SAM 2: auto (cuda if usable, else cpu), cuda, cpu.")] =
        "auto",
    chunk: Annotated[int, typer.Option(
        help="Frames per SAM 2 session (0 = whole video); SAM 2 holds 12.6 MB per frame of a session.")] = 0,
    progress: ProgressOpt = True,
) -> None:
    """Segment the instruments with SAM 2 from keypoint prompts; writes masks_left/ PNGs."""
    from surgcalib.data import load_recording
    from surgcalib.perception.io import read_keypoints_yaml
    from surgcalib.perception.sam2 import (
        ARM_NUMBERS,
        build_sam2_predictor,
        segment_video,
    )

    with reported_errors():
        rec = load_recording(data, video, size=None)
        if prompts == "labels":
            rec.require_labels("segment --prompts labels (the default; or --prompts FILE, e.g. detect's output)")
        kp = rec.kp_left if prompts == "labels" else read_keypoints_yaml(prompts, rec.n_frames)
        predictor = build_sam2_predictor(checkpoint, model_cfg, device)
        out_dir = out / f"{video:06d}"
        arms = [a for a in rec.arms if a in ARM_NUMBERS]
        res = segment_video(predictor, rec.iter_frames(), kp, out_dir, arms=arms, every=every,
                            min_area=min_area, progress=progress, chunk=chunk)
    typer.echo(f"wrote {res.n_frames} masks to {res.masks_dir}/ (prompt frames "
               f"{sorted({p.frame for p in res.prompts})}; empty frames per arm {res.empty_frames})")
