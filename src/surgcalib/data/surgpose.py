"""Readers of the SurgPose files, with one set of validation rules (``../shared/docs/surgpose-format.md``).

Every reader returns native (raw, ini-size) values; :mod:`surgcalib.data.working` maps pixels to the
working geometry. Errors are :class:`~surgcalib.errors.DataError` naming the file, the frame and what
was expected. The rules, the same for the loader, ``calibrate``'s detections and perception:

- keypoints (``keypoints_{left,right}.yaml``, ``surgcalib detect`` output): ``{frame: {id: [x, y] | null} | null}``,
  str or int keys; an id outside :data:`ARM_KEYPOINT_IDS` is an error, and so is a frame more than
  :data:`MAX_LENGTH_GAP` past the video (closer ones are left out; the span returned says how far the
  file went, which the loader reports).
- kinematics: ``api_cp_data.yaml`` (``R`` 9 values row-major, a rotation; ``t`` 3 values, m) and
  ``api_jp_data.yaml`` (q1..q6), every frame ``0..M-1``. Only the instrument arms (:mod:`surgcalib.arms`)
  are read; another entry (an ECM, with its own joint count) is named in :attr:`Kinematics.others` and
  not validated. An arm's entry that is ``null`` or holds NaN is a gap (that sample NaN, reported in
  :func:`sample_gaps`), as a recorder that missed a message writes it; malformed values are errors.
- ``gripper_angle.yaml`` (optional): ``{arm: [M-1 or M values]}`` in the folder, or at the data root
  keyed by video (``"000003"``, ``3`` or ``"3"``); ``M-1`` values get the first value prepended; a NaN
  or ``null`` value takes its nearest recorded neighbour's (reported).
- lengths: two streams (the kinematics files, the gripper angles against the kinematics) may differ by
  up to :data:`MAX_LENGTH_GAP` entries: they pair by index from the start, the longer one's trailing
  entries are dropped and missing trailing gripper angles are NaN, all reported; more is an error.
- masks: ``masks_{side}/frame{N}.png``, first channel, 0 background, value = arm number.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from surgcalib.arms import ARMS, IDS_TEXT, KEYPOINT_IDS, N_KEYPOINT_IDS, TIP_IDS
from surgcalib.data.yaml_io import contiguous_frames, frame_mapping, int_key, load_yaml
from surgcalib.errors import DataError

#: Keypoint ids of each arm and the arrays' width: the one table, :mod:`surgcalib.arms`.
ARM_KEYPOINT_IDS = KEYPOINT_IDS
__all__ = ["ARM_KEYPOINT_IDS", "MAX_LENGTH_GAP", "N_KEYPOINT_IDS", "ROTATION_TOLERANCE", "TIP_IDS", "Kinematics",
           "mask_path", "read_gripper_angles", "read_keypoints", "read_kinematics", "read_mask_png", "sample_gaps",
           "span_text", "video_folder_name"]
#: Entries by which two streams of one recording may differ in length: the longer one's trailing entries
#: are dropped (and reported); a larger difference is an error.
MAX_LENGTH_GAP = 2
#: How far ``RᵀR`` of a rotation read from a file may be from the identity (files round their values).
ROTATION_TOLERANCE = 1e-3
_IDS = frozenset(i for ids in ARM_KEYPOINT_IDS.values() for i in ids)
_NO_JAW = "assumed closed where needed"


def video_folder_name(video: int | str) -> str:
    """SurgPose's six-digit folder name of trajectory ``video`` (``3`` -> ``"000003"``)."""
    return f"{int(video):06d}"


def read_keypoints(path: Path, n_video: int) -> tuple[np.ndarray, int]:
    """A keypoint file of one camera as ``[n_video, N_KEYPOINT_IDS, 2]`` native pixels (NaN = missing).

    Args:
        path: the ``keypoints_*.yaml`` file (labels or detections).
        n_video: frames of the video the file belongs to; up to :data:`MAX_LENGTH_GAP` frames past it are
            left out (the span says so), a frame further on is an error.

    Returns:
        The points and the frames the file spans (its last frame + 1; 0 when empty).
    """
    frames = frame_mapping(load_yaml(path), path)
    out = np.full((n_video, N_KEYPOINT_IDS, 2), np.nan)
    for frame, entry in frames.items():
        if frame >= n_video + MAX_LENGTH_GAP:
            raise DataError(f"{path}: frame {frame} is past the video (expected frames 0..{n_video - 1}: "
                            f"the video has {n_video}; up to {MAX_LENGTH_GAP} more are left out)")
        if frame >= n_video:
            continue
        if entry is not None:
            _keypoint_entry(entry, path, frame, out[frame])
    return out, (max(frames) + 1 if frames else 0)


