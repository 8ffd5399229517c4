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
import zipfile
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
from surgcalib.perception.detector import Detector

#: the detector's own output in a detection folder (:class:`RawDetections`)
RAW_FILE = "detections.npz"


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
class RawDetections:
    """The detector's own output on a run of frames: before a calibration's prior, a threshold or ids.

    Kept in a detection folder as :data:`RAW_FILE`, so that the tips can be chosen again with a
    calibration, or written with another threshold, without running the network again
    (:func:`redetect_recording`).
    """

    frames: np.ndarray
    """``[n]`` the frames detected."""
    uv: np.ndarray
    """``[n, K, 2]`` points (px of the raw images), K = ``len(DETECTED_IDS)``."""
    confidence: np.ndarray
    """``[n, K]``."""
    peaks: TipPeaks | None
    """``own [n, A, 2, 2]``, ``candidates [n, A, C, 3]``: the tip refiner's peaks; None without a refiner."""
    video: int
    image_size: tuple[int, int]
    """(W, H) of the images detected."""

    def save(self, path: str | Path) -> None:
        """Write to ``path`` (``.npz``), atomically."""
        arrays = {"frames": self.frames, "uv": self.uv, "confidence": self.confidence,
                  "video": np.array(self.video), "image_size": np.array(self.image_size),
                  "detected_ids": np.array(DETECTED_IDS)}
        if self.peaks is not None:
            arrays |= {"tip_own": self.peaks.own, "tip_candidates": self.peaks.candidates}
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "xb") as fh:
            np.savez_compressed(fh, **arrays)

    @classmethod
    def load(cls, path: str | Path, recording) -> RawDetections:
        """Read ``path`` and check that it is of ``recording`` (its video, image size and frames), with a
        :class:`~surgcalib.errors.DataError` that names the file where it is not."""
        path = Path(path)
        if not path.is_file():
            raise DataError(f"{path}: no such file; it is written by `surgcalib detect` (detect that video "
                            "again to make one)")
        try:
            with np.load(path) as z:
                a = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise DataError(f"{path}: not a detections file ({exc})") from exc
        need = {"frames", "uv", "confidence", "video", "image_size", "detected_ids"}
        if "tip_own" in a or "tip_candidates" in a:
            need |= {"tip_own", "tip_candidates"}
        if not need <= set(a):
            raise DataError(f"{path}: lacks {sorted(need - set(a))}; expected what `surgcalib detect` writes")
        n, k = len(a["frames"]), len(DETECTED_IDS)
        if a["detected_ids"].tolist() != list(DETECTED_IDS):
            raise DataError(f"{path}: its ids are {a['detected_ids'].tolist()}, expected {list(DETECTED_IDS)}")
        shapes = {"uv": (n, k, 2), "confidence": (n, k)}
        if "tip_own" in need:
            c = a["tip_candidates"].shape[-2] if a["tip_candidates"].ndim == 4 else -1
            shapes |= {"tip_own": (n, len(TIP_SLOTS), 2, 2), "tip_candidates": (n, len(TIP_SLOTS), c, 3)}
        for key, shape in shapes.items():
            if a[key].shape != shape:
                raise DataError(f"{path}: {key} has shape {a[key].shape}, expected {shape} ({n} frames)")
        size = tuple(int(x) for x in a["image_size"])
        if int(a["video"]) != int(recording.video) or size != tuple(recording.size):
            raise DataError(f"{path}: is of video {int(a['video'])} at {size[0]}x{size[1]}, not of video "
                            f"{recording.video} at {recording.size[0]}x{recording.size[1]}")
        frames = a["frames"].astype(int)
        bad = frames[(frames < 0) | (frames >= recording.n_frames)]
        if len(bad):
            raise DataError(f"{path}: frame {int(bad[0])} is not in video {recording.video} "
                            f"({recording.n_frames} frames)")
        peaks = TipPeaks(a["tip_own"], a["tip_candidates"]) if "tip_own" in need else None
        return cls(frames, a["uv"], a["confidence"], peaks, int(a["video"]), size)

    def select(self, frames: Iterable[int], path: str | Path) -> RawDetections:
        """The same for ``frames`` only, each of which must have been detected (``path`` names the file
        in the error where one was not)."""
        where = {int(n): k for k, n in enumerate(self.frames)}
        missing = [int(n) for n in frames if int(n) not in where]
        if missing:
            raise DataError(f"{path}: frame {missing[0]} was not detected ({len(missing)} of the frames asked for "
                            f"were not)")
        k = np.array([where[int(n)] for n in frames], int)
        peaks = None if self.peaks is None else TipPeaks(self.peaks.own[k], self.peaks.candidates[k])
        return dataclasses.replace(self, frames=self.frames[k], uv=self.uv[k], confidence=self.confidence[k],
                                   peaks=peaks)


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
                     calibration: Calibration | None = None, prior: PriorConfig = PriorConfig()) -> DetectResult:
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

    Returns:
        :class:`DetectResult`.
    """
    out_dir = Path(out_dir)
    layout = recording_layout(recording)
    written = _written_ids(ids, layout)
    _check_calibration(recording, calibration, detector.refiner is not None,
                       f"{model_path or 'the model'}: a calibration guides the tip refiner, and this model has "
                       "none (or it was turned off)")
    idx = list(range(recording.n_frames)) if frames is None else [int(n) for n in frames]
    uv = np.zeros((len(idx), len(DETECTED_IDS), 2))
    conf = np.zeros((len(idx), len(DETECTED_IDS)))
    peaks = TipPeaks.empty(len(idx), len(TIP_SLOTS))
    mask_dir = out_dir / "masks_left" if write_masks else None
    t_run = 0.0
    t0 = time.perf_counter()
    it = detector.run(recording.iter_frames(idx), batch_size=batch_size)
    for k, det in enumerate(tqdm(it, total=len(idx), desc=f"detect video {recording.video}", disable=not progress)):
        t_run += time.perf_counter() - t0
        uv[k], conf[k] = det.uv, det.confidence
        if det.peaks is not None:
            peaks.own[k], peaks.candidates[k] = det.peaks.own, det.peaks.candidates
        if mask_dir is not None:
            write_mask(mask_dir, det.frame, layout.relabel_mask(det.mask))
        t0 = time.perf_counter()
    raw = RawDetections(np.array(idx, int), uv, conf, peaks if detector.refiner is not None else None,
                        int(recording.video), tuple(recording.size))
    raw.save(out_dir / RAW_FILE)
    fps = len(idx) / t_run if t_run > 0 else float("nan")
    source = {"model": model_path, "frames_per_s": fps, "threads": torch.get_num_threads(),
              "tip_refiner": detector.refiner is not None,
              "mirror_tips": detector.refiner is not None and detector.mirror_tips}
    return _write(recording, raw, out_dir, threshold, written, calibration, prior, mask_dir, source)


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
           calibration: Calibration | None, prior: PriorConfig, mask_dir: Path | None, source: dict) -> DetectResult:
    """Choose the tips with a calibration where there is one, then write the keypoint and confidence
    YAMLs and ``detect.json`` (``source``: how ``raw`` was detected)."""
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
    kp_path = out_dir / "keypoints_left.yaml"
    conf_path = out_dir / "keypoints_left_confidence.yaml"
    write_keypoints_yaml(kp_path, kp_out)
    write_confidence_yaml(conf_path, conf_out)
    null_fraction = {i: float(nulls[k] / max(1, len(idx))) for k, i in enumerate(out_ids)}
    report = ({"model": source.get("model"), "recording": str(recording.folder), "video": int(recording.video),
               "image_size": list(recording.size), "arms": list(recording_layout(recording).arms),
               "threshold": threshold, "ids": sorted(written),
               "n_frames": len(idx)} | source
              | {"tip_prior": prior_report, "null_fraction": null_fraction, "keypoints": kp_path.name,
                 "confidence": conf_path.name, "detections": RAW_FILE, "masks": "masks_left" if mask_dir else None})
    atomic_write_json(out_dir / "detect.json", report, end="", indent=2)
    return DetectResult(out_dir, kp_path, conf_path, mask_dir, len(idx), source.get("frames_per_s") or float("nan"),
                        null_fraction, report["ids"])
