"""The gsplat adapter, without a GPU: a stand-in ``gsplat`` module records the call.

gsplat cannot rasterise on a CPU, so what is tested here is the argument mapping (wxyz quaternions,
identity view matrices, +0.5 principal point, one-hot label channels, accumulated depth, eps2d,
packed, rasterize mode) and the unpacking of its outputs. The stand-in renders with our torch
reference after undoing gsplat's conventions, so a wrong mapping shows as a wrong image.
"""

from __future__ import annotations

import sys
import types

import pytest
import torch
from render_scenes import random_scene

from surgcalib.errors import SurgcalibError
from surgcalib.render import PinholeCamera, rasterize
from surgcalib.render.gsplat_backend import import_gsplat, rasterize_gsplat


def _fake_gsplat(calls):
    def rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kw):
        calls.append(dict(kw, means=means, quats=quats, viewmats=viewmats, Ks=Ks, colors=colors))
        K = Ks[0].clone()
        K[0, 2] -= 0.5  # gsplat's pixel centres are at +0.5
        K[1, 2] -= 0.5
        cam = PinholeCamera(K, width, height, kw["near_plane"], kw["far_plane"])
        out = rasterize(means, quats[:, [1, 2, 3, 0]], scales, opacities, colors, cam, backend="torch",
                        alpha_min=1 / 255)
        img = out.rgb
        if kw["render_mode"] == "RGB+D":
            img = torch.cat([img, (out.depth * out.alpha)[..., None]], -1)
        return img[None], out.alpha[None, ..., None], {}

    return types.SimpleNamespace(rasterization=rasterization)


def test_adapter_arguments_and_outputs(seed, monkeypatch):
    calls = []
    monkeypatch.setitem(sys.modules, "gsplat", _fake_gsplat(calls))
    sc = random_scene(seed, n=40, dtype=torch.float64)
    B = 2
    means = torch.stack([sc.means, sc.means + 0.002])
    quats = torch.stack([sc.quats, sc.quats.roll(1, 0)])
    K = sc.camera.K.expand(B, 3, 3)
    color, depth, alpha, label = rasterize_gsplat(
        means, quats, sc.scales.expand(B, -1, -1), sc.opacities.expand(B, -1), sc.colors.expand(B, -1, -1),
        sc.labels, 3, K, 64, 48, sc.camera.near, sc.camera.far, 1 / 255, 1e-4, True,
    )
    assert len(calls) == B
    c = calls[0]
    assert c["eps2d"] == 0.3 and c["packed"] is False and c["rasterize_mode"] == "classic"
    assert c["render_mode"] == "RGB+D" and c["sh_degree"] is None
    torch.testing.assert_close(c["viewmats"], torch.eye(4, dtype=torch.float64)[None])
    torch.testing.assert_close(c["quats"], sc.quats[:, [3, 0, 1, 2]])
    assert c["Ks"][0, 0, 2] == sc.camera.K[0, 2] + 0.5 and c["Ks"][0, 1, 2] == sc.camera.K[1, 2] + 0.5
    assert c["colors"].shape == (40, 6)  # rgb + 3 label one-hots
    ref = rasterize(means, quats, sc.scales, sc.opacities, sc.colors, sc.camera, labels=sc.labels,
                    n_labels=3, backend="torch", alpha_min=1 / 255)
    torch.testing.assert_close(color, ref.rgb)
    torch.testing.assert_close(alpha, ref.alpha)
    torch.testing.assert_close(label, ref.label_alpha)
    torch.testing.assert_close(depth, ref.depth * ref.alpha)


def test_adapter_warns_on_other_cutoffs(monkeypatch):
    monkeypatch.setitem(sys.modules, "gsplat", _fake_gsplat([]))
    sc = random_scene(0, n=5)
    with pytest.warns(UserWarning, match="fixed alpha cut-off"):
        rasterize_gsplat(sc.means[None], sc.quats[None], sc.scales[None], sc.opacities[None], None, None, 0,
                         sc.camera.K[None], 64, 48, 0.01, 1.0, 1e-3, 1e-4, False)


def test_missing_gsplat_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "gsplat", None)  # import raises ImportError
    with pytest.raises(SurgcalibError, match=r"pip install 'surgcalib\[cuda\]'"):
        import_gsplat()
