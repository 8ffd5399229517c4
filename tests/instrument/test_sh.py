"""Spherical harmonics: orthonormal basis (quadrature), DC round trip, degree bookkeeping."""

import numpy as np
import pytest
import torch

from surgcalib.errors import ShapeError
from surgcalib.instrument.sh import eval_sh, n_sh_coeffs, rgb_to_sh_dc, sh_basis, sh_degree_of


def _sphere_quadrature(n: int = 20000):
    """Fibonacci-sphere points: equal-area, weight 4 pi / n each."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z * z)
    return torch.tensor(np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)), 4 * np.pi / n


def test_basis_is_orthonormal_on_the_sphere():
    dirs, w = _sphere_quadrature()
    Y = sh_basis(dirs, 3)  # [n, 16]
    gram = (Y.T @ Y) * w
    assert torch.allclose(gram, torch.eye(16, dtype=gram.dtype), atol=2e-3)


def test_dc_roundtrip_and_view_independence():
    rgb = torch.rand(50, 3, dtype=torch.float64)
    sh = torch.zeros(50, 4, 3, dtype=torch.float64)
    sh[:, 0] = rgb_to_sh_dc(rgb)
    dirs = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64), dim=-1)
    assert torch.allclose(eval_sh(sh, dirs), rgb, atol=1e-12)
    assert torch.allclose(eval_sh(sh[:, :1], None), rgb, atol=1e-12)


def test_degree_one_is_linear_in_direction():
    sh = torch.zeros(1, 4, 3, dtype=torch.float64)
    sh[0, 2, 0] = 1.0  # the z band of R
    up = eval_sh(sh, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))
    down = eval_sh(sh, torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64))
    assert up[0, 0] - 0.5 == pytest.approx(0.4886025119029199)
    assert down[0, 0] == pytest.approx(max(0.0, 0.5 - 0.4886025119029199))


def test_degree_bookkeeping():
    assert [n_sh_coeffs(d) for d in range(4)] == [1, 4, 9, 16]
    assert [sh_degree_of(k) for k in (1, 4, 9, 16)] == [0, 1, 2, 3]
    with pytest.raises(ShapeError, match="1, 4, 9 or 16"):
        sh_degree_of(5)
    with pytest.raises(ShapeError, match="SH degree"):
        n_sh_coeffs(4)
