"""Pair an :class:`~.source.ImportSource` by stamp and write it as a SurgPose trajectory folder.

Written into ``OUT/.<N:06d>.importing-<pid>/`` and renamed to ``OUT/<N:06d>/`` only once every file is
complete (a failed import leaves nothing that looks like a recording). Files: ``regular/left_video.mp4``
(and ``right_video.mp4``), ``api_jp_data.yaml``, ``api_cp_data.yaml``, ``gripper_angle.yaml`` (one jaw
value per frame, arms with a jaw topic), ``StereoCalibrationDVRK.ini`` (``T`` in mm; ``R`` stored as it is,
not transposed as MATLAB exports it, since an imported recording has no labels by which the loader could
decide between the two, and it then reads ``R`` as written) and ``import.json`` (``docs/importing.md``).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import surgcalib
from surgcalib.data.importers.source import ImportSource
from surgcalib.data.importers.sync import Paired, check_mode, match_right, pair_stream
from surgcalib.data.importers.video_out import write_videos
from surgcalib.data.surgpose import video_folder_name
from surgcalib.errors import ConfigError, DataError
from surgcalib.io import atomic_write_json, json_safe


@dataclass(frozen=True)
class FramePlan:
    """Which source images become the written frames, and the kinematics paired with them.

    Attributes:
        left, right: ``[N]`` source indices per side (``right`` None without right images).
        stamps: ``[N]`` int ns stamps of the written frames.
        paired: arm -> role -> :class:`Paired` at the written frames.
        right_offset_ms: ``[N]`` right minus left image stamp (None without right images).
        dropped: reason -> frames (a frame may count under several reasons); ``total`` the frames dropped.
    """

    left: np.ndarray
    right: np.ndarray | None
    stamps: np.ndarray
    paired: dict[str, dict[str, Paired]]
    right_offset_ms: np.ndarray | None
    dropped: dict[str, int]


def plan_frames(source: ImportSource, mode: str, tolerance_ms: float) -> FramePlan:
    """The frames to write: left images (stamp order, repeated stamps once) with a right image (when the
    recording has them) and every stream of every arm within the tolerance."""
    tol = round(float(tolerance_ms) * 1e6)
    if tol < 0:
        raise ConfigError(f"--tolerance-ms must be >= 0, got {tolerance_ms}")
    t_left = source.stamps["left"]
    order = np.argsort(t_left, kind="stable")
    first = np.ones(len(order), bool)
    first[1:] = t_left[order][1:] != t_left[order][:-1]
    dropped = {"repeated left image stamp": int((~first).sum())}
    order = order[first]
    t = t_left[order]
    keep = np.ones(len(order), bool)
    right = right_offset = None
    if "right" in source.stamps:
        r_order = np.argsort(source.stamps["right"], kind="stable")
        near, ok = match_right(t, source.stamps["right"][r_order], tol)
        right, keep = r_order[near], keep & ok
        right_offset = (source.stamps["right"][right] - t) / 1e6
        dropped["no right image within the tolerance"] = int((~ok).sum())
    paired = {arm: {role: pair_stream(s, t, mode, tol) for role, s in roles.items()}
              for arm, roles in source.streams.items()}
    for arm, roles in paired.items():
        for role, p in roles.items():
            dropped[f"no {arm} {role} within the tolerance"] = int((~p.ok).sum())
            keep &= p.ok
    dropped["total"] = int(len(t_left) - keep.sum())
    if keep.sum() < 2:
        raise DataError(f"{source.name}: only {int(keep.sum())} of {len(t_left)} images have kinematics within "
                        f"{tolerance_ms} ms ({_reasons(dropped)}); expected at least 2")
    paired = {a: {r: Paired(p.values[keep], p.offset_ms[keep], p.ok[keep]) for r, p in roles.items()}
              for a, roles in paired.items()}
    return FramePlan(order[keep], None if right is None else right[keep], t[keep], paired,
                     None if right_offset is None else right_offset[keep], dropped)


def _reasons(dropped: dict[str, int]) -> str:
    return "; ".join(f"{k}: {v}" for k, v in dropped.items() if v and k != "total") or "none dropped"


@contextmanager
def staging(out: Path, video: int) -> Iterator[Path]:
    """A temporary folder beside ``OUT/<video:06d>/``, renamed to it when the block completes; on failure it
    is removed, and so is ``OUT`` when this import created it and it is empty."""
    final = out / video_folder_name(video)
    if final.exists():
        raise ConfigError(f"{final} exists: remove it or import as another --video")
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f".{final.name}.importing-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
        if created and not final.exists() and not any(out.iterdir()):
            out.rmdir()


def write_import(source: ImportSource, out: str | os.PathLike, video: int, mode: str = "nearest",
                 tolerance_ms: float = 20.0, progress: bool = True) -> Path:
    """Pair ``source`` (:func:`plan_frames`) and write ``OUT/<video:06d>/`` (module docstring); return it."""
    from surgcalib.data.synth.camera import StereoRig, ini_text
    from surgcalib.data.synth.files import write_kinematics

    plan = plan_frames(source, check_mode(mode), tolerance_ms)
    out = Path(out)
    with staging(out, int(video)) as tmp:
        fps = write_videos(tmp / "regular", source, plan.left, plan.right, plan.stamps, progress)
        p = plan.paired
        write_kinematics(tmp, {a: r["measured_cp"].values for a, r in p.items()},
                         {a: r["measured_js"].values for a, r in p.items()},
                         {a: r["jaw"].values[:, 0] for a, r in p.items() if "jaw" in r}, len(plan.stamps))
        c = source.camera  # ini_text stores rig.R transposed (MATLAB's export); given Rᵀ it stores R itself
        rig = StereoRig(c.size, c.K_left, c.K_right, _eight(c.dist_left), _eight(c.dist_right), c.R.T, c.T)
        (tmp / "StereoCalibrationDVRK.ini").write_text(ini_text(rig))
        atomic_write_json(tmp / "import.json", json_safe(_description(source, plan, mode, tolerance_ms, fps)),
                          indent=1)
    return out / video_folder_name(video)


def _eight(dist: np.ndarray) -> np.ndarray:
    return np.concatenate([dist, np.zeros(8 - len(dist))])


def _description(source: ImportSource, plan: FramePlan, mode: str, tolerance_ms: float, fps: float) -> dict:
    """``import.json`` (``docs/importing.md``)."""
    streams = {a: {r: {"samples": len(s.stamps), "rate_hz": s.rate_hz(), "repeated_stamps": s.duplicates}
                   for r, s in roles.items()} for a, roles in source.streams.items()}
    images = {side: {"images": len(t), "rate_hz": _rate(t)} for side, t in source.stamps.items()}
    offsets = {a: {r: p.offset_ms for r, p in roles.items()} for a, roles in plan.paired.items()}
    return {
        "generator": f"surgcalib {surgcalib.__version__} import", "source": source.name, "kind": source.kind,
        "ini_R": "StereoCalibrationDVRK.ini stores R itself (R_0..R_8 row-major, X_right = R X_left + T), not "
                 "MATLAB's transpose: without labels the loader reads R as written",
        **source.described,
        "pairing": {"mode": mode, "tolerance_ms": float(tolerance_ms),
                    "offset": "stamp of the kinematics sample used minus the image stamp, ms (interpolate: "
                              "of the closer of the two samples blended)"},
        "streams": streams, "images": images, "video_fps": fps,
        "frames": {"source_images": len(source.stamps["left"]), "written": len(plan.stamps),
                   "dropped": plan.dropped,
                   "dropped_note": "a frame may count under several reasons; total counts each frame once"},
        "frame_stamps_ns": plan.stamps, "source_index": {"left": plan.left, "right": plan.right},
        "offsets_ms": offsets, "right_image_offset_ms": plan.right_offset_ms,
    }


def _rate(t: np.ndarray) -> float | None:
    s = np.unique(t)
    return None if len(s) < 2 else float(1e9 / np.median(np.diff(s)))
