"""The numba backend against the torch reference: forward images and gradients on random scenes."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from render_scenes import random_cotangents, random_scene

from surgcalib.render import rasterize


def _render_and_grads(sc, backend, mode="full", **kw):
    leaves = [x.clone().requires_grad_(True) for x in (sc.means, sc.quats, sc.colors, sc.opacities, sc.scales)]
    m, q, c, o, s = leaves
    out = rasterize(m, q, s, o, c, sc.camera, labels=sc.labels, n_labels=3, backend=backend, mode=mode, **kw)
    random_cotangents(out, torch.Generator().manual_seed(7)).backward()
    return out, [x.grad for x in leaves]


@pytest.mark.parametrize("n, max_opacity", [(80, 0.95), (300, 0.999)])
def test_numba_matches_torch_float64(seed, n, max_opacity):
    """Identical rules: images and gradients agree to rounding (300 opaque Gaussians hit the early stop)."""
    sc = random_scene(seed, n=n, dtype=torch.float64, max_opacity=max_opacity)
    ref, g_ref = _render_and_grads(sc, "torch")
    fast, g_fast = _render_and_grads(sc, "numba")
    assert fast.backend == "numba" and ref.backend == "torch"
    for name in ("rgb", "alpha", "depth", "label_alpha"):
        torch.testing.assert_close(getattr(fast, name), getattr(ref, name), rtol=1e-9, atol=1e-11, msg=name)
    for name, a, b in zip(("means", "quats", "colors", "opacities", "scales"), g_fast, g_ref):
        scale = b.abs().max().item()
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9 * scale, msg=name)


def test_numba_float32_close_to_reference(seed):
    """float32 kernels vs the float64 reference: images to ~1e-5, pose gradients to ~1e-3 relative."""
    sc64 = random_scene(seed, n=150, dtype=torch.float64)
    sc32 = dataclasses.replace(
        sc64, **{f: getattr(sc64, f).float() for f in ("means", "quats", "scales", "opacities", "colors")}
    )
    ref, g_ref = _render_and_grads(sc64, "torch")
    fast, g_fast = _render_and_grads(sc32, "numba")
    assert fast.alpha.dtype == torch.float32
    for name in ("rgb", "alpha", "label_alpha"):
        err = (getattr(fast, name).double() - getattr(ref, name)).abs()
        # a cut-off decision may flip at a pixel where alpha is right at alpha_min (1e-3)
        assert (err > 1e-4).float().mean() < 1e-3 and err.max() < 5e-3, name
    for name, a, b in zip(("means", "quats", "colors", "opacities"), g_fast, g_ref):
        cos = torch.nn.functional.cosine_similarity(a.double().flatten(), b.flatten(), dim=0)
        assert cos > 0.999, (name, cos)


def test_silhouette_mode_equals_full(seed):
    sc = random_scene(seed, n=120, dtype=torch.float64)
    full, g_full = _render_and_grads(sc, "numba", mode="full")
    leaves = [x.clone().requires_grad_(True) for x in (sc.means, sc.quats)]
    sil = rasterize(leaves[0], leaves[1], sc.scales, sc.opacities, sc.colors, sc.camera, labels=sc.labels,
                    n_labels=3, backend="numba", mode="silhouette")
    assert sil.rgb is None and sil.depth is None
    torch.testing.assert_close(sil.alpha, full.alpha, rtol=0, atol=1e-14)
    torch.testing.assert_close(sil.label_alpha, full.label_alpha, rtol=0, atol=1e-14)
    g = torch.Generator().manual_seed(3)
    w = torch.randn(sil.alpha.shape, generator=g, dtype=torch.float64)
    (sil.alpha * w).sum().backward()
    m_ref = sc.means.clone().requires_grad_(True)
    out = rasterize(m_ref, sc.quats, sc.scales, sc.opacities, None, sc.camera, backend="torch", mode="silhouette")
    (out.alpha * w).sum().backward()
    torch.testing.assert_close(leaves[0].grad, m_ref.grad, rtol=1e-7, atol=1e-9 * m_ref.grad.abs().max().item())


def test_feature_channels_and_unbatched(seed):
    """Any number of colour channels; unbatched in gives unbatched out, like a batch of one."""
    sc = random_scene(seed, n=50, dtype=torch.float64)
    feats = torch.rand(50, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    one = rasterize(sc.means, sc.quats, sc.scales, sc.opacities, feats, sc.camera, backend="numba")
    ref = rasterize(sc.means, sc.quats, sc.scales, sc.opacities, feats, sc.camera, backend="torch")
    batch = rasterize(sc.means[None], sc.quats[None], sc.scales, sc.opacities, feats, sc.camera, backend="numba")
    assert one.rgb.shape == (48, 64, 5) and batch.rgb.shape == (1, 48, 64, 5) and one.label_alpha is None
    torch.testing.assert_close(one.rgb, ref.rgb, rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(batch.rgb[0], one.rgb)


def test_auto_picks_numba_on_cpu():
    sc = random_scene(0, n=10)
    assert rasterize(sc.means, sc.quats, sc.scales, sc.opacities, sc.colors, sc.camera).backend == "numba"


def test_jit_compiles_uncached_when_no_cache_dir_is_writable(monkeypatch):
    """numba raises at decoration when no cache locator is writable; the kernels then compile uncached."""
    import numba

    from surgcalib.render import numba_kernels as nk

    real = numba.njit

    def njit(*args, **kwargs):
        if kwargs.get("cache"):
            raise RuntimeError("cannot cache function 'f': no locator available for file 'f.py'")
        return real(*args, **kwargs)

    monkeypatch.setattr(numba, "njit", njit)
    with pytest.warns(UserWarning, match="numba cache unavailable"):
        f = nk._jit(parallel=False)(lambda x: x + 1)
    assert f(1) == 2


def test_tile_culling_is_conservative(seed):
    """The ellipse-vs-tile test never drops a rectangle holding a pixel centre with sigma <= thr,
    and it does drop some that only the bounding box touches (brute force over the pixels)."""
    import numpy as np

    from surgcalib.render import numba_kernels as nk

    rng = np.random.default_rng(seed)
    n = 400
    means2d = rng.uniform(0, 16, (n, 2))
    L = rng.normal(size=(n, 2, 2)) * rng.uniform(0.3, 3.0, (n, 1, 1))
    cov = L @ L.transpose(0, 2, 1) + 0.3 * np.eye(2)
    inv = np.linalg.inv(cov)
    conics = np.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], 1)
    log_thr = rng.uniform(0.5, 7.0, n)
    dropped = 0
    for g in range(n):
        x0, y0 = rng.integers(0, 16, 2)
        x1, y1 = x0 + rng.integers(0, 8), y0 + rng.integers(0, 8)
        ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        dx, dy = xs - means2d[g, 0], ys - means2d[g, 1]
        sig = 0.5 * (conics[g, 0] * dx * dx + conics[g, 2] * dy * dy) + conics[g, 1] * dx * dy
        hit = nk._touches(means2d, conics, log_thr, g, float(x0), float(x1), float(y0), float(y1))
        if (sig <= log_thr[g]).any():
            assert hit, g
        dropped += not hit
    assert dropped > 0
