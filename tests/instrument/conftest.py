"""Fixtures of the instrument tests: small models, a camera, poses from the kinematics."""

from __future__ import annotations

import pytest
import torch

from surgcalib.geometry import make_T, so3_exp
from surgcalib.instrument import pose_from_paper, procedural
from surgcalib.kinematics import PSM, PaperPose
from surgcalib.render import PinholeCamera


@pytest.fixture(scope="session")
def psm() -> PSM:
    return PSM.classic_lnd()


@pytest.fixture(scope="session")
def small_model():
    """A 3000-Gaussian procedural LND (float32)."""
    return procedural(3000, seed=1)


def paper_pose(rotvec, t, alpha, theta_l, theta_r, dtype=torch.float64) -> PaperPose:
    T = make_T(so3_exp(torch.as_tensor(rotvec, dtype=dtype)), torch.as_tensor(t, dtype=dtype))
    return PaperPose(T, torch.as_tensor(alpha, dtype=dtype), torch.as_tensor(theta_l, dtype=dtype),
                     torch.as_tensor(theta_r, dtype=dtype))


@pytest.fixture(scope="session")
def side_view(psm):
    """An instrument seen from the side at 100 mm, wrist pitched, jaws open: (T_cam_parts [4,4,4], pose)."""
    pose = paper_pose([0.3, 1.2, 0.2], [0.0, 0.0, 0.10], 0.5, 0.4, -0.3)
    return pose_from_paper(psm, pose).T_cam_parts, pose


@pytest.fixture(scope="session")
def camera320() -> PinholeCamera:
    K = torch.tensor([[450.0, 0.0, 159.5], [0.0, 450.0, 127.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return PinholeCamera(K, 320, 256)
