"""Steps 2 and 5: the RCM from shaft lines, and the robust weighted Kabsch-Umeyama with its outlier rule."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from surgcalib.calib.handeye import fit_hand_eye
from surgcalib.calib.rcm import estimate_rcm, line_distance_sq
from surgcalib.errors import DataError, SurgcalibError
from surgcalib.geometry.se3 import so3_exp


def test_rcm_from_true_shaft_lines_is_the_rcm_and_outliers_are_rejected(synth):
    g = synth(30, seed=3)
    T = g.T_cam_shaft.copy()
    est = estimate_rcm(T)
    np.testing.assert_allclose(est.point, g.T_cam_rcm[:3, 3], atol=1e-9)
    # corrupt 4 lines by 2 cm sideways: they must be flagged and not move the point
    T[:4, :3, 3] += np.cross(T[:4, :3, 2], [0.0, 0.0, 1.0]) * 0.02 / np.linalg.norm(
        np.cross(T[:4, :3, 2], [0.0, 0.0, 1.0]), axis=1, keepdims=True)
    est = estimate_rcm(T, threshold=0.004)
    assert not est.inliers[:4].any() and est.inliers[4:].all()
    np.testing.assert_allclose(est.point, g.T_cam_rcm[:3, 3], atol=1e-6)
    assert est.residuals[:4].min() > 0.01


def test_line_distance_matches_geometry():
    T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    T[1, :3, :3] = so3_exp(torch.tensor([0.0, np.pi / 2, 0.0], dtype=torch.float64))  # z -> x
    p = torch.tensor([0.003, 0.004, 0.05], dtype=torch.float64)
    d2 = line_distance_sq(T, p)
    np.testing.assert_allclose(d2.numpy(), [0.005 ** 2, 0.004 ** 2 + 0.05 ** 2], rtol=1e-12)


def _rigid(seed):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = so3_exp(torch.tensor(rng.normal(0, 1, 3))).numpy()
    T[:3, 3] = rng.normal(0, 0.1, 3)
    return T, rng


def test_kabsch_recovers_transform_and_excludes_outliers_by_mad_rule():
    T, rng = _rigid(0)
    p_base = rng.normal(0, 0.03, (60, 3))
    p_cam = p_base @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 3e-4, (60, 3))
    bad = [3, 17, 40]
    p_cam[bad] += rng.normal(0, 0.02, (3, 3))  # 2 cm blunders
    fit = fit_hand_eye(p_base, p_cam)
    assert not fit.inliers[bad].any() and fit.inliers.sum() >= 52
    np.testing.assert_allclose(fit.T_cam_base, T, atol=2e-3)
    assert fit.rms < 1e-3 and fit.residuals[bad].min() > fit.threshold
    assert fit.well_posed and np.all(fit.spread > 0.02)
    # candidates and zero weights are honoured; too few frames is a DataError
    cand = np.ones(60, bool)
    cand[:10] = False
    fit2 = fit_hand_eye(p_base, p_cam, candidates=cand, weights=np.linspace(0, 1, 60))
    assert not fit2.inliers[:10].any() and np.isnan(fit2.residuals[:10]).all()
    with pytest.raises(DataError, match="at least 3"):
        fit_hand_eye(p_base[:2], p_cam[:2])


def test_kabsch_rule_keeps_at_least_half():
    T, rng = _rigid(1)
    p_base = rng.normal(0, 0.03, (10, 3))
    p_cam = p_base @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 5e-3, (10, 3))
    fit = fit_hand_eye(p_base, p_cam, mad_k=0.01)
    assert fit.inliers.sum() >= 5 and not fit.well_posed  # 5 inliers: flagged as poorly posed


def test_shaft_axes_fix_the_rotation_about_a_line_of_pivots():
    """Pivots moving along a line leave the rotation about it free; the shaft directions fix it."""
    from surgcalib.calib.handeye import ShaftAxes
    from surgcalib.geometry.se3 import rotation_angle, so3_exp

    rng = np.random.default_rng(4)
    n = 60
    T = np.eye(4)
    T[:3, :3] = so3_exp(torch.tensor([0.5, -0.2, 0.3], dtype=torch.float64)).numpy()
    T[:3, 3] = [0.02, 0.0, 0.11]
    s = np.linspace(-0.02, 0.02, n)
    p_base = np.stack([s, np.zeros(n), np.zeros(n)], 1)  # a straight line
    a = rng.uniform(-0.4, 0.4, (n, 2))
    d_base = np.stack([np.sin(a[:, 0]), np.sin(a[:, 1]), -np.cos(a[:, 0]) * np.cos(a[:, 1])], 1)
    d_base /= np.linalg.norm(d_base, axis=1, keepdims=True)
    p_cam = p_base @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.0005, (n, 3))
    d_cam = d_base @ T[:3, :3].T + rng.normal(0, 0.01, (n, 3))
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    with pytest.raises(SurgcalibError, match="collinear"):
        fit_hand_eye(p_base, p_cam)
    with_axes = fit_hand_eye(p_base, p_cam, axes=ShaftAxes(d_base, d_cam))
    err = float(np.degrees(rotation_angle(torch.as_tensor(with_axes.T_cam_base[:3, :3]), torch.as_tensor(T[:3, :3]))))
    assert err < 1.0 and with_axes.axis_weight > 1e-6 and with_axes.axis_rms_deg < 2.0
    # with the points well spread, the axes change the fit by little
    p_wide = rng.uniform(-0.02, 0.02, (n, 3))
    c_wide = p_wide @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.0005, (n, 3))
    a, b = fit_hand_eye(p_wide, c_wide), fit_hand_eye(p_wide, c_wide, axes=ShaftAxes(d_base, d_cam))
    assert np.abs(a.T_cam_base - b.T_cam_base)[:3, 3].max() < 0.0005
