"""The reported kinematics of one arm as the kinematic initialisation reads them: input checks, the
forward kinematics of the reported joints, and the model keypoints placed in the arm's reported frame.

Conventions (OpenCV camera, ``T_a_b`` maps b-coordinates into a): docs/conventions.md.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from surgcalib.errors import ShapeError


def check_inputs(cp, joints, jaw, kp2d, K, dist):
    """``(cp, joints, jaw, kp2d, K)`` as float64 arrays of checked shapes; distorted labels undistorted.

    Raises:
        ShapeError: naming the argument and the shape expected.
    """
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 2 or joints.shape[1] != 6:
        raise ShapeError(f"joints: expected [N, 6], got {list(joints.shape)}")
    n = len(joints)
    cp = np.asarray(cp, dtype=np.float64)
    if cp.shape != (n, 4, 4):
        raise ShapeError(f"cp: expected [{n}, 4, 4] (reported measured_cp per frame), got {list(cp.shape)}")
    kp2d = np.asarray(kp2d, dtype=np.float64)
    if kp2d.shape != (n, 7, 2):
        raise ShapeError(f"kp2d: expected [{n}, 7, 2] (keypoints 1..7 of one arm), got {list(kp2d.shape)}")
    if jaw is not None:
        jaw = np.asarray(jaw, dtype=np.float64)
        if jaw.shape != (n,):
            raise ShapeError(f"jaw: expected [{n}] or None, got {list(jaw.shape)}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ShapeError(f"K: expected [3, 3], got {list(K.shape)}")
    if dist is not None and np.any(np.asarray(dist) != 0):
        kp2d = _undistort(kp2d, K, np.asarray(dist, dtype=np.float64))
    return cp, joints, jaw, kp2d, K


def _undistort(kp2d: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Labels in undistorted pixels of ``K`` (the initialisation works with a pinhole model)."""
    flat = kp2d.reshape(-1, 1, 2)
    good = np.isfinite(flat).all(-1).ravel()
    und = np.full_like(flat, np.nan)
    if good.any():
        und[good] = cv2.undistortPoints(np.ascontiguousarray(flat[good]), K, dist, P=K)
    return und.reshape(kp2d.shape)


def valid_frames(cp: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """``[N]`` bool: the frame's reported pose and joints are finite."""
    return np.isfinite(cp).all((1, 2)) & np.isfinite(joints).all(1)


def fk(psm, joints: np.ndarray, jaw: np.ndarray | None):
    """``(T_tip_rcm [N,4,4], T_rcm_shaft [N,4,4], keypoints_rcm [N,7,3])`` of the reported joints."""
    q = torch.as_tensor(joints, dtype=torch.float64)
    pose = psm.forward(q, None if jaw is None else torch.as_tensor(np.nan_to_num(jaw), dtype=torch.float64))
    return np.linalg.inv(pose.T_rcm_tip.numpy()), pose.parts[:, 0].numpy(), pose.keypoints.numpy()


def shaft_axes(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None) -> np.ndarray:
    """``[N, 3, 3]`` the reported shaft frames' axes (rows x, y, z) in the arm's reported frame, ``cp_n ·
    T_tip_shaft(q_n)`` (NaN where the kinematics are invalid)."""
    out = np.full((len(cp), 3, 3), np.nan)
    ok = valid_frames(cp, joints)
    if ok.any():
        T_tip_rcm, T_rcm_shaft, _ = fk(psm, joints[ok], None if jaw is None else jaw[ok])
        out[ok] = np.swapaxes((cp[ok] @ T_tip_rcm @ T_rcm_shaft)[:, :3, :3], 1, 2)
    return out


def reference_keypoints(psm, cp: np.ndarray, joints: np.ndarray, jaw: np.ndarray | None) -> np.ndarray:
    """FK keypoints 1..7 in the arm's reported frame, ``[N, 7, 3]`` (m): ``cp_n · T_tip_rcm(q_n) · p_rcm(q_n)``.

    Args:
        cp: ``[N, 4, 4]`` reported ``measured_cp``; joints ``[N, 6]``; jaw ``[N]`` or None.
    """
    T_tip_rcm, _, kp = fk(psm, joints, jaw)
    T_ref_rcm = cp @ T_tip_rcm
    return np.einsum("nij,nkj->nki", T_ref_rcm[:, :3, :3], kp) + T_ref_rcm[:, None, :3, 3]
