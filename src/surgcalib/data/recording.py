"""``load_recording``: one SurgPose trajectory folder as a :class:`Recording` (the one way data enters).

What is read (format: ``../shared/docs/surgpose-format.md``; conventions: ``docs/conventions.md``):

- ``StereoCalibrationDVRK.ini`` → :class:`~surgcalib.data.stereo.StereoCamera` (T mm → m). ``R`` vs
  ``Rᵀ`` is decided by the epipolar error of the labelled left/right keypoint pairs and recorded.
- the kinematics, keypoint, gripper-angle and mask files, by the readers and rules of
  :mod:`surgcalib.data.surgpose`. The keypoint files and ``gripper_angle.yaml`` are optional: without
  ``keypoints_left.yaml`` the labels are all NaN and ``has_labels`` is False (what needs ground truth
  calls :meth:`Recording.require_labels`), without ``keypoints_right.yaml`` there are no stereo labels,
  without the gripper file no jaw angle; the report says so.
- arms: every instrument arm (PSM1, PSM2, PSM3: :mod:`surgcalib.arms`) of the kinematics files.
- frames: see :mod:`surgcalib.data.video` for the layouts; ``masks_left/`` / ``masks_right/`` optional.

Working size and undistortion: frames, masks and labels are mapped to the working pixels by one
:class:`~surgcalib.data.working.WorkingGeometry`; with ``undistort=True`` the recording's camera has
zero distortion. Frame counts and the lag: :mod:`surgcalib.data.pairing`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from surgcalib.arms import check_arm
from surgcalib.data.pairing import (
    LagSpec,
    arm_report,
    count_frames,
    pair_arm,
    resolve_lag,
)
from surgcalib.data.report import ArmReport, LoadReport
from surgcalib.data.stereo import (
    INI_NAME,
    StereoCamera,
    decide_rotation,
    read_stereo_ini,
)
from surgcalib.data.surgpose import (
    ARM_KEYPOINT_IDS,
    N_KEYPOINT_IDS,
    TIP_IDS,
    Kinematics,
    mask_path,
    read_gripper_angles,
    read_keypoints,
    read_kinematics,
    read_mask_png,
    sample_gaps,
    video_folder_name,
)
from surgcalib.data.video import FrameSource, VideoSource, find_frames, open_frames
from surgcalib.data.working import SIDES, WorkingGeometry, check_side
from surgcalib.errors import DataError

__all__ = ["ARM_KEYPOINT_IDS", "DEFAULT_SIZE", "TIP_IDS", "ArmReport", "LagSpec", "LoadReport", "Recording",
           "load_recording", "video_folder_name"]

DEFAULT_SIZE = (640, 512)
LABELS_NAME = "keypoints_left.yaml"
NO_LABELS_NOTE = (f"no {LABELS_NAME}: no labels (keypoints all missing); detection, segmentation and "
                  "calibration from a detections file work, evaluation and calibration from labels do not")


@dataclass
class Recording:
    """One trajectory: cameras, per-arm kinematics paired with the images, labels, frames on demand.

    Per-arm arrays are dicts keyed by arm name; ``N = n_frames`` image frames, ``M`` kinematics samples.
    Frames whose kinematics are unpaired (``valid`` False) hold NaN in ``joints``/``jaw``/``cp``.

    Attributes:
        root, video, folder: data root, trajectory number, its folder.
        size, raw_size: ``(W, H)`` working and raw (ini) sizes.
        camera: stereo pair at the working size (zero distortion when ``undistorted``).
        raw_camera: the ini's cameras at ``raw_size`` (with the decided ``R``).
        undistorted: whether frames/masks/labels were undistorted.
        n_frames: ``N``.
        arms: arm names loaded.
        joints: arm -> ``[N, 6]`` reported q1..q6 (rad, q3 in m).
        jaw: arm -> ``[N]`` jaw opening (rad, as recorded, not clamped; NaN for a sample the gripper file
            has no value for) or ``None`` without gripper_angle.
        cp: arm -> ``[N, 4, 4]`` reported measured_cp (m).
        valid: arm -> ``[N]`` bool, kinematics paired after the lag.
        lag: arm -> lag in frames.
        raw_joints, raw_jaw, raw_cp: the same as recorded (``M`` samples, before pairing; a gap's sample NaN).
        kp_left, kp_right: ``[N, N_KEYPOINT_IDS, 2]`` labels at the working size, NaN when missing (index
            id - 1; every arm's ids, :mod:`surgcalib.arms`); all NaN without the keypoint file.
        has_labels: whether the folder has ``keypoints_left.yaml`` (see :meth:`require_labels`).
        report: :class:`LoadReport`.
        geometry: the native -> working mapping of points, masks and frames.
    """

    root: Path
    video: int
    folder: Path
    size: tuple[int, int]
    raw_size: tuple[int, int]
    camera: StereoCamera
    raw_camera: StereoCamera
    undistorted: bool
    n_frames: int
    arms: tuple[str, ...]
    joints: dict[str, np.ndarray]
    jaw: dict[str, np.ndarray | None]
    cp: dict[str, np.ndarray]
    valid: dict[str, np.ndarray]
    lag: dict[str, int]
    raw_joints: dict[str, np.ndarray]
    raw_jaw: dict[str, np.ndarray | None]
    raw_cp: dict[str, np.ndarray]
    kp_left: np.ndarray
    kp_right: np.ndarray
    has_labels: bool
    report: LoadReport
    geometry: WorkingGeometry = field(repr=False)
    _sources: dict[str, FrameSource | None] = field(repr=False, default_factory=dict)

    def frame(self, n: int, side: str = "left") -> np.ndarray:
        """Image frame ``n`` of ``side`` as read-only ``uint8 [H, W, 3]`` RGB at the working size."""
        return self._source(side).frame(self._check_frame(n))

    def iter_frames(self, indices: Iterable[int] | None = None, side: str = "left") -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(n, frame)`` for ``indices`` (default: all), decoding one at a time."""
        for n in range(self.n_frames) if indices is None else indices:
            yield int(n), self.frame(int(n), side)

    def mask(self, n: int, side: str = "left") -> np.ndarray | None:
        """``masks_{side}/frame{n}.png`` as ``uint8 [H, W]`` at the working size (0 background, value =
        arm number), or ``None`` when the recording has no mask for that frame."""
        path = mask_path(self.folder / f"masks_{side}", self._check_frame(n))
        m = read_mask_png(path, n)
        return None if m is None else self.geometry.mask(m, side, path)

    def read_keypoints(self, path: str | os.PathLike, side: str = "left") -> np.ndarray:
        """``[N, N_KEYPOINT_IDS, 2]`` working pixels of a keypoint file of ``side``'s camera (labels or detections).

        The file is checked against that camera's video (:func:`~surgcalib.data.surgpose.read_keypoints`);
        frames of the video past the recording (the one-frame alignment) are left out.
        """
        working, _, _, note = _working_keypoints(Path(path), self.report.n_images, self.n_frames, self.geometry,
                                                 side, self.report.kinematics_arms or self.arms)
        if note and note not in self.report.notes:
            self.report.notes.append(note)
        return working

    def with_keypoints(self, left: np.ndarray, right: np.ndarray | None = None) -> Recording:
        """The same recording with ``left`` (and ``right``; default all missing) ``[N, N_KEYPOINT_IDS, 2]``
        working-pixel keypoints in place of its labels, e.g. detections (:meth:`read_keypoints`) for what
        reads ``kp_left`` / ``kp_right`` such as the lag estimate. ``has_labels`` still describes the folder."""
        shape = self.kp_left.shape
        right = np.full(shape, np.nan) if right is None else right
        for side, kp in (("left", left), ("right", right)):
            if np.shape(kp) != shape:
                raise DataError(f"{self.folder}: {side} keypoints of shape {np.shape(kp)}, expected {shape}")
        return replace(self, kp_left=np.asarray(left, np.float64), kp_right=np.asarray(right, np.float64))

    def require_labels(self, what: str) -> None:
        """Raise a :class:`DataError` naming the folder and the missing file unless the recording has
        hand labels; ``what`` is the step that needs them (e.g. ``"evaluate"``)."""
        if not self.has_labels:
            raise DataError(f"{self.folder}: no {LABELS_NAME}: {what} needs the recording's keypoint labels "
                            "(ground truth); this recording has none")

    def has_frames(self, side: str = "left") -> bool:
        """Whether the recording has ``side``'s video or frame folder."""
        return self._sources.get(check_side(side)) is not None

    def has_masks(self, side: str = "left") -> bool:
        """Whether a ``masks_{side}/`` folder exists."""
        return (self.folder / f"masks_{side}").is_dir()

    def keypoint_ids(self, arm: str) -> tuple[int, ...]:
        """Keypoint ids of ``arm`` (PSM1 1..7, PSM3 8..14, PSM2 15..21: :mod:`surgcalib.arms`)."""
        return ARM_KEYPOINT_IDS[arm]

    def tip_ids(self, arm: str) -> tuple[int, int]:
        """The jaw-tip ids of ``arm``."""
        return TIP_IDS[arm]

    def close(self) -> None:
        """Release video handles (frames can still be read afterwards; files reopen)."""
        for src in self._sources.values():
            if src is not None:
                src.close()

    def _check_frame(self, n: int) -> int:
        if not 0 <= n < self.n_frames:
            raise DataError(f"{self.folder}: frame {n} out of range (0..{self.n_frames - 1})")
        return n

    def _source(self, side: str) -> FrameSource:
        src = self._sources.get(check_side(side))
        if src is None:
            raise DataError(f"{self.folder}: no {side} frames in this recording")
        return src


def _trajectory_folder(root: str | os.PathLike, video: int | str) -> tuple[Path, int, Path]:
    """``(root, video, folder)``; a trajectory folder given as ``root`` is accepted when it is ``video``'s."""
    root, video = Path(root), int(video)
    folder = root / video_folder_name(video)
    if not folder.is_dir() and root.name == video_folder_name(video) and (root / "api_cp_data.yaml").is_file():
        folder, root = root, root.parent
    if not folder.is_dir():
        raise DataError(f"{folder}: trajectory folder not found (video {video} under {root})")
    return root, video, folder


def _select_arms(kin: Kinematics, arms: Iterable[str] | None, folder: Path, notes: list[str]) -> list[str]:
    """The arms to load: those asked for (each must be in the kinematics and be an instrument arm), or
    every instrument arm of the kinematics. What is left out (an ECM, an arm in one file only) and the
    arms' gaps go into ``notes``."""
    available = kin.arms
    if kin.others:
        notes.append(f"not loaded: {', '.join(kin.others)} (not instrument arms: {', '.join(ARM_KEYPOINT_IDS)})")
    for arm, where in kin.one_file_only.items():
        notes.append(f"not loaded: {arm} (only in {where}; an arm needs both kinematics files)")
    if arms is None:
        arm_list = list(available)
        if not arm_list:
            raise DataError(f"{folder}: api_cp_data.yaml/api_jp_data.yaml hold no instrument arm in both files "
                            f"(have {sorted(set(kin.cp) | set(kin.jp) | set(kin.others))}, expected some of "
                            f"{', '.join(ARM_KEYPOINT_IDS)})")
    else:
        arm_list = [str(a) for a in arms]
        for arm in arm_list:
            check_arm(arm, f"{folder}: arm")
            if arm not in available:
                raise DataError(f"{folder}: arm {arm} not in api_cp_data.yaml/api_jp_data.yaml (have {available}"
                                " in both files)")
    for arm in arm_list:
        gaps = np.flatnonzero(sample_gaps(kin.cp[arm], kin.jp[arm]))
        if gaps.size:
            notes.append(f"{arm}: {gaps.size} kinematics sample(s) without a value (null or NaN in "
                         f"api_cp_data.yaml/api_jp_data.yaml, first {gaps[0]}): the frames they pair are unpaired")
    return arm_list


def _open_sources(folder: Path, geometry: WorkingGeometry, notes: list[str]) -> dict[str, FrameSource | None]:
    """Both cameras' frames (the right one optional: a right source that cannot be opened is noted and
    left out), checked against the ini's image size."""
    sources: dict[str, FrameSource | None] = {}
    for side in SIDES:
        try:
            src, skipped = open_frames(folder, side, geometry.frame_transform(side))
            notes.extend(skipped)
        except DataError as exc:
            if side == "left":
                raise
            if find_frames(folder, side):
                notes.append(f"right frames not used: {exc}")
            src = None
        if src is not None and src.size != geometry.native_size:
            raise DataError(f"{src.path}: frames are {src.size[0]}x{src.size[1]}, but {INI_NAME} says "
                            f"res {geometry.native_size[0]}x{geometry.native_size[1]}")
        if isinstance(src, VideoSource):
            src.check_last_frame()
        sources[side] = src
    return sources


def _video_length(n_images: dict[str, int], side: str) -> int:
    """Frames of ``side``'s video (the left one's when that camera has no frames)."""
    return n_images.get(side, n_images["left"])


def _working_keypoints(path: Path, n_images: dict[str, int], n_frames: int, geometry: WorkingGeometry,
                       side: str, arms: Iterable[str]) -> tuple[np.ndarray, np.ndarray, int, str | None]:
    """``(working [N, ids, 2], native [n_video, ids, 2], span, note)`` of one camera's keypoint file, its
    ids read as :func:`second_arm_ids` says for the recording's ``arms``."""
    native, span = read_keypoints(path, _video_length(n_images, side))
    native, note = second_arm_ids(native, arms, path)
    return geometry.points(native[:n_frames], side), native, span, note


def second_arm_ids(kp: np.ndarray, arms: Iterable[str], path: Path) -> tuple[np.ndarray, str | None]:
    """``kp [..., N_KEYPOINT_IDS, 2]`` with SurgPose's ids of "the other arm" (8-14) moved to PSM2's ids when
    the kinematics files' instrument ``arms`` are PSM2 without PSM3 and the file labels ids 8-14 but none
    of PSM2's own; and the note that says so (None when nothing moved). SurgPose has no PSM2, so another
    rig's labeller following its table gives its second arm ids 8-14."""
    arms = set(arms)
    psm3 = np.asarray(ARM_KEYPOINT_IDS["PSM3"]) - 1
    psm2 = np.asarray(ARM_KEYPOINT_IDS["PSM2"]) - 1
    if "PSM2" not in arms or "PSM3" in arms or not np.isfinite(kp[..., psm3, :]).any() or \
            np.isfinite(kp[..., psm2, :]).any():
        return kp, None
    out = kp.copy()
    out[..., psm2, :] = kp[..., psm3, :]
    out[..., psm3, :] = np.nan
    return out, (f"{path.name}: ids 8-14 read as PSM2's (the kinematics hold {', '.join(sorted(arms))}, "
                 "no PSM3; SurgPose's ids of the other arm)")


def _labels(folder: Path, n_images: dict[str, int], n_frames: int, geometry: WorkingGeometry, dropped: list[str],
            notes: list[str], arms: list[str]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, int]]:
    """Working labels, native labels and the frames each file spans, per side (all NaN without the file)."""
    working, native, spans = {}, {}, {}
    for side in SIDES:
        path = folder / f"keypoints_{side}.yaml"
        if not path.is_file():
            native[side] = np.full((_video_length(n_images, side), N_KEYPOINT_IDS, 2), np.nan)
            working[side], spans[side] = native[side][:n_frames], 0
            notes.append(NO_LABELS_NOTE if side == "left" else
                         "no keypoints_right.yaml: no stereo labels (no triangulation, stereo R as written)")
            continue
        working[side], native[side], spans[side], note = _working_keypoints(path, n_images, n_frames, geometry,
                                                                             side, arms)
        if note:
            notes.append(note)
        if spans[side] > n_frames:
            which = f"frame {n_frames}" if spans[side] == n_frames + 1 else f"frames {n_frames}..{spans[side] - 1}"
            dropped.append(f"labels of {which} in keypoints_{side}.yaml (beyond the last image frame)")
    return working, native, spans


def _stereo_pairs(native: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``[M, 2]`` left and right native labels of the same frame and id (NaN rows included)."""
    n = min(len(native["left"]), len(native["right"]))
    return native["left"][:n].reshape(-1, 2), native["right"][:n].reshape(-1, 2)


def load_recording(root: str | os.PathLike, video: int | str, size: tuple[int, int] | None = DEFAULT_SIZE,
                   undistort: bool = False, lag: LagSpec = None, arms: Iterable[str] | None = None) -> Recording:
    """Load trajectory ``video`` of the SurgPose-format data root ``root``.

    Args:
        root: data root holding ``000000/``, ``000001/``, ... (a trajectory folder itself is accepted
            when ``video`` matches its name).
        video: trajectory number (``3`` → ``root/000003``).
        size: working ``(W, H)``; ``None`` keeps the raw (ini) size.
        undistort: undistort frames, masks and labels (the returned camera then has zero distortion).
        lag: ``None`` (the folder's ``surgcalib_lag.json`` if present, else 0), an int for every arm,
            ``{arm: int}``, or the path of a lag file (:mod:`surgcalib.data.lag_file`).
        arms: arms to load (default: every instrument arm in ``api_cp_data.yaml``).

    Returns:
        The :class:`Recording`; ``recording.report`` says what was decided and dropped.

    Raises:
        DataError: a missing file, truncated video, malformed YAML (with its line), lengths that differ by
            more than :data:`~surgcalib.data.surgpose.MAX_LENGTH_GAP`, inf or a non-number in the
            kinematics, a matrix that is not a rotation, an unknown arm; messages name file and frame.
            A ``null`` or NaN sample of an arm is a gap (its frames unpaired, noted in the report).
    """
    root, video, folder = _trajectory_folder(root, video)
    native_camera = read_stereo_ini(folder / INI_NAME)
    size = native_camera.size if size is None else (int(size[0]), int(size[1]))
    kin = read_kinematics(folder)
    dropped: list[str] = list(kin.dropped)
    notes: list[str] = []
    arm_list = _select_arms(kin, arms, folder, notes)
    geometry = WorkingGeometry.of(native_camera, size, undistort)
    sources = _open_sources(folder, geometry, notes)
    n_frames = count_frames(sources["left"], sources["right"], kin.n_samples, folder, dropped)
    n_images = {s: v.n_frames for s, v in sources.items() if v is not None}
    kp, native, spans = _labels(folder, n_images, n_frames, geometry, dropped, notes, kin.arms)
    if sources["right"] is None:
        notes.append("no right frames: stereo images unavailable (labels still used)")
    raw_camera, decision = decide_rotation(native_camera, *_stereo_pairs(native))
    lags, lag_source = resolve_lag(lag, folder, arm_list)
    jaws, jaw_sources = read_gripper_angles(root, folder, video, arm_list, kin.n_samples)
    paired = {a: pair_arm(kin.cp[a], kin.jp[a], jaws[a], lags[a], n_frames) for a in arm_list}
    report = LoadReport(
        folder=folder, frame_sources={s: (None if v is None else str(v.path)) for s, v in sources.items()},
        n_images=n_images, n_kinematics=kin.n_samples, n_labelled_frames=spans, n_frames=n_frames,
        dropped=dropped, stereo=decision, lag_source=lag_source, size=size, raw_size=geometry.native_size,
        undistorted=undistort, notes=notes, has_labels=(folder / LABELS_NAME).is_file(),
        kinematics_arms=tuple(kin.arms),
        arms={a: arm_report(a, paired[a], lags[a], kin.n_samples, kp["left"], kp["right"], jaw_sources[a])
              for a in arm_list})
    camera = raw_camera.resized(size)
    return Recording(
        root=root, video=video, folder=folder, size=size, raw_size=geometry.native_size,
        camera=camera.undistorted() if undistort else camera, raw_camera=raw_camera, undistorted=undistort,
        n_frames=n_frames, arms=tuple(arm_list), joints={a: p.joints for a, p in paired.items()},
        jaw={a: p.jaw for a, p in paired.items()}, cp={a: p.cp for a, p in paired.items()},
        valid={a: p.valid for a, p in paired.items()}, lag=lags, raw_joints={a: kin.jp[a] for a in arm_list},
        raw_jaw={a: jaws[a] for a in arm_list}, raw_cp={a: kin.cp[a] for a in arm_list}, kp_left=kp["left"],
        kp_right=kp["right"], has_labels=report.has_labels, report=report, geometry=geometry, _sources=sources)
