"""Classical hand-eye calibration (AX = XB and AX = ZB) as baselines, through OpenCV.

Set-up (eye-to-hand): the camera is fixed and the "target" is the instrument on the arm. Per frame ``i``:

- ``T_base_tip[i]``: the reported ``measured_cp`` pose (tool tip in the arm's reported frame);
- ``T_cam_tool[i]``: the tool pose estimated in the left OpenCV camera (e.g. PnP of the instrument).

Both are tied by the two unknown constant transforms ``T_cam_tool[i] = T_cam_base · T_base_tip[i] ·
T_tip_tool`` (``docs/conventions.md``: ``T_a_b`` maps b into a).

- ``calibrateHandEye`` (methods ``tsai``, ``park``, ``horaud``, ``andreff``, ``daniilidis``) solves the
  eye-in-hand problem ``gripper2base · cam2gripper · target2cam = const``; as its documentation explains
  for eye-to-hand, feeding it the inverted robot poses ``T_tip_base[i]`` as "gripper2base" returns
  ``T_base_cam`` as "cam2gripper". ``T_tip_tool`` is then the chordal mean of
  ``T_tip_base[i] · T_base_cam · T_cam_tool[i]`` over the frames.
- ``calibrateRobotWorldHandEye`` (``shah``, ``li``) solves ``A_i X = Z B_i`` for both unknowns at once
  with ``A_i = world2cam``, ``B_i = base2gripper``: here ``A_i = T_cam_tool[i]``, ``B_i =
  T_base_tip[i]``, ``X = T_tool_tip`` and ``Z = T_cam_base``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from surgcalib.errors import ConfigError, DataError
from surgcalib.geometry.se3 import invert, make_T

HAND_EYE_METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
                    "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
                    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
ROBOT_WORLD_METHODS = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
#: every method name :func:`classical_hand_eye` accepts
METHODS = tuple(HAND_EYE_METHODS) + tuple(ROBOT_WORLD_METHODS)
#: the relative rotations of the robot poses must span two axes by at least this much (rad): the
#: second singular value of their stacked rotation vectors (a single rotation axis leaves the
#: translation along it unobservable)
MIN_ROTATION_SPREAD = np.deg2rad(2.0)


@dataclass
class AXXBResult:
    """A classical hand-eye solution.

    Attributes:
        T_cam_base: ``[4, 4]`` maps reported-frame coordinates into the left OpenCV camera.
        T_tip_tool: ``[4, 4]`` maps the tool (target) frame into the tool-tip (measured_cp) frame.
        method: the method name (one of :data:`METHODS`).
    """

    T_cam_base: np.ndarray
    T_tip_tool: np.ndarray
    method: str


def _check_poses(T: np.ndarray, name: str) -> np.ndarray:
    """``[N, 4, 4]`` float64 rigid transforms, or a DataError naming ``name``."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise DataError(f"{name}: expected poses of shape [N, 4, 4], got {list(T.shape)}")
    if not np.isfinite(T).all():
        raise DataError(f"{name}: {int((~np.isfinite(T)).any(axis=(1, 2)).sum())} poses hold NaN or inf")
    R = T[:, :3, :3]
    bad = (np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2)) > 1e-6) | (np.linalg.det(R) < 0) \
        | (np.abs(T[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1) > 1e-9)
    if bad.any():
        raise DataError(f"{name}: pose {int(np.flatnonzero(bad)[0])} is not a rigid transform "
                        "(rotation block not orthonormal with det +1, or last row not [0, 0, 0, 1])")
    return T


def _check_rotation_diversity(T_base_tip: np.ndarray) -> None:
    """DataError unless the relative rotations of the poses span two axes (:data:`MIN_ROTATION_SPREAD`)."""
    R0 = T_base_tip[0, :3, :3]
    rvecs = np.array([cv2.Rodrigues(R0.T @ R)[0].reshape(3) for R in T_base_tip[1:, :3, :3]])
    spread = np.linalg.svd(rvecs, compute_uv=False)
    if len(spread) < 2 or spread[1] < MIN_ROTATION_SPREAD:
        raise DataError(f"T_base_tip: the {len(T_base_tip)} poses rotate about at most one axis (second "
                        f"rotation spread {np.rad2deg(spread[1] if len(spread) > 1 else 0.0):.2f} deg < "
                        f"{np.rad2deg(MIN_ROTATION_SPREAD):.1f} deg): hand-eye calibration needs rotations "
                        "about at least two different axes")


def _lists(T: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Rotations ``[3, 3]`` and translations ``[3, 1]`` as the lists OpenCV's hand-eye functions take."""
    return [R.copy() for R in T[:, :3, :3]], [t.reshape(3, 1).copy() for t in T[:, :3, 3]]


def _mean_transform(T: np.ndarray) -> np.ndarray:
    """Chordal mean of rigid transforms ``[N, 4, 4]``: the rotation nearest the mean rotation matrix
    (SVD, det +1), the mean translation."""
    U, _, Vt = np.linalg.svd(T[:, :3, :3].mean(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return make_T(U @ D @ Vt, T[:, :3, 3].mean(axis=0))


def classical_hand_eye(T_base_tip: np.ndarray, T_cam_tool: np.ndarray, method: str) -> AXXBResult:
    """``T_cam_base`` and ``T_tip_tool`` from paired robot and camera poses by a classical method.

    Args:
        T_base_tip: ``[N, 4, 4]`` reported measured_cp poses (tool tip in the arm's reported frame), metres.
        T_cam_tool: ``[N, 4, 4]`` the tool's poses in the left OpenCV camera, metres, same frames.
        method: one of :data:`METHODS` (module docstring).

    Raises:
        ConfigError: unknown method.
        DataError: wrong shapes, non-finite or non-rigid poses, fewer than 3 pairs, or robot
            rotations about fewer than two axes.
    """
    if method not in METHODS:
        raise ConfigError(f"hand-eye method {method!r}: expected one of {', '.join(METHODS)}")
    A = _check_poses(T_base_tip, "T_base_tip")
    B = _check_poses(T_cam_tool, "T_cam_tool")
    if len(A) != len(B):
        raise DataError(f"T_base_tip has {len(A)} poses but T_cam_tool has {len(B)}: they must be paired")
    if len(A) < 3:
        raise DataError(f"hand-eye calibration needs at least 3 pose pairs, got {len(A)}")
    _check_rotation_diversity(A)
    try:
        T_cam_base, T_tip_tool = _solve(A, B, method)
    except cv2.error as exc:
        raise DataError(f"hand-eye method {method!r}: OpenCV found no solution for these {len(A)} poses "
                        f"({str(exc).strip().splitlines()[-1]})") from None
    R = T_cam_base[:3, :3]
    if not (np.isfinite(T_cam_base).all() and np.isfinite(T_tip_tool).all()) or np.linalg.det(R) < 0.5:
        raise DataError(f"hand-eye method {method!r} returned no proper rotation for these {len(A)} poses "
                        "(not finite, or a reflection)")
    return AXXBResult(T_cam_base=T_cam_base, T_tip_tool=T_tip_tool, method=method)


def _solve(A: np.ndarray, B: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray]:
    """``(T_cam_base, T_tip_tool)`` of one OpenCV solver on checked poses."""
    if method in HAND_EYE_METHODS:
        T_tip_base = invert(A)
        R, t = cv2.calibrateHandEye(*_lists(T_tip_base), *_lists(B), method=HAND_EYE_METHODS[method])
        T_base_cam = make_T(R, t.reshape(3))
        T_cam_base = invert(T_base_cam)
        return T_cam_base, _mean_transform(T_tip_base @ T_base_cam @ B)
    R_x, t_x, R_z, t_z = cv2.calibrateRobotWorldHandEye(*_lists(B), *_lists(A), method=ROBOT_WORLD_METHODS[method])
    return make_T(R_z, t_z.reshape(3)), invert(make_T(R_x, t_x.reshape(3)))
