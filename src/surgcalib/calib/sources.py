"""Where ``calibrate`` takes its keypoints and masks from, when not the recording's own.

Both are read by the SurgPose readers (:mod:`surgcalib.data.surgpose`) and mapped by the recording's
:class:`~surgcalib.data.working.WorkingGeometry`, the same rules and mapping as the recording's labels
and masks:

- :func:`keypoints_from_file`: a detections file in the SurgPose keypoint YAML format (native pixels of
  the left camera, e.g. written by ``surgcalib detect``).
- :func:`mask_reader`: ``DIR/frame{N}.png`` masks (0 background, value = arm number) at the native size.
- :func:`right_keypoints`: which right keypoints go with the left ones.
- :func:`kinematics_from_files`: each arm's kinematic model from the dVRK's own arm and tool JSON files
  (``--arm-json`` / ``--tool-json``), instead of the Classic PSM + LND 400006.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from surgcalib.arms import ARMS
from surgcalib.data.surgpose import mask_path, read_mask_png
from surgcalib.errors import ConfigError, DataError
from surgcalib.kinematics import PSM


def right_keypoints(recording, kp_left: np.ndarray | None, kp_right: np.ndarray | None) -> np.ndarray | None:
    """The right view's keypoints: ``kp_right`` where given, else the recording's right labels where the left
    keypoints are its labels too (``kp_left`` None), else None: detections are never paired with the other
    view's labels."""
    if kp_right is not None:
        return kp_right
    return recording.kp_right if kp_left is None else None


def keypoints_from_file(path: str | Path, recording, side: str = "left") -> np.ndarray:
    """``[N, 14, 2]`` keypoints (NaN = missing) of ``path`` (``side``'s camera) in the recording's working pixels."""
    return recording.read_keypoints(path, side)


def mask_reader(folder: str | Path, recording, side: str = "left") -> Callable[[int], np.ndarray | None]:
    """``n -> uint8 [H, W]`` reading ``folder/frame{n}.png`` (``side``'s camera) into the recording's working
    geometry."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: mask folder not found")

    def read(n: int) -> np.ndarray | None:
        path = mask_path(folder, n)
        m = read_mask_png(path, n)
        return None if m is None else recording.geometry.mask(m, side, path)

    return read


def kinematics_from_files(arm_json: str | None, tool_json: str | None, arms: Sequence[str]) -> dict[str, PSM]:
    """Per arm the :class:`~surgcalib.kinematics.PSM` of its dVRK arm and tool files.

    Each spec is one file for every arm (``PSM_Si.json``), files per arm (``PSM1=a.json,PSM2=b.json``), or
    both (``PSM2=b.json,a.json``: the plain file for the arms not named). An arm given one of the two
    files must be given the other (a tool on the wrong arm moves the tip by centimetres); arms given
    neither are left out (the caller's default, the Classic PSM + LND 400006).

    Raises:
        ConfigError: a malformed spec, an arm the recording does not have, one file of a pair only, or
            a file the dVRK reader refuses (naming it).
    """
    files = {"--arm-json": _per_arm(arm_json, "--arm-json", arms), "--tool-json": _per_arm(tool_json, "--tool-json", arms)}
    models: dict[str, PSM] = {}
    for arm in arms:
        a, t = files["--arm-json"].get(arm), files["--tool-json"].get(arm)
        if (a is None) != (t is None):
            given, missing = ("--arm-json", "--tool-json") if t is None else ("--tool-json", "--arm-json")
            raise ConfigError(f"{given} gives {arm} a file but {missing} does not: the arm and tool files go "
                              "together")
        if a is not None:
            models[arm] = PSM.from_dvrk_json(a, t)
    return models


def _per_arm(spec: str | None, option: str, arms: Sequence[str]) -> dict[str, Path]:
    """``arm -> file`` of one ``--arm-json`` / ``--tool-json`` spec (see :func:`kinematics_from_files`)."""
    if not spec:
        return {}
    named: dict[str, Path] = {}
    plain: list[Path] = []
    for item in (p.strip() for p in spec.split(",")):
        arm, sep, path = item.partition("=")
        if sep and arm in ARMS:
            if arm not in arms:
                raise ConfigError(f"{option} {spec!r}: {arm} is not an arm of this calibration ({', '.join(arms)})")
            named[arm] = Path(path)
        elif item:
            plain.append(Path(item))
    if len(plain) > 1:
        raise ConfigError(f"{option} {spec!r}: at most one file without an arm name (ARM=FILE for the others)")
    return {a: named.get(a, plain[0] if plain else None) for a in arms if a in named or plain}
