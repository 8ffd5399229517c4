"""The digital twin: SurgPose-format recordings of a simulated dVRK with known ground truth.

Modules: ``camera`` (stereo rig, ini, per-pixel rays), ``lnd`` (analytic instrument solids), ``raycast``
(ray/solid intersection), ``tissue`` (textured background surface), ``scene`` (shading, dots, blur,
noise), ``motion`` (arm placement, hand-eye frames, trajectories), ``errors`` (kinematic error model),
``labels`` (keypoint labels and boxes), ``world`` (the family of worlds a recording is drawn from),
``session`` (what a session's videos share, one video's truth), ``views`` (rendering and labelling the
frames), ``files`` (the text files and ground truth), ``writer`` (:func:`write_twin`, the files on disk).
Image formation is a ray caster of analytic solids, independent of the Gaussian-splatting renderer
that the calibration fits. Conventions: ``docs/conventions.md``; worlds: ``docs/twin.md``.
"""

from surgcalib.data.synth.errors import LEVELS, ErrorModel, sample_error_model
from surgcalib.data.synth.session import Session
from surgcalib.data.synth.world import AXES, VARY_LEVELS, World, load_world, sample_world
from surgcalib.data.synth.writer import make_session, simulate_video, write_twin, write_video

__all__ = ["AXES", "LEVELS", "VARY_LEVELS", "ErrorModel", "Session", "World", "load_world", "make_session",
           "sample_error_model", "sample_world", "simulate_video", "write_twin", "write_video"]
