"""The tip refiner: window geometry, the network, its training and the mapping of its tips back."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from perception_helpers import NO_AUG, DrawnRecording, PeakRefiner

from surgcalib.errors import ConfigError
from surgcalib.perception.refine import (
    RefineTrainConfig,
    TipRefiner,
    TipRefinerConfig,
    apply_affine,
    crop,
    invert_affine,
    refine_tips,
    sample_window,
    train_refiner,
    window_affine,
)

SMALL = TipRefinerConfig(crop_size=32, widths=(8, 8, 8, 12, 12), decoder_width=8)


def test_window_affine_centre_scale_and_inverse():
    A = window_affine(np.array([40.0, 30.0]), 2.0, 0.3, 64)
    np.testing.assert_allclose(apply_affine(A, np.array([40.0, 30.0])), [31.5, 31.5])
    d = apply_affine(A, np.array([41.0, 30.0])) - apply_affine(A, np.array([40.0, 30.0]))
    np.testing.assert_allclose(d, 2.0 * np.array([np.cos(0.3), np.sin(0.3)]))
    p = np.random.default_rng(0).uniform(0, 80, (5, 2))
    np.testing.assert_allclose(apply_affine(invert_affine(A), apply_affine(A, p)), p, atol=1e-9)


@pytest.mark.parametrize("scale, angle", [(1.0, 0.0), (2.0, 0.7), (0.8, -2.0)])
def test_crop_puts_a_frame_point_where_the_affine_says(scale, angle):
    """A bright dot drawn in the frame peaks in the window at A @ dot (bilinear sampling, pixel centres)."""
    img = np.zeros((60, 80, 3), np.uint8)
    yy, xx = np.mgrid[0:60, 0:80]
    dot = np.array([47.3, 21.6])
    img[...] = (255 * np.exp(-((xx - dot[0]) ** 2 + (yy - dot[1]) ** 2) / (2 * 2.0**2)))[..., None]
    A = window_affine(np.array([45.0, 25.0]), scale, angle, 32)
    win = crop(img, A, 32)[..., 0].astype(np.float64)
    w = np.clip(win - 0.5 * win.max(), 0, None)
    wy, wx = np.mgrid[0:32, 0:32]
    centroid = np.array([(w * wx).sum(), (w * wy).sum()]) / w.sum()
    np.testing.assert_allclose(centroid, apply_affine(A, dot), atol=0.25)


def test_refiner_shapes_gradients_and_config():
    net = TipRefiner(SMALL)
    heat, off = net(torch.rand(2, 3, 32, 32))
    assert heat.shape == (2, 1, 32, 32) and off.shape == (2, 1, 2, 32, 32)
    (heat.mean() + off.square().mean()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())
    assert TipRefinerConfig.from_dict(SMALL.to_dict()) == SMALL
    with pytest.raises(ConfigError, match="multiple of 16"):
        TipRefinerConfig(crop_size=40)
    with pytest.raises(ConfigError, match="unknown tip-refiner keys"):
        TipRefinerConfig.from_dict({"size": 3})


def test_refine_tips_maps_window_peaks_back_to_the_frame():
    net = PeakRefiner([(20, 9), (5, 27)], SMALL)
    img = np.zeros((70, 90, 3), np.uint8)
    tips = np.array([[[30.0, 20.0], [40.0, 24.0]], [[60.0, 50.0], [60.0, 50.0]]])  # two arms
    base = 1.5
    uv, conf = refine_tips(net, img, tips, base)
    for a in range(2):
        A = window_affine(tips[a].mean(0), base, 0.0, 32)
        expect = apply_affine(invert_affine(A), np.array([[20.0, 9.0], [5.0, 27.0]]))
        np.testing.assert_allclose(uv[a], expect, atol=1e-5)
    np.testing.assert_allclose(conf, [[torch.sigmoid(torch.tensor(3.0)), torch.sigmoid(torch.tensor(1.0))]] * 2,
                               atol=1e-6)


def test_sample_window_keeps_labels_on_the_image():
    rec = DrawnRecording(n_frames=1, size=(96, 80))
    img, kp = rec.images[0], rec.kp_left[0]
    cfg = RefineTrainConfig(refiner=SMALL, augment=NO_AUG, centre_sigma=0.0, rotate_deg=0.0, scale=1.0)
    win, p = sample_window(np.random.default_rng(0), img, kp[[3, 4]], cfg, base_scale=1.0)
    assert win.shape == (32, 32, 3)
    for q in p:
        x, y = np.round(q).astype(int)
        assert win[y, x].mean() > 100  # the drawn (light) PSM1 jaw is under each label
    assert sample_window(np.random.default_rng(0), img, np.full((2, 2), np.nan), cfg, 1.0) is None


def test_train_refiner_lowers_its_loss():
    rec = DrawnRecording(n_frames=6, size=(96, 80))
    imgs = np.stack(rec.images)
    tips = np.stack([rec.kp_left[:, [3, 4]], rec.kp_left[:, [10, 11]]], 1)
    cfg = RefineTrainConfig(refiner=SMALL, augment=NO_AUG, epochs=6, batch_size=4, lr=1e-2)
    net, hist = train_refiner(imgs, tips, cfg, base_scale=1.0, progress=False)
    assert RefineTrainConfig.from_dict(cfg.to_dict()) == cfg
    assert len(hist) == 6 and not net.training
    assert hist[-1]["heat"] < 0.7 * hist[0]["heat"]
    with pytest.raises(ConfigError, match="no labelled jaw tips"):
        train_refiner(imgs, np.full_like(tips, np.nan), cfg, 1.0, progress=False)


def test_train_refiner_resumes_exactly(tmp_path):
    rec = DrawnRecording(n_frames=4, size=(96, 80))
    imgs = np.stack(rec.images)
    tips = np.stack([rec.kp_left[:, [3, 4]], rec.kp_left[:, [10, 11]]], 1)
    cfg = RefineTrainConfig(refiner=SMALL, epochs=3, batch_size=3)  # default augmentation: its rng is resumed too
    full, h_full = train_refiner(imgs, tips, cfg, 1.0, seed=2, checkpoint=tmp_path / "a.ckpt", progress=False)
    _, h_part = train_refiner(imgs, tips, cfg, 1.0, seed=2, checkpoint=tmp_path / "b.ckpt", stop_after=1,
                              progress=False)
    assert len(h_part) == 1
    rest, h_rest = train_refiner(imgs, tips, cfg, 1.0, seed=2, checkpoint=tmp_path / "b.ckpt", resume=True,
                                 progress=False)
    assert [h["heat"] for h in h_rest] == [h["heat"] for h in h_full]
    for k, v in full.state_dict().items():
        torch.testing.assert_close(v, rest.state_dict()[k], rtol=0, atol=0)
    with pytest.raises(ConfigError, match="another config or data"):
        train_refiner(imgs, tips, RefineTrainConfig(refiner=SMALL, epochs=3, lr=1e-4), 1.0,
                      checkpoint=tmp_path / "b.ckpt", resume=True, progress=False)
