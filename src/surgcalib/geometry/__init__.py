"""Geometry core: rigid transforms, the OpenCV camera, triangulation, line intersection, Kabsch.

Pure torch functions, batched over leading dims, differentiable, dtype/device following the inputs;
numpy arrays are accepted too (numpy in, numpy out). Every convention (``T_a_b``, quaternion order
x-y-z-w, OpenCV camera frame, pixel centres) is in docs/conventions.md.

Modules: ``se3`` (SE(3)/SO(3) maps and parametrisations, roma underneath), ``camera`` (projection,
distortion, undistortion, rays, resized intrinsics), ``triangulate`` (two-view DLT + LM refinement),
``lines`` (least-squares intersection of 3D lines with outlier rejection: the RCM), ``registration``
(weighted Kabsch-Umeyama).
"""

from surgcalib.geometry.camera import (
    DIST_SIZES,
    distort_normalized,
    pixel_to_ray,
    project_points,
    projection_matrix,
    scale_intrinsics,
    undistort_normalized,
    undistort_points,
)
from surgcalib.geometry.lines import LineIntersection, intersect_lines
from surgcalib.geometry.registration import RigidFit, kabsch_umeyama
from surgcalib.geometry.se3 import (
    hat,
    invert,
    make_T,
    matrix_to_quat,
    matrix_to_rot6d,
    quat_to_matrix,
    rot6d_to_matrix,
    rotation_angle,
    se3_exp,
    se3_log,
    so3_exp,
    so3_log,
    transform_points,
)
from surgcalib.geometry.triangulate import reprojection_errors, triangulate_points

__all__ = [
    "DIST_SIZES",
    "distort_normalized",
    "hat",
    "intersect_lines",
    "invert",
    "kabsch_umeyama",
    "LineIntersection",
    "make_T",
    "matrix_to_quat",
    "matrix_to_rot6d",
    "pixel_to_ray",
    "project_points",
    "projection_matrix",
    "quat_to_matrix",
    "reprojection_errors",
    "RigidFit",
    "rot6d_to_matrix",
    "rotation_angle",
    "scale_intrinsics",
    "se3_exp",
    "se3_log",
    "so3_exp",
    "so3_log",
    "transform_points",
    "triangulate_points",
    "undistort_normalized",
    "undistort_points",
]
