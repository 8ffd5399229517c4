"""The right view's depth scale in the kinematic initialisation: the scale itself, the poses it moves, and
an instrument smaller than the model, whose left-only initialisation is too far away, with its jaw seen or
hidden (then the dots measure it, whatever ids they carry)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from surgcalib.calib.config import InitConfig
from surgcalib.calib.kinematic_init import jaw_pivots, kinematic_init
from surgcalib.calib.pnp import PnPInit
from surgcalib.calib.stereo_init import (
    MIN_POINTS,
    DepthScale,
    RightLabels,
    compared_points,
    depth_scale,
    scale_depth,
    shift_reference,
    triangulated_dot,
)
from surgcalib.data.stereo import StereoCamera
from surgcalib.errors import ShapeError
from surgcalib.geometry.se3 import so3_exp

BASELINE_M = 0.005


def _camera(K: np.ndarray) -> StereoCamera:
    return StereoCamera(K.copy(), np.zeros(5), K.copy(), np.zeros(5), np.eye(3), np.array([-BASELINE_M, 0.0, 0.0]),
                        (640, 512))


def _project(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X[..., :2] / X[..., 2:3] * K[[0, 1], [0, 1]] + K[:2, 2]


def test_depth_scale_is_the_median_ratio_along_the_rays_and_needs_enough_points():
    rng = np.random.default_rng(0)
    posed = rng.normal(0, 0.01, (40, 2, 3)) + [0.0, 0.0, 0.12]
    tri = posed * 1.08
    tri[:5] *= 3.0  # wrong triangulations (a tip paired with the other one) do not move the median
    got = depth_scale(posed, tri)
    assert got.applied and got.n_points == 80
    assert got.scale == pytest.approx(1.08, abs=1e-9)
    few = np.full_like(tri, np.nan)
    few[: MIN_POINTS // 2 - 1] = tri[: MIN_POINTS // 2 - 1]
    assert not depth_scale(posed, few).applied and depth_scale(posed, few).scale == 1.0
    assert depth_scale(posed, few).reason.startswith(f"not applied: {2 * (MIN_POINTS // 2 - 1)} points (the jaw "
                                                     f"pivot, the tips' midpoint) labelled in both views")
    # a right view whose labels miss the pivot and the tips (a hidden jaw) is not "no right keypoints"
    none = depth_scale(posed, np.full_like(tri, np.nan))
    assert none.compared and "not applied: 0 points" in none.reason and "left view's alone" in none.reason
    assert DepthScale().reason.startswith("not measured")
    with pytest.raises(ShapeError, match="differ"):
        depth_scale(posed, tri[:, :1])


def test_scale_depth_and_shift_reference_move_along_the_rays():
    rng = np.random.default_rng(1)
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, :3, :3] = so3_exp(torch.tensor(rng.normal(0, 1, (3, 3)))).numpy()
    T[:, :3, 3] = rng.normal(0, 0.01, (3, 3)) + [0.0, 0.0, 0.12]
    init = PnPInit(T, np.zeros(3), np.zeros(3), np.zeros(3), np.ones(3, bool), np.zeros(3), np.full(3, 5),
                   np.full(3, 5), np.zeros(3, bool), np.tile(np.arange(7), (3, 1)), {})
    out = scale_depth(init, 0.9)
    assert np.allclose(out.T_cam_shaft[:, :3, 3], 0.9 * T[:, :3, 3]) and np.array_equal(out.T_cam_shaft[:, :3, :3],
                                                                                        T[:, :3, :3])
    centre = np.array([0.01, -0.02, 0.13])
    T_ref = np.eye(4)
    T_ref[:3, 3] = [0.2, 0.1, -0.3]
    x = np.linalg.solve(T_ref, np.append(centre, 1.0))  # the reported-frame point mapped to ``centre``
    assert np.allclose((shift_reference(T_ref, centre, 1.1) @ x)[:3], 1.1 * centre)


def _smaller_instrument(synth, n=60, seed=4, shrink=0.9, noise_px=0.3):
    """A scene whose instrument is ``shrink`` times the model's size about the jaw pivot; labels in both views."""
    g = synth(n, seed)
    rng = np.random.default_rng(seed)
    T_ref_rcm = np.eye(4)
    T_ref_rcm[:3, :3] = so3_exp(torch.tensor(rng.normal(0, 1.0, 3))).numpy()
    T_ref_rcm[:3, 3] = rng.normal(0, 0.2, 3)
    cp = T_ref_rcm @ g.psm.forward(torch.as_tensor(g.q), torch.as_tensor(g.jaw)).T_rcm_tip.numpy()
    kp = g.kp[:, 2:3] + shrink * (g.kp - g.kp[:, 2:3])
    cam = _camera(g.K)
    uv_l = _project(g.K, kp) + rng.normal(0, noise_px, kp.shape[:2] + (2,))
    uv_r = _project(g.K, kp + [-BASELINE_M, 0.0, 0.0]) + rng.normal(0, noise_px, kp.shape[:2] + (2,))
    return g, cp, uv_l, RightLabels(uv_r, cam)


def _depth_error_mm(g, init) -> float:
    """Median signed error (mm) of the pivots along the viewing ray."""
    p, truth = jaw_pivots(g.psm, init), g.kp[:, 2]
    ray = truth / np.linalg.norm(truth, axis=1, keepdims=True)
    return float(np.nanmedian(((p - truth) * ray).sum(1)) * 1e3)


