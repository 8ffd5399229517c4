"""The paper's parameters q = {theta_l, theta_r, alpha, T_cam_shaft}: both directions of the joint map."""

from __future__ import annotations

import pytest
import torch
from scipy.spatial.transform import Rotation

from surgcalib.errors import ConfigError, ShapeError
from surgcalib.kinematics import PSM, DHChain, DHJoint, PaperPose, joints_from_paper, paper_from_joints, shaft_line


def _T_cam_rcm(seed=0):
    R = Rotation.random(random_state=seed).as_matrix()
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.from_numpy(R)
    T[:3, 3] = torch.tensor([0.02, -0.03, 0.16], dtype=torch.float64)
    return T


def _random_joints(psm, n, seed):
    g = torch.Generator().manual_seed(seed)
    lo, hi = psm.chain.qmin, psm.chain.qmax
    q = lo + (hi - lo) * torch.rand(n, 6, generator=g, dtype=torch.float64)
    q[:, 3] = (torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1) * 3.1  # roll within (-pi, pi)
    jaw = torch.rand(n, generator=g, dtype=torch.float64) * 1.3
    return q, jaw


@pytest.fixture(scope="module", params=["classic", "si"])
def psm(request):
    return PSM.classic_lnd() if request.param == "classic" else PSM.si_lnd()


def test_joints_paper_joints_round_trip(psm):
    q, jaw = _random_joints(psm, 200, 1)
    T = _T_cam_rcm(1)
    pose = paper_from_joints(psm, q, jaw, T)
    back = joints_from_paper(psm, pose, T)
    torch.testing.assert_close(back.q, q, rtol=0, atol=1e-9)
    torch.testing.assert_close(back.jaw, jaw, rtol=0, atol=1e-12)
    assert back.rcm_distance.max() < 1e-12
    torch.testing.assert_close(pose.alpha, q[:, 4], rtol=0, atol=0)
    torch.testing.assert_close(pose.theta_l - pose.theta_r, jaw, rtol=0, atol=1e-15)
    torch.testing.assert_close(pose.q6, q[:, 5], rtol=0, atol=1e-15)


def test_roll_beyond_pi_needs_a_reference(psm):
    q, jaw = _random_joints(psm, 20, 2)
    q[:, 3] = torch.linspace(-4.5, 4.5, 20, dtype=torch.float64)
    T = _T_cam_rcm(2)
    pose = paper_from_joints(psm, q, jaw, T)
    wrapped = joints_from_paper(psm, pose, T).q[:, 3]
    assert (wrapped.abs() <= torch.pi + 1e-12).all()
    torch.testing.assert_close(torch.remainder(wrapped - q[:, 3] + 1, 2 * torch.pi) - 1, torch.zeros(20, dtype=torch.float64), rtol=0, atol=1e-9)
    unwrapped = joints_from_paper(psm, pose, T, roll_ref=q[:, 3] + 0.5).q[:, 3]
    torch.testing.assert_close(unwrapped, q[:, 3], rtol=0, atol=1e-9)


def test_paper_parts_equal_forward_parts(psm):
    q, jaw = _random_joints(psm, 64, 3)
    jaw[::4] = -0.3  # squeezed: clamped in both paths
    T = _T_cam_rcm(3)
    pose = paper_from_joints(psm, q, jaw, T)
    fw = psm.forward(q, jaw)
    torch.testing.assert_close(psm.parts_from_paper(pose), T @ fw.parts, rtol=0, atol=1e-14)
    kp_cam = (T[:3, :3] @ fw.keypoints[..., None])[..., 0] + T[:3, 3]
    torch.testing.assert_close(psm.keypoints_from_paper(pose), kp_cam, rtol=0, atol=1e-14)
    torch.testing.assert_close(psm.tips_from_paper(pose), kp_cam[:, [3, 4]], rtol=0, atol=1e-14)
    torch.testing.assert_close(psm.ee_from_paper(pose), T @ fw.T_rcm_tip, rtol=0, atol=1e-14)
    o, d = shaft_line(pose.T_cam_shaft)
    torch.testing.assert_close(o, pose.T_cam_shaft[:, :3, 3])
    rcm_cam = T[:3, 3]
    # the shaft line in the camera passes through the RCM
    assert torch.linalg.cross(rcm_cam - o, d).norm(dim=-1).max() < 1e-12


def test_free_paper_pose_is_projected_onto_the_rcm_line(psm):
    """A shaft that misses the RCM: rotation kept, origin moved along the perpendicular onto the RCM line."""
    q, jaw = _random_joints(psm, 16, 4)
    T = _T_cam_rcm(4)
    pose = paper_from_joints(psm, q, jaw, T)
    g = torch.Generator().manual_seed(4)
    shift = torch.randn(16, 3, generator=g, dtype=torch.float64) * 0.003
    _, d = shaft_line(pose.T_cam_shaft)
    perp = shift - (shift * d).sum(-1, keepdim=True) * d
    moved = pose.T_cam_shaft.clone()
    moved[:, :3, 3] += perp
    back = joints_from_paper(psm, PaperPose(moved, pose.alpha, pose.theta_l, pose.theta_r), T)
    torch.testing.assert_close(back.q, q, rtol=0, atol=1e-9)
    torch.testing.assert_close(back.rcm_distance, perp.norm(dim=-1), rtol=0, atol=1e-12)
    # a shift along the shaft is an insertion change
    along = pose.T_cam_shaft.clone()
    along[:, :3, 3] += 0.004 * d
    back = joints_from_paper(psm, PaperPose(along, pose.alpha, pose.theta_l, pose.theta_r), T)
    torch.testing.assert_close(back.q[:, 2], q[:, 2] + 0.004, rtol=0, atol=1e-12)


