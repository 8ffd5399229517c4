"""``import_csv``: a plain video (left, optionally right) and a CSV of kinematics, for labs without ROS.

CSV columns (a header row; ``docs/importing.md``): ``time`` (s), and per arm ``ARM`` (``PSM1``, ...)
``ARM_q1`` .. ``ARM_q6`` (rad; q3 in m), optionally ``ARM_jaw`` (rad), and the pose ``ARM_x``,
``ARM_y``, ``ARM_z`` (m) and ``ARM_qx``, ``ARM_qy``, ``ARM_qz``, ``ARM_qw`` (quaternion x, y, z, w).
An empty cell means no sample of that quantity in that row, so topics logged at different times can
share one file. Image times: a ``--frame-times`` CSV (a ``time`` column, one row per video frame, the
same clock), else frame ``n`` at ``time_offset_s + n / fps`` (the video's own frame rate).
"""

from __future__ import annotations

import csv
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from surgcalib.arms import ARMS
from surgcalib.data.importers.assemble import write_import
from surgcalib.data.importers.camera import read_camera_file
from surgcalib.data.importers.source import ImportSource
from surgcalib.data.importers.sync import Stream
from surgcalib.data.stereo import StereoCamera
from surgcalib.data.video import VideoSource
from surgcalib.errors import ConfigError, DataError

JOINT_COLUMNS = tuple(f"q{i}" for i in range(1, 7))
POSE_COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")
#: The largest time (s) read as seconds: about 3000 years of epoch time; nanoseconds since 1970 are 1e18.
MAX_SECONDS = 1e11


def read_table(path: Path) -> dict[str, np.ndarray]:
    """The CSV as column -> ``[rows]`` floats (NaN for empty cells)."""
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    with path.open(newline="", encoding="utf-8-sig") as fh:   # a byte-order mark (Excel's CSV UTF-8) is no header
        rows = list(csv.reader(fh))
    if not rows:
        raise DataError(f"{path}: empty (expected a header row naming the columns)")
    header = [h.strip() for h in rows[0]]
    out = {h: np.full(len(rows) - 1, np.nan) for h in header}
    for r, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise DataError(f"{path}: line {r} has {len(row)} cells, the header {len(header)}")
        for h, cell in zip(header, row):
            if cell.strip():
                try:
                    out[h][r - 2] = float(cell)
                except ValueError:
                    raise DataError(f"{path}: line {r}, column {h}: {cell!r} is not a number") from None
    return out


