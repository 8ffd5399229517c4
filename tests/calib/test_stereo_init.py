"""The right view's depth scale in the kinematic initialisation: the scale itself, the poses it moves, and
an instrument smaller than the model, whose left-only initialisation is too far away."""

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
    convention_free_points,
    depth_scale,
    scale_depth,
    shift_reference,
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
    posed = convention_free_points(g.psm, kinematic_init(g.psm, cp, g.q, g.jaw, uv_l, g.K, InitConfig()).init)
    assert posed.shape == (20, 2, 3)
