"""The torch reference backend against independent ground truth (numpy/scipy maths, finite differences)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from render_scenes import apply_pose, make_camera, random_cotangents, random_scene
from scipy.spatial.transform import Rotation

from surgcalib.errors import ShapeError, SurgcalibError
from surgcalib.render import PinholeCamera, rasterize


def _numpy_alpha(mean, quat, scale, opacity, K, width, height):
    """Alpha image of one Gaussian, written out with numpy/scipy (no early stop for one Gaussian)."""
    R = Rotation.from_quat(quat).as_matrix()  # scipy: (x, y, z, w)
    cov3 = R @ np.diag(scale**2) @ R.T
    x, y, z = mean
    fx, fy = K[0, 0], K[1, 1]
    J = np.array([[fx / z, 0, -fx * x / z**2], [0, fy / z, -fy * y / z**2]])
    cov2 = J @ cov3 @ J.T + 0.3 * np.eye(2)
    u = fx * x / z + K[0, 2]
    v = fy * y / z + K[1, 2]
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))  # pixel centres at integers
    d = np.stack([cols - u, rows - v], -1)
    m = np.einsum("...i,ij,...j->...", d, np.linalg.inv(cov2), d)
    a = np.minimum(0.999, opacity * np.exp(-0.5 * m))
    return np.where(a >= 1e-3, a, 0.0)


def test_single_gaussian_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    cam = make_camera(dtype=torch.float64)
    K = cam.K.numpy()
    mean = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.015, 0.015), rng.uniform(0.06, 0.12)])
    quat = Rotation.random(random_state=rng).as_quat()
    scale = rng.uniform(0.3e-3, 2e-3, 3)
    opacity = rng.uniform(0.3, 0.99)
    out = rasterize(
        torch.tensor(mean)[None], torch.tensor(quat)[None], torch.tensor(scale)[None],
        torch.tensor([opacity]), torch.ones(1, 3, dtype=torch.float64), cam, backend="torch",
    )
    ref = _numpy_alpha(mean, quat, scale, opacity, K, cam.width, cam.height)
    np.testing.assert_allclose(out.alpha.numpy(), ref, atol=1e-10)
    np.testing.assert_allclose(out.rgb[..., 1].numpy(), ref, atol=1e-10)
    assert np.allclose(out.depth.numpy()[ref > 0], mean[2])


def test_front_to_back_compositing():
    """Two coincident Gaussians: the front one's colour is weighted by alpha, the back by alpha T."""
    cam = make_camera(dtype=torch.float64)
    K = cam.K
    z = torch.tensor([0.1, 0.05], dtype=torch.float64)  # given back first: the sort must reorder
    centre = torch.stack([(20 - K[0, 2]) / K[0, 0], (10 - K[1, 2]) / K[1, 1]])
    means = torch.cat([centre[None] * z[:, None], z[:, None]], 1)
    quats = torch.tensor([[0, 0, 0, 1.0]] * 2, dtype=torch.float64)
    scales = torch.tensor([[2e-3] * 3, [1e-3] * 3], dtype=torch.float64)
    opac = torch.tensor([0.9, 0.6], dtype=torch.float64)
    colors = torch.tensor([[1.0, 0, 0], [0, 1.0, 0]], dtype=torch.float64)
    out = rasterize(means, quats, scales, opac, colors, cam, labels=torch.tensor([0, 1]), backend="torch")
    a_back, a_front = 0.9, 0.6  # at the pixel under both centres, exp(0) = 1
    px = out.rgb[10, 20]
    assert px[1].item() == pytest.approx(a_front)
    assert px[0].item() == pytest.approx(a_back * (1 - a_front))
    assert out.alpha[10, 20].item() == pytest.approx(1 - (1 - a_back) * (1 - a_front))
    assert out.label_alpha[10, 20, 1].item() == pytest.approx(a_front)
    expected_depth = (a_front * 0.05 + a_back * (1 - a_front) * 0.1) / out.alpha[10, 20].item()
    assert out.depth[10, 20].item() == pytest.approx(expected_depth)


