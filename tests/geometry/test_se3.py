"""SE(3)/SO(3) maps vs scipy, torch.linalg.matrix_exp and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from surgcalib.errors import ShapeError, SurgcalibError
from surgcalib.geometry import (
    hat,
    invert,
    make_T,
    matrix_to_quat,
    matrix_to_rot6d,
    quat_to_matrix,
    rot6d_to_matrix,
    rotation_angle,
    se3_exp,
    se3_log,
    so3_exp,
    so3_log,
    transform_points,
)

D = torch.float64


def test_quaternion_round_trips_match_scipy(rng):
    rot = Rotation.random(200, random_state=rng)
    R = torch.from_numpy(rot.as_matrix())
    q_scipy = rot.as_quat(canonical=True)  # (x, y, z, w), w >= 0
    q = matrix_to_quat(R)
    np.testing.assert_allclose(q.numpy(), q_scipy, atol=1e-12)
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(quat_to_matrix(torch.from_numpy(rot.as_quat())).numpy(), rot.as_matrix(),
                               atol=1e-12)
    # Non-unit quaternions are normalised first.
    np.testing.assert_allclose(quat_to_matrix(3.0 * torch.from_numpy(rot.as_quat())).numpy(),
                               rot.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R)).numpy(), rot.as_matrix(), atol=1e-12)


def test_so3_exp_log_match_scipy(rng):
    rot = Rotation.random(200, random_state=rng)
    w = rot.as_rotvec()
    np.testing.assert_allclose(so3_exp(torch.from_numpy(w)).numpy(), rot.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(so3_log(torch.from_numpy(rot.as_matrix())).numpy(), w, atol=1e-9)
    tiny = torch.tensor([1e-9, -2e-9, 3e-10], dtype=D)
    np.testing.assert_allclose(so3_log(so3_exp(tiny)).numpy(), tiny.numpy(), rtol=1e-6)


def test_se3_exp_matches_matrix_exponential_and_log_inverts(gen):
    xi = torch.randn(100, 6, generator=gen, dtype=D)
    xi[:, 3:] *= 2.5 / xi[:, 3:].norm(dim=-1, keepdim=True).clamp_min(2.5)  # angles < pi
    twist = torch.zeros(100, 4, 4, dtype=D)
    twist[:, :3, :3] = hat(xi[:, 3:])
    twist[:, :3, 3] = xi[:, :3]
    torch.testing.assert_close(se3_exp(xi), torch.linalg.matrix_exp(twist), atol=1e-12, rtol=0)
    torch.testing.assert_close(se3_log(se3_exp(xi)), xi, atol=1e-10, rtol=0)
    small = 1e-7 * torch.randn(10, 6, generator=gen, dtype=D)
    torch.testing.assert_close(se3_log(se3_exp(small)), small, atol=1e-18, rtol=1e-8)


def test_invert_make_T_transform_points(rng):
    rot = Rotation.random(8, random_state=rng)
    t = rng.normal(size=(8, 3))
    T = make_T(torch.from_numpy(rot.as_matrix()), torch.from_numpy(t))
    assert T.shape == (8, 4, 4)
    torch.testing.assert_close(invert(T) @ T, torch.eye(4, dtype=D).expand(8, 4, 4), atol=1e-12, rtol=0)
    p = rng.normal(size=(8, 5, 3))
    p_h = np.concatenate([p, np.ones((8, 5, 1))], axis=-1)
    expected = np.einsum("bij,bnj->bni", T.numpy(), p_h)[..., :3]
    np.testing.assert_allclose(transform_points(T, torch.from_numpy(p)).numpy(), expected, atol=1e-12)
    # Broadcasting: one transform, a batch of point sets; a batch of rotations, one translation.
    assert transform_points(T[0], torch.from_numpy(p)).shape == (8, 5, 3)
    assert make_T(torch.from_numpy(rot.as_matrix()), torch.zeros(3, dtype=D)).shape == (8, 4, 4)


def test_rot6d_round_trip_and_orthonormalisation(gen):
    R = so3_exp(torch.randn(50, 3, generator=gen, dtype=D))
    torch.testing.assert_close(rot6d_to_matrix(matrix_to_rot6d(R)), R, atol=1e-12, rtol=0)
    noisy = rot6d_to_matrix(torch.randn(50, 6, generator=gen, dtype=D))
    torch.testing.assert_close(noisy @ noisy.transpose(-1, -2), torch.eye(3, dtype=D).expand(50, 3, 3),
                               atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(noisy), torch.ones(50, dtype=D))


def test_rotation_angle_accurate_near_zero_and_pi(rng):
    rot = Rotation.random(100, random_state=rng)
    np.testing.assert_allclose(rotation_angle(torch.from_numpy(rot.as_matrix())).numpy(), rot.magnitude(),
                               atol=1e-12)
    axis = np.array([0.6, 0.0, 0.8])
    for angle in (1e-9, np.pi - 1e-7, np.pi):
        R = torch.from_numpy(Rotation.from_rotvec(angle * axis).as_matrix())
        assert abs(float(rotation_angle(R)) - angle) < 1e-12 + 1e-9 * angle
    R1 = torch.from_numpy(rot[:10].as_matrix())
    R2 = torch.from_numpy(rot[10:20].as_matrix())
    np.testing.assert_allclose(rotation_angle(R2, R1).numpy(), (rot[:10].inv() * rot[10:20]).magnitude(),
                               atol=1e-12)


def test_gradients_match_finite_differences(gen):
    w = torch.randn(4, 3, generator=gen, dtype=D, requires_grad=True)
    xi = torch.randn(4, 6, generator=gen, dtype=D, requires_grad=True)
    x6 = torch.randn(4, 6, generator=gen, dtype=D, requires_grad=True)
    q = torch.randn(4, 4, generator=gen, dtype=D, requires_grad=True)
    T = se3_exp(torch.randn(4, 6, generator=gen, dtype=D)).requires_grad_(True)
    p = torch.randn(4, 5, 3, generator=gen, dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(so3_exp, (w,))
    assert torch.autograd.gradcheck(se3_exp, (xi,))
    assert torch.autograd.gradcheck(rot6d_to_matrix, (x6,))
    assert torch.autograd.gradcheck(quat_to_matrix, (q,))
    assert torch.autograd.gradcheck(transform_points, (T, p))
    assert torch.autograd.gradcheck(invert, (T,))
    # The log is evaluated on proper rotations only: perturb through the exponential.
    assert torch.autograd.gradcheck(lambda v: se3_log(se3_exp(v)), (xi,))


def test_dtype_and_numpy_interop():
    w = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float32)
    assert so3_exp(w).dtype == torch.float32
    R_np = so3_exp(np.array([0.1, 0.2, 0.3]))
    assert isinstance(R_np, np.ndarray) and R_np.dtype == np.float64
    # numpy arguments follow a torch argument's dtype.
    T = make_T(R_np, torch.zeros(3, dtype=torch.float32))
    assert isinstance(T, torch.Tensor) and T.dtype == torch.float32


def test_bad_shapes_and_values_raise():
    with pytest.raises(ShapeError, match=r"R: expected shape \[\.\.\., 3, 3\], got \[4, 4\]"):
        make_T(torch.eye(4), torch.zeros(3))
    with pytest.raises(ShapeError, match=r"p: expected shape \[\.\.\., N, 3\], got \[5, 4\]"):
        transform_points(torch.eye(4), torch.zeros(5, 4))
    with pytest.raises(ShapeError, match=r"xi: expected shape \[\.\.\., 6\], got \[3\]"):
        se3_exp(torch.zeros(3))
    with pytest.raises(ShapeError, match=r"q: expected shape \[\.\.\., 4\]"):
        quat_to_matrix(torch.zeros(2, 3))
    with pytest.raises(SurgcalibError, match="zero-norm"):
        quat_to_matrix(torch.zeros(4))
    with pytest.raises(ShapeError, match="expected a torch.Tensor or numpy array, got list"):
        so3_exp([0.0, 0.0, 0.0])
