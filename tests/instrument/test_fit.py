"""Appearance fitting on a synthetic case with known colours: held-out error must drop."""

from dataclasses import replace

import pytest
import torch

from surgcalib.errors import ShapeError, SurgcalibError
from surgcalib.geometry import make_T, so3_exp
from surgcalib.instrument import pose_from_paper, procedural
from surgcalib.instrument.fit import FitConfig, fit_appearance, photometric_error
from surgcalib.instrument.sh import rgb_to_sh_dc
from surgcalib.kinematics import PaperPose
from surgcalib.render import PinholeCamera


def _poses(psm, n, seed):
    g = torch.Generator().manual_seed(seed)
    w = torch.tensor([0.3, 1.2, 0.2]) + 0.3 * torch.randn(n, 3, generator=g)
    t = torch.stack([0.004 * torch.randn(n, generator=g), 0.003 * torch.randn(n, generator=g),
                     0.075 + 0.02 * torch.rand(n, generator=g)], -1)
    alpha, q6, jaw = 0.6 * torch.randn(n, generator=g), 0.4 * torch.randn(n, generator=g), 0.6 * torch.rand(n, generator=g)
    return pose_from_paper(psm, PaperPose(make_T(so3_exp(w), t), alpha, q6 + jaw / 2, q6 - jaw / 2)).T_cam_parts


@pytest.fixture(scope="module")
def case(psm):
    """A model with a 'true' texture (stripes on the shaft, a colour per part, view-dependent wrist)
    rendered at random poses, and the same geometry with the default flat colours to start from."""
    start = procedural(2000, seed=0)
    z = start.means[:, 2]
    rgb = start.base_colors().clone()
    shaft = start.part_index == 0
    stripe = (torch.floor(z[shaft] / 0.006) % 2 == 0)[:, None]
    rgb[shaft] = torch.where(stripe, torch.tensor([0.1, 0.1, 0.12]), torch.tensor([0.35, 0.3, 0.2]))
    for part, c in ((1, (0.7, 0.6, 0.5)), (2, (0.4, 0.5, 0.7)), (3, (0.6, 0.4, 0.4))):
        rgb[start.part_index == part] = torch.tensor(c)
    sh = start.with_sh_degree(1).sh.clone()
    sh[:, 0] = rgb_to_sh_dc(rgb)
    sh[start.part_index == 1, 3] = 0.3
    truth = replace(start, sh=sh)
    cam = PinholeCamera(torch.tensor([[150.0, 0, 47.5], [0, 150.0, 39.5], [0, 0, 1]]), 96, 80)
    T_train, T_test = _poses(psm, 8, 0).float(), _poses(psm, 4, 1).float()

    def frames(T):
        out = truth.render(T, cam)
        return (out.rgb.clamp(0, 1) * 255).round().to(torch.uint8), out.alpha > 0.5

    return start, cam, T_train, frames(T_train), T_test, frames(T_test)


def test_fit_reproduces_held_out_frames_better(case):
    start, cam, T_train, (I_train, M_train), T_test, (I_test, M_test) = case
    res = fit_appearance(start, I_train, T_train, M_train, cam, FitConfig(iters=40, batch_size=4, lr=0.1), progress=False)
    assert len(res.history) == 40 and res.history[-1] < 0.3 * res.history[0]
    before = photometric_error(start, I_test, T_test, M_test, cam)
    after = photometric_error(res.model, I_test, T_test, M_test, cam)
    assert before.mean() > 0.05  # the untextured model is clearly wrong
    assert after.mean() < 0.25 * before.mean(), (before, after)
    assert (after < before).all()
    assert res.model.sh_degree == 1 and torch.equal(res.model.means, start.means)  # geometry fixed
    assert res.final_error.mean() < res.initial_error.mean()


def test_fit_input_checks(case):
    start, cam, T_train, (I_train, M_train), _, _ = case
    with pytest.raises(ShapeError, match="masks: expected"):
        fit_appearance(start, I_train, T_train, M_train[:, :10], cam, FitConfig(iters=1), progress=False)
    with pytest.raises(ShapeError, match="T_cam_parts: expected"):
        fit_appearance(start, I_train, T_train[:3], M_train, cam, FitConfig(iters=1), progress=False)
    with pytest.raises(SurgcalibError, match="every mask is empty"):
        fit_appearance(start, I_train, T_train, torch.zeros_like(M_train), cam, FitConfig(iters=1), progress=False)
