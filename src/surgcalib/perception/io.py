"""Writing and reading perception outputs in the project's on-disk formats.

- Keypoints: SurgPose ``keypoints_left.yaml`` layout (``../shared/docs/surgpose-format.md``): frame
  (int) -> id (int) -> ``[x, y]`` float pixels of the raw image, or ``null``.
- Confidences: the same layout with one float in [0, 1] per point (``keypoints_left_confidence.yaml``).
- Masks: ``masks_left/frame{N}.png``, uint8, 0 background, value = arm number (``docs/conventions.md``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

from surgcalib.errors import DataError
from surgcalib.io import atomic_path, atomic_write_text

try:  # the C dumper is 10x faster for 1000-frame files
    _Dumper = yaml.CSafeDumper
    _Loader = yaml.CSafeLoader
except AttributeError:  # pragma: no cover - libyaml missing
    _Dumper = yaml.SafeDumper
    _Loader = yaml.SafeLoader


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


def read_yaml(path: str | Path):
    """Load a YAML file (fast loader), with a :class:`DataError` naming the file on failure."""
    try:
        with open(path) as f:
            return yaml.load(f, Loader=_Loader)
    except (OSError, yaml.YAMLError) as exc:
        raise DataError(f"{path}: cannot read YAML ({exc})") from exc


def mask_path(mask_dir: str | Path, frame: int) -> Path:
    """``mask_dir/frame{N}.png`` (the SurgPose frame-naming rule, no zero padding)."""
    return Path(mask_dir) / f"frame{int(frame)}.png"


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
    """Read ``mask_dir/frame{N}.png`` as ``uint8 [H, W]``; None when the file does not exist."""
    path = mask_path(mask_dir, frame)
    if not path.is_file():
        return None
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None or m.ndim != 2:
        raise DataError(f"{path}: expected a one-channel uint8 PNG mask (0 = background, value = arm number)")
    return m


def read_keypoints_yaml(path: str | Path, n_frames: int) -> np.ndarray:
    """Read a SurgPose-format keypoint file (labels or ``detect`` output) into an array.

    Args:
        path: ``keypoints_left.yaml``-style file.
        n_frames: rows of the result; frames beyond it are an error.

    Returns:
        ``[n_frames, 14, 2]`` pixels as in the file, NaN where missing or null.
    """
    from surgcalib.data.yaml_io import frame_mapping, int_key, load_yaml

    path = Path(path)
    out = np.full((n_frames, 14, 2), np.nan)
    for frame, entry in frame_mapping(load_yaml(path), path).items():
        if frame >= n_frames:
            raise DataError(f"{path}: frame {frame} beyond the recording's {n_frames} frames")
        if entry is None:
            continue
        if not isinstance(entry, dict):
            raise DataError(f"{path}: frame {frame}: expected a mapping id -> [x, y], got {type(entry).__name__}")
        for key, value in entry.items():
            kid = int_key(key, path, f"frame {frame} keypoint id")
            if not 1 <= kid <= 14:
                raise DataError(f"{path}: frame {frame}: keypoint id {kid} outside 1..14")
            if value is None:
                continue
            try:
                out[frame, kid - 1] = np.asarray(value, dtype=np.float64).reshape(2)
            except (TypeError, ValueError) as exc:
                raise DataError(f"{path}: frame {frame}, id {kid}: expected [x, y], got {value!r}") from exc
    return out
