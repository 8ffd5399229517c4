"""Targets, losses and decoding agree with each other and with the keypoints they came from."""

from __future__ import annotations

import numpy as np
import torch

from surgcalib.perception.decode import decode_keypoints, decode_masks
from surgcalib.perception.layout import (DETECTED_IDS, N_CHANNELS, channel_peaks, classes_to_mask_values,
                                         TIP_CHANNELS, grid_to_image, image_to_grid, mask_values_to_classes,
                                         rescale_points)
from surgcalib.perception.losses import build_targets, focal_loss, mask_loss, tip_pixel_weights


def _peaks(rng, n=2, size=(64, 48)):
    kp = np.full((n, 14, 2), np.nan, np.float32)
    for i in DETECTED_IDS:
        kp[:, i - 1] = rng.uniform([4, 4], [size[0] - 5, size[1] - 5], (n, 2))
    return torch.from_numpy(channel_peaks(kp)), kp


def test_grid_mapping_is_pixel_centred():
    # a stride-2 cell 0 covers input pixels 0 and 1: its centre is 0.5
    assert grid_to_image(np.array(0.0), 2) == 0.5
    np.testing.assert_allclose(image_to_grid(grid_to_image(np.array([3.25]), 4), 4), [3.25])
    # resizing 1400 -> 640 maps the image edges onto each other (pixel-centre rule)
    uv = rescale_points(np.array([[-0.5, -0.5], [1399.5, 985.5]]), (1400, 986), (640, 512))
    np.testing.assert_allclose(uv, [[-0.5, -0.5], [639.5, 511.5]])


def test_targets_decode_back_to_the_keypoints():
    rng = np.random.default_rng(0)
    peaks, kp = _peaks(rng)
    t = build_targets(peaks, (32, 24), stride=2, sigma=1.5)
    assert t.heat.shape == (2, N_CHANNELS, 24, 32) and float(t.heat.max()) == 1.0
    # one positive cell per keypoint (tips: two), where the heat is exactly 1
    assert int(t.pos.sum()) == 2 * len(DETECTED_IDS)
    assert bool((t.heat[t.pos] == 1).all())
    # logits from the targets + the offset targets decode to the original points
    logits = torch.logit(t.heat.clamp(1e-4, 1 - 1e-4))
    dec = decode_keypoints(logits, t.offset, stride=2)
    got = dec.uv.numpy()
    want = kp[:, np.asarray(DETECTED_IDS) - 1]
    for b in range(2):
        for k, i in enumerate(DETECTED_IDS):
            if i in (4, 5, 11, 12):  # tips come back in either order
                pair = [DETECTED_IDS.index(j) for j in ((4, 5) if i < 8 else (11, 12))]
                d = min(np.linalg.norm(got[b, k] - want[b, j]) for j in pair)
            else:
                d = np.linalg.norm(got[b, k] - want[b, k])
            assert d < 1e-3, (b, i, d)
    assert bool((dec.confidence > 0.99).all())


def test_tip_targets_do_not_depend_on_label_order():
    rng = np.random.default_rng(1)
    peaks, _ = _peaks(rng)
    swapped = peaks.clone()
    swapped[:, [3, 7]] = peaks[:, [3, 7]].flip(2)
    a = build_targets(peaks, (32, 24), 2, 1.5)
    b = build_targets(swapped, (32, 24), 2, 1.5)
    for ta, tb in zip(a, b):
        torch.testing.assert_close(ta, tb)


def test_focal_loss_prefers_the_right_heatmap():
    rng = np.random.default_rng(2)
    peaks, _ = _peaks(rng)
    t = build_targets(peaks, (32, 24), 2, 1.5)
    good = torch.logit(t.heat.clamp(0.01, 0.99))
    bad = good.roll(5, dims=-1)
    assert float(focal_loss(good, t.heat, t.pos)) < 0.2 * float(focal_loss(bad, t.heat, t.pos))


def test_missing_and_out_of_grid_points_make_no_target():
    peaks = torch.full((1, N_CHANNELS, 2, 2), float("nan"))
    peaks[0, 0, 0] = torch.tensor([200.0, 10.0])  # outside a 64-px-wide input
    t = build_targets(peaks, (32, 24), 2, 1.5)
    assert float(t.heat.abs().sum()) == 0 and not bool(t.pos.any()) and float(t.offset_weight.sum()) == 0


def test_closed_jaw_single_peak_gives_both_tips():
    heat = torch.full((1, N_CHANNELS, 16, 16), -8.0)
    heat[0, :, 5, 7] = 6.0  # one peak per channel
    off = torch.zeros(1, N_CHANNELS, 2, 16, 16)
    dec = decode_keypoints(heat, off, stride=4)
    t4, t5 = DETECTED_IDS.index(4), DETECTED_IDS.index(5)
    torch.testing.assert_close(dec.uv[0, t4], dec.uv[0, t5])
    torch.testing.assert_close(dec.uv[0, t4], torch.tensor([4 * 7.5 - 0.5, 4 * 5.5 - 0.5]))


