"""mode="alpha" (order-free alpha, no sort, no stop): numba against the torch reference, against the
ordered silhouette with the stop disabled, the stop's bounded effect, and finite differences."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from render_scenes import apply_pose, random_scene

from surgcalib.render import PinholeCamera, rasterize
from surgcalib.render.rules import ALPHA_MAX


def _alpha_and_grads(sc, backend, mode="alpha", **kw):
    leaves = [x.clone().requires_grad_(True) for x in (sc.means, sc.quats, sc.opacities, sc.scales)]
    m, q, o, s = leaves
    out = rasterize(m, q, s, o, sc.colors, sc.camera, labels=sc.labels, n_labels=3, backend=backend, mode=mode, **kw)
    w = torch.randn(out.alpha.shape, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    (out.alpha * w.to(out.alpha.dtype)).sum().backward()
    return out, [x.grad for x in leaves]


def _with_opaque_stack(sc, k: int = 6):
    """The first ``k`` Gaussians moved onto the principal point at distinct depths, at the scene's highest
    opacity: every seed then has pixels where the coverage saturates (alpha > 0.99)."""
    means, opac = sc.means.clone(), sc.opacities.clone()
    means[:k, :2] = 0.0  # on the optical axis: the principal point
    means[:k, 2] = 0.08 + 1e-3 * torch.arange(k, dtype=means.dtype)
    opac[:k] = opac.max()
    return dataclasses.replace(sc, means=means, opacities=opac)


@pytest.mark.parametrize("n, max_opacity", [(80, 0.95), (400, 0.999)])
def test_alpha_mode_matches_torch_and_unstopped_silhouette(seed, n, max_opacity):
    """float64: numba "alpha" == torch "alpha" == numba "silhouette" with transmittance_min=0 (images
    and gradients w.r.t. means, quats, opacities, scales); no rgb, depth or labels."""
    sc = _with_opaque_stack(random_scene(seed, n=n, dtype=torch.float64, max_opacity=max_opacity))
    fast, g_fast = _alpha_and_grads(sc, "numba")
    ref, g_ref = _alpha_and_grads(sc, "torch")
    sil, g_sil = _alpha_and_grads(sc, "numba", mode="silhouette", transmittance_min=0.0)
    assert fast.rgb is None and fast.depth is None and fast.label_alpha is None and fast.backend == "numba"
    assert (fast.alpha > 0.99).any()  # saturated pixels present (the stack), whatever the seed
    for other, g_other in ((ref, g_ref), (sil, g_sil)):
        torch.testing.assert_close(fast.alpha, other.alpha, rtol=1e-9, atol=1e-12)
        for name, a, b in zip(("means", "quats", "opacities", "scales"), g_fast, g_other):
            torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9 * b.abs().max().item(), msg=name)


def test_alpha_mode_differs_from_stopped_silhouette_by_the_stated_bound(seed):
    """With the 1e-4 stop, the ordered alpha differs only where T reached the stop, by at most
    transmittance_min / (1 - ALPHA_MAX) (rules.py)."""
    sc = random_scene(seed, n=400, dtype=torch.float64, max_opacity=0.999)
    a = rasterize(sc.means, sc.quats, sc.scales, sc.opacities, None, sc.camera, mode="alpha").alpha
    s = rasterize(sc.means, sc.quats, sc.scales, sc.opacities, None, sc.camera, mode="silhouette").alpha
    d = (a - s).abs()
    assert d.max() <= 1e-4 / (1 - ALPHA_MAX)
    assert (d[s < 1 - 0.1] == 0).all() or d[s < 1 - 0.1].max() < 1e-12  # unsaturated pixels: identical
    assert (a >= s - 1e-12).all()  # dropping the stop only adds coverage


def test_alpha_mode_float32_and_batch(seed):
    """float32 kernels vs the float64 reference; a batch with per-item intrinsics equals items alone."""
    sc64 = random_scene(seed, n=200, dtype=torch.float64)
    sc32 = dataclasses.replace(sc64, **{f: getattr(sc64, f).float() for f in ("means", "quats", "scales",
                                                                              "opacities", "colors")})
    ref, g_ref = _alpha_and_grads(sc64, "torch")
    fast, g_fast = _alpha_and_grads(sc32, "numba")
    assert fast.alpha.dtype == torch.float32
    err = (fast.alpha.double() - ref.alpha).abs()
    assert (err > 1e-4).float().mean() < 1e-3 and err.max() < 5e-3
    for name, a, b in zip(("means", "quats", "opacities"), g_fast, g_ref):
        cos = torch.nn.functional.cosine_similarity(a.double().flatten(), b.flatten(), dim=0)
        assert cos > 0.999, (name, cos)
    scenes = [random_scene(seed + i, n=60) for i in range(3)]
    K = torch.stack([s.camera.K * (1 + 0.05 * i) for i, s in enumerate(scenes)])
    K[:, 2, 2] = 1
    c0 = scenes[0].camera
    cam = PinholeCamera(K, c0.width, c0.height, c0.near, c0.far)
    means, quats = torch.stack([s.means for s in scenes]), torch.stack([s.quats for s in scenes])
    out = rasterize(means, quats, scenes[0].scales, scenes[0].opacities, None, cam, mode="alpha")
    for i in range(3):
        one = rasterize(means[i], quats[i], scenes[0].scales, scenes[0].opacities, None,
                        PinholeCamera(K[i], c0.width, c0.height, c0.near, c0.far), mode="alpha")
        torch.testing.assert_close(out.alpha[i], one.alpha)


def test_alpha_mode_wide_gaussians_cover_several_windows(seed):
    """Gaussians wider than the kernels' 16-pixel vector window (several windows per row)."""
    sc = random_scene(seed, n=30, dtype=torch.float64, width=96, height=64)
    sc = dataclasses.replace(sc, scales=sc.scales * 6)
    fast, g_fast = _alpha_and_grads(sc, "numba")
    ref, g_ref = _alpha_and_grads(sc, "torch")
    torch.testing.assert_close(fast.alpha, ref.alpha, rtol=1e-9, atol=1e-12)
    for a, b in zip(g_fast, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9 * b.abs().max().item())


