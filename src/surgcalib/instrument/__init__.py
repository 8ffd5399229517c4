"""The articulated Gaussian model of a surgical instrument (the Large Needle Driver by default).

Owns: the model itself, Gaussians fixed in the frames of the four rigid parts
(``shaft, wrist, jaw_left, jaw_right``), posed by the kinematics and rendered with the part or the arm
as label (:mod:`.model`); building it without downloads, from the instrument's geometry
(:mod:`.shapes`) or from meshes placed by the dVRK URDF layout (:mod:`.mesh_layout`), by sampling
flat Gaussians on the surfaces (:mod:`.surface`, :mod:`.build`); the 3DGS PLY format with part labels
(:mod:`.ply`); view-dependent colour (:mod:`.sh`); appearance fitting from frames (:mod:`.fit`); and the
one bridge from kinematics to part transforms, keypoints and shaft line (:mod:`.pose`).
Frames and conventions: docs/conventions.md.
"""

from surgcalib.instrument.build import from_meshes, procedural
from surgcalib.instrument.mesh_layout import DVRK_CAUDIER_LAYOUT, MeshPlacement, load_layout
from surgcalib.instrument.model import PARTS, InstrumentModel, PosedGaussians, render_scene
from surgcalib.instrument.ply import PLY_VERSION, load_ply, save_ply
from surgcalib.instrument.pose import InstrumentPose, ProjectedFeatures, pose_from_joints, pose_from_paper
from surgcalib.instrument.shapes import LNDGeometry, lnd_part_meshes

__all__ = [
    "PARTS",
    "InstrumentModel",
    "PosedGaussians",
    "render_scene",
    "procedural",
    "from_meshes",
    "DVRK_CAUDIER_LAYOUT",
    "MeshPlacement",
    "load_layout",
    "PLY_VERSION",
    "load_ply",
    "save_ply",
    "InstrumentPose",
    "ProjectedFeatures",
    "pose_from_joints",
    "pose_from_paper",
    "LNDGeometry",
    "lnd_part_meshes",
]
