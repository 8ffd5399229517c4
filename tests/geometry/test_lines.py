"""Line intersection: RCM recovery with gross outliers, exactness, gradients, degenerate input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from surgcalib.errors import ShapeError, SurgcalibError
from surgcalib.geometry import intersect_lines

D = torch.float64


def rcm_lines(rng, n=200, noise=0.0005, outlier_frac=0.3, rcm=(0.01, -0.02, 0.12)):
    """Shaft-like lines through a remote centre of motion, with noise and a fraction of gross outliers."""
    rcm = np.asarray(rcm)
    d = rng.normal(size=(n, 3)) * [0.3, 0.3, 1.0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origins = rcm + d * rng.uniform(0.02, 0.15, size=(n, 1)) + rng.normal(scale=noise, size=(n, 3))
    n_out = int(round(outlier_frac * n))
    out = rng.choice(n, n_out, replace=False)
    origins[out] += rng.normal(scale=0.03, size=(n_out, 3))  # shifted lines (wrong detections)
    d[out] = rng.normal(size=(n_out, 3))  # and a random direction
    is_out = np.zeros(n, bool)
    is_out[out] = True
    return origins, d, rcm, is_out


def test_rcm_recovered_with_30_percent_gross_outliers(rng):
    origins, d, rcm, is_out = rcm_lines(rng)
    res = intersect_lines(torch.from_numpy(origins), torch.from_numpy(d))
    err = np.linalg.norm(res.point.numpy() - rcm)
    assert err < 3e-4, err  # 0.5 mm noise per line, 140 inliers
    plain = intersect_lines(torch.from_numpy(origins), torch.from_numpy(d), max_iters=0)
    assert np.linalg.norm(plain.point.numpy() - rcm) > 5 * err  # the outliers do bias a plain solve
    inl = res.inliers.numpy()
    assert (inl[is_out].mean() < 0.1) and (inl[~is_out].mean() > 0.9)
    assert 1 <= res.n_iters <= 10 and res.residuals.shape == (200,)
    # An absolute threshold (2.5 mm) works as well.
    res_abs = intersect_lines(torch.from_numpy(origins), torch.from_numpy(d), threshold=0.0025)
    assert np.linalg.norm(res_abs.point.numpy() - rcm) < 3e-4
    assert float(res_abs.threshold) == 0.0025


def test_exact_lines_weights_nan_and_batch(rng):
    origins, d, rcm, _ = rcm_lines(rng, n=20, noise=0.0, outlier_frac=0.0)
    o, x = torch.from_numpy(origins), torch.from_numpy(d * 3.0)  # directions need not be unit
    res = intersect_lines(o, x, max_iters=0)
    np.testing.assert_allclose(res.point.numpy(), rcm, atol=1e-12)
    assert res.n_iters == 0 and res.inliers.all() and (res.residuals < 1e-12).all()
    o_nan = o.clone()
    o_nan[3] = float("nan")
    res_nan = intersect_lines(o_nan, x)
    np.testing.assert_allclose(res_nan.point.numpy(), rcm, atol=1e-12)
    assert torch.isnan(res_nan.residuals[3]) and not res_nan.inliers[3]
    # Zero weight removes a line; a batch of bundles is solved independently.
    o_bad = o.clone()
    o_bad[0] += 0.05
    w = torch.ones(20, dtype=D)
    w[0] = 0
    res_w = intersect_lines(o_bad, x, weights=w, max_iters=0)
    np.testing.assert_allclose(res_w.point.numpy(), rcm, atol=1e-12)
    batch = intersect_lines(torch.stack([o, o + 1.0]), torch.stack([x, x]), max_iters=0)
    np.testing.assert_allclose(batch.point.numpy(), [rcm, rcm + 1.0], atol=1e-12)


def test_single_solve_gradient_matches_finite_differences(rng):
    origins, d, _, _ = rcm_lines(rng, n=6, noise=0.001, outlier_frac=0.0)
    o = torch.from_numpy(origins).requires_grad_(True)
    x = torch.from_numpy(d).requires_grad_(True)
    w = torch.rand(6, dtype=D).add(0.5).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b, c: intersect_lines(a, b, c, max_iters=0).point, (o, x, w))


def test_bad_line_inputs_raise():
    o = torch.zeros(4, 3, dtype=D)
    parallel = torch.tensor([[0.0, 0.0, 1.0]], dtype=D).expand(4, 3)
    with pytest.raises(SurgcalibError, match="parallel or fewer than two"):
        intersect_lines(o + torch.rand(4, 3, dtype=D), parallel)
    with pytest.raises(ShapeError, match=r"origins, dirs: expected the same shape"):
        intersect_lines(o, torch.ones(5, 3, dtype=D))
    with pytest.raises(ShapeError, match=r"weights: expected shape \[4\] \(one per line\), got \[3\]"):
        intersect_lines(o, torch.eye(3, dtype=D).repeat(2, 1)[:4], weights=torch.ones(3, dtype=D))
    with pytest.raises(SurgcalibError, match="non-negative"):
        intersect_lines(o, torch.eye(3, dtype=D).repeat(2, 1)[:4], weights=-torch.ones(4, dtype=D))
