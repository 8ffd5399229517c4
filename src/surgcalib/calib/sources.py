"""Where ``calibrate`` takes its keypoints and masks from, when not the recording's own.

Both are read by the SurgPose readers (:mod:`surgcalib.data.surgpose`) and mapped by the recording's
:class:`~surgcalib.data.working.WorkingGeometry`, the same rules and mapping as the recording's labels
and masks:

- :func:`keypoints_from_file`: a detections file in the SurgPose keypoint YAML format (native pixels of
  the left camera, e.g. written by ``surgcalib detect``).
- :func:`mask_reader`: ``DIR/frame{N}.png`` masks (0 background, value = arm number) at the native size.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from surgcalib.data.surgpose import mask_path, read_mask_png
from surgcalib.errors import DataError


def keypoints_from_file(path: str | Path, recording) -> np.ndarray:
    """``[N, 14, 2]`` keypoints (NaN = missing) of ``path`` in the recording's working pixels."""
    return recording.read_keypoints(path, "left")


def mask_reader(folder: str | Path, recording) -> Callable[[int], np.ndarray | None]:
    """``n -> uint8 [H, W]`` reading ``folder/frame{n}.png`` into the recording's working geometry."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: mask folder not found")

    def read(n: int) -> np.ndarray | None:
        path = mask_path(folder, n)
        m = read_mask_png(path, n)
        return None if m is None else recording.geometry.mask(m, "left", path)

    return read
