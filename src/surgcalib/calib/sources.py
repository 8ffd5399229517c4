"""Where ``calibrate`` takes its keypoints and masks from, when not the recording's own.

- :func:`keypoints_from_file`: a detections file in the SurgPose keypoint YAML format (raw pixels of
  the left camera, e.g. written by ``surgcalib detect``), mapped exactly as the loader maps labels:
  resized to the working size by the pixel-centre rule, then undistorted with the working-size ``K``.
- :func:`mask_reader`: ``DIR/frame{N}.png`` masks (0 background, value = arm number) at the raw image
  size, resized (nearest) and undistorted (nearest) like the recording's frames.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from surgcalib.data.recording import read_mask_png, to_working_pixels
from surgcalib.data.yaml_io import frame_mapping, load_yaml
from surgcalib.errors import DataError


def _working_camera(recording) -> tuple[np.ndarray, np.ndarray]:
    """(K, dist) of the left camera at the working size, before undistortion."""
    cam = recording.raw_camera.resized(recording.size)
    return np.asarray(cam.K_left, np.float64), np.asarray(cam.dist_left, np.float64)


def keypoints_from_file(path: str | Path, recording) -> np.ndarray:
    """``[N, 14, 2]`` keypoints (NaN = missing) of ``path`` in the recording's working pixels."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: keypoints file not found")
    frames = frame_mapping(load_yaml(path), path)
    out = np.full((recording.n_frames, 14, 2), np.nan)
    for n, pts in frames.items():
        if not 0 <= n < recording.n_frames:
            continue
        if pts is None:
            continue
        if not isinstance(pts, dict):
            raise DataError(f"{path}: frame {n}: expected a mapping id -> [x, y] or null")
        for key, uv in pts.items():
            try:
                kid = int(key)
            except (TypeError, ValueError):
                raise DataError(f"{path}: frame {n}: keypoint id {key!r} is not an integer") from None
            if uv is None or not 1 <= kid <= 14:
                continue
            if not isinstance(uv, (list, tuple)) or len(uv) < 2:
                raise DataError(f"{path}: frame {n}, id {kid}: expected [x, y], got {uv!r}")
            out[n, kid - 1] = [float(uv[0]), float(uv[1])]
    K, dist = _working_camera(recording)
    out = to_working_pixels(out, recording.raw_size, recording.size, K, dist, recording.undistorted)
    return out


def mask_reader(folder: str | Path, recording) -> Callable[[int], np.ndarray | None]:
    """``n -> uint8 [H, W]`` reading ``folder/frame{n}.png`` into the recording's working geometry."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: mask folder not found")
    maps = None
    if recording.undistorted:
        K, dist = _working_camera(recording)
        maps = cv2.initUndistortRectifyMap(K, dist, None, K, tuple(recording.size), cv2.CV_32FC1)

    def read(n: int) -> np.ndarray | None:
        m = read_mask_png(folder / f"frame{int(n)}.png", n)
        if m is None:
            return None
        if tuple(m.shape[::-1]) != tuple(recording.size):
            m = cv2.resize(m, tuple(recording.size), interpolation=cv2.INTER_NEAREST)
        if maps is not None:
            m = cv2.remap(m, maps[0], maps[1], interpolation=cv2.INTER_NEAREST)
        return m.astype(np.uint8)

    return read