def _stream(table: dict[str, np.ndarray], t_ns: np.ndarray, columns: list[str], path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(stamps, values [k, len(columns)])`` of the rows where every one of ``columns`` is filled."""
    values = np.stack([table[c] for c in columns], axis=1)
    filled = np.isfinite(values)
    partial = np.flatnonzero(filled.any(1) & ~filled.all(1))
    if partial.size:
        raise DataError(f"{path}: line {partial[0] + 2}: columns {', '.join(columns)} are partly empty "
                        f"(fill all of them or none)")
    rows = filled.all(1)
    if not np.all(np.isfinite(t_ns[rows])):
        raise DataError(f"{path}: line {np.flatnonzero(rows & ~np.isfinite(t_ns))[0] + 2}: no time")
    return t_ns[rows].astype(np.int64), values[rows]


def _arm_streams(table: dict[str, np.ndarray], arm: str, t_ns: np.ndarray, path: Path) -> dict[str, Stream]:
    missing = [f"{arm}_{c}" for c in JOINT_COLUMNS + POSE_COLUMNS if f"{arm}_{c}" not in table]
    if missing:
        raise DataError(f"{path}: {arm} has no column {', '.join(missing)} (docs/importing.md)")
    streams = {}
    t, q = _stream(table, t_ns, [f"{arm}_{c}" for c in JOINT_COLUMNS], path)
    streams["measured_js"] = Stream.of(t, q)
    t, pose = _stream(table, t_ns, [f"{arm}_{c}" for c in POSE_COLUMNS], path)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    norms = np.linalg.norm(pose[:, 3:], axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        raise DataError(f"{path}: {arm}_qx..{arm}_qw is not a unit quaternion on some rows")
    T[:, :3, :3] = Rotation.from_quat(pose[:, 3:]).as_matrix()
    T[:, :3, 3] = pose[:, :3]
    streams["measured_cp"] = Stream.of(t, T, pose=True)
    if f"{arm}_jaw" in table:
        streams["jaw"] = Stream.of(*_stream(table, t_ns, [f"{arm}_jaw"], path))
    for role, s in streams.items():
        if len(s.stamps) == 0:
            raise DataError(f"{path}: {arm} {role}: no row holds it")
    return streams


def seconds_to_ns(t: np.ndarray, where: str) -> np.ndarray:
    """``t`` (s, NaN kept) as float ns; times that cannot be seconds (nanoseconds or microseconds since the
    epoch, as loggers write) are a :class:`DataError` saying so."""
    t = np.asarray(t, np.float64)
    big = np.abs(t[np.isfinite(t)]) > MAX_SECONDS
    if big.any():
        raise DataError(f"{where}: times up to {np.nanmax(np.abs(t)):.6g} are not seconds (nanoseconds, "
                        f"microseconds or milliseconds since the epoch?): give the 'time' column in seconds")
    return np.where(np.isfinite(t), np.round(t * 1e9), np.nan)


def _frame_times(video: VideoSource, frame_times: Path | None, offset_s: float) -> np.ndarray:
    if frame_times is None:
        if not video.fps > 0:
            raise DataError(f"{video.path}: the video states no frame rate; give --frame-times")
        return np.round((offset_s + np.arange(video.n_frames) / video.fps) * 1e9).astype(np.int64)
    t = read_table(frame_times).get("time")
    if t is None or len(t) != video.n_frames or not np.all(np.isfinite(t)):
        raise DataError(f"{frame_times}: expected a 'time' column with one value per frame of {video.path} "
                        f"({video.n_frames})")
    return seconds_to_ns(t, f"{frame_times}: column time").astype(np.int64)


def _open_videos(left: Path, right: Path | None, stereo: StereoCamera, camera: Path) -> dict[str, VideoSource]:
    """Both videos, checked against each other (frame count) and the camera file (size)."""
    sources = {"left": VideoSource(left)} | ({} if right is None else {"right": VideoSource(right)})
    if right is not None and sources["right"].n_frames != sources["left"].n_frames:
        raise DataError(f"{right}: {sources['right'].n_frames} frames but {left} has {sources['left'].n_frames} "
                        f"(the right video shares the left's frame times)")
    for src in sources.values():
        if src.size != stereo.size:
            raise DataError(f"{src.path}: frames are {src.size[0]}x{src.size[1]} but {camera} is for "
                            f"{stereo.size[0]}x{stereo.size[1]}")
    return sources


def import_csv(video: str | os.PathLike, csv_path: str | os.PathLike, camera: str | os.PathLike,
               out: str | os.PathLike, number: int, right_video: str | os.PathLike | None = None,
               frame_times: str | os.PathLike | None = None, time_offset_s: float = 0.0,
               arms: list[str] | None = None, pairing: str = "nearest", tolerance_ms: float = 20.0,
               progress: bool = True) -> Path:
    """Import a video + CSV recording as ``OUT/<number:06d>/`` (SurgPose layout); returns the folder.

    Args:
        video, right_video: the left (and right) camera's video; the right one has the left's frame times.
        csv_path: the kinematics (module docstring).
        camera: ``StereoCalibrationDVRK.ini`` or a YAML/JSON ``{left, right}`` camera file (:mod:`.camera`).
        out, number: data root and trajectory number written.
        frame_times, time_offset_s: image times (module docstring).
        arms: arms to import (default: every instrument arm with a ``_q1`` column; others, e.g. ``ECM_q1``,
            are noted); pairing, tolerance_ms: :mod:`.sync`.
    """
    if frame_times is not None and time_offset_s:
        raise ConfigError("--time-offset applies to frame times from the video's rate; with --frame-times "
                          "shift those times instead")
    path = Path(csv_path)
    table = read_table(path)
    if "time" not in table:
        raise DataError(f"{path}: no 'time' column (seconds)")
    t_ns = seconds_to_ns(table["time"], f"{path}: column time")
    found = sorted(h[:-3] for h in table if h.endswith("_q1"))
    names = arms or [a for a in found if a in ARMS]
    if not names:
        raise DataError(f"{path}: no instrument arm columns (expected e.g. PSM1_q1 .. PSM1_q6, docs/importing.md; "
                        f"found {found or 'none'})")
    notes = [f"columns of {a} not imported (not an instrument arm: {', '.join(ARMS)})"
             for a in found if a not in ARMS and not arms]
    stereo = read_camera_file(Path(camera))
    sources = _open_videos(Path(video), None if right_video is None else Path(right_video), stereo, Path(camera))
    stamps = _frame_times(sources["left"], None if frame_times is None else Path(frame_times), time_offset_s)

    def frames(side: str, indices: Iterable[int]) -> Iterator[tuple[int, np.ndarray]]:
        for i in indices:
            yield i, np.array(sources[side].frame(i))

    source = ImportSource(
        name=str(video), kind="video + csv", stamps={s: stamps for s in sources},
        streams={arm: _arm_streams(table, arm, t_ns, path) for arm in names}, camera=stereo, frames=frames,
        described={"csv": str(path), "videos": {s: str(v.path) for s, v in sources.items()},
                   "camera": {"from": str(camera)},
                   **({"ini_R": f"R_0..R_8 as in {camera}"} if Path(camera).suffix.lower() == ".ini" else {}),
                   "frame_times": str(frame_times) if frame_times else f"offset {time_offset_s} s + n / fps",
                   "notes": notes})
    try:
        return write_import(source, out, number, pairing, tolerance_ms, progress)
    finally:
        for src in sources.values():
            src.close()
