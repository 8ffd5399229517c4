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

import cv2
import numpy as np
from tqdm import tqdm

from surgcalib.perception.io import read_mask
from surgcalib.perception.layout import (
    DETECTED_IDS,
    TIP_IDS,
    channel_peaks,
    mask_values_to_classes,
    rescale_points,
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


def _resize_mask(m: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if (m.shape[1], m.shape[0]) != size:
        m = cv2.resize(m, size, interpolation=cv2.INTER_NEAREST)
    return m


def frames_from_recordings(recordings, input_size: tuple[int, int], mask_dirs: dict[int, Path] | None = None,
                           frame_step: int = 1, max_frames: int | None = None, progress: bool = True,
                           tip_size: tuple[int, int] | None = None) -> FrameSet:
    """Collect labelled frames of several recordings.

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
    tip_size = None if tip_size is None else (int(tip_size[0]), int(tip_size[1]))
    images, masks, has, peaks, src, tip_images, tip_points = [], [], [], [], [], [], []
    ids0 = np.asarray(DETECTED_IDS) - 1
    w, h = input_size
    for rec in recordings:
        frames = np.arange(0, rec.n_frames, max(1, int(frame_step)))
        if max_frames is not None and len(frames) > max_frames:
            frames = frames[np.linspace(0, len(frames) - 1, max_frames).round().astype(int)]
        kp = rec.kp_left
        mdir = mask_dirs.get(int(rec.video))
        it = rec.iter_frames(frames.tolist())
        for n, img in tqdm(it, total=len(frames), desc=f"frames of video {rec.video}", disable=not progress,
                           leave=False):
            m = rec.mask(n)
            if m is None and mdir is not None:
                m = read_mask(mdir, n)
                if m is not None:
                    m = _resize_mask(m, rec.size)
            labelled = np.isfinite(kp[n, ids0]).all(-1).any()
            if not labelled and m is None:
                continue
            fh, fw = img.shape[:2]
            if tip_size is not None:
                big = img if (fw, fh) == tip_size else cv2.resize(img, tip_size, interpolation=cv2.INTER_AREA)
                tip_images.append(np.ascontiguousarray(big))
                t = rescale_points(kp[n].astype(np.float32), (fw, fh), tip_size)
                tip_points.append(np.stack([t[[a - 1, b - 1]] for a, b in TIP_IDS]))
            if (fw, fh) != (w, h):
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            images.append(np.ascontiguousarray(img))
            k = rescale_points(kp[n].astype(np.float32), (fw, fh), (w, h))
            peaks.append(channel_peaks(k))
            if m is not None:
                masks.append(mask_values_to_classes(_resize_mask(m, (w, h))))
                has.append(True)
            else:
                masks.append(np.zeros((h, w), np.uint8))
                has.append(False)
            src.append((int(rec.video), int(n)))
    if not images:
        return FrameSet(np.zeros((0, h, w, 3), np.uint8), np.zeros((0, h, w), np.uint8), np.zeros(0, bool),
                        np.zeros((0, 8, 2, 2), np.float32), np.zeros((0, 2), int))
    tips = (np.stack(tip_images), np.stack(tip_points)) if tip_size is not None else (None, None)
    return FrameSet(np.stack(images), np.stack(masks), np.asarray(has), np.stack(peaks), np.asarray(src), *tips)
