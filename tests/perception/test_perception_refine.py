"""The tip refiner: window geometry, the network, its training and the mapping of its tips back."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import torch
from perception_helpers import NO_AUG, DrawnRecording, PeakRefiner

from surgcalib.dataclass_io import from_dict, to_dict
from surgcalib.errors import ConfigError
from surgcalib.perception.layout import mask_values_to_classes
from surgcalib.perception.refine import refine_frame_tips, refine_tips, refiner_outputs, split_merged
from surgcalib.perception.refine_train import RefineTrainConfig, sample_window, train_refiner
from surgcalib.perception.tipnet import TipRefiner, TipRefinerConfig
from surgcalib.perception.window import (
    apply_affine,
    crop,
    frame_scale,
    frame_size,
    invert_affine,
    mask_window,
    window_affine,
)

SMALL = TipRefinerConfig(crop_size=32, zoom=2.0, widths=(8, 8, 8, 12, 12), decoder_width=8)


def _input_classes(rec: DrawnRecording) -> np.ndarray:
    """The recording's class masks at the main input size behind a zoom-2 refiner (half the frame)."""
    w, h = rec.size
    return np.stack([cv2.resize(mask_values_to_classes(m), (w // 2, h // 2), interpolation=cv2.INTER_NEAREST)
                     for m in rec.masks])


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


@pytest.mark.parametrize("zoom", [2.0, 1.5])
def test_mask_window_puts_an_input_point_where_the_frame_point_is(zoom):
    """A blob in the input-size mask lands in the window where A puts its frame-size position
    (frame px = zoom * input px + (zoom - 1) / 2 under the pixel-centre rule)."""
    yy, xx = np.mgrid[0:30, 0:40]
    c_in = np.array([23.4, 11.7])
    mask = np.exp(-((xx - c_in[0]) ** 2 + (yy - c_in[1]) ** 2) / (2 * 1.5**2))
    A = window_affine(np.array([45.0, 25.0]), 1.3, 0.4, 32)
    win = mask_window(mask, A, zoom, 32, blur=1.0).astype(np.float64)  # a symmetric blur keeps the centroid
    assert win.max() > 150  # the blurred blob: 1.5^2 / (1.5^2 + 1) = 0.69 of the peak
    w = np.clip(win - 0.5 * win.max(), 0, None)
    wy, wx = np.mgrid[0:32, 0:32]
    centroid = np.array([(w * wx).sum(), (w * wy).sum()]) / w.sum()
    np.testing.assert_allclose(centroid, apply_affine(A, zoom * c_in + (zoom - 1) / 2), atol=0.3)


def test_refiner_shapes_gradients_and_config():
    net = TipRefiner(SMALL)
    assert net.in_channels == 4 and TipRefiner(dataclasses.replace(SMALL, arm_mask=False)).in_channels == 3
    heat, off = net(torch.rand(2, 4, 32, 32))
    assert heat.shape == (2, 1, 32, 32) and off.shape == (2, 1, 2, 32, 32)
    (heat.mean() + off.square().mean()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())
    assert from_dict(TipRefinerConfig, to_dict(SMALL)) == SMALL
    with pytest.raises(ConfigError, match="multiple of 16"):
        TipRefinerConfig(crop_size=40)
    with pytest.raises(ConfigError, match="mask_blur"):
        TipRefinerConfig(mask_blur=-1.0)
    with pytest.raises(ConfigError, match=r"c.yaml: refiner: unknown field\(s\) \['refiner.size'\]"):
        from_dict(TipRefinerConfig, {"size": 3}, "c.yaml", "refiner.")
    for name in ("mask_drop", "far_share"):
        with pytest.raises(ConfigError, match=f"tip_refiner.{name}"):
            RefineTrainConfig(**{name: 1.5})


def test_refiner_outputs_with_mirror_are_mirror_equivariant():
    torch.manual_seed(0)
    net = TipRefiner(SMALL).eval()
    with torch.no_grad():
        net.offset_head.weight.normal_()  # non-zero offsets
        x = torch.rand(2, 4, 32, 32)
        np.testing.assert_array_equal(refiner_outputs(net, x)[0].numpy(), net(x)[0].numpy())
        heat, off = refiner_outputs(net, x, mirror=True)
        heat_m, off_m = refiner_outputs(net, x.flip(-1), mirror=True)
    np.testing.assert_allclose(heat_m.flip(-1).numpy(), heat.numpy(), atol=1e-5)
    np.testing.assert_allclose(-off_m[:, :, 0].flip(-1).numpy(), off[:, :, 0].numpy(), atol=1e-5)
    np.testing.assert_allclose(off_m[:, :, 1].flip(-1).numpy(), off[:, :, 1].numpy(), atol=1e-5)
    assert not np.allclose(heat.numpy(), net(x)[0].detach().numpy(), atol=1e-3)  # the untrained net is not symmetric


def test_refine_tips_maps_window_peaks_back_to_the_frame():
    net = PeakRefiner([(20, 9), (5, 27)], SMALL)
    img = np.zeros((70, 90, 3), np.uint8)
    tips = np.array([[[30.0, 20.0], [40.0, 24.0]], [[60.0, 50.0], [60.0, 50.0]]])  # two arms
    base = 1.5
    uv, conf, _ = refine_tips(net, img, tips, base, arm_masks=np.zeros((2, 35, 45)))
    for a in range(2):
        A = window_affine(tips[a].mean(0), base, 0.0, 32)
        expect = apply_affine(invert_affine(A), np.array([[20.0, 9.0], [5.0, 27.0]]))
        np.testing.assert_allclose(uv[a], expect, atol=1e-5)
    np.testing.assert_allclose(conf, [[torch.sigmoid(torch.tensor(3.0)), torch.sigmoid(torch.tensor(1.0))]] * 2,
                               atol=1e-6)


def test_refine_tips_takes_a_second_tip_near_the_main_networks_far_tip():
    """One strong refiner peak at the window centre: a weak local maximum near the main network's far tip
    becomes the second tip; without one, that tip itself; not for close or unconfident main tips."""
    img = np.zeros((70, 90, 3), np.uint8)
    masks = np.zeros((1, 35, 45))
    base = 1.0
    main = np.array([[[30.0, 20.0], [46.0, 20.0]]])  # window centre (15.5, 15.5) = frame (38, 20)
    A = window_affine(main[0].mean(0), base, 0.0, 32)
    strong = (8, 16)  # window px, near the first main tip (window x 7.5)
    weak = (22, 18)  # 2.5 px from the far main tip (window (23.5, 15.5)); p = sigmoid(-2) = 0.12
    back = lambda q: apply_affine(invert_affine(A), np.array([q], float))[0]  # noqa: E731
    conf = np.array([[0.8, 0.6]])
    uv, c, _ = refine_tips(PeakRefiner([strong, weak], SMALL, logits=(3.0, -2.0)), img, main, base, masks, conf)
    np.testing.assert_allclose(uv[0], [back(strong), back(weak)], atol=1e-6)
    np.testing.assert_allclose(c[0], [torch.sigmoid(torch.tensor(3.0)), 0.6], atol=1e-6)
    uv, c, _ = refine_tips(PeakRefiner([strong], SMALL, logits=(3.0,)), img, main, base, masks, conf)
    np.testing.assert_allclose(uv[0], [back(strong), main[0, 1]], atol=1e-6)
    for m, cf in ((np.array([[[36.0, 20.0], [40.0, 20.0]]]), conf), (main, np.array([[0.8, 0.2]])), (main, None)):
        uv, c, _ = refine_tips(PeakRefiner([strong, weak], SMALL, logits=(3.0, -2.0)), img, m, base, masks, cf)
        A2 = window_affine(m[0].mean(0), base, 0.0, 32)
        np.testing.assert_allclose(uv[0], [apply_affine(invert_affine(A2), np.array(strong, float))] * 2, atol=1e-6)
    with pytest.raises(ConfigError, match="arm_masks"):
        refine_tips(PeakRefiner([strong], SMALL), img, main, base)


def test_refine_frame_tips_at_a_zoom_below_two():
    """Zoom 1.5 behind a 40x32 input: the refiner's frame is 60x48, so a 120x96 frame is halved, and the
    peaks come back at the frame's size (pixel-centre rule both ways)."""
    cfg = dataclasses.replace(SMALL, zoom=1.5)
    assert frame_size(cfg, (40, 32)) == (60, 48) and frame_scale(cfg, 40, 60) == 1.0
    peaks = [(20, 9), (5, 27)]
    tips = np.array([[[50.0, 40.0], [70.0, 48.0]]])
    masks = np.zeros((1, 32, 40))
    uv, _, _ = refine_frame_tips(PeakRefiner(peaks, cfg), np.zeros((96, 120, 3), np.uint8), tips, (40, 32), masks)
    want, _, _ = refine_tips(PeakRefiner(peaks, cfg), np.zeros((48, 60, 3), np.uint8), (tips + 0.5) / 2 - 0.5, 1.0, masks)
    np.testing.assert_allclose(uv, (want + 0.5) * 2 - 0.5, atol=1e-5)


def _one_frame() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A drawn frame, its keypoints and PSM1's mask at the input size."""
    rec = DrawnRecording(n_frames=1, size=(96, 80))
    return rec.images[0], rec.kp_left[0], _input_classes(rec)[0] == 1


def test_sample_window_keeps_labels_on_the_image_and_the_arm_mask_under_them():
    img, kp, arm = _one_frame()
    sharp = dataclasses.replace(SMALL, mask_blur=0.0)
    cfg = RefineTrainConfig(refiner=sharp, augment=NO_AUG, centre_sigma=0.0, rotate_deg=0.0, scale=1.0,
                            far_share=0.0, mask_drop=0.0)
    win, p = sample_window(np.random.default_rng(0), img, kp[[3, 4]], cfg, base_scale=1.0, arm_mask=arm)
    assert win.shape == (32, 32, 4)
    A = window_affine(kp[[3, 4]].mean(0), 1.0, 0.0, 32)
    near = cv2.dilate(mask_window(arm, A, 2.0, 32), np.ones((5, 5), np.uint8))  # one input px of erosion/dilation
    assert win[..., 3].max() > 0 and not win[..., 3][near == 0].any()
    for q in p:
        x, y = np.round(q).astype(int)
        assert win[y, x, :3].mean() > 100  # the drawn (light) PSM1 jaw is under each label
    assert sample_window(np.random.default_rng(0), img, np.full((2, 2), np.nan), cfg, 1.0, arm) is None
    with pytest.raises(ConfigError, match="needs masks"):
        sample_window(np.random.default_rng(0), img, kp[[3, 4]], cfg, 1.0)
    blurred = dataclasses.replace(cfg, refiner=SMALL)
    assert (sample_window(np.random.default_rng(0), img, kp[[3, 4]], blurred, 1.0, arm)[0][..., 3] > 0).sum() > \
        (win[..., 3] > 0).sum()
    rgb = dataclasses.replace(cfg, refiner=dataclasses.replace(SMALL, arm_mask=False))
    assert sample_window(np.random.default_rng(0), img, kp[[3, 4]], rgb, 1.0)[0].shape == (32, 32, 3)


def test_sample_window_moves_a_far_window_within_its_radius():
    img, kp, arm = _one_frame()
    cfg = RefineTrainConfig(refiner=SMALL, augment=NO_AUG, centre_sigma=0.0, rotate_deg=0.0, scale=1.0,
                            far_share=1.0, far_radius=3.0)
    centred = apply_affine(window_affine(kp[[3, 4]].mean(0), 1.0, 0.0, 32), kp[[3, 4]])
    shifts = []
    for seed in range(20):
        _, p = sample_window(np.random.default_rng(seed), img, kp[[3, 4]], cfg, 1.0, arm)
        d = p - centred
        np.testing.assert_allclose(d[0], d[1], atol=1e-4)  # one translation of the whole window
        shifts.append(np.linalg.norm(d[0]))
    assert 0 < min(shifts) and max(shifts) <= 3.0 * SMALL.zoom + 1e-4 and max(shifts) > 0.5 * 3.0 * SMALL.zoom


def test_sample_window_can_erase_the_arm_mask_about_the_tips():
    img, kp, arm = _one_frame()
    sharp = dataclasses.replace(SMALL, mask_blur=0.0)
    cfg = RefineTrainConfig(refiner=sharp, augment=NO_AUG, centre_sigma=0.0, rotate_deg=0.0, scale=1.0,
                            far_share=0.0, mask_drop=0.0)
    kept, p = sample_window(np.random.default_rng(0), img, kp[[3, 4]], cfg, 1.0, arm)
    dropped, q = sample_window(np.random.default_rng(0), img, kp[[3, 4]],
                               dataclasses.replace(cfg, mask_drop=1.0, mask_drop_radius=40.0), 1.0, arm)
    np.testing.assert_allclose(q, p)
    np.testing.assert_array_equal(dropped[..., :3], kept[..., :3])
    assert kept[..., 3].any() and not dropped[..., 3].any()  # radius >= 10 input px: no arm left in the window
    for seed in range(10):
        small = sample_window(np.random.default_rng(seed), img, kp[[3, 4]],
                              dataclasses.replace(cfg, mask_drop=1.0, mask_drop_radius=4.0), 1.0, arm)[0][..., 3]
        x, y = np.round(p.mean(0)).astype(int)
        assert not small[y, x] and small.any()  # erased at the tips' midpoint, not everywhere


def test_train_refiner_lowers_its_loss():
    rec = DrawnRecording(n_frames=6, size=(96, 80))
    imgs = np.stack(rec.images)
    tips = np.stack([rec.kp_left[:, [3, 4]], rec.kp_left[:, [10, 11]]], 1)
    masks = _input_classes(rec)
    cfg = RefineTrainConfig(refiner=SMALL, augment=NO_AUG, epochs=12, batch_size=4, lr=1e-2)
    net, hist = train_refiner(imgs, tips, cfg, base_scale=1.0, progress=False, masks=masks)
    assert from_dict(RefineTrainConfig, to_dict(cfg)) == cfg
    assert len(hist) == 12 and not net.training
    assert hist[-1]["heat"] < 0.7 * hist[0]["heat"]
    with pytest.raises(ConfigError, match="no labelled jaw tips"):
        train_refiner(imgs, np.full_like(tips, np.nan), cfg, 1.0, progress=False, masks=masks)
    with pytest.raises(ConfigError, match="no labelled jaw tips on frames with masks"):
        train_refiner(imgs, tips, cfg, 1.0, progress=False, masks=masks, has_mask=np.zeros(len(imgs), bool))
    with pytest.raises(ConfigError, match="arm-mask input"):
        train_refiner(imgs, tips, cfg, 1.0, progress=False)


def test_train_refiner_resumes_exactly(tmp_path):
    rec = DrawnRecording(n_frames=4, size=(96, 80))
    imgs = np.stack(rec.images)
    tips = np.stack([rec.kp_left[:, [3, 4]], rec.kp_left[:, [10, 11]]], 1)
    m = _input_classes(rec)
    cfg = RefineTrainConfig(refiner=SMALL, epochs=3, batch_size=3)  # default augmentation: its rng is resumed too
    full, h_full = train_refiner(imgs, tips, cfg, 1.0, seed=2, checkpoint=tmp_path / "a.ckpt", progress=False,
                                 masks=m)
    _, h_part = train_refiner(imgs, tips, cfg, 1.0, seed=2, checkpoint=tmp_path / "b.ckpt", stop_after=1,
                              progress=False, masks=m)
    assert len(h_part) == 1
    serial = dataclasses.replace(cfg, parallel=False)  # where it trains does not decide the result
    rest, h_rest = train_refiner(imgs, tips, serial, 1.0, seed=2, checkpoint=tmp_path / "b.ckpt", resume=True,
                                 progress=False, masks=m)
    assert [h["heat"] for h in h_rest] == [h["heat"] for h in h_full]
    for k, v in full.state_dict().items():
        torch.testing.assert_close(v, rest.state_dict()[k], rtol=0, atol=0)
    with pytest.raises(ConfigError, match="another config or data"):
        train_refiner(imgs, tips, dataclasses.replace(cfg, lr=1e-4), 1.0,
                      checkpoint=tmp_path / "b.ckpt", resume=True, progress=False, masks=m)
    ck = torch.load(tmp_path / "b.ckpt", weights_only=False)
    del ck["config"]["far_radius"]  # as from before the option existed: it resumes with the option's default
    torch.save(ck, tmp_path / "b.ckpt")
    train_refiner(imgs, tips, cfg, 1.0, seed=2, checkpoint=tmp_path / "b.ckpt", resume=True, progress=False, masks=m)
    with pytest.raises(ConfigError, match="another config or data"):
        train_refiner(imgs, tips, dataclasses.replace(cfg, far_radius=12.0), 1.0, seed=2,
                      checkpoint=tmp_path / "b.ckpt", resume=True, progress=False, masks=m)


def test_train_refiner_resumes_a_checkpoint_saved_with_the_removed_options_off(tmp_path):
    """A tip-refiner checkpoint from while ``mirror``, ``hard_share``, ``mask_swap``, ``orient`` and
    ``other_mask`` existed resumes where they were off; one with an option on is rejected, naming the
    file and the field and what to do."""
    rec = DrawnRecording(n_frames=4, size=(96, 80))
    imgs = np.stack(rec.images)
    tips = np.stack([rec.kp_left[:, [3, 4]], rec.kp_left[:, [10, 11]]], 1)
    m = _input_classes(rec)
    cfg = RefineTrainConfig(refiner=SMALL, augment=NO_AUG, epochs=2, batch_size=3)
    full, h_full = train_refiner(imgs, tips, cfg, 1.0, seed=1, progress=False, masks=m)
    train_refiner(imgs, tips, cfg, 1.0, seed=1, checkpoint=tmp_path / "a.ckpt", stop_after=1, progress=False, masks=m)
    ck = torch.load(tmp_path / "a.ckpt", weights_only=False)
    ck["config"].update(mirror=0.0, hard_share=0.0, mask_swap=0.5)
    ck["config"]["refiner"].update(orient=False, other_mask=False)
    torch.save(ck, tmp_path / "a.ckpt")
    rest, h_rest = train_refiner(imgs, tips, cfg, 1.0, seed=1, checkpoint=tmp_path / "a.ckpt", resume=True,
                                 progress=False, masks=m)
    assert [h["heat"] for h in h_rest] == [h["heat"] for h in h_full]
    for k, v in full.state_dict().items():
        torch.testing.assert_close(v, rest.state_dict()[k], rtol=0, atol=0)
    ck["config"]["hard_share"] = 0.5
    torch.save(ck, tmp_path / "b.ckpt")
    with pytest.raises(ConfigError, match=r"b.ckpt: hard_share is 0.5, an option that was removed .*delete the "
                                          "tip-refiner checkpoint"):
        train_refiner(imgs, tips, cfg, 1.0, seed=1, checkpoint=tmp_path / "b.ckpt", resume=True, progress=False,
                      masks=m)


@pytest.mark.parametrize("d, angle", [(0.0, 0.0), (3.0, 0.3), (5.0, 1.2), (6.0, -0.7), (8.0, 2.0)])
def test_split_merged_finds_two_tips_in_one_blob_from_its_elongation(d, angle):
    """Two blobs of std 3 px (the refiner's targets) closer than about two and a half stds show one
    peak; its second moments give them back along the right axis, a little too close together (only
    the pixels above half the peak count), centred on the peak. A round blob (closed jaws) keeps both
    tips within half a pixel of its peak."""
    ys, xs = np.mgrid[0:40, 0:40].astype(np.float64)
    e = np.array([np.cos(angle), np.sin(angle)])
    true = np.array([20.3, 19.6]) + np.outer([-0.5, 0.5], d * e)
    prob = sum(0.8 * np.exp(-((xs - x) ** 2 + (ys - y) ** 2) / (2 * 3.0 ** 2)) for x, y in true)
    got = split_merged(prob, true.mean(0))
    np.testing.assert_allclose(got.mean(0), true.mean(0), atol=1e-12)
    sep = got[1] - got[0]
    if d == 0:
        assert np.linalg.norm(sep) < 1.0
    else:
        assert 0.65 * d <= np.linalg.norm(sep) <= 1.05 * d
        assert abs(np.dot(sep, e)) / np.linalg.norm(sep) > 0.999  # along the two blobs' axis
    assert (split_merged(np.zeros((40, 40)), [3.0, 4.0]) == [[3.0, 4.0], [3.0, 4.0]]).all()
