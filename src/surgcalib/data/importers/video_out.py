"""The written frames as ``regular/{left,right}_video.mp4``, in stamp order, with a progress bar.

A source yields its images in its own order (a bag's receive order); frames wanted earlier in stamp
order than they arrive are held until their turn, so only the out-of-order ones are kept in memory.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from surgcalib.data.importers.source import ImportSource
from surgcalib.errors import DataError

_DEFAULT_FPS = 30.0


def video_fps(stamps: np.ndarray) -> float:
    """The frame rate written into the videos: the median rate of the written frames' stamps."""
    if len(stamps) < 2:
        return _DEFAULT_FPS
    return float(1e9 / np.median(np.diff(stamps)))


def write_videos(folder: Path, source: ImportSource, left: np.ndarray, right: np.ndarray | None,
                 stamps: np.ndarray, progress: bool = True) -> float:
    """Write ``left_video.mp4`` (and ``right_video.mp4``) of the source indices ``left`` / ``right`` ``[N]``
    into ``folder``; returns the frame rate written."""
    folder.mkdir(parents=True, exist_ok=True)
    fps = video_fps(stamps)
    sides = {"left": left} if right is None else {"left": left, "right": right}
    with tqdm(total=len(left) * len(sides), desc="import", unit="frame", disable=not progress) as bar:
        for side, indices in sides.items():
            _write_side(folder / f"{side}_video.mp4", source, side, indices, fps, bar)
    return fps


def _write_side(path: Path, source: ImportSource, side: str, indices: np.ndarray, fps: float, bar: tqdm) -> None:
    positions: dict[int, list[int]] = {}
    for k, i in enumerate(indices.tolist()):
        positions.setdefault(i, []).append(k)
    W, H = source.camera.size
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    if not writer.isOpened():
        raise DataError(f"{path}: OpenCV cannot open an mp4v video writer")
    pending: dict[int, np.ndarray] = {}
    done = 0
    try:
        for i, rgb in source.frames(side, sorted(positions)):
            if rgb.shape[:2] != (H, W):
                raise DataError(f"{source.name}: {side} image {i} is {rgb.shape[1]}x{rgb.shape[0]} but the camera "
                                f"calibration is {W}x{H}")
            for k in positions[i]:
                pending[k] = rgb
            while done in pending:
                writer.write(cv2.cvtColor(pending.pop(done), cv2.COLOR_RGB2BGR))
                done += 1
                bar.update(1)
    finally:
        writer.release()
    if done != len(indices):
        raise DataError(f"{source.name}: {side} images ended after {done} of the {len(indices)} frames to write "
                        f"(truncated)")
