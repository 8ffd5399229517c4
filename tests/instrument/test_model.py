"""InstrumentModel: posing against an independent per-Gaussian computation, gradients, shapes."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from surgcalib.errors import ShapeError
from surgcalib.geometry import make_T, so3_exp
from surgcalib.instrument import PARTS, InstrumentModel, procedural


def _random_parts(B: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    R = so3_exp(torch.randn(B, 4, 3, generator=g, dtype=dtype))
    t = 0.05 * torch.randn(B, 4, 3, generator=g, dtype=dtype)
    return make_T(R, t)


def test_posed_matches_scipy_per_gaussian(small_model):
    model = small_model.to(dtype=torch.float64)
    T = _random_parts(3, 0)
    posed = model.posed(T)
    assert posed.means.shape == (3, model.n, 3) and posed.quats.shape == (3, model.n, 4)
    idx = model.part_index.numpy()
    for b in range(3):
        Tb = T[b].numpy()[idx]  # [N, 4, 4]
        ref_means = np.einsum("nij,nj->ni", Tb[:, :3, :3], model.means.numpy()) + Tb[:, :3, 3]
        ref_rot = Rotation.from_matrix(Tb[:, :3, :3]) * Rotation.from_quat(model.quats.numpy())
        np.testing.assert_allclose(posed.means[b].numpy(), ref_means, atol=1e-12)
        got = Rotation.from_quat(posed.quats[b].numpy())
        assert np.abs((got.inv() * ref_rot).magnitude()).max() < 1e-9
        np.testing.assert_allclose(np.linalg.norm(posed.quats[b].numpy(), axis=-1), 1.0, atol=1e-12)


def test_posed_unbatched_equals_batched(small_model):
    T = _random_parts(2, 1, torch.float32)
    full = small_model.posed(T)
    one = small_model.posed(T[1])
    assert torch.equal(one.means, full.means[1]) and torch.equal(one.quats, full.quats[1])


def test_posed_gradients_match_finite_differences():
    model = procedural(16, seed=3).to(dtype=torch.float64)
    T0 = _random_parts(2, 2)
    w = torch.zeros(2, 4, 6, dtype=torch.float64, requires_grad=True)

    def f(w):
        dT = make_T(so3_exp(w[..., 3:]), w[..., :3])
        posed = model.posed(T0 @ dT)
        # quats are defined up to sign; use the rotated frames' matrices through a sign-free product
        q = posed.quats
        return posed.means, q * q[..., 3:4].sign()

    assert torch.autograd.gradcheck(f, (w,), eps=1e-6, atol=1e-7)


def test_part_checks_and_views(small_model):
    with pytest.raises(ShapeError, match=r"T_cam_parts: expected shape \[B, 4, 4, 4\]"):
        small_model.posed(torch.eye(4).expand(3, 4, 4))
    assert sum(small_model.counts().values()) == small_model.n
    assert set(small_model.counts()) == set(PARTS)
    assert torch.all((small_model.opacities > 0) & (small_model.opacities < 1))
    assert torch.allclose(small_model.scales, small_model.log_scales.exp())
    m2 = small_model.with_sh_degree(2)
    assert m2.sh.shape[1] == 9 and torch.equal(m2.sh[:, 0], small_model.sh[:, 0]) and not m2.sh[:, 1:].any()
    assert m2.with_sh_degree(0).sh.shape[1] == 1


def test_constructor_rejects_bad_fields(small_model):
    m = small_model
    with pytest.raises(ShapeError, match="quats"):
        InstrumentModel(m.means, m.quats[:, :3], m.log_scales, m.opacity_logits, m.sh, m.part_index)
    with pytest.raises(ShapeError, match="part_index: expected values in 0..3"):
        InstrumentModel(m.means, m.quats, m.log_scales, m.opacity_logits, m.sh, m.part_index + 4)
    with pytest.raises(ShapeError, match="SH coefficients"):
        InstrumentModel(m.means, m.quats, m.log_scales, m.opacity_logits, m.sh.expand(-1, 2, -1), m.part_index)


def test_view_dependent_colour_moves_with_the_part(small_model):
    """SH live in the part frame: moving camera and instrument together leaves the colours unchanged."""
    model = small_model.with_sh_degree(1).to(dtype=torch.float64)
    g = torch.Generator().manual_seed(5)
    sh = model.sh.clone()
    sh[:, 1:] = 0.5 * torch.randn(sh[:, 1:].shape, generator=g, dtype=torch.float64)
    model = InstrumentModel(model.means, model.quats, model.log_scales, model.opacity_logits, sh, model.part_index)
    T = _random_parts(1, 4)
    T[..., 2, 3] += 0.2  # in front of the camera
    c1 = model.colors(T)
    M = make_T(so3_exp(torch.tensor([0.4, -0.2, 0.9], dtype=torch.float64)), torch.tensor([0.01, 0.02, -0.03], dtype=torch.float64))
    # A rigid motion of the whole scene about the camera centre (rotation only) keeps every view ray
    # fixed relative to each part.
    M[:3, 3] = 0
    c2 = model.colors(M @ T)
    assert torch.allclose(c1, c2, atol=1e-12)
    # ...while turning one part relative to the camera changes its colours
    T3 = T.clone()
    T3[0, 1, :3, :3] = T3[0, 1, :3, :3] @ so3_exp(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    c3 = model.colors(T3)
    wrist = model.part_index == 1
    assert (c3[0, wrist] - c1[0, wrist]).abs().max() > 1e-3
    assert torch.equal(c3[0, ~wrist], c1[0, ~wrist])
