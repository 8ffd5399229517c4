"""PCK, per-id errors (order-free tips, nulls are misses) and mask IoU."""

from __future__ import annotations

import numpy as np
import pytest

from surgcalib.perception.metrics import MaskIoU, keypoint_errors, keypoint_report, match_tips


def test_tips_are_matched_order_free_and_nulls_are_misses():
    gt = np.full((2, 14, 2), np.nan)
    gt[:, 3] = [10, 10]
    gt[:, 4] = [30, 10]
    gt[:, 0] = [0, 0]
    pred = gt.copy()
    pred[0, 3], pred[0, 4] = [31, 10], [10, 12]  # swapped tips, errors 1 and 2
    pred[1, 0] = np.nan  # detector said null
    pred[1, 5] = [3, 3]  # a detection without a label is ignored
    err = keypoint_errors(pred, gt)
    np.testing.assert_allclose(err[0, [3, 4]], [2.0, 1.0])
    assert np.isinf(err[1, 0]) and np.isnan(err[1, 5])
    rep = keypoint_report(pred, gt, [1, 4, 5], thresholds=(1.5, 5.0))
    assert rep.detected[1] == 0.5 and rep.pck[1] == {1.5: 0.5, 5.0: 0.5}
    assert rep.pck[4][1.5] == 0.5 and rep.pck[4][5.0] == 1.0
    assert rep.mean_px[5] == 0.5 and rep.n_labelled[4] == 2


def test_mask_iou_pools_frames():
    iou = MaskIoU()
    g = np.zeros((4, 4), np.uint8)
    g[:2] = 1
    g[2:] = 3
    p = g.copy()
    p[0, :2] = 0  # 2 of 8 PSM1 pixels missed
    iou.add(p, g)
    iou.add(g, g)
    r = iou.iou()
    assert r[1] == 14 / 16 and r[3] == 1.0


def test_match_tips_swaps_only_a_pair_that_fits_better_swapped():
    gt = np.full((2, 14, 2), np.nan)
    gt[:, 3], gt[:, 4] = [10.0, 0.0], [20.0, 0.0]
    pred = gt.copy()
    pred[0, 3], pred[0, 4] = [20.5, 0.0], [9.5, 0.0]  # frame 0: the detector's order is the other one
    pred[1, 3], pred[1, 4] = [11.0, 0.0], [19.0, 0.0]
    out = match_tips(pred, gt)
    np.testing.assert_array_equal(out[0, [3, 4]], [[9.5, 0.0], [20.5, 0.0]])
    np.testing.assert_array_equal(out[1, [3, 4]], pred[1, [3, 4]])
    assert np.isnan(out[:, 10:12]).all() and out is not pred


def test_match_tips_with_one_tip_unlabelled_or_undetected():
    """An arm with one labelled tip gets its nearer detection; a lone detection goes to the nearer label."""
    gt = np.full((3, 14, 2), np.nan)
    gt[:, 3], gt[:, 4] = [10.0, 0.0], [40.0, 0.0]
    gt[0, 4] = np.nan  # frame 0: only id 4 labelled
    pred = np.full((3, 14, 2), np.nan)
    pred[0, 3], pred[0, 4] = [39.0, 0.0], [11.0, 0.0]  # the nearer detection is in the other slot
    pred[1, 3] = [41.0, 0.0]  # frame 1: one detection, nearer to id 5's label
    pred[2, 3], pred[2, 4] = [11.0, 0.0], [39.0, 0.0]  # frame 2: already in order
    e = keypoint_errors(pred, gt)
    np.testing.assert_allclose(e[0, 3], 1.0)
    assert np.isnan(e[0, 4])
    assert e[1, 3] == np.inf and e[1, 4] == pytest.approx(1.0)
    np.testing.assert_allclose(e[2, [3, 4]], [1.0, 1.0])
