"""The files of a detection folder: which names each view writes (:func:`side_files`) and the detector's own
output before any threshold (:class:`RawDetections`, ``detections.npz``), read back with checks that name
the file."""

from __future__ import annotations

import dataclasses
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from surgcalib.errors import ConfigError, DataError
from surgcalib.io import atomic_path
from surgcalib.perception.layout import DETECTED_IDS, TIP_SLOTS
from surgcalib.perception.prior import TipPeaks


def side_files(side: str) -> dict[str, str]:
    """The names a detection of ``side``'s view writes in its folder (the left view's are the module
    docstring's; the right's carry ``right``)."""
    if side not in ("left", "right"):
        raise ConfigError(f"detect: side must be left or right, got {side!r}")
    tag = "" if side == "left" else "_right"
    return {"keypoints": f"keypoints_{side}.yaml", "confidence": f"keypoints_{side}_confidence.yaml",
            "masks": f"masks_{side}", "raw": f"detections{tag}.npz", "report": f"detect{tag}.json"}


#: the detector's own output in a detection folder (:class:`RawDetections`), left view
RAW_FILE = side_files("left")["raw"]


@dataclass
class RawDetections:
    """The detector's own output on a run of frames: before a calibration's prior, a threshold or ids.

    Kept in a detection folder as :data:`RAW_FILE`, so that the tips can be chosen again with a
    calibration, or written with another threshold, without running the network again
    (:func:`~surgcalib.perception.detect.redetect_recording`).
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
