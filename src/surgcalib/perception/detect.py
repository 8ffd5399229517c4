"""Running a perception model over a recording: keypoints + confidences + masks, written to disk.

Output folder (``DIR``)::

    DIR/keypoints_left.yaml             SurgPose format at the raw image size; low confidence -> null
    DIR/keypoints_left_confidence.yaml  the same layout, one confidence in [0, 1] per point
    DIR/masks_left/frame{N}.png         uint8, 0 background, else the arm's number (1 = PSM1, 2 = PSM2,
                                        3 = PSM3), raw size
    DIR/detect.json                     model, threshold, ids written, frames, speed, refiner use, tip prior,
                                        nulls per id
    DIR/detections.npz                  the detector's own output (:class:`RawDetections`): every point and
                                        confidence before the threshold, and the tip refiner's peaks

The right view (``side="right"``) writes the same under its own names (:func:`side_files`):
``keypoints_right.yaml``, ``keypoints_right_confidence.yaml``, ``masks_right/``, ``detect_right.json``,
``detections_right.npz``; ``calibrate`` then refines in both views from detections alone.

``calibrate --keypoints DIR/keypoints_left.yaml --masks DIR/masks_left`` takes them as they are.

The network's right-hand and left-hand instruments are written as the recording's arms in those places
(:func:`~surgcalib.perception.layout.arm_layout`): on a PSM1 + PSM2 recording the left-hand one gets
PSM2's ids (15-19) and mask number 2; ``detections.npz`` keeps the network's own ids.

The points come from a :class:`~surgcalib.perception.detector.Detector` (the main network and, with one in
the model file, the jaw-tip refiner), whose tip ids follow each jaw through the video (consumers match
tips order-free anyway).

Given a calibration of the recording (``calibration``, e.g. from a first pass of these detections), each
arm's tips are chosen again from the refiner's peaks with the tips that calibration and the kinematics
predict (:mod:`~surgcalib.perception.prior`), and they take the prior's order (id 4/11 the left jaw's).
The predictions are first shifted by how far they sit from the detected tips in the median
(:func:`~surgcalib.perception.prior.align_prior`). The detector runs once either way: the choice is made
afterwards, from the peaks it kept. So it need not run again at all: :func:`redetect_recording` writes
a folder anew from an earlier one's ``detections.npz``, with a calibration, another threshold or other ids
(``surgcalib detect --from DIR``).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import torch
from tqdm import tqdm

from surgcalib.data.calibration_file import Calibration
from surgcalib.errors import ConfigError, DataError
from surgcalib.io import atomic_path, atomic_write_json
from surgcalib.perception.io import (
    mask_path,
    write_confidence_yaml,
    write_keypoints_yaml,
    write_mask,
)
from surgcalib.perception.layout import (
    DETECTED_IDS,
    TIP_SLOTS,
    ArmLayout,
    arm_layout,
)
from surgcalib.perception.prior import (
    PRIOR_REFERENCE_WIDTH,
    PriorConfig,
    TipPeaks,
    align_prior,
    apply_prior,
    kinematic_tips,
)
from surgcalib.perception.detections import RAW_FILE, RawDetections, side_files
from surgcalib.perception.detector import Detector


def recording_layout(recording) -> ArmLayout:
    """The :class:`~surgcalib.perception.layout.ArmLayout` detections of ``recording`` are written in."""
    return arm_layout(recording.arms, str(recording.folder))


def calibrated_arms(recording, calibration: Calibration) -> list[str]:
    """The arms of ``recording`` that ``calibration`` calibrates (in the detector's order), or a
    :class:`~surgcalib.errors.ConfigError` that names both where there is none."""
    arms = [a for a in recording_layout(recording).arms if a in calibration.arms and a in recording.cp]
    if not arms:
        raise ConfigError(f"{calibration.path or 'the calibration'} calibrates none of this recording's arms "
                          f"({sorted(recording.cp)}; it has {sorted(calibration.arms)})")
    return arms


def choose_with_calibration(recording, calibration: Calibration, idx: list[int], uv: np.ndarray, conf: np.ndarray,
                            peaks: TipPeaks, config: PriorConfig, threshold: float
                            ) -> tuple[np.ndarray, np.ndarray, dict]:
    """The tips of frames ``idx`` chosen again from the refiner's peaks with those a calibration predicts.

    Args:
        recording: the recording the detections are of (its kinematics and camera).
        calibration: a calibration of its camera; its arms that the recording has are used.
        idx: the frames detected.
        uv, conf: ``[n, K, 2]``, ``[n, K]`` per frame of ``idx`` the detected points (frame px).
        peaks: per frame of ``idx`` the refiner's peaks (``own [n, A, 2, 2]``, ``candidates [n, A, C, 3]``).
        config: how far the predicted tips are trusted (px of a 640-px-wide frame, scaled to the recording's
            width: :meth:`~surgcalib.perception.prior.PriorConfig.for_width`).
        threshold: the detection threshold (tips below it do not count for the shift).

    Returns:
        (uv, conf with the tips chosen again, the ``tip_prior`` entry of ``detect.json``).
    """
    arms = calibrated_arms(recording, calibration)
    order = recording_layout(recording).arms
    t0 = time.perf_counter()
    prior = kinematic_tips(recording, {a: calibration.arms[a].T_cam_base for a in arms}, order)[idx]
    shift = align_prior(prior, uv[:, TIP_SLOTS], conf[:, TIP_SLOTS], threshold)
    prior = prior + shift[None, :, None, :]
    tips, tip_conf, used = apply_prior(uv[:, TIP_SLOTS], conf[:, TIP_SLOTS], peaks, prior,
                                       config.for_width(recording.size[0]))
    uv, conf = uv.copy(), conf.copy()
    uv[:, TIP_SLOTS], conf[:, TIP_SLOTS] = tips, tip_conf
    report = ({"calibration": str(calibration.path or ""), "arms": arms} | dataclasses.asdict(config)
              | {"px_scale": recording.size[0] / PRIOR_REFERENCE_WIDTH,
                 "shift_px": {a: shift[k].round(2).tolist() for k, a in enumerate(order) if a in arms},
                 "chosen": {a: float(used[:, k].mean()) for k, a in enumerate(order) if a in arms},
                 "prior_s": time.perf_counter() - t0})
    return uv, conf, report


@dataclass
class DetectResult:
    """What :func:`detect_recording` wrote and measured."""

    out_dir: Path
    keypoints_path: Path
    confidence_path: Path
    masks_dir: Path | None
    n_frames: int
    frames_per_s: float
    """Frames per second of the whole loop (decode + resize + network + post-processing), not writing;
    that of the run reused by :func:`redetect_recording`."""
    null_fraction: dict[int, float] = field(default_factory=dict)
    ids: list[int] = field(default_factory=list)
    """The ids whose points were written (the others are all null), the recording's arms' ids."""


def _written_ids(ids: Iterable[int] | None, layout: ArmLayout) -> set[int]:
    """``ids`` (None: all) checked against the ids detections are written with on this recording."""
    written = set(layout.ids if ids is None else (int(i) for i in ids))
    if not written or not written <= set(layout.ids):
        raise ConfigError(f"ids to write must be a non-empty subset of {list(layout.ids)} (the detected ids of "
                          f"{', '.join(layout.arms)}), got {sorted(written)}")
    return written


def _check_calibration(recording, calibration: Calibration | None, has_refiner: bool, no_refiner: str) -> None:
    """Fail before any work where a calibration is given that cannot guide the tips: with ``no_refiner``
    where the detections have no refiner peaks, or (:func:`calibrated_arms`) where it calibrates none of
    the recording's arms."""
    if calibration is None:
        return
    if not has_refiner:
        raise ConfigError(no_refiner)
    calibrated_arms(recording, calibration)


def detect_recording(detector: Detector, recording, out_dir: str | Path, frames: Iterable[int] | None = None,
                     threshold: float = 0.3, write_masks: bool = True, batch_size: int = 4,
                     model_path: str = "", progress: bool = True, ids: Iterable[int] | None = None,
                     calibration: Calibration | None = None, prior: PriorConfig = PriorConfig(),
                     side: str = "left") -> DetectResult:
    """Detect keypoints and masks on every (or the given) frame of a recording and write them.

    Args:
        detector: the model.
        recording: a :class:`surgcalib.data.Recording`, loaded at the raw size (``size=None``) so that
            coordinates and masks are in the raw image's pixels, as the SurgPose files are.
        out_dir: output folder (see the module docstring).
        frames: frame indices (default all).
        threshold: points with confidence below it are written as ``null``.
        write_masks: also write ``masks_left/``.
        batch_size: frames per network call.
        ids: the ids whose points are written, as the recording's arms number them (default all of its
            layout's ``ids``, :func:`recording_layout`); the others are written
            as ``null`` (their confidences are kept). On unmarked instruments nothing shows where the
            shaft, wrist and pivot points are, they are found far less well than the tips, and a
            calibration from the tips alone did better (``docs/perception.md``).
        calibration: a calibration of this recording's camera (e.g. from a first pass of detections):
            each calibrated arm's tips are then chosen from the refiner's peaks with the tips it and the
            kinematics predict (:func:`choose_with_calibration`). Needs a model with a tip refiner.
        prior: how far those predicted tips are trusted (px of a 640-px-wide image, scaled to the
            recording's width).
        side: the view detected (``"right"``: the recording's right video, written under
            :func:`side_files`' names; a calibration guides the left view only).

    Returns:
        :class:`DetectResult`.
    """
    out_dir, names = Path(out_dir), side_files(side)
    if calibration is not None and side != "left":
        raise ConfigError("detect: a calibration guides the left view's tips only (it predicts them in the left camera)")
    layout = recording_layout(recording)
    written = _written_ids(ids, layout)
    _check_calibration(recording, calibration, detector.refiner is not None,
                       f"{model_path or 'the model'}: a calibration guides the tip refiner, and this model has "
                       "none (or it was turned off)")
    idx = list(range(recording.n_frames)) if frames is None else [int(n) for n in frames]
    mask_dir = out_dir / names["masks"] if write_masks else None
    uv, conf, peaks, t_run = _run_network(detector, recording, idx, side, batch_size, progress,
                                          lambda det: write_mask(mask_dir, det.frame, layout.relabel_mask(det.mask))
                                          if mask_dir is not None else None)
    raw = RawDetections(np.array(idx, int), uv, conf, peaks if detector.refiner is not None else None,
                        int(recording.video), tuple(recording.size))
    raw.save(out_dir / names["raw"])
    fps = len(idx) / t_run if t_run > 0 else float("nan")
    source = {"model": model_path, "frames_per_s": fps, "threads": torch.get_num_threads(),
              "tip_refiner": detector.refiner is not None,
              "mirror_tips": detector.refiner is not None and detector.mirror_tips}
    return _write(recording, raw, out_dir, threshold, written, calibration, prior, mask_dir, source, side)


def detect_views(detector: Detector, recording, out_dir: str | Path, views: str = "auto",
                 **kwargs) -> tuple[DetectResult, DetectResult | None]:
    """:func:`detect_recording` (``kwargs``) of the left video and, as ``views`` says, of the right one:
    ``auto`` where the recording has one, ``stereo`` always (a :class:`~surgcalib.errors.DataError` without
    one), ``left`` never. The right view is detected without a calibration's prior, which predicts
    left-camera tips. Returns ``(left, right or None)``."""
    if views not in ("auto", "left", "stereo"):
        raise ConfigError(f"detect: views must be auto, left or stereo, got {views!r}")
    if views == "stereo" and not recording.has_frames("right"):
        raise DataError(f"{recording.folder}: detect --views stereo: the recording has no right video")
    left = detect_recording(detector, recording, out_dir, **kwargs)
    if views == "left" or not recording.has_frames("right"):
        return left, None
    return left, detect_recording(detector, recording, out_dir, **(kwargs | {"calibration": None}), side="right")


def _run_network(detector: Detector, recording, idx: list[int], side: str, batch_size: int, progress: bool,
                 on_frame) -> tuple[np.ndarray, np.ndarray, TipPeaks, float]:
    """``(uv, confidence, tip peaks, seconds)`` of the network over frames ``idx`` of ``side``'s video;
    ``on_frame(detection)`` is called on each (the masks' writing, not timed)."""
    uv = np.zeros((len(idx), len(DETECTED_IDS), 2))
    conf = np.zeros((len(idx), len(DETECTED_IDS)))
    peaks = TipPeaks.empty(len(idx), len(TIP_SLOTS))
    t_run = 0.0
    t0 = time.perf_counter()
    it = detector.run(recording.iter_frames(idx, side), batch_size=batch_size)
    desc = f"detect video {recording.video}" + ("" if side == "left" else f" ({side})")
    for k, det in enumerate(tqdm(it, total=len(idx), desc=desc, disable=not progress)):
        t_run += time.perf_counter() - t0
        uv[k], conf[k] = det.uv, det.confidence
        if det.peaks is not None:
            peaks.own[k], peaks.candidates[k] = det.peaks.own, det.peaks.candidates
        on_frame(det)
        t0 = time.perf_counter()
    return uv, conf, peaks, t_run


def redetect_recording(recording, from_dir: str | Path, out_dir: str | Path, frames: Iterable[int] | None = None,
                       threshold: float = 0.3, write_masks: bool = True, ids: Iterable[int] | None = None,
                       calibration: Calibration | None = None, prior: PriorConfig = PriorConfig()) -> DetectResult:
    """Write a detection folder again from an earlier one's :data:`RAW_FILE`, without the network: with
    a calibration's prior on the tips (a second pass for the cost of choosing), another threshold or
    other ids. The arguments are :func:`detect_recording`'s; ``from_dir`` is the earlier folder, whose
    masks are copied where ``write_masks`` (and ``out_dir`` is another folder)."""
    from_dir, out_dir = Path(from_dir), Path(out_dir)
    written = _written_ids(ids, recording_layout(recording))
    raw = RawDetections.load(from_dir / RAW_FILE, recording)
    if frames is not None:
        raw = raw.select(frames, from_dir / RAW_FILE)
    _check_calibration(recording, calibration, raw.peaks is not None,
                       f"{from_dir / RAW_FILE}: detected by a model without a tip refiner, which a calibration "
                       "guides")
    mask_dir = None
    if write_masks:
        src = from_dir / "masks_left"
        mask_dir = out_dir / "masks_left"
        if src.resolve() != mask_dir.resolve():
            mask_dir.mkdir(parents=True, exist_ok=True)
            for n in raw.frames:
                path = mask_path(src, int(n))
                if not path.is_file():
                    raise DataError(f"{path}: missing; {from_dir} was detected without masks (pass --no-masks)")
                with atomic_path(mask_path(mask_dir, int(n))) as tmp:
                    shutil.copyfile(path, tmp)
    if from_dir.resolve() != out_dir.resolve():
        raw.save(out_dir / RAW_FILE)
    try:
        before = json.loads((from_dir / "detect.json").read_text())
    except (OSError, ValueError):
        before = {}
    source = {k: before.get(k) for k in ("model", "frames_per_s", "threads", "tip_refiner", "mirror_tips")}
    source |= {"from": str(from_dir)}
    return _write(recording, raw, out_dir, threshold, written, calibration, prior, mask_dir, source)


def _write(recording, raw: RawDetections, out_dir: Path, threshold: float, written: set[int],
           calibration: Calibration | None, prior: PriorConfig, mask_dir: Path | None, source: dict,
           side: str = "left") -> DetectResult:
    """Choose the tips with a calibration where there is one, then write ``side``'s keypoint and confidence
    YAMLs and report (``detect.json``; ``source``: how ``raw`` was detected)."""
    names = side_files(side)
    idx = [int(n) for n in raw.frames]
    uv, conf, prior_report = raw.uv, raw.confidence, None
    if calibration is not None:
        uv, conf, prior_report = choose_with_calibration(recording, calibration, idx, uv, conf, raw.peaks, prior,
                                                         threshold)
    out_ids = recording_layout(recording).ids
    kp_out: dict[int, dict[int, list[float] | None]] = {}
    conf_out: dict[int, dict[int, float]] = {}
    nulls = np.zeros(len(out_ids))
    for k, n in enumerate(idx):
        kp_out[n], conf_out[n] = {}, {}
        for j, i in enumerate(out_ids):
            c = float(conf[k, j])
            conf_out[n][i] = c
            ok = c >= threshold and i in written
            nulls[j] += not ok
            kp_out[n][i] = [round(float(uv[k, j, 0]), 2), round(float(uv[k, j, 1]), 2)] if ok else None
    kp_path = out_dir / names["keypoints"]
    conf_path = out_dir / names["confidence"]
    write_keypoints_yaml(kp_path, kp_out)
    write_confidence_yaml(conf_path, conf_out)
    null_fraction = {i: float(nulls[k] / max(1, len(idx))) for k, i in enumerate(out_ids)}
    report = ({"model": source.get("model"), "recording": str(recording.folder), "video": int(recording.video),
               "image_size": list(recording.size), "arms": list(recording_layout(recording).arms),
               "threshold": threshold, "ids": sorted(written),
               "n_frames": len(idx)} | source
              | {"tip_prior": prior_report, "null_fraction": null_fraction, "keypoints": kp_path.name,
                 "confidence": conf_path.name, "detections": names["raw"], "masks": names["masks"] if mask_dir else None,
                 "side": side})
    atomic_write_json(out_dir / names["report"], report, end="", indent=2)
    return DetectResult(out_dir, kp_path, conf_path, mask_dir, len(idx), source.get("frames_per_s") or float("nan"),
                        null_fraction, report["ids"])
