"""What to paste into a dVRK configuration: the arm's ``base-frame``, and the ECM form for ``suj-fixed.json``.

The dVRK prepends an arm's ``base-frame`` B to its whole kinematic chain: ``measured_cp = B @ local``
(``local/measured_cp`` is the chain alone). ``T_cam_base``, which ``calibrate`` estimates, maps the frame
the recorded poses are expressed in into the left OpenCV camera, so the camera <- arm's own base transform is ``T_cam_base @ B_recorded``, with ``B_recorded`` the base frame
in effect while recording (the identity when the recording holds ``local/measured_cp``). The base frame
to paste is that transform in the dVRK camera convention (x left, y up):
``diag(-1,-1,1,1) @ T_cam_base @ B_recorded``. Which form to use for which set-up: docs/dvrk-output.md.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from surgcalib.data.calibration_file import Calibration, check_rigid
from surgcalib.errors import ConfigError, DataError
from surgcalib.io import atomic_write_json
from surgcalib.kinematics.dvrk_json import strip_json_comments

#: the file beside an imported recording that says which poses it holds (key ``cp``)
IMPORT_FILE = "import.json"
CP_KINDS = ("reported", "local")
#: the keys that make a JSON object one base frame rather than a mapping of arms to base frames
_SINGLE_KEYS = {"transform", "base-frame", "base_frame"}
ASSUMED_NO_BASE_FRAME = (
    "ASSUMED: measured_cp was recorded without a base frame (identity), so base-frame = "
    "diag(-1,-1,1,1) @ T_cam_base. If the arm had one while recording (set-up joints, an earlier "
    "registration, poses relative to the ECM as in SurgPose), this base-frame discards it: pass it with "
    "--recorded-base-frame FILE, or record local/measured_cp.")


@dataclass(frozen=True)
class BaseFrame:
    """One arm's base frame in effect while recording.

    Attributes:
        T: ``[4, 4]`` metres, maps the arm's own base into the frame its ``measured_cp`` is reported in.
        reference: the dVRK ``reference-frame`` name it was given with, or ``None``.
    """

    T: np.ndarray
    reference: str | None = None


@dataclass(frozen=True)
class ArmBaseFrame:
    """What ``dvrk_base_frame`` of one arm is computed from: the recorded base frame (``None``: the
    identity) and, in words, the assumption that makes it right."""

    recorded: np.ndarray | None
    assumption: str


def _load_json(path: Path, what: str) -> Any:
    """A JSON file that may carry ``//`` and ``/* */`` comments (as dVRK files do)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the {what} ({e.strerror or e})") from e
    try:
        return json.loads(strip_json_comments(text, str(path)))
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: invalid JSON at line {e.lineno} col {e.colno}: {e.msg}") from e


def _base_frame(value: Any, where: str) -> BaseFrame:
    """A 4x4 list, ``{"reference-frame": ..., "transform": 4x4}`` or ``{"base-frame": that}``."""
    if isinstance(value, dict):
        for key in ("base-frame", "base_frame"):
            if key in value:
                return _base_frame(value[key], f"{where}.{key}")
        if "transform" not in value:
            raise ConfigError(f"{where}: expected a 4x4 list or an object with 'transform' (and "
                              f"'reference-frame'), got keys {sorted(value)}")
        ref = value.get("reference-frame", value.get("reference_frame"))
        return BaseFrame(_matrix(value["transform"], f"{where}.transform"), None if ref is None else str(ref))
    return BaseFrame(_matrix(value, where))


def _matrix(value: Any, where: str) -> np.ndarray:
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: not a 4x4 list of numbers") from e
    try:
        return check_rigid(T, where, "the transform")
    except DataError as e:
        raise ConfigError(str(e)) from e


def _is_single(obj: Any) -> bool:
    """Whether ``obj`` is one base frame (not a mapping of arms to base frames)."""
    return isinstance(obj, list) or (isinstance(obj, dict) and bool(_SINGLE_KEYS & set(obj)))


