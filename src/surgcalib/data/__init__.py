"""Data: the SurgPose loader (the one way data enters) and the digital twin (``data.synth``).

- :func:`load_recording` / :class:`Recording` (``recording``): a SurgPose trajectory folder, with the
  stereo camera (``stereo``), frames decoded on demand (``video``), the SurgPose file readers and their
  validation rules (``surgpose``, over ``yaml_io``), the native -> working mapping of points, masks and
  frames (``working``), frame/kinematics pairing and the lag (``pairing``), the loader's report (``report``).
- ``lag`` / ``lag_file``: the video/kinematics lag, estimated from the data and stored per folder.
- ``calibration_file``: ``calibration.json`` read/write (schema: ``docs/calibration-format.md``).
- ``synth``: the digital twin that writes SurgPose-format recordings with ground truth.

Conventions: ``docs/conventions.md``.
"""

from surgcalib.data.calibration_file import Calibration, read_calibration, write_calibration
from surgcalib.data.recording import Recording, load_recording
from surgcalib.data.report import LoadReport
from surgcalib.data.stereo import StereoCamera
from surgcalib.data.surgpose import ARM_KEYPOINT_IDS, TIP_IDS
from surgcalib.data.working import WorkingGeometry

__all__ = ["ARM_KEYPOINT_IDS", "TIP_IDS", "Calibration", "LoadReport", "Recording", "StereoCamera",
           "WorkingGeometry", "load_recording", "read_calibration", "write_calibration"]
