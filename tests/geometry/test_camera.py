"""Camera model vs OpenCV (projectPoints, undistortPoints, resize) and finite differences."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from surgcalib.errors import ShapeError
from surgcalib.geometry import (
    distort_normalized,
    pixel_to_ray,
    project_points,
    projection_matrix,
    scale_intrinsics,
    undistort_normalized,
    undistort_points,
)

D = torch.float64


SURGPOSE_RADIAL = np.array([-0.2517, 0.5034, -0.2460])  # k1, k2, k3 (docs/surgpose-format.md)


def random_dist(rng: np.random.Generator, n: int) -> np.ndarray:
    """Realistic coefficients: SurgPose's radial terms perturbed, small tangential/prism terms."""
    d = np.zeros(12)
    d[[0, 1, 4]] = SURGPOSE_RADIAL * rng.uniform(0.8, 1.2, size=3)
    d[[2, 3]] = rng.uniform(-3e-3, 3e-3, size=2)
    d[5:8] = rng.uniform(-0.05, 0.05, size=3)
    d[8:12] = rng.uniform(-2e-3, 2e-3, size=4)
    return d[:n]


@pytest.mark.parametrize("n_dist", [0, 4, 5, 8, 12])
def test_projection_matches_cv2(rng, n_dist, cam, points_in_view):
    p = points_in_view(300, half_fov=0.4)
    dist = random_dist(rng, n_dist)
    K = cam.K.copy()
    K[0, 0] *= rng.uniform(0.9, 1.1)
    uv_cv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, dist if n_dist else None)
    uv = project_points(torch.from_numpy(p), torch.from_numpy(K),
                        torch.from_numpy(dist) if n_dist else None)
    np.testing.assert_allclose(uv.numpy(), uv_cv[:, 0], atol=1e-8)


def test_projection_batched_broadcasting(rng, cam, points_in_view):
    p = torch.from_numpy(points_in_view(40)).reshape(4, 10, 3)
    K = torch.from_numpy(cam.K).expand(4, 3, 3).clone()
    K[:, 0, 0] += torch.arange(4, dtype=D)
    dist = torch.from_numpy(np.stack([random_dist(rng, 5) for _ in range(4)]))
    uv = project_points(p, K, dist)
    for b in range(4):
        torch.testing.assert_close(uv[b], project_points(p[b], K[b], dist[b]))
    assert project_points(p, K[0], dist[0]).shape == (4, 10, 2)


def test_points_behind_camera_give_nan_and_zero_gradient(cam):
    K = torch.from_numpy(cam.K)
    p = torch.tensor([[0.01, 0.02, 0.1], [0.01, 0.02, -0.1], [0.0, 0.0, 0.0],
                      [float("nan"), 0.0, 0.1]], dtype=D, requires_grad=True)
    uv = project_points(p, K, torch.from_numpy(cam.dist))
    visible = torch.isfinite(uv).all(-1)
    assert visible.tolist() == [True, False, False, False]
    uv[visible].sum().backward()
    assert torch.isfinite(p.grad[:3]).all() and (p.grad[1:3] == 0).all()


def test_undistort_matches_cv2_and_round_trips(rng, cam):
    K = torch.from_numpy(cam.K)
    W, H = cam.size
    uv = rng.uniform([0, 0], [W - 1, H - 1], size=(500, 2))
    for n in (5, 8):
        dist = random_dist(rng, n)
        ref = cv2.undistortPoints(uv[:, None], cam.K, dist, R=None, P=cam.K,
                                    criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12))
        und = undistort_points(torch.from_numpy(uv), K, torch.from_numpy(dist))
        np.testing.assert_allclose(und.numpy(), ref[:, 0], atol=1e-6)
        # Round trip: the undistorted pixel, back-projected and re-projected with distortion, is uv.
        xy = (und - K[:2, 2]) / torch.diagonal(K)[:2]
        p = torch.cat([xy, torch.ones(500, 1, dtype=D)], dim=-1) * 0.1
        np.testing.assert_allclose(project_points(p, K, torch.from_numpy(dist)).numpy(), uv, atol=1e-9)


