"""The robustness rules of the hand-eye step: relative IoU selection and the held-out choice of estimate."""

from __future__ import annotations

import numpy as np
import torch

from surgcalib.calib.select import (
    Candidate,
    choose,
    cross_validated_errors,
    fold_ids,
    held_out_predictor,
    keypoint_error,
)
from surgcalib.calib.stages import relative_iou_frames
from surgcalib.geometry.camera import project_rigid_np
from surgcalib.geometry.se3 import so3_exp


def test_relative_iou_keeps_a_systematically_lower_recording():
    """A slimmer instrument lowers every frame's IoU: none is excluded for it, only the real outliers."""
    rng = np.random.default_rng(0)
    iou = np.clip(0.66 + rng.normal(0, 0.015, 60), 0, 1)
    iou[[5, 40]] = [0.25, 0.31]
    iou[7] = np.nan  # a frame that was not rendered
    keep = relative_iou_frames(iou, 3.0)
    assert keep.sum() == 57 and not keep[[5, 7, 40]].any()
    assert (iou >= 0.7).sum() < 15  # an absolute 0.7 gate would have kept almost nothing


def test_keypoint_error_is_order_free_for_the_tips():
    proj = np.zeros((2, 7, 2))
    proj[:, 3], proj[:, 4] = [10.0, 0.0], [0.0, 10.0]
    kp = np.full((2, 7, 2), np.nan)
    kp[0, 2], kp[0, 3], kp[0, 4] = [0.0, 0.0], [0.0, 10.0], [10.0, 0.0]  # tips swapped
    kp[1, 4] = [1.0, 10.0]  # one tip only, labelled as the other
    err = keypoint_error(proj, kp)
    np.testing.assert_allclose(err, [0.0, 1.0])


def _scene(n=80, seed=0):
    """A reported trajectory, the true T_cam_base, labels of the pivot and tips, and the predictor."""
    rng = np.random.default_rng(seed)
    K = np.array([[800.0, 0, 320], [0, 800, 256], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = so3_exp(torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)).numpy()
    T[:3, 3] = [0.01, -0.02, 0.12]
    p_base = rng.uniform(-0.03, 0.03, (n, 3))
    P = p_base[:, None] + rng.normal(0, 0.005, (n, 7, 3))  # keypoints about each pivot, reported frame
    kp = project_rigid_np(T, P, K) + rng.normal(0, 0.7, (n, 7, 2))
    kp[:, [0, 1, 5, 6]] = np.nan

    def predict(T_):
        return keypoint_error(project_rigid_np(T_, P, K), kp)

    return T, p_base, predict


def test_held_out_choice_returns_the_better_estimate_and_says_why():
    T, p_base, predict = _scene()
    n = len(p_base)
    rng = np.random.default_rng(1)
    good = p_base @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.0005, (n, 3))
    R_bad = so3_exp(torch.tensor([0.0, 0.0, 0.15], dtype=torch.float64)).numpy()  # 8.6 deg off
    bad = (good - good.mean(0)) @ R_bad.T + good.mean(0)
    folds = fold_ids(n, 5)
    ok = np.ones(n, bool)
    errors = {c.name: cross_validated_errors(c, p_base, predict, folds, 3.0)
              for c in (Candidate("surgcalib", bad, ok), Candidate("pnp-kabsch", good, ok))}
    best, info = choose(errors, "surgcalib", folds)
    assert best == "pnp-kabsch" and info["returned"] == "pnp-kabsch" and "better" in info["reason"]
    assert info["scores"]["pnp-kabsch"]["mean_px"] < info["scores"]["surgcalib"]["mean_px"]


def test_held_out_choice_keeps_the_method_within_the_noise():
    T, p_base, predict = _scene(seed=2)
    n = len(p_base)
    rng = np.random.default_rng(3)
    truth = p_base @ T[:3, :3].T + T[:3, 3]
    a = truth + rng.normal(0, 0.0005, (n, 3))
    b = truth + rng.normal(0, 0.0005, (n, 3))
    folds = fold_ids(n, 5)
    ok = np.ones(n, bool)
    errors = {c.name: cross_validated_errors(c, p_base, predict, folds, 3.0)
              for c in (Candidate("surgcalib", a, ok), Candidate("init", b, ok))}
    assert choose(errors, "surgcalib", folds)[0] == "surgcalib"


def test_held_out_choice_takes_its_standard_error_over_blocks_not_frames():
    """A baseline better on some stretches of the video and worse on others is not better: per frame the
    difference looks certain (60 frames, 0.05 px of noise), over the five blocks it does not."""
    rng = np.random.default_rng(4)
    folds = fold_ids(60, 5)
    own = 5.0 + rng.normal(0, 0.05, 60)
    per_block = np.array([1.0, 0.9, -0.5, 1.2, -0.3])  # the baseline's gain on each stretch
    base = own - per_block[folds] + rng.normal(0, 0.05, 60)
    d = own - base
    assert d.mean() > 2.0 * d.std(ddof=1) / np.sqrt(60)  # the frames-as-draws test would switch
    best, info = choose({"surgcalib": own, "pnp-kabsch": base}, "surgcalib", folds)
    assert best == "surgcalib" and "5 blocks" in info["reason"]
    g = info["scores"]["pnp-kabsch"]
    assert g["blocks"] == 5 and abs(g["gain_vs_preferred_px"] - per_block.mean()) < 0.05
    assert abs(g["needed_se"] - 2.87) < 0.01  # t(4) at 97.7 %
    # the same gain on every stretch is
    steady = own - 0.46 + rng.normal(0, 0.05, 60)
    assert choose({"surgcalib": own, "pnp-kabsch": steady}, "surgcalib", folds)[0] == "pnp-kabsch"


def test_held_out_score_sees_depth_through_the_right_view():
    """A short clip (points within +-1 mm, 0.1 m away): a transform 8 mm too deep along the viewing ray moves
    the left image by a fraction of a pixel but the right image by the disparity's change: the held-out
    score with the right view's keypoints sees several times the difference, and the choice rejects it."""
    rng = np.random.default_rng(5)
    n = 60
    K = np.array([[500.0, 0, 320], [0, 500.0, 256], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.004, -0.002, 0.1]
    P = rng.uniform(-0.001, 0.001, (n, 7, 3))
    T_rl = np.eye(4)
    T_rl[0, 3] = -0.005  # a 5 mm baseline
    kp = project_rigid_np(T, P, K) + rng.normal(0, 0.2, (n, 7, 2))
    kp_r = project_rigid_np(T_rl @ T, P, K) + rng.normal(0, 0.2, (n, 7, 2))
    deep = T.copy()
    deep[:3, 3] *= 1.08
    folds = fold_ids(n, 5)
    left = held_out_predictor(P, kp, K)
    both = held_out_predictor(P, kp, K, right=(kp_r, T_rl, K))
    seen_left, seen_both = np.nanmean(left(deep) - left(T)), np.nanmean(both(deep) - both(T))
    assert seen_left < 0.3 and seen_both > 4 * seen_left
    best, info = choose({"surgcalib": both(deep), "pnp-kabsch": both(T)}, "surgcalib", folds)
    assert best == "pnp-kabsch", info["reason"]


def test_folds_are_contiguous_blocks():
    f = fold_ids(10, 3)
    assert f.tolist() == [0, 0, 0, 0, 1, 1, 1, 2, 2, 2]
    assert set(fold_ids(3, 5)) <= {0, 1, 2, 3, 4} and len(fold_ids(3, 5)) == 3