def test_mask_values_and_losses():
    m = np.array([[0, 1, 3, 7]], np.uint8)
    cl = mask_values_to_classes(m)
    assert cl.tolist() == [[0, 1, 2, 0]]
    assert classes_to_mask_values(cl).tolist() == [[0, 1, 3, 0]]
    classes = torch.randint(0, 3, (2, 8, 8))
    perfect = torch.nn.functional.one_hot(classes, 3).permute(0, 3, 1, 2).float() * 20
    ce, dice = mask_loss(perfect, classes, torch.tensor([True, True]))
    assert float(ce) < 1e-6 and float(dice) < 1e-3
    ce0, dice0 = mask_loss(perfect, classes, torch.tensor([False, False]))
    assert float(ce0) == 0 and float(dice0) == 0
    assert decode_masks(perfect, (16, 16)).shape == (2, 16, 16)


def test_tip_pixel_weights_and_the_weighted_cross_entropy():
    peaks = torch.full((2, N_CHANNELS, 2, 2), float("nan"))
    peaks[0, TIP_CHANNELS[0], 0] = torch.tensor([3.0, 2.0])
    peaks[0, TIP_CHANNELS[1], 1] = torch.tensor([9.4, 6.0])
    peaks[1, 0, 0] = torch.tensor([5.0, 5.0])  # not a tip: no weight
    w = tip_pixel_weights(peaks, (12, 8), radius=1.5, weight=4.0)
    ref = np.ones((2, 8, 12))
    for y in range(8):
        for x in range(12):
            if min(np.hypot(x - 3.0, y - 2.0), np.hypot(x - 9.4, y - 6.0)) <= 1.5:
                ref[0, y, x] = 4.0
    np.testing.assert_allclose(w.numpy(), ref)
    logits, classes = torch.randn(2, 3, 8, 12), torch.randint(0, 3, (2, 8, 12))
    has = torch.tensor([True, False])
    ce, dice = mask_loss(logits, classes, has, w)
    per_pixel = torch.nn.functional.cross_entropy(logits[:1], classes[:1], reduction="none")
    torch.testing.assert_close(ce, (per_pixel * w[:1]).mean())
    torch.testing.assert_close(dice, mask_loss(logits, classes, has)[1])  # Dice is unweighted
    torch.testing.assert_close(mask_loss(logits, classes, has, torch.ones_like(w))[0], mask_loss(logits, classes, has)[0])

def _reference_targets(peaks: np.ndarray, grid, stride, sigma):
    """Cell-by-cell loops: what build_targets must compute (including the nearer-tip offset rule)."""
    wg, hg = grid
    b_, c_ = peaks.shape[:2]
    heat = np.zeros((b_, c_, hg, wg))
    pos = np.zeros((b_, c_, hg, wg), bool)
    off = np.zeros((b_, c_, 2, hg, wg))
    wgt = np.zeros((b_, c_, hg, wg))
    g = (peaks + 0.5) / stride - 0.5
    for b in range(b_):
        for c in range(c_):
            pts = [q for q in g[b, c] if np.isfinite(q).all() and -0.5 < q[0] < wg - 0.5 and -0.5 < q[1] < hg - 0.5]
            for y in range(hg):
                for x in range(wg):
                    best = np.inf
                    for q in pts:
                        r = np.round(q)
                        heat[b, c, y, x] = max(heat[b, c, y, x], np.exp(-((x - r[0]) ** 2 + (y - r[1]) ** 2) / (2 * sigma**2)))
                        pos[b, c, y, x] |= (x, y) == (r[0], r[1])
                        d2 = (q[0] - x) ** 2 + (q[1] - y) ** 2
                        if abs(x - r[0]) <= 1 and abs(y - r[1]) <= 1 and d2 < best:
                            best = d2
                            off[b, c, :, y, x] = q[0] - x, q[1] - y
                            wgt[b, c, y, x] = 1
    return heat, pos, off, wgt


def test_targets_match_a_cell_by_cell_reference():
    rng = np.random.default_rng(5)
    pk = rng.uniform(-6, 40, (3, N_CHANNELS, 2, 2)).astype(np.float32)  # some outside the 32x24 input
    pk[rng.random((3, N_CHANNELS, 2)) < 0.25] = np.nan
    pk[:, 3, 1] = pk[:, 3, 0] + rng.uniform(-2.5, 2.5, (3, 2))  # nearly closed jaws: overlapping windows
    t = build_targets(torch.from_numpy(pk), (16, 12), 2, 1.5)
    heat, pos, off, wgt = _reference_targets(pk.astype(np.float64), (16, 12), 2, 1.5)
    np.testing.assert_allclose(t.heat.numpy(), heat, atol=1e-5)
    np.testing.assert_array_equal(t.pos.numpy(), pos)
    np.testing.assert_allclose(t.offset.numpy(), off, atol=1e-5)
    np.testing.assert_array_equal(t.offset_weight.numpy(), wgt)


def test_per_sample_focal_loss_adds_up_to_the_batch_loss():
    torch.manual_seed(0)
    pts = torch.tensor([[[[5.0, 6.0], [20.0, 9.0]]], [[[11.0, 3.0], [float("nan")] * 2]]])  # 2 peaks, 1 peak
    t = build_targets(pts, (24, 16), 1, 2.0)
    logits = torch.randn(2, 1, 16, 24)
    each = focal_loss(logits, t.heat, t.pos, per_sample=True)
    n = t.pos.flatten(1).sum(1).float()
    torch.testing.assert_close((each * n).sum() / n.sum(), focal_loss(logits, t.heat, t.pos))