def test_undistort_handles_nan_and_float32(cam):
    K = torch.from_numpy(cam.K).float()
    uv = torch.tensor([[100.0, 200.0], [float("nan"), 3.0], [1300.0, 900.0]])
    und = undistort_points(uv, K, torch.from_numpy(cam.dist).float())
    assert und.dtype == torch.float32
    assert torch.isnan(und[1]).all() and torch.isfinite(und[[0, 2]]).all()
    ref = undistort_points(uv.double(), K.double(), torch.from_numpy(cam.dist))
    torch.testing.assert_close(und[[0, 2]].double(), ref[[0, 2]], atol=2e-3, rtol=0)


def test_undistort_outside_the_invertible_region_is_nan(cam):
    """SurgPose's radial polynomial folds at r ~ 1.18: distorted radii beyond its maximum have no preimage."""
    dist = torch.from_numpy(cam.dist)
    xy_d = torch.tensor([[1.0, 0.0], [1.2, 0.0], [1.5, 0.0], [0.5, 0.5]], dtype=D)
    xy = undistort_normalized(xy_d, dist)
    assert torch.isnan(xy[1:3]).all() and torch.isfinite(xy[[0, 3]]).all()
    torch.testing.assert_close(distort_normalized(xy[[0, 3]], dist), xy_d[[0, 3]], atol=1e-12, rtol=0)


def test_pixel_to_ray_inverts_projection(rng, cam, points_in_view):
    p = points_in_view(100)
    K, dist = torch.from_numpy(cam.K), torch.from_numpy(cam.dist)
    uv = project_points(torch.from_numpy(p), K, dist)
    ray = pixel_to_ray(uv, K, dist)
    torch.testing.assert_close(ray.norm(dim=-1), torch.ones(100, dtype=D))
    expected = p / np.linalg.norm(p, axis=-1, keepdims=True)
    np.testing.assert_allclose(ray.numpy(), expected, atol=1e-10)
    ray_z1 = pixel_to_ray(uv, K, dist, normalize=False)
    np.testing.assert_allclose(ray_z1.numpy(), p / p[:, 2:], atol=1e-10)


def test_projection_gradients_match_finite_differences(rng, cam, points_in_view):
    p = torch.from_numpy(points_in_view(6)).requires_grad_(True)
    K = torch.from_numpy(cam.K).clone().requires_grad_(True)
    dist = torch.from_numpy(random_dist(rng, 12)).requires_grad_(True)
    assert torch.autograd.gradcheck(project_points, (p, K, dist))
    assert torch.autograd.gradcheck(project_points, (p, K, dist[:5]))
    uv = project_points(p, K, dist).detach().requires_grad_(True)
    # Undistortion is differentiable too (one implicit Newton step).
    assert torch.autograd.gradcheck(undistort_points, (uv, K, dist[:5]))


def test_scale_intrinsics_analytic(cam):
    K = torch.from_numpy(cam.K)
    W, H = cam.size
    sx, sy = 640 / W, 512 / H
    Ks = scale_intrinsics(K, sx, sy)
    # The image borders (-0.5 and W - 0.5) map onto the new borders, under a ray through them.
    border = torch.tensor([[-0.5, -0.5], [W - 0.5, H - 0.5]], dtype=D)
    rays = pixel_to_ray(border, K, normalize=False)
    expected = torch.tensor([[-0.5, -0.5], [639.5, 511.5]], dtype=D)
    torch.testing.assert_close(project_points(rays, Ks), expected, atol=1e-9, rtol=0)
    torch.testing.assert_close(Ks[0, 0], K[0, 0] * sx)
    torch.testing.assert_close(Ks[1, 2], sy * (K[1, 2] + 0.5) - 0.5)
    # Scaling back recovers K; tensor factors broadcast over a batch.
    torch.testing.assert_close(scale_intrinsics(Ks, 1 / sx, 1 / sy), K)
    batch = scale_intrinsics(K, torch.tensor([0.5, 2.0], dtype=D), torch.tensor([0.25, 1.0], dtype=D))
    assert batch.shape == (2, 3, 3)
    torch.testing.assert_close(batch[1], scale_intrinsics(K, 2.0, 1.0))


