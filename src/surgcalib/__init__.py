"""surgcalib: markerless hand-eye calibration of the da Vinci surgical robot (dVRK).

The Python API (the same steps as the ``surgcalib`` command; README "Python API")::

    import surgcalib
    rec = surgcalib.load_recording("data", 0)                         # one SurgPose trajectory
    cal = surgcalib.calibrate("data", video=0, out="cal")             # -> cal/calibration.json
    ev = surgcalib.evaluate("data", cal, videos=[1, 2], out="report") # the paper's tip errors

- :func:`load_recording` / ``Recording``: :func:`surgcalib.data.load_recording`.
- :func:`calibrate`: T_cam_base per arm from one video, written to ``out``; returns a :class:`Calibration`.
- :func:`evaluate`: :func:`surgcalib.eval.evaluate` (one calibration on some videos, no refitting).
- :class:`Calibration`: a ``calibration.json`` (:mod:`surgcalib.data.calibration_file`).
- :class:`CalibConfig`: the method's settings (:mod:`surgcalib.calib.config`).

These names are imported on first use, so ``import surgcalib`` loads neither torch nor numba.

Subpackages, one concept each (see docs/architecture.md):

- ``geometry``   SE(3)/SO(3), pinhole + OpenCV distortion, triangulation, line intersection, Kabsch.
- ``kinematics`` modified-DH chains, dVRK PSM + LND constants and JSON loader, LND keypoints.
- ``render``     differentiable Gaussian rasterizer (torch reference, numba CPU, gsplat CUDA).
- ``instrument`` articulated Gaussian model of the instrument (parts, PLY I/O, appearance fit).
- ``data``       SurgPose loader and the digital twin that writes SurgPose-format recordings.
- ``perception`` masks and keypoints from images (built-in network, SAM 2 adapter).
- ``calib``      the SurgCalib pipeline: EPnP init, RCM, two-phase render-and-compare, Kabsch.
- ``eval``       the paper's evaluation protocol and reports.
- ``cli``        the ``surgcalib`` command; parses and calls, computes nothing.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from surgcalib.calib.config import CalibConfig
    from surgcalib.data.calibration_file import Calibration

__version__ = "0.1.0"
__all__ = ["CalibConfig", "Calibration", "Recording", "calibrate", "evaluate", "load_recording"]

_LAZY = {
    "load_recording": "surgcalib.data.recording",
    "Recording": "surgcalib.data.recording",
    "evaluate": "surgcalib.eval.evaluate",
    "Calibration": "surgcalib.data.calibration_file",
    "CalibConfig": "surgcalib.calib.config",
}


def __getattr__(name: str) -> Any:
    """Import the API names of :data:`_LAZY` on first use (PEP 562)."""
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'surgcalib' has no attribute {name!r}")


def calibrate(data: str | os.PathLike, video: int, out: str | os.PathLike, *,
              config: CalibConfig | str | os.PathLike | None = None, method: str | None = None,
              arms: list[str] | None = None, keypoints: str | os.PathLike = "labels",
              masks: str | os.PathLike | None = None, frames: str | None = None,
              size: tuple[int, int] = (640, 512), device: str = "cpu", resume: bool = False,
              arm_json: str | None = None, tool_json: str | None = None,
              recorded_base_frame: str | os.PathLike | None = None, camera_frame: str = "camera",
              ecm_local_cp: str | os.PathLike | None = None) -> Calibration:
    """Calibrate each arm of trajectory ``video`` of the data root ``data``, as ``surgcalib calibrate`` does.

    Args:
        data: SurgPose-format data root (holds ``000000/``, ...).
        video: trajectory number.
        out: output folder: ``calibration.json``, ``dvrk_base_frame_<arm>.json``, ``diagnostics/``.
        config: a :class:`CalibConfig`, the path of a JSON/YAML config file, or None (the defaults).
        method: ``"surgcalib"`` or ``"pnp-kabsch"``; overrides the config's when given.
        arms: arms to calibrate (default: every arm of the recording).
        keypoints: ``"labels"`` (the recording's) or a SurgPose-format keypoint YAML of detections.
        masks: a root laid out as a data root (``MASKS/<video:06d>/masks_left/frame{N}.png``, what
            ``surgcalib detect``/``segment`` write); None: the recording's own ``masks_left/``.
        frames: ``"start:stop:step"`` (default: every frame).
        size: working image size ``(W, H)``.
        device: ``"cpu"`` or ``"cuda"``.
        resume: continue a killed run from ``out/checkpoint/``.
        arm_json, tool_json: the dVRK's own arm and tool files, one for every arm or ``"ARM=FILE,..."``
            per arm (as ``calibrate --arm-json/--tool-json``); default the Classic PSM + LND 400006.
        recorded_base_frame, camera_frame, ecm_local_cp: the dVRK output's inputs (as the command's
            options of the same names; ``docs/dvrk-output.md``).

    Returns:
        The :class:`Calibration` written to ``out/calibration.json`` (its ``path`` set).

    Raises:
        DataError: unusable data (messages name the file); ConfigError: a bad config or option.
    """
    from pathlib import Path

    from surgcalib.calib.config import CalibConfig, load_config
    from surgcalib.calib.dvrk_output import DvrkOptions
    from surgcalib.calib.run import run_calibration
    from surgcalib.data.calibration_file import read_calibration

    flags = {} if method is None else {"method": method}
    if isinstance(config, CalibConfig):
        cfg = config.updated(flags, "method")
    else:
        cfg = load_config(config, flags) if config is not None else CalibConfig().updated(flags, "method")
    mask_dir = None if masks is None else Path(masks) / f"{int(video):06d}" / "masks_left"
    res = run_calibration(data, video, out, arms=arms, keypoints=str(keypoints), masks=mask_dir, config=cfg,
                          size=size, frames=frames, resume=resume, device=device, arm_json=arm_json,
                          tool_json=tool_json, dvrk=DvrkOptions(recorded_base_frame, camera_frame, ecm_local_cp))
    return read_calibration(res.calibration)