def test_alpha_mode_pose_gradient_matches_finite_differences(seed):
    """float64, cut-off off: d(sum w * alpha)/d pose == central differences (no order to freeze)."""
    sc = random_scene(seed, n=14, dtype=torch.float64, max_opacity=0.9)
    w = torch.randn(sc.camera.height, sc.camera.width, generator=torch.Generator().manual_seed(seed),
                    dtype=torch.float64)

    def loss_of(xi):
        m, q = apply_pose(xi, sc.means, sc.quats)
        return (rasterize(m, q, sc.scales, sc.opacities, None, sc.camera, mode="alpha", alpha_min=0.0).alpha * w).sum()

    xi0 = (torch.rand(6, generator=torch.Generator().manual_seed(seed + 1), dtype=torch.float64) - 0.5) * 1e-3
    xi = xi0.clone().requires_grad_(True)
    loss_of(xi).backward()
    # A Gaussian's pixel box moves by whole pixels: a step that moves a box edge is a jump, not a
    # derivative. With h = 1e-7 that happened on ~5% of random scenes (7 of 150), with 1e-9 on none of 158.
    h = 1e-9
    fd = torch.stack([(loss_of(xi0 + h * e) - loss_of(xi0 - h * e)) / (2 * h) for e in torch.eye(6, dtype=torch.float64)])
    torch.testing.assert_close(xi.grad, fd, rtol=1e-5, atol=1e-6 * fd.abs().max().item())


def test_alpha_mode_empty_behind_and_out_of_frame():
    cam = PinholeCamera(torch.tensor([[120.0, 0, 32], [0, 120, 24], [0, 0, 1]]), 64, 48, 0.01, 1.0)
    for means in (torch.zeros(0, 3), torch.tensor([[0.0, 0, -0.1], [1.0, 0, 0.1], [0, 0, 5.0]])):
        n = means.shape[0]
        m = means.clone().requires_grad_(True)
        out = rasterize(m, torch.tensor([[0, 0, 0, 1.0]] * n).reshape(n, 4), torch.full((n, 3), 1e-3),
                        torch.full((n,), 0.9), None, cam, mode="alpha")
        assert out.alpha.shape == (48, 64) and out.alpha.abs().max() == 0
        out.alpha.sum().backward()
        assert m.grad is not None and m.grad.abs().sum() == 0


def test_instrument_model_alpha_mode():
    """InstrumentModel.render(mode="alpha"): the model's ordered silhouette without the stop, and
    within the stated bound of the default silhouette (opacity 0.95: 1e-4 / 0.05); gradients w.r.t.
    the part transforms (numba posing + projection + alpha) match the torch backend."""
    from surgcalib.geometry import make_T, so3_exp
    from surgcalib.instrument import pose_from_paper, procedural
    from surgcalib.kinematics import PSM, PaperPose
    from surgcalib.render.rasterize import rasterize as raster

    model = procedural(3000, seed=2).to(dtype=torch.float64)
    d = torch.float64
    pose = PaperPose(make_T(so3_exp(torch.tensor([0.3, 1.2, 0.2], dtype=d)), torch.tensor([0.0, 0.0, 0.1], dtype=d)),
                     torch.tensor(0.5, dtype=d), torch.tensor(0.4, dtype=d), torch.tensor(-0.3, dtype=d))
    T = pose_from_paper(PSM.classic_lnd(), pose).T_cam_parts
    cam = PinholeCamera(torch.tensor([[300.0, 0, 79.5], [0, 300, 63.5], [0, 0, 1]], dtype=d), 160, 128)
    posed = model.posed(T)
    unstopped = raster(posed.means, posed.quats, model.scales, model.opacities, None, cam, mode="silhouette",
                       transmittance_min=0.0).alpha
    stopped = model.render(T, cam, mode="silhouette").alpha
    grads = {}
    for backend in ("numba", "torch"):
        Tg = T.clone().requires_grad_(True)
        out = model.render(Tg, cam, mode="alpha", backend=backend)
        assert out.rgb is None and out.label_alpha is None
        if backend == "numba":
            torch.testing.assert_close(out.alpha, unstopped.detach(), rtol=1e-9, atol=1e-12)
            assert (out.alpha - stopped).abs().max() <= 1e-4 / (1 - 0.95) and (out.alpha > 0.5).float().mean() > 0.05
        w = torch.randn(out.alpha.shape, generator=torch.Generator().manual_seed(0), dtype=d)
        (out.alpha * w).sum().backward()
        grads[backend] = Tg.grad
    torch.testing.assert_close(grads["numba"], grads["torch"], rtol=1e-7, atol=1e-9 * grads["torch"].abs().max().item())
