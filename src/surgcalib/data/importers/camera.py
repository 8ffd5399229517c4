"""The stereo camera of an import, from the two cameras' calibrations (ROS ``camera_info``).

Raw (distorted) images: ``K`` and ``D`` are each camera's own; the extrinsics come from the
rectification: ``R1``, ``R2`` rotate each raw camera into the common rectified frame, in which the right
camera sits at ``(Tx, 0, 0)`` with ``Tx = P2[0,3] / P2[0,0]`` (``= -B``, the baseline). Then
``X_right = R2ᵀ R1 X_left + R2ᵀ (Tx, 0, 0)``. Rectified images: ``K = P[:, :3]``, no distortion and
``(I, (Tx, 0, 0))`` (``../shared/docs/dvrk-recordings.md``). Conventions: ``docs/conventions.md``.

A camera file for the video + CSV import is either a ``StereoCalibrationDVRK.ini`` or a YAML/JSON
mapping ``{left: CAMERA, right: CAMERA}`` where ``CAMERA`` is a ROS camera-calibration YAML
(``image_width``, ``image_height``, ``camera_matrix``, ``distortion_coefficients``,
``rectification_matrix``, ``projection_matrix``, each matrix a list or ``{data: [...]}``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from surgcalib.data.importers.messages import OPENCV_MODELS, CameraInfo, camera_info_arrays
from surgcalib.data.stereo import StereoCamera, read_stereo_ini
from surgcalib.data.yaml_io import load_yaml
from surgcalib.errors import DataError

_CALIBRATION_KEYS = ("image_width", "image_height", "camera_matrix", "distortion_coefficients",
                     "rectification_matrix", "projection_matrix")


def stereo_from_infos(left: CameraInfo, right: CameraInfo, rectified: bool, where: str) -> StereoCamera:
    """The stereo pair of the module docstring from both cameras' infos (``rectified``: the images are)."""
    if left.size != right.size:
        raise DataError(f"{where}: left camera is {left.size[0]}x{left.size[1]} but right is "
                        f"{right.size[0]}x{right.size[1]}")
    tx = right.P[0, 3] / right.P[0, 0] - left.P[0, 3] / left.P[0, 0]
    if tx == 0.0:
        raise DataError(f"{where}: the right camera's P[0,3] is 0: the camera infos hold no stereo calibration")
    offset = np.array([tx, 0.0, 0.0])
    if rectified:
        zero = np.zeros(8)
        return StereoCamera(left.P[:, :3].copy(), zero, right.P[:, :3].copy(), zero.copy(), np.eye(3), offset,
                            left.size)
    return StereoCamera(left.K, left.D, right.K, right.D, right.R.T @ left.R, right.R.T @ offset, left.size)


def read_camera_file(path: Path) -> StereoCamera:
    """A camera file of the module docstring (ini or YAML/JSON with ``left`` and ``right``)."""
    if path.suffix.lower() == ".ini":
        return read_stereo_ini(path)
    data = load_yaml(path)
    if not isinstance(data, dict) or not {"left", "right"} <= set(data):
        raise DataError(f"{path}: expected a mapping with 'left' and 'right' camera calibrations "
                        f"(ROS camera-calibration YAML: {', '.join(_CALIBRATION_KEYS)})")
    left, right = (_calibration(data[side], path, side) for side in ("left", "right"))
    return stereo_from_infos(left, right, rectified=False, where=str(path))


def _matrix(value: Any) -> Any:
    """A calibration YAML matrix: a list, or ``{rows, cols, data: [...]}``."""
    return value.get("data") if isinstance(value, dict) else value


def _calibration(entry: Any, path: Path, side: str) -> CameraInfo:
    where = f"{path} [{side}]"
    if not isinstance(entry, dict):
        raise DataError(f"{where}: expected a camera calibration mapping, got {type(entry).__name__}")
    missing = [k for k in _CALIBRATION_KEYS if k not in entry]
    if missing:
        raise DataError(f"{where}: missing {', '.join(missing)}")
    model = str(entry.get("distortion_model", "plumb_bob"))
    if model not in OPENCV_MODELS:
        raise DataError(f"{where}: distortion model {model!r} is not supported (expected plumb_bob or "
                        f"rational_polynomial)")
    size = (int(entry["image_width"]), int(entry["image_height"]))
    values = [_matrix(entry[k]) for k in _CALIBRATION_KEYS[2:]]
    return camera_info_arrays(size, *values, model, where)
