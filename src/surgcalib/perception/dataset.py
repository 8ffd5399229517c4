"""Training frames gathered from recordings, held in memory at the network's input size.

Keypoint labels come from the recording (its ``keypoints_left.yaml``, via the loader); masks from the
recording's ``masks_left/`` where present (the twin writes them) or else from a user's mask folder
(what ``surgcalib segment`` or ``detect`` wrote: ``masks_left/frame{N}.png`` at the raw size).
Frames are decoded once, resized to the input size (``INTER_AREA``) and kept as ``uint8``: 320x256
costs 0.25 MB a frame. For the jaw-tip refiner (:mod:`~surgcalib.perception.refine_train`) a second copy is
kept at ``tip_size`` (its zoom times the input size: 400x320 at the default zoom costs 0.4 MB a frame)
with the tips there.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from surgcalib.data.working import WorkingGeometry
from surgcalib.perception.io import mask_path, read_mask
from surgcalib.perception.layout import (
    DETECTED_IDS,
    TIP_IDS,
    channel_peaks,
    mask_values_to_classes,
)


@dataclass
class FrameSet:
    """Frames, class masks and keypoint peaks of the training data.

    Attributes:
        images: ``uint8 [N, H, W, 3]`` RGB at the input size.
        masks: ``uint8 [N, H, W]`` classes 0/1/2 (zeros where ``has_mask`` is False).
        has_mask: ``[N]`` bool.
        peaks: ``float32 [N, C, 2, 2]`` keypoints by heatmap channel, input pixels, NaN = missing.
        source: ``[N, 2]`` int (video, frame) of each sample.
        tip_images: ``uint8 [N, H2, W2, 3]`` at ``tip_size``, or None when not collected.
        tip_points: ``float32 [N, 2, 2, 2]`` per frame, arm (PSM1, PSM3) and tip the labelled jaw tips at
            ``tip_size`` (NaN = missing), or None.
    """

    images: np.ndarray
    masks: np.ndarray
    has_mask: np.ndarray
    peaks: np.ndarray
    source: np.ndarray
    tip_images: np.ndarray | None = None
    tip_points: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.images)


@dataclass
class _Sample:
    """One training frame at the input size (and at the tip refiner's size where collected)."""

    image: np.ndarray
    mask: np.ndarray | None
    peaks: np.ndarray
    source: tuple[int, int]
    tip_image: np.ndarray | None = None
    tip_points: np.ndarray | None = None


def frames_from_recordings(recordings, input_size: tuple[int, int], mask_dirs: dict[int, Path] | None = None,
                           frame_step: int = 1, max_frames: int | None = None, progress: bool = True,
                           tip_size: tuple[int, int] | None = None) -> FrameSet:
    """Collect labelled frames of several recordings.

    Frames, masks and keypoints go from a recording's working size to ``input_size`` (and ``tip_size``)
    by one :class:`~surgcalib.data.working.WorkingGeometry`, so that they stay aligned.

    Args:
        recordings: :class:`surgcalib.data.Recording` objects (any working size).
        input_size: network input (W, H).
        mask_dirs: video -> folder of ``frame{N}.png`` masks at the raw size, used for frames the
            recording itself has no mask for.
        frame_step: keep every ``frame_step``-th frame.
        max_frames: at most this many frames per recording (evenly spread), None = all.
        tip_size: also keep each frame and its jaw tips at this (W, H) for the tip refiner. Load the
            recordings at their raw size (or larger than this) so that nothing is upsampled.

    Returns:
        :class:`FrameSet` of the frames that have at least one labelled keypoint or a mask.
    """
    mask_dirs = mask_dirs or {}
    input_size = (int(input_size[0]), int(input_size[1]))
    tip_size = None if tip_size is None else (int(tip_size[0]), int(tip_size[1]))
    samples: list[_Sample] = []
    for rec in recordings:
        frames = _frame_indices(rec.n_frames, frame_step, max_frames)
        samples += _recording_samples(rec, frames, input_size, tip_size, mask_dirs.get(int(rec.video)), progress)
    return _frame_set(samples, input_size, tip_size)


def _frame_indices(n_frames: int, frame_step: int, max_frames: int | None) -> np.ndarray:
    """Every ``frame_step``-th frame, at most ``max_frames`` of them evenly spread."""
    frames = np.arange(0, n_frames, max(1, int(frame_step)))
    if max_frames is not None and len(frames) > max_frames:
        frames = frames[np.linspace(0, len(frames) - 1, max_frames).round().astype(int)]
    return frames


def _resizing(src: tuple[int, int], dst: tuple[int, int]) -> WorkingGeometry:
    """The geometry of a plain resize from ``src`` to ``dst`` pixels (no undistortion)."""
    return WorkingGeometry(native_size=tuple(src), size=dst, undistort=False, intrinsics={})


def _recording_samples(rec, frames: np.ndarray, input_size: tuple[int, int], tip_size: tuple[int, int] | None,
                       mask_dir: Path | None, progress: bool) -> list[_Sample]:
    """The samples of ``rec``'s ``frames`` that have a labelled keypoint or a mask."""
    ids0 = np.asarray(DETECTED_IDS) - 1
    to_input = _resizing(rec.size, input_size)
    to_tips = None if tip_size is None else _resizing(rec.size, tip_size)
    out = []
    for n, img in tqdm(rec.iter_frames(frames.tolist()), total=len(frames), desc=f"frames of video {rec.video}",
                       disable=not progress, leave=False):
        m = _working_mask(rec, n, mask_dir)
        kp = rec.kp_left[n]
        if not np.isfinite(kp[ids0]).all(-1).any() and m is None:
            continue
        sample = _Sample(np.ascontiguousarray(to_input.frame(img)), None if m is None else to_input.mask(m),
                         channel_peaks(to_input.points(kp).astype(np.float32)), (int(rec.video), int(n)))
        if to_tips is not None:
            sample.tip_image = np.ascontiguousarray(to_tips.frame(img))
            t = to_tips.points(kp).astype(np.float32)
            sample.tip_points = np.stack([t[[a - 1, b - 1]] for a, b in TIP_IDS])
        out.append(sample)
    return out


def _working_mask(rec, n: int, mask_dir: Path | None) -> np.ndarray | None:
    """Frame ``n``'s mask at the recording's working size: its own, else the one in ``mask_dir`` (raw size)."""
    m = rec.mask(n)
    if m is None and mask_dir is not None:
        m = read_mask(mask_dir, n)
        if m is not None:
            m = rec.geometry.mask(m, "left", mask_path(mask_dir, n))
    return m


def _frame_set(samples: list[_Sample], input_size: tuple[int, int], tip_size: tuple[int, int] | None) -> FrameSet:
    """The samples stacked, masks as classes (zeros where a frame has none)."""
    w, h = input_size
    if not samples:
        return FrameSet(np.zeros((0, h, w, 3), np.uint8), np.zeros((0, h, w), np.uint8), np.zeros(0, bool),
                        np.zeros((0, 8, 2, 2), np.float32), np.zeros((0, 2), int))
    masks = [np.zeros((h, w), np.uint8) if s.mask is None else mask_values_to_classes(s.mask) for s in samples]
    tips = (None, None)
    if tip_size is not None:
        tips = (np.stack([s.tip_image for s in samples]), np.stack([s.tip_points for s in samples]))
    return FrameSet(np.stack([s.image for s in samples]), np.stack(masks),
                    np.asarray([s.mask is not None for s in samples]), np.stack([s.peaks for s in samples]),
                    np.asarray([s.source for s in samples]), *tips)
