"""Augmentation moves labels with the pixels and stays in range."""

from __future__ import annotations

import numpy as np

from surgcalib.perception.augment import AugmentConfig, augment, random_affine, warp_sample


def test_keypoints_follow_the_pixels():
    rng = np.random.default_rng(0)
    cfg = AugmentConfig(scale=1.3, rotate_deg=20, translate=0.1)
    w, h = 96, 80
    for _ in range(5):
        img = np.zeros((h, w, 3), np.uint8)
        p = rng.uniform([30, 25], [66, 55])
        yy, xx = np.mgrid[0:h, 0:w]
        img[..., 0] = (255 * np.exp(-((xx - p[0]) ** 2 + (yy - p[1]) ** 2) / (2 * 2.0**2))).astype(np.uint8)
        A = random_affine(rng, (w, h), cfg)
        out, _, q = warp_sample(img, None, p[None].astype(np.float64), A)
        # centroid of the warped blob = where the label says it went (independent of the affine maths)
        wgt = out[..., 0].astype(np.float64)
        c = np.array([(wgt * xx).sum(), (wgt * yy).sum()]) / wgt.sum()
        np.testing.assert_allclose(q[0], c, atol=0.25)


def test_points_leaving_the_frame_become_nan_and_mask_is_nearest():
    img = np.zeros((40, 40, 3), np.uint8)
    mask = np.zeros((40, 40), np.uint8)
    mask[10:20, 10:20] = 2
    A = np.array([[1.0, 0, 25], [0, 1.0, 0]])  # shift right by 25 px
    _, m, q = warp_sample(img, mask, np.array([[5.0, 5.0], [30.0, 5.0]]), A)
    np.testing.assert_allclose(q[0], [30, 5])
    assert np.isnan(q[1]).all()
    assert set(np.unique(m).tolist()) == {0, 2} and m[15, 35] == 2 and m[15, 34] == 0 and m[15, 39] == 2


def test_full_augment_is_seeded_and_in_range():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    mask = (rng.random((64, 64)) > 0.7).astype(np.uint8)
    pts = np.array([[[10.0, 12.0], [np.nan, np.nan]]])
    cfg = AugmentConfig(specular_prob=1.0, blur_prob=1.0)
    a = augment(np.random.default_rng(5), img, mask, pts, cfg)
    b = augment(np.random.default_rng(5), img, mask, pts, cfg)
    assert a[0].dtype == np.uint8 and a[0].shape == img.shape
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert np.isnan(a[2][0, 1]).all()
