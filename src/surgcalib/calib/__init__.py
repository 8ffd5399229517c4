"""The SurgCalib calibration pipeline: T_cam_base per arm from monocular video + raw joints.

The method of ``docs/calibration.md``, one module per stage: :mod:`.config` (:class:`CalibConfig`, one
section per stage), :mod:`.state` and :mod:`.stages` (the stages over one state), :mod:`.checkpoint`
(resume), the initialisation (:mod:`.pnp`, :mod:`.global_pnp`, :mod:`.jaw_length`, :mod:`.prior`,
:mod:`.insertion`, :mod:`.kinematic_init`, :mod:`.pairs`, :mod:`.reported`), render-and-compare
(:mod:`.observations`, :mod:`.problem`, :mod:`.losses`, :mod:`.optim`, :mod:`.phases`, :mod:`.rcm`), the
hand-eye step (:mod:`.handeye`, :mod:`.select`, and :mod:`.axxb` for comparison),
:mod:`.pipeline` (:func:`calibrate`), :mod:`.result`, :mod:`.run` (files in, files out), :mod:`.sources`
(detections files, mask folders), :mod:`.dvrk_output` (the dVRK base frame to paste) and :mod:`.diagnostics`.
Conventions: ``docs/conventions.md``.
"""

from surgcalib.calib.config import CalibConfig, load_config
from surgcalib.calib.pipeline import calibrate
from surgcalib.calib.result import ArmResult, CalibrationResult

__all__ = ["ArmResult", "CalibConfig", "CalibrationResult", "calibrate", "load_config"]