def test_crossed_jaws_are_reported_not_clamped(psm):
    q, jaw = _random_joints(psm, 4, 5)
    T = _T_cam_rcm(5)
    pose = paper_from_joints(psm, q, jaw, T)
    crossed = PaperPose(pose.T_cam_shaft, pose.alpha, pose.theta_r, pose.theta_l)
    torch.testing.assert_close(joints_from_paper(psm, crossed, T).jaw, -jaw, rtol=0, atol=1e-15)


def test_gradcheck_parts_from_paper(psm):
    q, jaw = _random_joints(psm, 1, 6)
    pose = paper_from_joints(psm, q, jaw, _T_cam_rcm(6))
    args = tuple(t.clone().requires_grad_(True) for t in (pose.T_cam_shaft, pose.alpha, pose.theta_l, pose.theta_r))

    def f(T, a, tl, tr):
        p = PaperPose(T, a, tl, tr)
        return psm.parts_from_paper(p), psm.keypoints_from_paper(p)

    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-8)


def test_gradcheck_joints_from_paper(psm):
    q, jaw = _random_joints(psm, 2, 7)
    T = _T_cam_rcm(7)
    pose = paper_from_joints(psm, q, jaw, T)
    Ts = pose.T_cam_shaft.clone().requires_grad_(True)

    def f(Ts):
        return joints_from_paper(psm, PaperPose(Ts, pose.alpha, pose.theta_l, pose.theta_r), T).q

    assert torch.autograd.gradcheck(f, (Ts,), eps=1e-7, atol=1e-6)


def test_bad_inputs(psm):
    q, jaw = _random_joints(psm, 3, 8)
    with pytest.raises(ShapeError, match=r"T_cam_rcm: expected \[\.\.\., 4, 4\], got \(3, 4\)"):
        paper_from_joints(psm, q, jaw, torch.zeros(3, 4))
    pose = paper_from_joints(psm, q, jaw, _T_cam_rcm(8))
    with pytest.raises(ShapeError, match=r"alpha: shape \(5,\) does not broadcast with the shaft frames' batch \(3,\)"):
        psm.parts_from_paper(PaperPose(pose.T_cam_shaft, torch.zeros(5), pose.theta_l, pose.theta_r))
    with pytest.raises(ShapeError, match=r"T_x_shaft: expected \[\.\.\., 4, 4\]"):
        psm.parts_from_paper(PaperPose(pose.T_cam_shaft[..., :3, :], pose.alpha, pose.theta_l, pose.theta_r))


def test_non_psm_structure_cannot_be_inverted():
    base = PSM.classic_lnd()
    j1 = base.arm.joints[0]
    odd = DHChain([DHJoint(j1.name, "revolute", j1.alpha, 0.01, 0.0, 0.0, j1.offset), *base.arm.joints[1:]])
    psm = PSM(odd, base.tool, base.tooltip_offset, name="odd")
    q = torch.zeros(6, dtype=torch.float64)
    q[2] = 0.1
    pose = paper_from_joints(psm, q, 0.2, torch.eye(4, dtype=torch.float64))
    with pytest.raises(ConfigError, match=r"odd: joints_from_paper assumes a dVRK PSM chain .*yaw\.A = 0\.01"):
        joints_from_paper(psm, pose, torch.eye(4, dtype=torch.float64))


def test_paper_batches_broadcast(psm):
    """One shaft pose with many jaw angles (a jaw sweep) and many shafts with one articulation."""
    q, jaw = _random_joints(psm, 5, 9)
    pose = paper_from_joints(psm, q, jaw, _T_cam_rcm(9))
    sweep = PaperPose(pose.T_cam_shaft[0], pose.alpha[0], pose.theta_l, pose.theta_r)
    parts = psm.parts_from_paper(sweep)
    assert parts.shape == (5, 4, 4, 4)
    torch.testing.assert_close(parts[:, 0], pose.T_cam_shaft[0].expand(5, 4, 4))
    many = PaperPose(pose.T_cam_shaft, 0.1, 0.3, -0.2)
    assert psm.keypoints_from_paper(many).shape == (5, 7, 3)
    torch.testing.assert_close(psm.keypoints_from_paper(many)[2], psm.keypoints_from_paper(
        PaperPose(pose.T_cam_shaft[2], 0.1, 0.3, -0.2)), rtol=0, atol=1e-15)
