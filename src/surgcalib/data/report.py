"""What :func:`~surgcalib.data.recording.load_recording` decided and counted, for reports and ``evaluate``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from surgcalib.data.stereo import RotationDecision


@dataclass
class ArmReport:
    """What the loader decided and counted for one arm (frame counts over the ``n_frames`` images).

    Attributes:
        lag: frames applied (image ``n`` ↔ kinematics ``n + lag``).
        n_valid: frames with a kinematics sample after the lag.
        n_unpaired: frames whose sample ``n + lag`` is outside the kinematics or a gap of it (invalid).
        n_unused_samples: kinematics samples no image frame is paired with.
        n_no_labels_left / n_no_labels_right: frames without any label of this arm in that camera.
        n_tips_left / n_tips_right: frames with both jaw tips labelled in that camera.
        jaw_source: where the jaw angle came from, or why there is none.
    """

    lag: int
    n_valid: int
    n_unpaired: int
    n_unused_samples: int
    n_no_labels_left: int
    n_no_labels_right: int
    n_tips_left: int
    n_tips_right: int
    jaw_source: str


@dataclass
class LoadReport:
    """A structured record of every decision :func:`load_recording` took.

    Attributes:
        folder: the trajectory folder.
        frame_sources: side -> path of the video or frame folder (``None`` when absent).
        n_images: side -> frames in that source.
        n_kinematics: samples in ``api_cp_data.yaml`` (= ``api_jp_data.yaml``).
        n_labelled_frames: side -> frames in that keypoint file.
        n_frames: image frames of the recording.
        dropped: what was cut to align lengths, one sentence each.
        stereo: the R vs Rᵀ decision with both epipolar errors.
        lag_source: ``"argument"``, the lag file's path, or ``"none (0)"``.
        arms: arm -> :class:`ArmReport`.
        size, raw_size, undistorted: the working size, the ini's size, whether images were undistorted.
        notes: anything else worth telling a user.
        has_labels: whether the folder has ``keypoints_left.yaml`` (without it the labels are all NaN).
        kinematics_arms: every instrument arm of both kinematics files (loaded or not): what decides how
            keypoint ids are read (:func:`~surgcalib.data.recording.second_arm_ids`).
    """

    folder: Path
    frame_sources: dict[str, str | None]
    n_images: dict[str, int]
    n_kinematics: int
    n_labelled_frames: dict[str, int]
    n_frames: int
    dropped: list[str]
    stereo: RotationDecision
    lag_source: str
    arms: dict[str, ArmReport]
    size: tuple[int, int]
    raw_size: tuple[int, int]
    undistorted: bool
    notes: list[str] = field(default_factory=list)
    has_labels: bool = True
    kinematics_arms: tuple[str, ...] = ()

    def lines(self) -> list[str]:
        """Human-readable summary, one decision per line."""
        out = [(f"{self.folder}: {self.n_frames} frames at {self.size[0]}x{self.size[1]} "
                f"(raw {self.raw_size[0]}x{self.raw_size[1]}, {'undistorted' if self.undistorted else 'distorted'})"),
               (f"images {self.n_images}, kinematics {self.n_kinematics} samples, labelled frames "
                f"{self.n_labelled_frames}"),
               self.stereo.describe(), f"lag from {self.lag_source}"]
        out += [f"dropped: {d}" for d in self.dropped]
        for arm, r in self.arms.items():
            out.append(f"{arm}: lag {r.lag}, {r.n_valid} frames paired ({r.n_unpaired} unpaired, "
                       f"{r.n_unused_samples} samples unused), both tips labelled left {r.n_tips_left} / right "
                       f"{r.n_tips_right}, no labels left {r.n_no_labels_left} / right {r.n_no_labels_right}; "
                       f"jaw: {r.jaw_source}")
        out += self.notes
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return {"folder": str(self.folder), "frame_sources": self.frame_sources, "n_images": self.n_images,
                "n_kinematics": self.n_kinematics, "n_labelled_frames": self.n_labelled_frames,
                "n_frames": self.n_frames, "dropped": self.dropped,
                "stereo": {"choice": self.stereo.choice, "epipolar_px_R": self.stereo.epipolar_px_R,
                           "epipolar_px_RT": self.stereo.epipolar_px_RT, "n_pairs": self.stereo.n_pairs},
                "lag_source": self.lag_source, "arms": {a: vars(r) for a, r in self.arms.items()},
                "size": list(self.size), "raw_size": list(self.raw_size), "undistorted": self.undistorted,
                "notes": self.notes, "has_labels": self.has_labels}
