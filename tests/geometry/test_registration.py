"""Weighted Kabsch-Umeyama vs scipy Rotation.align_vectors and a known transform."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from surgcalib.errors import ShapeError, SurgcalibError
from surgcalib.geometry import kabsch_umeyama

D = torch.float64


def test_matches_scipy_align_vectors_weighted(rng):
    src = rng.normal(size=(50, 3)) * 0.05
    R_true = Rotation.random(random_state=rng)
    dst = R_true.apply(src) + [0.1, -0.2, 0.3] + rng.normal(scale=0.003, size=(50, 3))
    w = rng.uniform(0.1, 2.0, size=50)
    fit = kabsch_umeyama(torch.from_numpy(src), torch.from_numpy(dst), torch.from_numpy(w))
    # scipy solves the rotation between centred vector sets (with the same weights).
    mu_s, mu_d = np.average(src, axis=0, weights=w), np.average(dst, axis=0, weights=w)
    rot, _ = Rotation.align_vectors(dst - mu_d, src - mu_s, weights=w)
    np.testing.assert_allclose(fit.R.numpy(), rot.as_matrix(), atol=1e-10)
    np.testing.assert_allclose(fit.t.numpy(), mu_d - rot.apply(mu_s), atol=1e-10)
    np.testing.assert_allclose(fit.T[:3, :3].numpy(), fit.R.numpy())
    np.testing.assert_allclose(fit.T[:3, 3].numpy(), fit.t.numpy())
    resid = np.linalg.norm(rot.apply(src) + mu_d - rot.apply(mu_s) - dst, axis=1)
    np.testing.assert_allclose(fit.residuals.numpy(), resid, atol=1e-10)
    np.testing.assert_allclose(float(fit.rms), np.sqrt(np.average(resid ** 2, weights=w)), atol=1e-12)
    assert float(fit.scale) == 1.0


def test_recovers_known_transform_with_noise_and_weights(rng):
    R_true = Rotation.random(random_state=rng).as_matrix()
    t_true = np.array([0.05, 0.02, -0.1])
    src = rng.uniform(-0.05, 0.05, size=(300, 3))
    dst = src @ R_true.T + t_true + rng.normal(scale=0.0005, size=(300, 3))
    bad = rng.choice(300, 30, replace=False)
    dst[bad] += rng.normal(scale=0.02, size=(30, 3))  # corrupted points
    w = np.ones(300)
    w[bad] = 0.0  # ... which the weights switch off
    fit = kabsch_umeyama(torch.from_numpy(src), torch.from_numpy(dst), torch.from_numpy(w))
    angle = Rotation.from_matrix(fit.R.numpy().T @ R_true).magnitude()
    # Expected error ~ sigma / (spread sqrt(N)) ~ 1e-3 rad; the corrupted points alone would give more.
    assert angle < np.deg2rad(0.3) and np.linalg.norm(fit.t.numpy() - t_true) < 2e-4
    assert 0.0005 < float(fit.rms) < 0.0012  # ~ sqrt(3) * 0.5 mm, inliers only
    assert fit.residuals[bad].mean() > 10 * fit.residuals[w > 0].mean()
    unweighted = kabsch_umeyama(torch.from_numpy(src), torch.from_numpy(dst))
    assert np.linalg.norm(unweighted.t.numpy() - t_true) > np.linalg.norm(fit.t.numpy() - t_true)


def test_scale_batch_gradient_and_numpy(rng):
    src = rng.normal(size=(2, 10, 3))
    R = Rotation.random(2, random_state=rng).as_matrix()
    dst = 1.7 * np.einsum("bij,bnj->bni", R, src) + 0.3
    fit = kabsch_umeyama(src, dst, with_scale=True)  # numpy in, numpy out, batched
    assert isinstance(fit.R, np.ndarray) and fit.R.shape == (2, 3, 3)
    np.testing.assert_allclose(fit.scale, [1.7, 1.7], atol=1e-12)
    np.testing.assert_allclose(fit.R, R, atol=1e-12)
    np.testing.assert_allclose(fit.T[:, :3, :3], 1.7 * R, atol=1e-12)
    s = torch.from_numpy(src[0]).requires_grad_(True)
    d = torch.from_numpy(dst[0] / 1.7 + 0.01 * rng.normal(size=(10, 3))).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: kabsch_umeyama(a, b).T, (s, d))


def test_degenerate_and_bad_inputs_raise():
    p = torch.rand(5, 3, dtype=D)
    with pytest.raises(ShapeError, match=r"at least 3 corresponding points, got shape \[2, 3\]"):
        kabsch_umeyama(p[:2], p[:2])
    with pytest.raises(ShapeError, match="expected the same shape"):
        kabsch_umeyama(p, p[:4])
    line = torch.linspace(0, 1, 5, dtype=D)[:, None] * torch.tensor([1.0, 2.0, 3.0], dtype=D)
    with pytest.raises(SurgcalibError, match="src points are collinear"):
        kabsch_umeyama(line, p)
    nan = p.clone()
    nan[2, 1] = float("nan")
    with pytest.raises(SurgcalibError, match="dst has 1 point.* NaN"):
        kabsch_umeyama(p, nan)
    with pytest.raises(SurgcalibError, match="at least 3 points with positive weight"):
        kabsch_umeyama(p, p, torch.tensor([1.0, 1.0, 0.0, 0.0, 0.0], dtype=D))
    with pytest.raises(SurgcalibError, match="finite non-negative"):
        kabsch_umeyama(p, p, torch.tensor([1.0, 1.0, -1.0, 1.0, 1.0], dtype=D))
    with pytest.raises(ShapeError, match=r"weights: expected shape \[5\]"):
        kabsch_umeyama(p, p, torch.ones(4, dtype=D))
