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
    """Joints ``[n, 6]`` and jaw ``[n]`` in a realistic range (instrument 8-16 cm past the RCM)."""
    rng = np.random.default_rng(seed)
    q = np.stack([rng.uniform(-0.35, 0.35, n), rng.uniform(-0.35, 0.35, n), rng.uniform(0.12, 0.18, n),
                  rng.uniform(-1.5, 1.5, n), rng.uniform(-0.8, 0.8, n), rng.uniform(-0.8, 0.8, n)], 1)
    return q, rng.uniform(0.1, 0.8, n)


def camera_from_rcm(seed: int = 0) -> np.ndarray:
    """A ``T_cam_rcm`` that puts the tool tips ~8-14 cm in front of the camera."""
    rng = np.random.default_rng(seed + 100)
    # RCM frame: the shaft points along -z of the RCM frame at q = 0; look down it.
    R = so3_exp(torch.tensor([np.pi, 0.0, 0.0]) + torch.tensor(rng.normal(0, 0.05, 3))).numpy()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [rng.normal(0, 0.005), rng.normal(0, 0.005), -0.03]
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