@pytest.mark.parametrize("shrink", [0.9, 1.1])
def test_right_labels_remove_the_depth_bias_of_a_model_of_the_wrong_size(synth, shrink):
    g, cp, uv_l, right = _smaller_instrument(synth, shrink=shrink)
    cfg = InitConfig(insertion=False)
    left = kinematic_init(g.psm, cp, g.q, g.jaw, uv_l, g.K, cfg, seed=0)
    both = kinematic_init(g.psm, cp, g.q, g.jaw, uv_l, g.K, cfg, seed=0, right=right)
    # the premise: 10 % too small looks 10 % too far (12 mm at 12 cm), 10 % too large as much too near
    assert np.sign(1 - shrink) * _depth_error_mm(g, left.init) > 8.0
    assert abs(_depth_error_mm(g, both.init)) < 1.5  # what is left is the disparity's noise
    assert both.depth.applied and not left.depth.applied
    assert both.depth.n_points >= 2 * 50
    assert both.depth.to_dict()["reason"].startswith(f"scale {both.depth.scale:.4f}")
    assert left.depth.to_dict()["reason"].startswith("not measured")


def test_right_labels_of_an_exact_model_change_nothing_that_matters(synth):
    g, cp, uv_l, right = _smaller_instrument(synth, shrink=1.0)
    cfg = InitConfig(insertion=False)
    left = kinematic_init(g.psm, cp, g.q, g.jaw, uv_l, g.K, cfg, seed=0)
    both = kinematic_init(g.psm, cp, g.q, g.jaw, uv_l, g.K, cfg, seed=0, right=right)
    assert both.depth.scale == pytest.approx(1.0, abs=3 * both.depth.se + 1e-3)
    assert abs(_depth_error_mm(g, both.init)) < 1.0 and abs(_depth_error_mm(g, left.init)) < 1.0


def test_right_labels_of_another_length_are_refused(synth):
    g, cp, uv_l, right = _smaller_instrument(synth, n=20)
    with pytest.raises(ShapeError, match="right keypoints"):
        kinematic_init(g.psm, cp, g.q, g.jaw, uv_l, g.K, InitConfig(), right=RightLabels(right.kp[:10], right.camera))
    posed = compared_points(g.psm, kinematic_init(g.psm, cp, g.q, g.jaw, uv_l, g.K, InitConfig()).init)
    assert posed.shape == (20, 4, 3)


def test_triangulated_dot_takes_whatever_ids_the_views_give_and_keeps_the_facing_dot():
    K = np.array([[600.0, 0, 320], [0, 600.0, 256], [0, 0, 1]])
    cam = _camera(K)
    near, far = np.array([0.004, -0.002, 0.100]), np.array([0.003, 0.001, 0.108])  # one pair's two dots
    X = np.stack([near, far])
    uv_l, uv_r = _project(K, X), _project(K, X + [-BASELINE_M, 0.0, 0.0])
    nan = np.full(2, np.nan)
    left = np.stack([uv_l, uv_l, uv_l, [uv_l[0], nan], [nan, nan]])
    right = np.stack([uv_r, uv_r[::-1], [nan, uv_r[0]], [nan, uv_r[0]], uv_r])
    got = triangulated_dot(cam, left, right)
    assert np.allclose(got[:4], near, atol=1e-7)  # as labelled, exchanged in one view, id 1 here and id 7 there
    assert np.isnan(got[4]).all()  # the left view labels neither


def test_depth_scale_takes_the_dots_only_where_the_exact_points_are_too_few():
    rng = np.random.default_rng(2)
    posed = rng.normal(0, 0.01, (30, 4, 3)) + [0.0, 0.0, 0.12]
    tri = posed.copy()
    tri[:, :2] *= 1.05
    tri[:, 2:] *= 1.10  # the dots' comparison made as biased as it may be, to tell which points were used
    got = depth_scale(posed, tri, 2)
    assert got.scale == pytest.approx(1.05) and got.n_points == 60 and not got.dots
    assert "(the jaw pivot, the tips' midpoint)" in got.reason
    tri[3:, :2] = np.nan  # the jaw hidden on all but three frames
    got = depth_scale(posed, tri, 2)
    assert got.applied and got.dots and got.n_points == 6 + 60 and got.scale == pytest.approx(1.10)
    assert "shaft and wrist dots" in got.reason and got.to_dict()["dots"]
    tri[:, 2:] = np.nan
    assert not depth_scale(posed, tri, 2).applied and depth_scale(posed, tri, 2).n_points == 6


def _facing_dots_only(kp: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``uv`` with the jaw's points removed and, of each dot pair, only the dot nearer the camera labelled,
    always with the pair's first id (a labeller who names the dot the camera sees)."""
    out = uv.copy()
    out[:, 2:5] = np.nan
    for a, b in ((0, 6), (1, 5)):
        near_b = np.linalg.norm(kp[:, b], axis=-1) < np.linalg.norm(kp[:, a], axis=-1)
        out[near_b, a] = uv[near_b, b]
        out[:, b] = np.nan
    return out


def test_a_hidden_jaw_still_gets_its_depth_from_the_dots(synth):
    g, cp, uv_l, right = _smaller_instrument(synth, shrink=0.9)
    kp = g.kp[:, 2:3] + 0.9 * (g.kp - g.kp[:, 2:3])
    uv_r = _facing_dots_only(kp, right.kp)
    uv_r[:3] = right.kp[:3]  # the jaw seen in both views on three frames
    cfg = InitConfig(insertion=False)
    both = kinematic_init(g.psm, cp, g.q, g.jaw, uv_l, g.K, cfg, seed=0, right=RightLabels(uv_r, right.camera))
    assert both.depth.applied and both.depth.dots and "dots" in both.depth.reason
    assert abs(_depth_error_mm(g, both.init)) < 2.0  # left alone: more than 8 mm (the test above)
