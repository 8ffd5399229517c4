"""``load_recording``: one SurgPose trajectory folder as a :class:`Recording` (the one way data enters).

What is read (format: ``../shared/docs/surgpose-format.md``; conventions: ``docs/conventions.md``):

- ``StereoCalibrationDVRK.ini`` → :class:`~surgcalib.data.stereo.StereoCamera` (T mm → m). ``R`` vs
  ``Rᵀ`` is decided by the epipolar error of the labelled left/right keypoint pairs and recorded.
- ``api_cp_data.yaml`` (``R`` 9 values row-major, ``t`` m) and ``api_jp_data.yaml`` (q1..q6) per arm.
- ``keypoints_{left,right}.yaml``: ``{frame: {id: [u, v] | null}}``, str or int keys, ids 1..14
  (the right file is optional: without it there are no stereo labels, and the report says so).
- ``gripper_angle.yaml`` (optional): ``{arm: [M-1 values]}`` in the folder, or at the data root keyed
  by video (``{"000003": {arm: [...]}}``, also ``3`` or ``"3"``). ``M-1`` values get the first value
  prepended; ``M`` values are used as they are.
- frames: see :mod:`surgcalib.data.video` for the layouts; ``masks_left/`` / ``masks_right/`` optional.

Working size: frames are resized (``cv2.INTER_AREA``, anisotropic allowed) to ``size`` and ``K`` is
scaled by the pixel-centre rule; labels are mapped the same way. With ``undistort=True`` frames, masks
(nearest) and labels are undistorted with the same ``K`` at the working size, and the recording's
camera has zero distortion.

Frame counts: image frames ``n < n_frames = min(video frames, kinematics samples)``; a difference of
one (SurgPose's 1000 vs 1001) is aligned by index and reported, a larger one is an error (a truncated
video or mismatched files). Lag ``L`` of an arm: image frame ``n`` is paired with kinematics sample
``n + L``; frames whose sample falls outside the recording are marked invalid.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from surgcalib.data.lag_file import LAG_FILE_NAME, read_lag_file
from surgcalib.data.stereo import INI_NAME, RotationDecision, StereoCamera, decide_rotation, read_stereo_ini
from surgcalib.data.video import FrameSource, VideoSource, open_frames
from surgcalib.data.yaml_io import contiguous_frames, frame_mapping, int_key, load_yaml
from surgcalib.errors import DataError

N_KEYPOINTS = 14
#: SurgPose keypoint ids of each arm (index into ``kp_*`` is ``id - 1``).
ARM_KEYPOINT_IDS: dict[str, tuple[int, ...]] = {"PSM1": tuple(range(1, 8)), "PSM3": tuple(range(8, 15))}
#: The two jaw-tip ids of each arm (left jaw, right jaw; labels swap on some frames).
TIP_IDS: dict[str, tuple[int, int]] = {"PSM1": (4, 5), "PSM3": (11, 12)}
DEFAULT_SIZE = (640, 512)

LagSpec = None | int | Mapping[str, int] | str | os.PathLike


def video_folder_name(video: int | str) -> str:
    """SurgPose's six-digit folder name of trajectory ``video`` (``3`` -> ``"000003"``)."""
    return f"{int(video):06d}"


