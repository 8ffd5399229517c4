"""PSM + LND geometry: the frames and keypoints of docs/conventions.md, the jaw split, dvrk-kinematics.md facts."""

from __future__ import annotations

import math

import pytest
import torch

from surgcalib.kinematics import JAW_LENGTH, KEYPOINTS, PARTS, PSM, shaft_line

L = JAW_LENGTH


def _rigid_inv(T):
    R, t = T[..., :3, :3], T[..., :3, 3:]
    top = torch.cat([R.transpose(-1, -2), -R.transpose(-1, -2) @ t], -1)
    return torch.cat([top, T[..., 3:, :]], -2)


def _in(T, p):
    """p (in the frame T maps into) expressed in T's own frame."""
    Ti = _rigid_inv(T)
    return (Ti[..., :3, :3] @ p[..., None])[..., 0] + Ti[..., :3, 3]


@pytest.fixture(scope="module", params=["classic", "si"])
def psm(request):
    return PSM.classic_lnd() if request.param == "classic" else PSM.si_lnd()


@pytest.fixture(scope="module")
def q():
    g = torch.Generator().manual_seed(3)
    q = (torch.rand(32, 6, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor([1.5, 0.9, 0, 4.0, 1.3, 1.3])
    q[:, 2] = 0.05 + 0.19 * torch.rand(32, generator=g, dtype=torch.float64)
    return q


def test_jaw_split_signs(psm, q):
    jaw = torch.linspace(0.0, 1.3, len(q), dtype=torch.float64)
    pose = psm.forward(q, jaw)
    left, right = _in(pose.T_rcm_tip, pose.tips[:, 0]), _in(pose.T_rcm_tip, pose.tips[:, 1])
    s, c = L * torch.sin(jaw / 2), L * torch.cos(jaw / 2)
    zero = torch.zeros_like(s)
    torch.testing.assert_close(left, torch.stack([zero, s, c], -1), rtol=0, atol=1e-14)  # left at +y
    torch.testing.assert_close(right, torch.stack([zero, -s, c], -1), rtol=0, atol=1e-14)


def test_jaw_frames_are_tip_frame_with_q6_replaced(psm, q):
    jaw = torch.full((len(q),), 0.6, dtype=torch.float64)
    pose = psm.forward(q, jaw)
    for k, sign in ((2, 1.0), (3, -1.0)):
        q_jaw = q.clone()
        q_jaw[:, 5] += sign * jaw / 2
        torch.testing.assert_close(pose.parts[:, k], psm.forward(q_jaw).T_rcm_tip, rtol=0, atol=1e-14)
    assert PARTS.index("jaw_left") == 2 and PARTS.index("jaw_right") == 3


def test_negative_jaw_is_clamped(psm, q):
    closed, squeezed = psm.forward(q, torch.zeros(len(q))), psm.forward(q, torch.full((len(q),), -0.5))
    torch.testing.assert_close(squeezed.tips, closed.tips, rtol=0, atol=0)
    assert (squeezed.jaw == 0).all()
    torch.testing.assert_close(closed.tips[:, 0], closed.tips[:, 1])
    torch.testing.assert_close(psm.forward(q).keypoints, closed.keypoints)  # None = closed


def test_frame_origins_and_axes(psm, q):
    pose = psm.forward(q, torch.full((len(q),), 0.3, dtype=torch.float64))
    F = pose.frames
    shaft, wrist = pose.parts[:, 0], pose.parts[:, 1]
    torch.testing.assert_close(shaft, F[:, 4], rtol=0, atol=0)
    torch.testing.assert_close(wrist, F[:, 5], rtol=0, atol=0)
    # the shaft line passes through the RCM (origin of the base frame), z distal
    o, d = shaft_line(shaft)
    assert torch.linalg.cross(o, d).norm(dim=-1).max() < 1e-12
    assert ((o * d).sum(-1) > 0).all()
    # wrist-pitch point from dvrk-kinematics.md (its pi/2 is the configs' 1.5708: agree to ~1e-6)
    j3, j4 = psm.arm.joints[2], psm.tool.joints[0]
    r = q[:, 2] + j3.offset + j4.D
    expected = r[:, None] * torch.stack(
        [torch.sin(q[:, 0]) * torch.cos(q[:, 1]), -torch.sin(q[:, 1]), -torch.cos(q[:, 0]) * torch.cos(q[:, 1])], -1
    )
    torch.testing.assert_close(o, expected, rtol=0, atol=2e-6)
    # the wrist origin is the shaft origin; x5 points to the jaw pivot 9.1 mm away
    torch.testing.assert_close(wrist[:, :3, 3], o, rtol=0, atol=0)
    pivot = pose.T_rcm_tip[:, :3, 3]
    torch.testing.assert_close(pivot - o, 0.0091 * wrist[:, :3, 0], rtol=0, atol=1e-14)
    # the tip frame's x is the jaw-pivot axis (= DH frame 6's z), its z is distal along the closed jaws
    torch.testing.assert_close(pose.T_rcm_tip[:, :3, 0].abs(), F[:, 6, :3, 2].abs(), rtol=0, atol=1e-14)
    closed = psm.forward(q).tips.mean(1)
    torch.testing.assert_close(closed - pivot, L * pose.T_rcm_tip[:, :3, 2], rtol=0, atol=1e-14)


def test_keypoints_follow_the_table(psm, q):
    jaw = torch.full((len(q),), 0.5, dtype=torch.float64)
    pose = psm.forward(q, jaw)
    frame_of = {"shaft": pose.parts[:, 0], "wrist": pose.parts[:, 1], "dh6": pose.frames[:, 6],
                "jaw_left": pose.parts[:, 2], "jaw_right": pose.parts[:, 3]}
    for i, k in enumerate(KEYPOINTS):
        local = _in(frame_of[k.frame], pose.keypoints[:, i])
        torch.testing.assert_close(local, torch.tensor(k.position, dtype=torch.float64).expand_as(local), rtol=0, atol=1e-14)
    torch.testing.assert_close(pose.tips, pose.keypoints[:, [3, 4]], rtol=0, atol=0)
    # shaft dots: on the 8 mm shaft surface, 9 mm proximal of the pitch axis; pivot dot on the yaw axis
    o, d = shaft_line(pose.parts[:, 0])
    for i in (0, 6):
        v = pose.keypoints[:, i] - o
        along = (v * d).sum(-1)
        torch.testing.assert_close(along, torch.full_like(along, -0.009))
        torch.testing.assert_close((v - along[:, None] * d).norm(dim=-1), torch.full_like(along, 0.004))
    pin = pose.keypoints[:, 2] - pose.T_rcm_tip[:, :3, 3]
    assert torch.linalg.cross(pin, pose.T_rcm_tip[:, :3, 0]).norm(dim=-1).max() < 1e-14
    torch.testing.assert_close(pin.norm(dim=-1), torch.full((len(q),), 0.00275, dtype=torch.float64))
    # the tips are L from the pivot
    for i in (3, 4):
        dist = (pose.keypoints[:, i] - pose.T_rcm_tip[:, :3, 3]).norm(dim=-1)
        torch.testing.assert_close(dist, torch.full_like(dist, L))


def test_wrong_pair_moves_the_wrist(q):
    """Classic + 420006 puts the pitch axis at q3 + 0.0352 instead of q3 - 0.0156 (dvrk-kinematics.md)."""
    from surgcalib.kinematics.dvrk_json import builtin_config, dh_chain_from_config, tool_from_config

    arm = dh_chain_from_config(builtin_config("PSM.json"))
    tool = tool_from_config(builtin_config("LARGE_NEEDLE_DRIVER_420006.json"))
    wrong = PSM(arm, tool.chain, tool.tooltip_offset)
    for psm, delta in ((PSM.classic_lnd(), -0.0156), (PSM.si_lnd(), -0.0156), (wrong, 0.0352)):
        r = psm.forward(q).parts[:, 0, :3, 3].norm(dim=-1)
        torch.testing.assert_close(r, q[:, 2] + delta, rtol=0, atol=1e-12)


def test_single_and_multi_batch(psm):
    q = torch.tensor([0.1, -0.2, 0.12, 0.3, 0.2, -0.1], dtype=torch.float64)
    p = psm.forward(q, torch.tensor(0.4, dtype=torch.float64))
    assert p.frames.shape == (7, 4, 4) and p.parts.shape == (4, 4, 4)
    assert p.tips.shape == (2, 3) and p.keypoints.shape == (7, 3) and p.jaw.shape == ()
    qb = q.expand(2, 3, 6)
    pb = psm.forward(qb, torch.full((2, 3), 0.4, dtype=torch.float64))
    assert pb.frames.shape == (2, 3, 7, 4, 4) and pb.keypoints.shape == (2, 3, 7, 3)
    torch.testing.assert_close(pb.keypoints[1, 2], p.keypoints, rtol=0, atol=1e-15)
    assert math.isclose(float(psm.measured_cp(q)[2, 3]), float(p.T_rcm_tip[2, 3]))


def test_jaw_length_places_the_tips(shared_dir, q):
    d = shared_dir / "dvrk"
    longer = PSM.from_dvrk_json(d / "PSM.json", d / "LARGE_NEEDLE_DRIVER_400006.json", jaw_length=0.012)
    pose, ref = longer.forward(q, torch.full((len(q),), 0.4)), PSM.classic_lnd().forward(q, torch.full((len(q),), 0.4))
    dist = (pose.tips - pose.T_rcm_tip[:, None, :3, 3]).norm(dim=-1)
    torch.testing.assert_close(dist, torch.full_like(dist, 0.012))
    torch.testing.assert_close(pose.keypoints[:, [0, 1, 2, 5, 6]], ref.keypoints[:, [0, 1, 2, 5, 6]], rtol=0, atol=0)