def test_early_stop_and_alpha_max():
    """Opaque layers: alpha clamps at 0.999 and the layer that would take T to <= 1e-4 is dropped."""
    cam = make_camera(dtype=torch.float64)
    n = 3
    z = torch.tensor([0.05, 0.06, 0.07], dtype=torch.float64)
    means = torch.stack([torch.zeros(n), torch.zeros(n), z], 1).to(torch.float64)
    out = rasterize(
        means, torch.tensor([[0, 0, 0, 1.0]] * n, dtype=torch.float64), torch.full((n, 3), 5e-3, dtype=torch.float64),
        torch.ones(n, dtype=torch.float64), torch.eye(3, dtype=torch.float64), cam, backend="torch",
    )
    u, v = int(round(cam.K[0, 2].item())), int(round(cam.K[1, 2].item()))
    # layer 1 alpha ~0.999 (T = 1e-3), layer 2 would give T = 1e-6 <= 1e-4: stop; layer 3 never drawn.
    rgb = out.rgb[v, u]
    assert rgb[0].item() == pytest.approx(0.999, abs=1e-4)
    assert rgb[1].item() == 0.0 and rgb[2].item() == 0.0
    assert out.alpha[v, u].item() == pytest.approx(0.999, abs=1e-4)


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_pose_gradient_matches_finite_differences(seed, backend):
    """float64, order frozen (separated depths), cut-offs off: autograd == central differences."""
    sc = random_scene(seed, n=14, dtype=torch.float64, depth_gap=4e-3, max_opacity=0.8)
    g = torch.Generator().manual_seed(seed + 1)
    xi0 = (torch.rand(6, generator=g, dtype=torch.float64) - 0.5) * 1e-3

    def loss_of(xi):
        m, q = apply_pose(xi, sc.means, sc.quats)
        out = rasterize(m, q, sc.scales, sc.opacities, sc.colors, sc.camera, labels=sc.labels,
                        backend=backend, alpha_min=0.0, transmittance_min=0.0)
        return random_cotangents(out, torch.Generator().manual_seed(seed + 2))

    xi = xi0.clone().requires_grad_(True)
    loss_of(xi).backward()
    # A Gaussian's pixel box moves by whole pixels: a step that moves a box edge is a jump, not a
    # derivative. With h = 1e-7 that happened on ~5% of random scenes (7 of 150), with 1e-9 on none of 158.
    h = 1e-9
    fd = torch.stack([(loss_of(xi0 + h * e) - loss_of(xi0 - h * e)) / (2 * h) for e in torch.eye(6, dtype=torch.float64)])
    torch.testing.assert_close(xi.grad, fd, rtol=1e-5, atol=1e-6 * fd.abs().max().item())


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_empty_behind_and_out_of_frame(backend):
    cam = make_camera()
    quats = torch.tensor([[0, 0, 0, 1.0]] * 3)
    scales = torch.full((3, 3), 1e-3)
    opac = torch.full((3,), 0.9)
    colors = torch.ones(3, 3)
    cases = {
        "empty": torch.zeros(0, 3),
        "behind": torch.tensor([[0.0, 0, -0.1], [0.01, 0, -0.05], [0, 0, 0.0]]),
        "beyond_far": torch.tensor([[0.0, 0, 2.0], [0.01, 0, 3.0], [0, 0, 5.0]]),
        "out_of_frame": torch.tensor([[1.0, 0, 0.1], [-1.0, 0, 0.1], [0, 1.0, 0.1]]),
    }
    for name, means in cases.items():
        n = means.shape[0]
        m = means.clone().requires_grad_(True)
        out = rasterize(m, quats[:n], scales[:n], opac[:n], colors[:n], cam, labels=torch.zeros(n, dtype=torch.long),
                        n_labels=2, backend=backend)
        assert out.alpha.shape == (48, 64) and out.label_alpha.shape == (48, 64, 2), name
        assert out.alpha.abs().max() == 0 and out.rgb.abs().max() == 0 and out.depth.abs().max() == 0, name
        (out.alpha.sum() + out.rgb.sum() + out.depth.sum()).backward()
        assert m.grad is not None and torch.isfinite(m.grad).all() and m.grad.abs().sum() == 0, name


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_batch_equals_per_item(seed, backend):
    scenes = [random_scene(seed + i, n=40) for i in range(3)]
    s0 = scenes[0]
    means = torch.stack([s.means for s in scenes])
    quats = torch.stack([s.quats for s in scenes])
    K = torch.stack([s.camera.K * (1 + 0.05 * i) for i, s in enumerate(scenes)])
    K[:, 2, 2] = 1
    cam = PinholeCamera(K, s0.camera.width, s0.camera.height, s0.camera.near, s0.camera.far)
    out = rasterize(means, quats, s0.scales, s0.opacities, s0.colors, cam, labels=s0.labels, backend=backend)
    for i in range(3):
        cam_i = PinholeCamera(K[i], cam.width, cam.height, cam.near, cam.far)
        one = rasterize(means[i], quats[i], s0.scales, s0.opacities, s0.colors, cam_i, labels=s0.labels, backend=backend)
        for a, b in zip(out[:4], one[:4]):
            torch.testing.assert_close(a[i], b)


def test_checks_raise_typed_errors():
    sc = random_scene(0, n=5)
    with pytest.raises(ShapeError, match="quats must be"):
        rasterize(sc.means, sc.quats[:4], sc.scales, sc.opacities, sc.colors, sc.camera)
    with pytest.raises(ShapeError, match="scales must be"):
        rasterize(sc.means, sc.quats, sc.scales[:, :2], sc.opacities, sc.colors, sc.camera)
    with pytest.raises(SurgcalibError, match="backend must be one of"):
        rasterize(sc.means, sc.quats, sc.scales, sc.opacities, sc.colors, sc.camera, backend="opengl")
    with pytest.raises(SurgcalibError, match="labels must lie in"):
        rasterize(sc.means, sc.quats, sc.scales, sc.opacities, sc.colors, sc.camera, labels=sc.labels, n_labels=1)
    with pytest.raises(SurgcalibError, match="needs CUDA tensors"):
        rasterize(sc.means, sc.quats, sc.scales, sc.opacities, sc.colors, sc.camera, backend="gsplat")