def read_base_frames(path: str | Path, arms: list[str]) -> dict[str, BaseFrame]:
    """The recorded base frame of each of ``arms`` from ``path``.

    The file holds, per arm, a 4x4 list or the dVRK object ``{"reference-frame": ..., "transform": 4x4}``
    (or ``{"base-frame": that}``), as a mapping ``{"PSM1": ..., "PSM2": ...}``, as a console file's
    ``"arms": [{"name": "PSM1", "base-frame": ...}]``, or, when one arm is calibrated, a single one.

    Raises:
        ConfigError: unreadable or malformed file, or an arm of ``arms`` it has no base frame for.
    """
    path = Path(path)
    obj = _load_json(path, "recorded base frame file")
    if _is_single(obj):
        if len(arms) != 1:
            raise ConfigError(f"{path}: holds one base frame but {len(arms)} arms are calibrated "
                              f"({', '.join(arms)}): map each arm to its base frame, e.g. "
                              '{"PSM1": {"reference-frame": "ECM", "transform": [[...]]}, ...}')
        return {arms[0]: _base_frame(obj, str(path))}
    if isinstance(obj, dict) and isinstance(obj.get("arms"), list):
        obj = {a.get("name"): a for a in obj["arms"]
               if isinstance(a, dict) and {"base-frame", "base_frame"} & set(a)}
    if not isinstance(obj, dict):
        raise ConfigError(f"{path}: expected an object mapping arm names to base frames, got {type(obj).__name__}")
    missing = [a for a in arms if a not in obj]
    if missing:
        raise ConfigError(f"{path}: no base frame for {', '.join(missing)} (it has: "
                          f"{', '.join(map(str, obj)) or 'none'})")
    return {a: _base_frame(obj[a], f"{path}: {a}") for a in arms}


def recorded_cp_kind(folder: str | Path) -> str | None:
    """Which poses an imported recording holds, from ``folder/import.json`` key ``cp``.

    Returns ``"local"`` (``local/measured_cp``: the arm's own base), ``"reported"`` (``measured_cp``), or
    ``None`` when there is no such file or key.

    Raises:
        DataError: ``import.json`` is not valid JSON or ``cp`` is not one of :data:`CP_KINDS`.
    """
    path = Path(folder) / IMPORT_FILE
    if not path.is_file():
        return None
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"{path}: cannot read the import record ({e})") from e
    cp = obj.get("cp") if isinstance(obj, dict) else None
    if cp is not None and cp not in CP_KINDS:
        raise DataError(f"{path}: 'cp' is {cp!r}, expected one of {', '.join(CP_KINDS)}")
    return cp


@dataclass(frozen=True)
class DvrkOptions:
    """The options of the dVRK output (``calibrate --recorded-base-frame --camera-frame --ecm-local-cp``).

    Attributes:
        recorded_base_frame: file of the base frames in effect while recording (:func:`read_base_frames`).
        camera_frame: the ``reference-frame`` name the pasted base frame is given in.
        ecm_local_cp: file of the ECM's ``local/measured_cp`` while recording (:func:`read_ecm_local_cp`);
            with it, the ``suj-fixed.json`` form is written too.
    """

    recorded_base_frame: str | Path | None = None
    camera_frame: str = "camera"
    ecm_local_cp: str | Path | None = None


@dataclass(frozen=True)
class DvrkPlan:
    """The inputs of the dVRK output, read before calibrating so that a bad file fails fast."""

    arms: dict[str, ArmBaseFrame]
    camera_frame: str
    ecm_local_cp: np.ndarray | None


def plan_dvrk_output(folder: str | Path, arms: list[str], options: DvrkOptions | None = None) -> DvrkPlan:
    """Per arm, the recorded base frame ``dvrk_base_frame`` is computed with, and the assumption made.

    ``folder`` is the trajectory folder: its ``import.json`` may say that the poses are local.

    Raises:
        ConfigError: a bad base-frame or ECM file, or a base frame given for a recording of local poses
            (no base frame was prepended to them).
    """
    opt = options or DvrkOptions()
    ecm = None if opt.ecm_local_cp is None else read_ecm_local_cp(opt.ecm_local_cp)
    return DvrkPlan(_arm_base_frames(folder, arms, opt.recorded_base_frame), opt.camera_frame, ecm)


