"""Writing and reading perception outputs in the project's on-disk formats.

- Keypoints: SurgPose ``keypoints_left.yaml`` layout (``../shared/docs/surgpose-format.md``): frame
  (int) -> id (int) -> ``[x, y]`` float pixels of the raw image, or ``null``.
- Confidences: the same layout with one float in [0, 1] per point (``keypoints_left_confidence.yaml``).
- Masks: ``masks_left/frame{N}.png``, uint8, 0 background, value = arm number (``docs/conventions.md``).

Reading goes through the SurgPose readers (:mod:`surgcalib.data.surgpose`), so a file is held to the
same rules here as in the loader and ``calibrate``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

from surgcalib.data.surgpose import mask_path, read_keypoints, read_mask_png
from surgcalib.errors import DataError
from surgcalib.io import atomic_path, atomic_write_text

__all__ = ["mask_path", "read_keypoints_yaml", "read_mask", "write_confidence_yaml", "write_keypoints_yaml",
           "write_mask"]

try:  # the C dumper is 10x faster for 1000-frame files
    _Dumper = yaml.CSafeDumper
except AttributeError:  # pragma: no cover - libyaml missing
    _Dumper = yaml.SafeDumper


def write_keypoints_yaml(path: str | Path, keypoints: dict[int, dict[int, list[float] | None]]) -> None:
    """Write SurgPose-format keypoints (block style, as PyYAML's ``yaml.dump``), atomically."""
    data = {int(f): {int(i): (None if v is None else [float(v[0]), float(v[1])]) for i, v in ids.items()}
            for f, ids in keypoints.items()}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, yaml.dump(data, Dumper=_Dumper, sort_keys=True, default_flow_style=None))


def write_confidence_yaml(path: str | Path, confidence: dict[int, dict[int, float]]) -> None:
    """Write per-point confidences in the keypoint file's layout, atomically."""
    data = {int(f): {int(i): round(float(c), 4) for i, c in ids.items()} for f, ids in confidence.items()}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, yaml.dump(data, Dumper=_Dumper, sort_keys=True))


def write_mask(mask_dir: str | Path, frame: int, values: np.ndarray) -> None:
    """Write one ``masks_left/`` PNG (values 0/1/3), atomically.

    Args:
        values: ``uint8 [H, W]`` arm numbers (0 background).
    """
    path = mask_path(mask_dir, frame)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, keep_suffix=True) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(values, dtype=np.uint8)):
            raise DataError(f"{path}: could not write the mask PNG")


def read_mask(mask_dir: str | Path, frame: int) -> np.ndarray | None:
    """``mask_dir/frame{N}.png`` as stored (``uint8 [H, W]``, native size); None when it does not exist."""
    return read_mask_png(mask_path(mask_dir, frame), frame)


def read_keypoints_yaml(path: str | Path, n_frames: int) -> np.ndarray:
    """Read a SurgPose-format keypoint file (labels or ``detect`` output) into an array.

    Args:
        path: ``keypoints_left.yaml``-style file.
        n_frames: frames of the video it belongs to (rows of the result); up to
            :data:`~surgcalib.data.surgpose.MAX_LENGTH_GAP` frames past them are left out, more is an error.

    Returns:
        ``[n_frames, 14, 2]`` pixels as in the file, NaN where missing or null.
    """
    return read_keypoints(Path(path), n_frames)[0]
