"""Steps 2 and 5: the RCM from shaft lines, and the robust weighted Kabsch-Umeyama with its outlier rule."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from surgcalib.calib.handeye import fit_hand_eye, inlier_rule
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


def test_inlier_rule_cuts_at_median_plus_k_mads_of_the_inliers_and_keeps_half_the_candidates():
    res = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 30.0, 7.0, np.nan])
    cand = np.isfinite(res)
    # inliers' median 3.5, MAD 1.5: cut at 3.5 + 2 * 1.4826 * 1.5 = 7.95, which the 7 passes and the 30 not
    new, thr = inlier_rule(res, cand & (res < 10), cand, 2.0)
    assert thr == pytest.approx(3.5 + 2.0 * 1.4826 * 1.5)
    np.testing.assert_array_equal(new, [True, True, True, True, True, False, True, False])
    # a cut that would keep fewer than half of the 7 candidates (here the median 1.5 of two inliers keeps
    # one) keeps their best 4 and reports its reach
    new, thr = inlier_rule(res, np.arange(8) < 2, cand, 0.0)
    np.testing.assert_array_equal(np.flatnonzero(new), [0, 1, 2, 3])
    assert thr == 4.0


def _line_scene(n=60, seed=4, constant_direction=False):
    from surgcalib.geometry.se3 import so3_exp

    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = so3_exp(torch.tensor([0.5, -0.2, 0.3], dtype=torch.float64)).numpy()
    T[:3, 3] = [0.02, 0.0, 0.11]
    p_base = np.stack([np.linspace(-0.02, 0.02, n), np.zeros(n), np.zeros(n)], 1)  # a straight line
    if constant_direction:  # pure insertion: the shaft keeps its direction, only the roll changes
        R_base = np.stack([so3_exp(torch.tensor([0.0, 0.0, r], dtype=torch.float64)).numpy()
                           for r in rng.uniform(-1.5, 1.5, n)])
    else:
        R_base = np.stack([so3_exp(torch.tensor([*rng.uniform(-0.4, 0.4, 2), 0.0], dtype=torch.float64)).numpy()
                           for _ in range(n)])
    p_cam = p_base @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.0005, (n, 3))
    base = np.swapaxes(R_base, 1, 2)  # rows: the frame's x, y, z axes
    cam = base @ T[:3, :3].T
    cam = cam + rng.normal(0, 1, cam.shape) * np.array([0.08, 0.08, 0.015])[None, :, None]  # roll is noisier
    cam /= np.linalg.norm(cam, axis=-1, keepdims=True)
    return T, p_base, p_cam, base, cam, rng


def _rot_err(fit, T):
    from surgcalib.geometry.se3 import rotation_angle

    return float(np.degrees(float(rotation_angle(torch.as_tensor(fit.T_cam_base[:3, :3]), torch.as_tensor(T[:3, :3])))))


def test_frame_axes_fix_the_rotation_about_a_line_of_pivots():
    """Pivots moving along a line leave the rotation about it free; the shaft directions fix it."""
    from surgcalib.calib.handeye import FrameAxes

    T, p_base, p_cam, base, cam, rng = _line_scene()
    with pytest.raises(SurgcalibError, match="collinear"):
        fit_hand_eye(p_base, p_cam)
    shaft_only = fit_hand_eye(p_base, p_cam, axes=FrameAxes(base[:, 2:], cam[:, 2:]))
    assert _rot_err(shaft_only, T) < 1.0 and shaft_only.axis_weights[0] > 1e-6 and shaft_only.axis_rms_deg[0] < 2
    # with the points well spread, the axes change the fit by little
    p_wide = rng.uniform(-0.02, 0.02, (len(p_base), 3))
    c_wide = p_wide @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.0005, p_wide.shape)
    a, b = fit_hand_eye(p_wide, c_wide), fit_hand_eye(p_wide, c_wide, axes=FrameAxes(base, cam))
    assert np.abs(a.T_cam_base - b.T_cam_base)[:3, 3].max() < 0.0005


def test_the_roll_axes_fix_a_pure_insertion_and_count_by_their_noise():
    from surgcalib.calib.handeye import FrameAxes

    T, p_base, p_cam, base, cam, _ = _line_scene(seed=5, constant_direction=True)
    fit = fit_hand_eye(p_base, p_cam, axes=FrameAxes(base, cam))
    assert _rot_err(fit, T) < 3.0
    lam_x, lam_y, lam_z = fit.axis_weights
    assert lam_z > 5 * max(lam_x, lam_y)  # the shaft direction is 5x less noisy than the roll axes


def test_well_spread_points_are_not_pulled_by_biased_frame_axes():
    """A roll offset of the reported shaft frames (a roll-joint error the pivots do not see) must not bias the
    rotation when the points alone fix it; the axes are used only where the points are not well posed."""
    from surgcalib.calib.handeye import FrameAxes

    T, _, _, base, _, rng = _line_scene(seed=3)
    n = len(base)
    p_base = rng.uniform(-0.02, 0.02, (n, 3))
    p_cam = p_base @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.0002, (n, 3))
    roll = np.stack([so3_exp(torch.tensor(np.radians(3.0) * z, dtype=torch.float64)).numpy() for z in base[:, 2]])
    cam = np.einsum("nij,nkj->nki", roll, base) @ T[:3, :3].T  # every frame turned 3 deg about its own shaft
    fit = fit_hand_eye(p_base, p_cam, axes=FrameAxes(base, cam))
    assert fit.well_posed and fit.axis_weights == ()
    assert _rot_err(fit, T) < 0.3


def test_points_only_fit_equals_the_weighted_kabsch_umeyama_of_roma():
    """The hand-eye fit's numpy closed form against the library's roma-based Kabsch on the same weighted set."""
    from surgcalib.geometry.registration import kabsch_umeyama

    rng = np.random.default_rng(7)
    for _ in range(5):
        T = np.eye(4)
        T[:3, :3] = so3_exp(torch.tensor(rng.normal(0, 1.0, 3))).numpy()
        T[:3, 3] = rng.normal(0, 0.1, 3)
        p_base = rng.uniform(-0.03, 0.03, (40, 3)) + rng.normal(0, 0.2, 3)
        p_cam = p_base @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.001, p_base.shape)
        w = rng.uniform(0.2, 1.0, 40)
        fit = fit_hand_eye(p_base, p_cam, weights=w, mad_k=1e6)  # no frame is an outlier
        ref = kabsch_umeyama(torch.as_tensor(p_base), torch.as_tensor(p_cam), weights=torch.as_tensor(w))
        assert fit.inliers.all()
        assert np.allclose(fit.T_cam_base, np.asarray(ref.T), atol=1e-10)