def _arm_base_frames(folder: str | Path, arms: list[str], recorded: str | Path | None) -> dict[str, ArmBaseFrame]:
    kind = recorded_cp_kind(folder)
    if kind == "local":
        if recorded is not None:
            raise ConfigError(f"--recorded-base-frame {recorded}: {Path(folder) / IMPORT_FILE} says the poses "
                              "are local/measured_cp, which no base frame was prepended to; leave the option out")
        note = (f"the poses are local/measured_cp ({IMPORT_FILE}: cp = local), so T_cam_base maps the arm's "
                "own base and base-frame = diag(-1,-1,1,1) @ T_cam_base")
        return {a: ArmBaseFrame(None, note) for a in arms}
    if recorded is None:
        return {a: ArmBaseFrame(None, ASSUMED_NO_BASE_FRAME) for a in arms}
    out = {}
    for arm, bf in read_base_frames(recorded, arms).items():
        ref = f" (reference-frame {bf.reference!r})" if bf.reference else ""
        out[arm] = ArmBaseFrame(bf.T, f"measured_cp was recorded with the base frame of {recorded}{ref}: "
                                      "base-frame = diag(-1,-1,1,1) @ T_cam_base @ recorded_base_frame")
    return out


def apply_base_frames(cal: Calibration, plan: DvrkPlan) -> None:
    """Set each calibrated arm's recorded base frame and assumption (arms that failed are not in ``cal``)."""
    for arm, entry in cal.arms.items():
        entry.recorded_base_frame = plan.arms[arm].recorded
        entry.base_frame_assumption = plan.arms[arm].assumption


def console_snippet(dvrk_base_frame: np.ndarray, camera_frame: str = "camera") -> dict[str, Any]:
    """``{"base-frame": {"reference-frame": camera_frame, "transform": 4x4}}``, as a console file takes it."""
    return {"base-frame": {"reference-frame": camera_frame, "transform": np.asarray(dvrk_base_frame).tolist()}}


def suj_fixed_entry(arm: str, dvrk_base_frame: np.ndarray, ecm_local_cp: np.ndarray) -> dict[str, Any]:
    """The arm's ``suj-fixed.json`` entry: its base relative to the ECM's RCM, ``ECM local/measured_cp @
    dvrk_base_frame`` (the ECM tip taken as the dVRK camera frame, as dVRK registration tools do)."""
    return {"name": arm, "measured_cp": (np.asarray(ecm_local_cp) @ np.asarray(dvrk_base_frame)).tolist()}


def read_ecm_local_cp(path: str | Path) -> np.ndarray:
    """The ECM's ``local/measured_cp`` while recording: a 4x4 list or ``{"transform": 4x4}`` (metres)."""
    return _base_frame(_load_json(Path(path), "ECM pose file"), str(path)).T


def write_dvrk_outputs(out: str | Path, cal: Calibration, plan: DvrkPlan) -> dict[str, list[Path]]:
    """Write ``out/dvrk_base_frame_<arm>.json`` (and ``out/suj_fixed_<arm>.json`` given an ECM pose).

    Returns:
        arm -> the files written for it.
    """
    out = Path(out)
    written: dict[str, list[Path]] = {}
    for arm, entry in cal.arms.items():
        paths = [atomic_write_json(out / f"dvrk_base_frame_{arm}.json",
                                   console_snippet(entry.dvrk_base_frame, plan.camera_frame), indent=2)]
        if plan.ecm_local_cp is not None:
            paths.append(atomic_write_json(out / f"suj_fixed_{arm}.json",
                                           suj_fixed_entry(arm, entry.dvrk_base_frame, plan.ecm_local_cp),
                                           indent=2))
        written[arm] = paths
    return written
