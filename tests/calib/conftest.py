"""Fixtures of the calib tests: synthetic ground truth (random joints, a known T_cam_rcm, projections)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from surgcalib.geometry.se3 import so3_exp
from surgcalib.kinematics import PSM

K_TEST = np.array([[830.0, 0.0, 320.0], [0.0, 830.0, 256.0], [0.0, 0.0, 1.0]])


def random_joints(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Joints ``[n, 6]`` and jaw ``[n]`` in a realistic range (wrist 8-12 cm past the RCM)."""
    rng = np.random.default_rng(seed)
    q = np.stack([rng.uniform(-0.25, 0.25, n), rng.uniform(-0.25, 0.25, n), rng.uniform(0.10, 0.14, n),
                  rng.uniform(-1.5, 1.5, n), rng.uniform(-0.8, 0.8, n), rng.uniform(-0.8, 0.8, n)], 1)
    return q, rng.uniform(0.1, 0.8, n)


def camera_from_rcm(seed: int = 0) -> np.ndarray:
    """A ``T_cam_rcm`` with the RCM 8 cm to the side of the camera and the shaft (q = 0) aimed at the
    workspace centre 12 cm in front of the camera, as with a real port placement."""
    rng = np.random.default_rng(seed + 100)
    p = np.array([0.07, -0.02, 0.04]) + rng.normal(0, 0.005, 3)
    d = np.array([0.0, 0.0, 0.12]) - p
    z = -d / np.linalg.norm(d)  # the RCM frame's -z is the shaft direction at q = 0
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], 1)
    R = so3_exp(torch.tensor(rng.normal(0, 0.03, 3))).numpy() @ R
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def ground_truth(n: int, seed: int = 0):
    """Namespace: psm, q, jaw, T_cam_rcm, T_cam_shaft [n,4,4], kp (camera) [n,7,3], uv [n,7,2], K."""
    psm = PSM.classic_lnd()
    q, jaw = random_joints(n, seed)
    T_cam_rcm = camera_from_rcm(seed)
    pose = psm.forward(torch.as_tensor(q), torch.as_tensor(jaw))
    Tcr = torch.as_tensor(T_cam_rcm)
    T_cam_shaft = (Tcr @ pose.frames[:, 4]).numpy()
    kp = (pose.keypoints @ Tcr[:3, :3].T + Tcr[:3, 3]).numpy()
    uv = kp[..., :2] / kp[..., 2:3] * K_TEST[[0, 1], [0, 1]] + K_TEST[:2, 2]
    return SimpleNamespace(psm=psm, q=q, jaw=jaw, T_cam_rcm=T_cam_rcm, T_cam_shaft=T_cam_shaft, kp=kp, uv=uv,
                           K=K_TEST.copy())


@pytest.fixture
def synth():
    """``ground_truth`` as a fixture (call it with n and seed)."""
    return ground_truth
