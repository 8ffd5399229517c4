"""Reading and writing ``calibration.json``, the hand-eye result that ``calibrate`` writes.

The schema is documented in ``docs/calibration-format.md`` and kept stable: version 1 readers accept
every version-1 file, unknown keys are preserved on a read/write round trip. ``T_cam_base`` (per arm)
maps the arm's reported frame (the frame of ``api_cp_data.yaml`` / dVRK ``measured_cp``) into the left
OpenCV camera frame of the raw images, in metres (``docs/conventions.md``). The dVRK base frame derived
from it (``dvrk_base_frame``) also needs the base frame that was in effect while recording
(``recorded_base_frame``; docs/dvrk-output.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from surgcalib.errors import DataError
from surgcalib.io import atomic_write_json, read_json

FORMAT = "surgcalib-calibration"
VERSION = 1
#: ``T_dvrkcam_cvcam``: the dVRK camera convention (x left, y up) from the OpenCV one.
DVRK_FROM_OPENCV = np.diag([-1.0, -1.0, 1.0, 1.0])
#: the arm keys :class:`ArmCalibration` holds as fields (``dvrk_base_frame`` is derived, never read)
_ARM_KEYS = ("T_cam_base", "recorded_base_frame", "dvrk_base_frame", "dvrk_base_frame_assumption")


@dataclass
class ArmCalibration:
    """One arm's result.

    Attributes:
        T_cam_base: ``[4, 4]`` float64, maps the arm's reported frame into the left OpenCV camera (m).
        extra: every other key of the arm's entry (diagnostics such as ``rcm_cam``, ``n_frames_used``),
            kept verbatim.
        recorded_base_frame: ``[4, 4]`` the dVRK base frame in effect while the calibration video was
            recorded (reported frame <- the arm's own base), or ``None``: none was given, the reported
            frame is taken as the arm's own base.
        base_frame_assumption: in words, what ``dvrk_base_frame`` assumes about the recorded kinematics.
    """

    T_cam_base: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)
    recorded_base_frame: np.ndarray | None = None
    base_frame_assumption: str | None = None

    @property
    def T_cam_local(self) -> np.ndarray:
        """``[4, 4]`` the arm's own base (dVRK ``local/measured_cp`` frame) -> left OpenCV camera (m)."""
        B = np.eye(4) if self.recorded_base_frame is None else self.recorded_base_frame
        return self.T_cam_base @ B

    @property
    def dvrk_base_frame(self) -> np.ndarray:
        """``[4, 4]`` the dVRK ``base-frame`` to set: ``diag(-1,-1,1,1) @ T_cam_base @ recorded_base_frame``.

        The dVRK prepends its base frame to the whole chain (``measured_cp = base_frame @ local``), so
        this maps the arm's own base into the camera in the dVRK camera convention (x left, y up).
        """
        return DVRK_FROM_OPENCV @ self.T_cam_local


@dataclass
class Calibration:
    """A whole ``calibration.json``.

    Attributes:
        arms: arm name (``"PSM1"``, ``"PSM3"``) -> :class:`ArmCalibration`.
        method: what produced it (``"surgcalib"``, ``"pnp-kabsch"``, ...), or ``None``.
        camera: the camera the calibration was computed with (free-form, see the docs), or ``None``.
        extra: every other top-level key, kept verbatim.
        path: where it was read from, if it was.
    """

    arms: dict[str, ArmCalibration]
    method: str | None = None
    camera: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @classmethod
    def from_transforms(cls, transforms: dict[str, np.ndarray], method: str | None = None,
                        **extra: Any) -> Calibration:
        """Build a calibration from ``{arm: T_cam_base [4, 4]}`` (metres)."""
        arms = {arm: ArmCalibration(check_rigid(np.asarray(T, dtype=np.float64), f"arm {arm}"))
                for arm, T in transforms.items()}
        return cls(arms=arms, method=method, extra=dict(extra))

    def to_dict(self) -> dict[str, Any]:
        """The JSON object, with ``T_cam_base`` and the derived ``dvrk_base_frame`` as nested lists."""
        out: dict[str, Any] = {"format": FORMAT, "version": VERSION}
        if self.method is not None:
            out["method"] = self.method
        arms: dict[str, Any] = {}
        for name, arm in self.arms.items():
            entry = dict(arm.extra)
            entry["T_cam_base"] = arm.T_cam_base.tolist()
            if arm.recorded_base_frame is not None:
                entry["recorded_base_frame"] = arm.recorded_base_frame.tolist()
            entry["dvrk_base_frame"] = arm.dvrk_base_frame.tolist()
            if arm.base_frame_assumption is not None:
                entry["dvrk_base_frame_assumption"] = arm.base_frame_assumption
            arms[name] = entry
        out["arms"] = arms
        if self.camera is not None:
            out["camera"] = self.camera
        for key, value in self.extra.items():
            out.setdefault(key, value)
        return out


def check_rigid(T: np.ndarray, where: str, name: str = "T_cam_base") -> np.ndarray:
    """``T`` if it is a 4x4 rigid transform; else a :class:`DataError` naming ``where`` and ``name``."""
    if T.shape != (4, 4):
        raise DataError(f"{where}: {name} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise DataError(f"{where}: {name} holds NaN or inf")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise DataError(f"{where}: {name}'s rotation block is not a rotation (RᵀR ≠ I or det < 0)")
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise DataError(f"{where}: {name}'s last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def _read_T(entry: dict, key: str, where: str) -> np.ndarray:
    try:
        T = np.asarray(entry[key], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{where}: {key} is not a 4x4 list of numbers") from exc
    return check_rigid(T, where, key)


def read_calibration(path: str | os.PathLike[str]) -> Calibration:
    """Read and validate a ``calibration.json``.

    Accepts the minimal form ``{"arms": {"PSM1": {"T_cam_base": [[...]]}}}`` as well as full files.

    Raises:
        DataError: missing file, invalid JSON, wrong ``format``/``version``, or a ``T_cam_base`` that is
            not a 4x4 rigid transform (the message names the file and the arm).
    """
    path = Path(path)
    obj = read_json(path, "calibration file")
    if not isinstance(obj, dict) or not isinstance(obj.get("arms"), dict) or not obj["arms"]:
        raise DataError(f"{path}: expected an object with a non-empty 'arms' mapping")
    fmt = obj.get("format", FORMAT)
    if fmt != FORMAT:
        raise DataError(f"{path}: 'format' is {fmt!r}, expected {FORMAT!r}")
    version = obj.get("version", VERSION)
    if version != VERSION:
        raise DataError(f"{path}: 'version' is {version!r}; this surgcalib reads version {VERSION}")
    arms = {}
    for name, entry in obj["arms"].items():
        if not isinstance(entry, dict) or "T_cam_base" not in entry:
            raise DataError(f"{path}: arm {name!r} has no 'T_cam_base'")
        where = f"{path}: arm {name!r}"
        T = _read_T(entry, "T_cam_base", where)
        B = _read_T(entry, "recorded_base_frame", where) if "recorded_base_frame" in entry else None
        assumption = entry.get("dvrk_base_frame_assumption")
        extra = {k: v for k, v in entry.items() if k not in _ARM_KEYS}
        arms[str(name)] = ArmCalibration(T, extra, B, None if assumption is None else str(assumption))
    extra = {k: v for k, v in obj.items() if k not in ("format", "version", "arms", "method", "camera")}
    return Calibration(arms=arms, method=obj.get("method"), camera=obj.get("camera"), extra=extra,
                       path=path)


def write_calibration(path: str | os.PathLike[str], calibration: Calibration) -> Path:
    """Write ``calibration`` atomically (temporary file + ``os.replace``); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_json(path, calibration.to_dict(), indent=2, default=_json_default)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to calibration.json")