@pytest.mark.parametrize("interp", [cv2.INTER_AREA, cv2.INTER_LINEAR])
def test_scale_intrinsics_matches_cv2_resize(rng, interp, cam):
    """Dots rendered at 1400x986 and resized to 640x512 land where the scaled K projects them."""
    W, H = cam.size
    K = torch.from_numpy(cam.K)
    centres = np.stack(np.meshgrid(np.linspace(150, W - 150, 5), np.linspace(150, H - 150, 4)),
                       -1).reshape(-1, 2) + rng.uniform(-0.5, 0.5, size=(20, 2))
    sigma, img = 5.0, np.zeros((H, W), np.float32)
    for u, v in centres:
        u0, v0 = int(u), int(v)
        uu, vv = np.meshgrid(np.arange(u0 - 40, u0 + 41), np.arange(v0 - 40, v0 + 41))
        img[vv, uu] += np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * sigma ** 2)).astype(np.float32)
    small = cv2.resize(img, (640, 512), interpolation=interp).astype(np.float64)
    rays = pixel_to_ray(torch.from_numpy(centres), K, normalize=False)
    expected = project_points(rays, scale_intrinsics(K, 640 / W, 512 / H)).numpy()
    found = []
    for u, v in expected:
        u0, v0 = int(round(u)), int(round(v))
        uu, vv = np.meshgrid(np.arange(u0 - 12, u0 + 13), np.arange(v0 - 12, v0 + 13))
        w = small[vv, uu]
        found.append([(w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()])
    err = np.abs(np.array(found) - expected).max()
    assert err < 0.02, err
    # The naive rule (cx' = sx cx) is off by about a quarter pixel, which this test resolves.
    naive = centres * np.array([640 / W, 512 / H])
    assert np.abs(np.array(found) - naive).max() > 0.2


def test_projection_matrix_and_numpy_interop(rng, cam, points_in_view):
    p = points_in_view(10)
    P = projection_matrix(cam.K)
    assert isinstance(P, np.ndarray) and P.shape == (3, 4)
    x = (P @ np.concatenate([p, np.ones((10, 1))], axis=1).T).T
    uv = project_points(p, cam.K)
    assert isinstance(uv, np.ndarray)
    np.testing.assert_allclose(uv, x[:, :2] / x[:, 2:], atol=1e-9)
    T = np.eye(4)
    T[:3, 3] = [0.01, 0, 0]
    np.testing.assert_allclose(projection_matrix(cam.K, T)[:, 3], cam.K @ [0.01, 0, 0])


def test_bad_camera_inputs_raise(cam):
    K = torch.from_numpy(cam.K)
    p = torch.zeros(5, 3, dtype=D)
    with pytest.raises(ShapeError, match=r"dist: expected \(4, 5, 8, 12\) coefficients .* got shape \[6\]"):
        project_points(p, K, torch.zeros(6, dtype=D))
    with pytest.raises(ShapeError, match=r"K: expected shape \[\.\.\., 3, 3\], got \[3, 4\]"):
        project_points(p, torch.zeros(3, 4, dtype=D))
    with pytest.raises(ShapeError, match=r"p_cam: expected shape \[\.\.\., N, 3\], got \[5, 2\]"):
        project_points(torch.zeros(5, 2, dtype=D), K)
    with pytest.raises(ShapeError, match=r"uv: expected shape \[\.\.\., N, 2\], got \[2\]"):
        undistort_points(torch.zeros(2, dtype=D), K, torch.zeros(5, dtype=D))
