"""Loss terms: values on known cases and gradients against finite differences (float64)."""

from __future__ import annotations

import torch

from surgcalib.calib.losses import keypoint_chamfer, mask_iou, rcm_loss, silhouette_l1


def test_silhouette_l1_reads_like_one_minus_iou_and_ignores_other_arm():
    m = torch.zeros(1, 10, 10, dtype=torch.float64)
    m[0, 2:6, 2:6] = 1
    a = torch.zeros_like(m)
    a[0, 2:6, 4:8] = 1  # half overlap
    v = torch.ones_like(m)
    assert torch.isclose(silhouette_l1(a, m, v, min_area=1), torch.tensor(1.0, dtype=torch.float64))
    v[0, :, 6:] = 0  # the other arm covers the non-overlapping rendered half
    assert torch.isclose(silhouette_l1(a, m, v, min_area=1), torch.tensor(0.5, dtype=torch.float64))
    assert torch.isclose(mask_iou(a, m), torch.tensor(8 / 24, dtype=torch.float64))


def test_keypoint_chamfer_is_order_free_on_tips_and_skips_missing():
    pred = torch.rand(3, 7, 2, dtype=torch.float64) * 100
    obs = pred.clone()
    obs[1, [3, 4]] = obs[1, [4, 3]]  # swapped tips cost nothing
    obs[2, 2] = float("nan")  # missing pivot ignored
    loss = keypoint_chamfer(pred, obs)
    assert torch.allclose(loss, torch.zeros(3, dtype=torch.float64), atol=1e-4)
    obs[0, 2] += torch.tensor([10.0, 0.0], dtype=torch.float64)
    assert keypoint_chamfer(pred, obs)[0] > 0.05


def test_gradients_match_finite_differences():
    torch.manual_seed(0)
    pred = (torch.rand(2, 7, 2, dtype=torch.float64) * 50).requires_grad_(True)
    obs = pred.detach() + torch.randn(2, 7, 2, dtype=torch.float64) * 4
    assert torch.autograd.gradcheck(lambda p: keypoint_chamfer(p, obs, huber_px=3.0), (pred,))
    T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    T[:, :3, 3] = torch.randn(2, 3, dtype=torch.float64) * 0.01
    o = T[:, :3, 3].clone().requires_grad_(True)

    def f(o_):
        TT = T.clone()
        TT[:, :3, 3] = o_
        return rcm_loss(TT, torch.tensor([0.001, 0.002, 0.1], dtype=torch.float64))

    assert torch.autograd.gradcheck(f, (o,))
    a = torch.rand(1, 6, 6, dtype=torch.float64).requires_grad_(True)
    m = (torch.rand(1, 6, 6, dtype=torch.float64) > 0.5).double()
    assert torch.autograd.gradcheck(lambda x: silhouette_l1(x * 0.9 + 0.05, m, min_area=1.0), (a,))
