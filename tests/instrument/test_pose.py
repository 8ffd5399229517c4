"""The kinematics bridge: part transforms, keypoints and shaft line from one call, both entry points."""

import cv2
import numpy as np
import torch

from surgcalib.geometry import make_T, so3_exp
from surgcalib.instrument import pose_from_joints, pose_from_paper
from surgcalib.kinematics import paper_from_joints


def _setup(seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.tensor([0.2, -0.3, 0.12, 0.7, 0.4, -0.5], dtype=torch.float64) + torch.tensor([0.1, 0.1, 0.02, 0.3, 0.3, 0.3], dtype=torch.float64) * torch.randn(3, 6, generator=g, dtype=torch.float64)
    jaw = torch.tensor([0.0, 0.3, 0.8], dtype=torch.float64)
    T_cam_rcm = make_T(so3_exp(torch.tensor([2.8, 0.1, 0.2], dtype=torch.float64)), torch.tensor([0.01, -0.02, 0.22], dtype=torch.float64))
    return q, jaw, T_cam_rcm


def test_joints_path_equals_forward_kinematics(psm):
    q, jaw, T_cam_rcm = _setup()
    pose = pose_from_joints(psm, q, jaw, T_cam_rcm)
    fk = psm.forward(q, jaw)
    assert torch.allclose(pose.T_cam_parts, T_cam_rcm @ fk.parts, atol=1e-12)
    kp = fk.keypoints @ T_cam_rcm[:3, :3].T + T_cam_rcm[:3, 3]
    assert torch.allclose(pose.keypoints, kp, atol=1e-12)
    assert torch.allclose(pose.tips, kp[:, [3, 4]], atol=1e-12)
    assert torch.allclose(pose.T_cam_tip, T_cam_rcm @ fk.T_rcm_tip, atol=1e-12)
    # the shaft line starts at the shaft frame and passes through the RCM
    assert torch.allclose(pose.shaft_origin, pose.T_cam_parts[:, 0, :3, 3])
    rcm = T_cam_rcm[:3, 3]
    d = rcm - pose.shaft_origin
    off_line = d - (d * pose.shaft_dir).sum(-1, keepdim=True) * pose.shaft_dir
    assert off_line.norm(dim=-1).max() < 1e-9
    assert ((d * pose.shaft_dir).sum(-1) < 0).all()  # the RCM is proximal (shaft z is distal)


def test_paper_path_is_differentiable(psm):
    q, jaw, T_cam_rcm = _setup(1)
    paper = paper_from_joints(psm, q, jaw, T_cam_rcm)
    alpha = paper.alpha.clone().requires_grad_(True)
    pose = pose_from_paper(psm, type(paper)(paper.T_cam_shaft, alpha, paper.theta_l, paper.theta_r))
    (pose.T_cam_parts[:, 2:, :3, 3].sum() + pose.keypoints[:, 3].sum()).backward()
    assert alpha.grad is not None and alpha.grad.abs().min() > 0


def test_projection_matches_opencv(psm):
    q, jaw, T_cam_rcm = _setup(2)
    pose = pose_from_joints(psm, q, jaw, T_cam_rcm)
    K = torch.tensor([[900.0, 0, 320.0], [0, 880.0, 250.0], [0, 0, 1]], dtype=torch.float64)
    dist = torch.tensor([-0.2, 0.05, 0.001, -0.001, 0.0], dtype=torch.float64)
    feats = pose.project(K, dist, shaft_length=0.03)
    ref, _ = cv2.projectPoints(pose.keypoints[0].numpy(), np.zeros(3), np.zeros(3), K.numpy(), dist.numpy())
    np.testing.assert_allclose(feats.keypoints[0].numpy(), ref[:, 0], atol=1e-6)
    far = (pose.shaft_origin[0] - 0.03 * pose.shaft_dir[0]).numpy()[None]
    ref2, _ = cv2.projectPoints(far, np.zeros(3), np.zeros(3), K.numpy(), dist.numpy())
    np.testing.assert_allclose(feats.shaft_points[0, 1].numpy(), ref2[0, 0], atol=1e-6)
