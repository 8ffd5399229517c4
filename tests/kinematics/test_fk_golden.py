"""FK against ../shared/golden/psm_lnd_fk_golden.json (public implementations), both arm/tool pairs."""

from __future__ import annotations

import json

import pytest
import torch

from surgcalib.kinematics import PSM

PAIRS = {
    "classic_psm__lnd_400006": PSM.classic_lnd,
    "si_psm__lnd_420006": PSM.si_lnd,
}


@pytest.fixture(scope="module")
def golden(shared_dir):
    return json.loads((shared_dir / "golden" / "psm_lnd_fk_golden.json").read_text())


def _entries(golden, key):
    e = golden[key]
    q = torch.tensor([x["q"] for x in e], dtype=torch.float64)
    jaw = torch.tensor([x["jaw"] for x in e], dtype=torch.float64)
    cp = torch.tensor([x["measured_cp"] for x in e], dtype=torch.float64)
    return e, q, jaw, cp


def test_golden_covers_both_pairs(golden):
    assert set(PAIRS) <= set(golden)
    assert all(len(golden[k]) > 10 for k in PAIRS)


@pytest.mark.parametrize("key", sorted(PAIRS))
def test_measured_cp_matches_golden(golden, key):
    _, q, jaw, cp = _entries(golden, key)
    pose = PAIRS[key]().forward(q, jaw)
    assert (pose.T_rcm_tip[..., :3, 3] - cp[..., :3, 3]).abs().max() < 1e-9  # metres
    # rotation: angle of R_est^T R_gold below 1e-9 rad
    assert (pose.T_rcm_tip[..., :3, :3] - cp[..., :3, :3]).abs().max() < 1e-9
    R = pose.T_rcm_tip[..., :3, :3].transpose(-1, -2) @ cp[..., :3, :3]
    skew = R - R.transpose(-1, -2)  # 2 sin(angle) [axis]x: well conditioned near the identity
    sin_angle = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1).norm(dim=-1) / 2
    assert torch.asin(sin_angle.clamp(max=1)).max() < 1e-9
    assert (R.diagonal(dim1=-2, dim2=-1) > 0).all()
    # one at a time gives the same as the batch
    single = PAIRS[key]().forward(q[3], jaw[3])
    torch.testing.assert_close(single.T_rcm_tip, pose.T_rcm_tip[3], rtol=0, atol=1e-15)


@pytest.mark.parametrize("key", sorted(PAIRS))
def test_tip_frame_is_last_dh_frame_times_tooltip_offset(golden, key):
    _, q, jaw, _ = _entries(golden, key)
    psm = PAIRS[key]()
    pose = psm.forward(q, jaw)
    torch.testing.assert_close(pose.T_rcm_tip, pose.frames[:, 6] @ psm.tooltip_offset, rtol=0, atol=1e-15)
    torch.testing.assert_close(pose.frames[:, 0], torch.eye(4, dtype=torch.float64).expand(len(q), 4, 4))


def test_jaw_tips_match_golden_order_free(golden):
    key = "classic_psm__lnd_400006"
    e, q, jaw, _ = _entries(golden, key)
    assert "jaw_tips_unordered" in e[0]
    gold = torch.tensor([x["jaw_tips_unordered"] for x in e], dtype=torch.float64)  # [N, 2, 3]
    tips = PAIRS[key]().forward(q, jaw).tips
    direct = (tips - gold).abs().amax(dim=(-1, -2))
    swapped = (tips.flip(-2) - gold).abs().amax(dim=(-1, -2))
    assert torch.minimum(direct, swapped).max() < 1e-9
    # the open-jaw samples really test the split (tips apart by 2 L sin(jaw/2))
    sep = torch.linalg.norm(gold[:, 0] - gold[:, 1], dim=-1)
    torch.testing.assert_close(sep, 2 * 0.0102 * torch.sin(jaw.clamp(min=0) / 2), rtol=0, atol=1e-12)
    assert (sep > 1e-3).sum() > len(e) // 2
