"""The SurgCalib calibration pipeline: T_cam_base per arm from monocular video + raw joints.

Owns the method of ``docs/calibration.md``, one module per step: :mod:`.init` (EPnP + RANSAC),
:mod:`.rcm` (RCM from shaft lines), :mod:`.losses` and :mod:`.problem` (render-and-compare terms),
:mod:`.optim` (per-frame Adam and Levenberg-Marquardt), :mod:`.phases` (phase 1 and phase 2),
:mod:`.handeye` (robust weighted Kabsch-Umeyama), :mod:`.pipeline` (:func:`calibrate`), :mod:`.run`
(files in, files out), :mod:`.sources` (detections files, mask folders), :mod:`.checkpoint` (resume),
:mod:`.diagnostics` (tables and pictures) and :mod:`.config` (:class:`CalibConfig`).
Conventions: ``docs/conventions.md``.
"""

from surgcalib.calib.config import CalibConfig, load_config
from surgcalib.calib.pipeline import calibrate
from surgcalib.calib.result import ArmResult, CalibrationResult

__all__ = ["ArmResult", "CalibConfig", "CalibrationResult", "calibrate", "load_config"]