@dataclass
class ArmReport:
    """What the loader decided and counted for one arm (frame counts over the ``n_frames`` images).

    Attributes:
        lag: frames applied (image ``n`` ↔ kinematics ``n + lag``).
        n_valid: frames with a kinematics sample after the lag.
        n_unpaired: frames whose sample ``n + lag`` is outside the kinematics (invalid).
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

    def lines(self) -> list[str]:
        """Human-readable summary, one decision per line."""
        out = [f"{self.folder}: {self.n_frames} frames at {self.size[0]}x{self.size[1]} "
               f"(raw {self.raw_size[0]}x{self.raw_size[1]}, {'undistorted' if self.undistorted else 'distorted'})",
               f"images {self.n_images}, kinematics {self.n_kinematics} samples, labelled frames "
               f"{self.n_labelled_frames}",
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
                "notes": self.notes}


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
        jaw: arm -> ``[N]`` jaw opening (rad, as recorded, not clamped) or ``None`` without gripper_angle.
        cp: arm -> ``[N, 4, 4]`` reported measured_cp (m).
        valid: arm -> ``[N]`` bool, kinematics paired after the lag.
        lag: arm -> lag in frames.
        raw_joints, raw_jaw, raw_cp: the same as recorded (``M`` samples, before pairing).
        kp_left, kp_right: ``[N, 14, 2]`` labels at the working size, NaN when missing (index id - 1).
        report: :class:`LoadReport`.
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
    report: LoadReport
    _sources: dict[str, FrameSource | None] = field(repr=False, default_factory=dict)
    _undistort_maps: dict[str, tuple[np.ndarray, np.ndarray]] = field(repr=False, default_factory=dict)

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
        path = self.folder / f"masks_{side}" / f"frame{self._check_frame(n)}.png"
        m = read_mask_png(path, n)
        if m is None:
            return None
        if (m.shape[1], m.shape[0]) != self.raw_size:
            raise DataError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, expected the recording's image size "
                            f"{self.raw_size[0]}x{self.raw_size[1]}")
        if self.size != self.raw_size:
            m = cv2.resize(m, self.size, interpolation=cv2.INTER_NEAREST)
        if self.undistorted:
            mx, my = self._undistort_maps[side]
            m = cv2.remap(m, mx, my, interpolation=cv2.INTER_NEAREST)
        return m.astype(np.uint8)

    def has_masks(self, side: str = "left") -> bool:
        """Whether a ``masks_{side}/`` folder exists."""
        return (self.folder / f"masks_{side}").is_dir()

    def keypoint_ids(self, arm: str) -> tuple[int, ...]:
        """SurgPose ids of ``arm`` (1..7 for PSM1, 8..14 for PSM3)."""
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
        if side not in ("left", "right"):
            raise DataError(f"side must be 'left' or 'right', got {side!r}")
        src = self._sources.get(side)
        if src is None:
            raise DataError(f"{self.folder}: no {side} frames in this recording")
        return src


# ----------------------------------------------------------------------------------------------------
# file readers


def _read_keypoints(path: Path) -> tuple[dict[int, np.ndarray], int]:
    """``{frame: [14, 2] raw px, NaN missing}`` and the number of frames the file spans."""
    frames = frame_mapping(load_yaml(path), path)
    out: dict[int, np.ndarray] = {}
    for frame, entry in frames.items():
        arr = np.full((N_KEYPOINTS, 2), np.nan)
        if entry is None:
            out[frame] = arr
            continue
        if not isinstance(entry, dict):
            raise DataError(f"{path}: frame {frame}: expected a mapping from keypoint id to [x, y], "
                            f"got {type(entry).__name__}")
        for key, value in entry.items():
            kid = int_key(key, path, f"frame {frame} keypoint id")
            if not 1 <= kid <= N_KEYPOINTS:
                raise DataError(f"{path}: frame {frame}: keypoint id {kid} outside 1..{N_KEYPOINTS}")
            if value is None:
                continue
            try:
                uv = np.asarray(value, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError) as exc:
                raise DataError(f"{path}: frame {frame}, id {kid}: expected [x, y] numbers, got {value!r}") from exc
            if uv.shape != (2,):
                raise DataError(f"{path}: frame {frame}, id {kid}: expected [x, y], got {value!r}")
            arr[kid - 1] = uv  # NaN stays missing
        out[frame] = arr
    span = max(out) + 1 if out else 0
    return out, span


def _read_cp(path: Path) -> tuple[dict[str, np.ndarray], int]:
    frames = frame_mapping(load_yaml(path), path)
    count = contiguous_frames(frames, path)
    arms = _arm_names(frames[0], path, 0)
    out = {arm: np.zeros((count, 4, 4)) for arm in arms}
    for arm in arms:
        out[arm][:, 3, 3] = 1.0
    for f in range(count):
        entry = frames[f]
        for arm in arms:
            pose = entry.get(arm) if isinstance(entry, dict) else None
            if not isinstance(pose, dict) or "R" not in pose or "t" not in pose:
                raise DataError(f"{path}: frame {f}: expected {arm}: {{R: [9 floats], t: [3 floats]}}")
            R = _floats(pose["R"], path, f, arm, "R")
            t = _floats(pose["t"], path, f, arm, "t")
            if R.size != 9:
                raise DataError(f"{path}: frame {f}, {arm}: R has {R.size} values, expected 9 (row-major 3x3)")
            if t.size != 3:
                raise DataError(f"{path}: frame {f}, {arm}: t has {t.size} values, expected 3 (metres)")
            R = R.reshape(3, 3)
            if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
                raise DataError(f"{path}: frame {f}, {arm}: R is not a rotation matrix (RᵀR ≠ I)")
            out[arm][f, :3, :3] = R
            out[arm][f, :3, 3] = t
    return out, count


def _read_jp(path: Path) -> tuple[dict[str, np.ndarray], int]:
    frames = frame_mapping(load_yaml(path), path)
    count = contiguous_frames(frames, path)
    arms = _arm_names(frames[0], path, 0)
    out = {arm: np.zeros((count, 6)) for arm in arms}
    for f in range(count):
        entry = frames[f]
        for arm in arms:
            if not isinstance(entry, dict) or arm not in entry:
                raise DataError(f"{path}: frame {f}: {arm} missing (expected 6 joint values)")
            q = _floats(entry[arm], path, f, arm, "joints")
            if q.size != 6:
                raise DataError(f"{path}: frame {f}, {arm}: {q.size} joint values, expected 6 (q1..q6)")
            out[arm][f] = q
    return out, count


def _arm_names(entry: Any, path: Path, frame: int) -> list[str]:
    if not isinstance(entry, dict) or not entry:
        raise DataError(f"{path}: frame {frame}: expected a mapping from arm name (PSM1, PSM3) to values")
    return sorted(str(k) for k in entry)


def _floats(value: Any, path: Path, frame: int, arm: str, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{path}: frame {frame}, {arm}: {what} is not a list of numbers: {value!r}") from exc
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{path}: frame {frame}, {arm}: {what} holds NaN or inf")
    return arr


def _read_gripper(root: Path, folder: Path, video: int, arms: Iterable[str], n_samples: int
                  ) -> tuple[dict[str, np.ndarray | None], dict[str, str]]:
    """Jaw angle per arm (``[M]`` or None) and where it came from."""
    local = folder / "gripper_angle.yaml"
    table: Any = None
    source = ""
    if local.is_file():
        table, source = load_yaml(local), str(local)
        path = local
    else:
        path = root / "gripper_angle.yaml"
        if path.is_file():
            data = load_yaml(path)
            if isinstance(data, dict):
                for key, value in data.items():
                    try:
                        if int(str(key)) == video:
                            table, source = value, f"{path} [{key}]"
                            break
                    except ValueError:
                        continue
            if table is None:
                note = f"no entry for video {video} in {path}"
                return {a: None for a in arms}, {a: f"none ({note}); assumed closed where needed" for a in arms}
    if table is None:
        return {a: None for a in arms}, {a: "none (no gripper_angle.yaml); assumed closed where needed" for a in arms}
    if not isinstance(table, dict):
        raise DataError(f"{path}: expected {{arm: [jaw angles]}}, got {type(table).__name__}")
    jaws: dict[str, np.ndarray | None] = {}
    sources: dict[str, str] = {}
    for arm in arms:
        if arm not in table:
            jaws[arm], sources[arm] = None, f"none ({arm} not in {source}); assumed closed where needed"
            continue
        values = _floats(table[arm], path, -1, arm, "gripper angles")
        if values.size == n_samples - 1:
            jaws[arm] = np.concatenate([values[:1], values])
            sources[arm] = f"{source} ({values.size} values, first value prepended)"
        elif values.size == n_samples:
            jaws[arm], sources[arm] = values, f"{source} ({values.size} values)"
        else:
            raise DataError(f"{path}: {arm} has {values.size} gripper angles, expected {n_samples - 1} "
                            f"(kinematics samples minus one) or {n_samples}")
    return jaws, sources


def _resolve_lag(lag: LagSpec, folder: Path, arms: Iterable[str]) -> tuple[dict[str, int], str]:
    arms = list(arms)
    if lag is None:
        path = folder / LAG_FILE_NAME
        if path.is_file():
            lag, source = read_lag_file(path), str(path)
        else:
            return {a: 0 for a in arms}, "none (0)"
    elif isinstance(lag, (str, os.PathLike)):
        source = str(lag)
        lag = read_lag_file(Path(lag))
    else:
        source = "argument"
    if isinstance(lag, bool):
        raise DataError(f"lag must be an int or {{arm: int}}, got {lag!r}")
    if isinstance(lag, (int, np.integer)):
        return {a: int(lag) for a in arms}, source
    out = {}
    for a in arms:
        value = lag.get(a, 0)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise DataError(f"{source}: lag of {a} is {value!r}, expected an integer number of frames")
        out[a] = int(value)
    return out, source


def _undistort_map(camera: StereoCamera, side: str) -> tuple[np.ndarray, np.ndarray]:
    K = camera.K_left if side == "left" else camera.K_right
    dist = camera.dist_left if side == "left" else camera.dist_right
    return cv2.initUndistortRectifyMap(K, dist, None, K, camera.size, cv2.CV_32FC1)


@dataclass(frozen=True)
class _FrameTransform:
    """Raw RGB frame -> working size (``INTER_AREA``), then undistorted when maps are given (picklable)."""

    raw_size: tuple[int, int]
    size: tuple[int, int]
    maps: tuple[np.ndarray, np.ndarray] | None

    def __call__(self, img: np.ndarray) -> np.ndarray:
        if self.size != self.raw_size:
            img = cv2.resize(img, self.size, interpolation=cv2.INTER_AREA)
        if self.maps is not None:
            img = cv2.remap(img, self.maps[0], self.maps[1], interpolation=cv2.INTER_LINEAR)
        return img


def read_mask_png(path: Path, n: int) -> np.ndarray | None:
    """One mask PNG (first channel if it has several) as stored, or ``None`` when the file is absent."""
    if not path.is_file():
        return None
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise DataError(f"{path}: cannot read mask (frame {n})")
    return m[..., 0] if m.ndim == 3 else m


def to_working_pixels(uv: np.ndarray, raw_size: tuple[int, int], size: tuple[int, int],
                K: np.ndarray, dist: np.ndarray, undistort: bool) -> np.ndarray:
    """``[..., 2]`` raw pixels → working-size pixels (pixel-centre rule), undistorted if asked."""
    sx, sy = size[0] / raw_size[0], size[1] / raw_size[1]
    out = np.empty_like(uv)
    out[..., 0] = sx * (uv[..., 0] + 0.5) - 0.5
    out[..., 1] = sy * (uv[..., 1] + 0.5) - 0.5
    if undistort:
        flat = out.reshape(-1, 2)
        ok = np.all(np.isfinite(flat), axis=1)
        if ok.any():
            und = cv2.undistortPoints(flat[ok].reshape(-1, 1, 2), K, dist, P=K)
            flat[ok] = und.reshape(-1, 2)
        out = flat.reshape(uv.shape)
    return out


def _align(n_img: int, n_kin: int, folder: Path, image_path: str, dropped: list[str]) -> int:
    if n_img < n_kin - 1:
        raise DataError(f"{image_path}: {n_img} frames but {n_kin} kinematics samples in {folder}: truncated video "
                        f"(expected {n_kin} or {n_kin - 1} frames)")
    if n_img > n_kin + 1:
        raise DataError(f"{folder}: api_cp_data.yaml / api_jp_data.yaml hold {n_kin} samples but {image_path} has "
                        f"{n_img} frames (mismatched lengths: expected at most one frame of difference)")
    if n_img == n_kin + 1:
        dropped.append(f"image frame {n_img - 1} ({image_path} has one frame more than the kinematics)")
    elif n_img == n_kin - 1:
        dropped.append(f"kinematics sample {n_kin - 1} has no image frame ({image_path} has one frame fewer)")
    return min(n_img, n_kin)


# ----------------------------------------------------------------------------------------------------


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
        arms: arms to load (default: every arm in ``api_cp_data.yaml``).

    Returns:
        The :class:`Recording`; ``recording.report`` says what was decided and dropped.

    Raises:
        DataError: a missing file, truncated video, malformed YAML (with its line), mismatched lengths,
            NaN in the kinematics, a wrong-size rotation, an unknown arm; messages name file and frame.
    """
    root = Path(root)
    video = int(video)
    folder = root / video_folder_name(video)
    if not folder.is_dir() and root.name == video_folder_name(video) and (root / "api_cp_data.yaml").is_file():
        folder, root = root, root.parent
    if not folder.is_dir():
        raise DataError(f"{folder}: trajectory folder not found (video {video} under {root})")

    raw_camera = read_stereo_ini(folder / INI_NAME)
    raw_size = raw_camera.size
    size = raw_size if size is None else (int(size[0]), int(size[1]))

    cp_all, n_cp = _read_cp(folder / "api_cp_data.yaml")
    jp_all, n_jp = _read_jp(folder / "api_jp_data.yaml")
    if n_cp != n_jp:
        raise DataError(f"{folder}: api_cp_data.yaml has {n_cp} frames but api_jp_data.yaml has {n_jp} "
                        f"(mismatched lengths: expected the same count)")
    available = [a for a in cp_all if a in jp_all]
    arm_list = list(available) if arms is None else [str(a) for a in arms]
    for arm in arm_list:
        if arm not in available:
            raise DataError(f"{folder}: arm {arm} not in api_cp_data.yaml/api_jp_data.yaml (have {available})")
        if arm not in ARM_KEYPOINT_IDS:
            raise DataError(f"{folder}: arm {arm} has no SurgPose keypoint ids (expected PSM1 or PSM3)")

    kp_raw_left, span_left = _read_keypoints(folder / "keypoints_left.yaml")
    right_labels = folder / "keypoints_right.yaml"
    kp_raw_right, span_right = _read_keypoints(right_labels) if right_labels.is_file() else ({}, 0)

    # R vs Rᵀ from every labelled left/right pair
    common = sorted(set(kp_raw_left) & set(kp_raw_right))
    if common:
        pl = np.concatenate([kp_raw_left[f] for f in common])
        pr = np.concatenate([kp_raw_right[f] for f in common])
    else:
        pl = pr = np.zeros((0, 2))
    raw_camera, decision = decide_rotation(raw_camera, pl, pr)
    camera = raw_camera.resized(size)
    maps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if undistort:
        maps = {side: _undistort_map(camera, side) for side in ("left", "right")}

    sources: dict[str, FrameSource | None] = {}
    for side in ("left", "right"):
        try:
            src = open_frames(folder, side, _FrameTransform(raw_size, size, maps.get(side)))
        except DataError:
            if side == "left":
                raise
            src = None
        if src is not None and src.size != raw_size:
            raise DataError(f"{src.path}: frames are {src.size[0]}x{src.size[1]}, but {INI_NAME} says "
                            f"res {raw_size[0]}x{raw_size[1]}")
        if isinstance(src, VideoSource):
            src.check_last_frame()
        sources[side] = src

    dropped: list[str] = []
    notes: list[str] = []
    if not right_labels.is_file():
        notes.append("no keypoints_right.yaml: no stereo labels (no triangulation, stereo R as written)")
    left = sources["left"]
    assert left is not None  # open_frames raised otherwise
    n_img = left.n_frames
    right = sources["right"]
    if right is None:
        notes.append("no right frames: stereo images unavailable (labels still used)")
    elif right.n_frames != left.n_frames:
        if abs(right.n_frames - left.n_frames) > 1:
            raise DataError(f"{right.path}: {right.n_frames} frames but {left.path} has {left.n_frames} "
                            f"(mismatched lengths)")
        dropped.append(f"last frame of the longer video (left {left.n_frames}, right {right.n_frames} frames)")
        n_img = min(n_img, right.n_frames)
    n_frames = _align(n_img, n_cp, folder, str(left.path), dropped)
    for side, span in (("left", span_left), ("right", span_right)):
        if span > n_frames + 1:
            raise DataError(f"{folder / f'keypoints_{side}.yaml'}: labels up to frame {span - 1} but the recording "
                            f"has {n_frames} frames (mismatched lengths)")
        if span == n_frames + 1:
            dropped.append(f"labels of frame {n_frames} in keypoints_{side}.yaml (beyond the last image frame)")

    def labels(table: dict[int, np.ndarray], K: np.ndarray, dist: np.ndarray) -> np.ndarray:
        arr = np.full((n_frames, N_KEYPOINTS, 2), np.nan)
        for f, value in table.items():
            if f < n_frames:
                arr[f] = value
        return to_working_pixels(arr, raw_size, size, K, dist, undistort)

    kp_left = labels(kp_raw_left, camera.K_left, camera.dist_left)
    kp_right = labels(kp_raw_right, camera.K_right, camera.dist_right)

    lags, lag_source = _resolve_lag(lag, folder, arm_list)
    jaws_raw, jaw_sources = _read_gripper(root, folder, video, arm_list, n_cp)

    joints, jaw, cp, valid, arm_reports = {}, {}, {}, {}, {}
    idx = np.arange(n_frames)
    for arm in arm_list:
        L = lags[arm]
        k = idx + L
        ok = (k >= 0) & (k < n_cp)
        kk = np.clip(k, 0, n_cp - 1)
        joints[arm] = np.where(ok[:, None], jp_all[arm][kk], np.nan)
        cp[arm] = np.where(ok[:, None, None], cp_all[arm][kk], np.nan)
        jr = jaws_raw[arm]
        jaw[arm] = None if jr is None else np.where(ok, jr[kk], np.nan)
        valid[arm] = ok
        ids = np.asarray(ARM_KEYPOINT_IDS[arm]) - 1
        tips = np.asarray(TIP_IDS[arm]) - 1
        has_l = np.isfinite(kp_left[:, ids, 0]).any(axis=1)
        has_r = np.isfinite(kp_right[:, ids, 0]).any(axis=1)
        arm_reports[arm] = ArmReport(
            lag=L, n_valid=int(ok.sum()), n_unpaired=int((~ok).sum()),
            n_unused_samples=int(n_cp - np.unique(k[ok]).size),
            n_no_labels_left=int((~has_l).sum()), n_no_labels_right=int((~has_r).sum()),
            n_tips_left=int(np.isfinite(kp_left[:, tips, 0]).all(axis=1).sum()),
            n_tips_right=int(np.isfinite(kp_right[:, tips, 0]).all(axis=1).sum()),
            jaw_source=jaw_sources[arm])

    if undistort:
        camera = camera.undistorted()
    report = LoadReport(
        folder=folder, frame_sources={s: (None if v is None else str(v.path)) for s, v in sources.items()},
        n_images={s: v.n_frames for s, v in sources.items() if v is not None}, n_kinematics=n_cp,
        n_labelled_frames={"left": span_left, "right": span_right}, n_frames=n_frames, dropped=dropped,
        stereo=decision, lag_source=lag_source, arms=arm_reports, size=size, raw_size=raw_size,
        undistorted=undistort, notes=notes)
    return Recording(
        root=root, video=video, folder=folder, size=size, raw_size=raw_size, camera=camera, raw_camera=raw_camera,
        undistorted=undistort, n_frames=n_frames, arms=tuple(arm_list), joints=joints, jaw=jaw, cp=cp, valid=valid,
        lag=lags, raw_joints={a: jp_all[a] for a in arm_list}, raw_jaw={a: jaws_raw[a] for a in arm_list},
        raw_cp={a: cp_all[a] for a in arm_list}, kp_left=kp_left, kp_right=kp_right, report=report,
        _sources=sources, _undistort_maps=maps)