def _keypoint_entry(entry: Any, path: Path, frame: int, row: np.ndarray) -> None:
    """Fill ``row [N_KEYPOINT_IDS, 2]`` from one frame's ``{id: [x, y] | null}``."""
    if not isinstance(entry, dict):
        raise DataError(f"{path}: frame {frame}: expected a mapping from keypoint id to [x, y], "
                        f"got {type(entry).__name__}")
    for key, value in entry.items():
        kid = int_key(key, path, f"frame {frame} keypoint id")
        if kid not in _IDS:
            raise DataError(f"{path}: frame {frame}: keypoint id {kid} is not an arm's keypoint id (expected {IDS_TEXT})")
        if value is None:
            continue
        try:
            uv = np.asarray(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise DataError(f"{path}: frame {frame}, id {kid}: expected [x, y] numbers, got {value!r}") from exc
        if uv.shape != (2,):
            raise DataError(f"{path}: frame {frame}, id {kid}: expected [x, y], got {value!r}")
        row[kid - 1] = uv  # NaN stays missing


@dataclass(frozen=True)
class Kinematics:
    """``api_cp_data.yaml`` and ``api_jp_data.yaml`` of one trajectory, as recorded.

    Attributes:
        cp: arm -> ``[M, 4, 4]`` measured_cp (m).
        jp: arm -> ``[M, 6]`` measured_jp q1..q6 (rad, q3 in m).
        n_samples: ``M`` (the shorter file's count when they differ by up to :data:`MAX_LENGTH_GAP`).
        dropped: what was cut to pair the two files, one sentence each.
        others: entries of frame 0 that are not instrument arms (e.g. ``ECM``), not read.
    """

    cp: dict[str, np.ndarray]
    jp: dict[str, np.ndarray]
    n_samples: int
    dropped: tuple[str, ...] = ()
    others: tuple[str, ...] = ()

    @property
    def arms(self) -> list[str]:
        """Instrument arms present in both files."""
        return [a for a in self.cp if a in self.jp]

    @property
    def one_file_only(self) -> dict[str, str]:
        """Instrument arms found in one of the two files only -> the file they are in."""
        out = {a: "api_cp_data.yaml" for a in self.cp if a not in self.jp}
        out.update({a: "api_jp_data.yaml" for a in self.jp if a not in self.cp})
        return out


def read_kinematics(folder: Path) -> Kinematics:
    """Both kinematics files of ``folder``, cut to the shorter one's samples (see :data:`MAX_LENGTH_GAP`)."""
    cp, n_cp, others_cp = read_measured_cp(folder / "api_cp_data.yaml")
    jp, n_jp, others_jp = read_measured_jp(folder / "api_jp_data.yaml")
    if abs(n_cp - n_jp) > MAX_LENGTH_GAP:
        raise DataError(f"{folder}: api_cp_data.yaml has {n_cp} frames but api_jp_data.yaml has {n_jp} "
                        f"(mismatched lengths: expected counts within {MAX_LENGTH_GAP} of each other)")
    n = min(n_cp, n_jp)
    dropped = ()
    if n_cp != n_jp:
        longer = "api_cp_data.yaml" if n_cp > n else "api_jp_data.yaml"
        dropped = ((f"{span_text(n, max(n_cp, n_jp), 'sample')} of {longer} (api_cp_data.yaml has {n_cp}, "
                    f"api_jp_data.yaml {n_jp})"),)
    cp = {a: v[:n] for a, v in cp.items()}
    jp = {a: v[:n] for a, v in jp.items()}
    return Kinematics(cp, jp, n, dropped, tuple(sorted(set(others_cp) | set(others_jp))))


def sample_gaps(cp: np.ndarray, jp: np.ndarray) -> np.ndarray:
    """``[M]`` True where a kinematics sample is a gap: NaN in its pose ``cp [M, 4, 4]`` or joints ``jp [M, 6]``."""
    return ~(np.isfinite(cp).all(axis=(1, 2)) & np.isfinite(jp).all(axis=1))


def span_text(start: int, stop: int, what: str) -> str:
    """``"sample 60"`` or ``"samples 59..60"``: the entries ``start..stop-1`` in words."""
    return f"{what} {start}" if stop == start + 1 else f"{what}s {start}..{stop - 1}"


def read_measured_cp(path: Path) -> tuple[dict[str, np.ndarray], int, list[str]]:
    """``api_cp_data.yaml`` as instrument arm -> ``[M, 4, 4]`` (NaN where a sample is a gap), ``M`` and the
    other entries of frame 0."""
    frames, count, arms, others = _arm_frames(path)
    out = {arm: np.tile(np.eye(4), (count, 1, 1)) for arm in arms}
    for f in range(count):
        entry = frames[f]
        for arm in arms:
            pose = entry.get(arm) if isinstance(entry, dict) else None
            if pose is None and isinstance(entry, dict) and arm in entry:
                out[arm][f] = np.nan
                continue
            if not isinstance(pose, dict) or "R" not in pose or "t" not in pose:
                raise DataError(f"{path}: frame {f}: expected {arm}: {{R: [9 floats], t: [3 floats]}}")
            if pose["R"] is None or pose["t"] is None:
                out[arm][f] = np.nan
                continue
            R = _floats(pose["R"], path, f, arm, "R")
            t = _floats(pose["t"], path, f, arm, "t")
            if R.size != 9:
                raise DataError(f"{path}: frame {f}, {arm}: R has {R.size} values, expected 9 (row-major 3x3)")
            if t.size != 3:
                raise DataError(f"{path}: frame {f}, {arm}: t has {t.size} values, expected 3 (metres)")
            if not (np.isfinite(R).all() and np.isfinite(t).all()):
                out[arm][f] = np.nan
                continue
            out[arm][f, :3, :3] = _rotation(R, path, f, arm)
            out[arm][f, :3, 3] = t
    return out, count, others


def _rotation(R: np.ndarray, path: Path, frame: int, arm: str) -> np.ndarray:
    """The 9 row-major values ``R`` as a 3x3 rotation, else a :class:`DataError`."""
    R = R.reshape(3, 3)
    if np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOLERANCE or np.linalg.det(R) < 0:
        raise DataError(f"{path}: frame {frame}, {arm}: R is not a rotation matrix (RᵀR ≠ I)")
    return R


def read_measured_jp(path: Path) -> tuple[dict[str, np.ndarray], int, list[str]]:
    """``api_jp_data.yaml`` as instrument arm -> ``[M, 6]`` (NaN where a sample is a gap), ``M`` and the
    other entries of frame 0."""
    frames, count, arms, others = _arm_frames(path)
    out = {arm: np.zeros((count, 6)) for arm in arms}
    for f in range(count):
        entry = frames[f]
        if not isinstance(entry, dict) or any(arm not in entry for arm in arms):
            missing = [a for a in arms if not isinstance(entry, dict) or a not in entry]
            raise DataError(f"{path}: frame {f}: {', '.join(missing)} missing (expected 6 joint values each)")
        for arm in arms:
            if entry[arm] is None:
                out[arm][f] = np.nan
                continue
            q = _floats(entry[arm], path, f, arm, "joints")
            if q.size != 6:
                raise DataError(f"{path}: frame {f}, {arm}: {q.size} joint values, expected 6 (q1..q6)")
            out[arm][f] = q
    return out, count, others


def _arm_frames(path: Path) -> tuple[dict[int, Any], int, list[str], list[str]]:
    """A per-arm kinematics file's frames (every one of ``0..M-1``), ``M``, the instrument arms of
    frame 0 and its other entries."""
    frames = frame_mapping(load_yaml(path), path)
    count = contiguous_frames(frames, path)
    if not isinstance(frames[0], dict) or not frames[0]:
        raise DataError(f"{path}: frame 0: expected a mapping from arm name (PSM1, PSM3) to values")
    names = sorted(str(k) for k in frames[0])
    return frames, count, [a for a in names if a in ARMS], [a for a in names if a not in ARMS]


def _floats(value: Any, path: Path, frame: int | None, arm: str, what: str) -> np.ndarray:
    """``value`` as a flat float array (``null`` -> NaN); inf or a non-number is a :class:`DataError`."""
    where = f"{path}: {arm}" if frame is None else f"{path}: frame {frame}, {arm}"
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{where}: {what} is not a list of numbers: {value!r}") from exc
    if np.isinf(arr).any():
        raise DataError(f"{where}: {what} holds inf")
    return arr


def read_gripper_angles(root: Path, folder: Path, video: int, arms: Iterable[str], n_samples: int
                        ) -> tuple[dict[str, np.ndarray | None], dict[str, str]]:
    """Jaw angle per arm (``[n_samples]`` or ``None``) and, per arm, where it came from."""
    arms = list(arms)
    table, source, path = _gripper_table(root, folder, video)
    if table is None:
        return {a: None for a in arms}, {a: f"none ({source}); {_NO_JAW}" for a in arms}
    if not isinstance(table, dict):
        raise DataError(f"{path}: expected {{arm: [jaw angles]}}, got {type(table).__name__}")
    jaws: dict[str, np.ndarray | None] = {}
    sources: dict[str, str] = {}
    for arm in arms:
        if arm not in table:
            jaws[arm], sources[arm] = None, f"none ({arm} not in {source}); {_NO_JAW}"
            continue
        values, filled = _filled(_floats(table[arm], path, None, arm, "gripper angles"))
        if values is None:
            jaws[arm], sources[arm] = None, f"none (every {arm} value of {source} is NaN); {_NO_JAW}"
            continue
        jaws[arm], sources[arm] = _jaw_samples(values, n_samples, path, arm, source)
        if filled:
            sources[arm] += f"; {filled} NaN value(s) took their nearest recorded neighbour's"
    return jaws, sources


def _filled(values: np.ndarray) -> tuple[np.ndarray | None, int]:
    """``values`` with each NaN replaced by the nearest finite value (the earlier one on a tie), and how
    many were; None when none is finite."""
    ok = np.isfinite(values)
    if ok.all():
        return values, 0
    if not ok.any():
        return None, int(values.size)
    idx = np.flatnonzero(ok)
    pos = np.searchsorted(idx, np.arange(values.size))
    before, after = idx[np.clip(pos - 1, 0, idx.size - 1)], idx[np.clip(pos, 0, idx.size - 1)]
    nearest = np.where(np.abs(np.arange(values.size) - before) <= np.abs(after - np.arange(values.size)), before, after)
    return values[nearest], int((~ok).sum())


def _jaw_samples(values: np.ndarray, n_samples: int, path: Path, arm: str, source: str) -> tuple[np.ndarray, str]:
    """One arm's gripper angles as ``[n_samples]`` and how they were paired.

    ``M`` values pair one to one; ``M - 1`` (SurgPose's files) get the first value prepended; up to
    :data:`MAX_LENGTH_GAP` fewer than that leave the last samples without an angle (NaN), up to as many
    more are dropped from the end.
    """
    n = values.size
    if n <= n_samples - 1:
        values, how = np.concatenate([values[:1], values]), f"{n} values, first value prepended"
    else:
        how = f"{n} values"
    if not n_samples - MAX_LENGTH_GAP <= values.size <= n_samples + MAX_LENGTH_GAP:
        raise DataError(f"{path}: {arm} has {n} gripper angles, expected {n_samples - 1} (kinematics samples "
                        f"minus one) or {n_samples}, within {MAX_LENGTH_GAP} (mismatched lengths)")
    if values.size < n_samples:
        how += f"; no angle for {span_text(values.size, n_samples, 'sample')} (NaN)"
        values = np.concatenate([values, np.full(n_samples - values.size, np.nan)])
    elif values.size > n_samples:
        how += f"; {values.size - n_samples} trailing value(s) past the kinematics dropped"
        values = values[:n_samples]
    return values, f"{source} ({how})"


def _gripper_table(root: Path, folder: Path, video: int) -> tuple[Any, str, Path | None]:
    """``(table, source, path)``: the folder's file, else the root file's entry of ``video``; ``table``
    is ``None`` when there is neither (``source`` then says why)."""
    local = folder / "gripper_angle.yaml"
    if local.is_file():
        table = load_yaml(local)
        return table, (str(local) if table is not None else f"{local} is empty"), local
    path = root / "gripper_angle.yaml"
    if not path.is_file():
        return None, "no gripper_angle.yaml", None
    data = load_yaml(path)
    for key, value in (data.items() if isinstance(data, dict) else ()):
        try:
            if int(str(key)) == video:
                return value, f"{path} [{key}]", path
        except ValueError:
            continue
    return None, f"no entry for video {video} in {path}", path


def mask_path(mask_dir: str | Path, frame: int) -> Path:
    """``mask_dir/frame{N}.png`` (the SurgPose frame-naming rule, no zero padding)."""
    return Path(mask_dir) / f"frame{int(frame)}.png"


def read_mask_png(path: Path, frame: int) -> np.ndarray | None:
    """One mask PNG (first channel if it has several) as stored, or ``None`` when the file is absent."""
    if not path.is_file():
        return None
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise DataError(f"{path}: cannot read mask (frame {frame}; expected a PNG, 0 = background, "
                        f"value = arm number)")
    return m[..., 0] if m.ndim == 3 else m
