"""The initialisation's gates are scale-free and relative: the same scene at another image scale, or with a
model that is not exactly the instrument, keeps its frames; gross outliers are still rejected."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from surgcalib.calib.config import InitConfig, config_from_dict
from surgcalib.calib.global_pnp import global_pnp
from surgcalib.calib.pnp import pnp_init, px_per_mm, robust_limit
from surgcalib.calib.prior import init_from_prior
from surgcalib.errors import ConfigError
from surgcalib.geometry.se3 import rotation_angle, so3_exp

CFG = InitConfig()


def _mismatched(g, mm: float, noise_px: float, seed: int = 0) -> np.ndarray:
    """Labels of an instrument whose keypoints sit ``mm`` from the model's (a fixed offset per id, in the
    camera), with pixel noise: every frame's residual grows together."""
    rng = np.random.default_rng(seed)
    d = rng.normal(0, 1, (7, 3))
    d *= mm * 1e-3 / np.linalg.norm(d, axis=1, keepdims=True)
    kp = g.kp + d
    uv = kp[..., :2] / kp[..., 2:3] * g.K[[0, 1], [0, 1]] + g.K[:2, 2]
    return uv + rng.normal(0, noise_px, uv.shape)


def _scaled(K: np.ndarray, uv: np.ndarray, f: float) -> tuple[np.ndarray, np.ndarray]:
    """The same recording at ``f`` times the resolution (focal length, principal point and labels)."""
    K2 = K.copy()
    K2[:2] *= f
    return K2, uv * f


def _reported(g, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``(cp, T_cam_ref)`` of a random reported frame for the truth ``g`` (exact kinematics)."""
    rng = np.random.default_rng(seed)
    T_ref_rcm = np.eye(4)
    T_ref_rcm[:3, :3] = so3_exp(torch.tensor(rng.normal(0, 1.0, 3))).numpy()
    T_ref_rcm[:3, 3] = rng.normal(0, 0.2, 3)
    cp = T_ref_rcm @ g.psm.forward(torch.as_tensor(g.q), torch.as_tensor(g.jaw)).T_rcm_tip.numpy()
    return cp, g.T_cam_rcm @ np.linalg.inv(T_ref_rcm)


def test_robust_limit_follows_the_peers_and_keeps_a_minimum_spread():
    v = np.array([1.0, 1.1, 0.9, 1.05, 0.95, np.nan])
    assert 1.0 < robust_limit(v, 3.0) < 1.5
    assert robust_limit(v + 10, 3.0) == pytest.approx(robust_limit(v, 3.0) + 10)  # a shift moves it along
    assert robust_limit(np.ones(5), 3.0, min_spread=0.2) == pytest.approx(1.6)
    assert robust_limit(np.array([np.nan]), 3.0) == np.inf
    np.testing.assert_allclose(px_per_mm(np.diag([800.0, 800.0, 1.0]), np.array([0.1, -1.0])), [8.0, np.nan])


def test_pnp_keeps_every_frame_of_a_mismatched_model_at_any_resolution(synth):
    g = synth(40, seed=1)
    uv = _mismatched(g, mm=1.0, noise_px=0.3)
    one, three = (pnp_init(g.psm, g.q, g.jaw, uv * f, _scaled(g.K, uv, f)[0], CFG) for f in (1.0, 3.0))
    assert one.ok.all() and three.ok.all(), (one.failures, three.failures)
    same = np.linalg.norm(one.T_cam_shaft[:, :3, 3] - three.T_cam_shaft[:, :3, 3], axis=1) < 1e-5
    assert same.sum() >= 36  # RANSAC may settle a near-tie of a barely conditioned frame the other way
    np.testing.assert_array_equal(one.n_inliers[same], three.n_inliers[same])


@pytest.mark.parametrize("scale", [1.0, 3.0])
def test_pnp_still_rejects_gross_label_outliers(synth, scale):
    g = synth(40, seed=2)
    rng = np.random.default_rng(3)
    uv = g.uv + rng.normal(0, 0.3, g.uv.shape)
    bad = np.zeros(uv.shape[:2], bool)
    bad[::5, [0, 5]] = True  # a shaft dot and a wrist dot ~20 mm from where they are (150 px at 1x)
    uv[bad] += 150.0
    K, uv = _scaled(g.K, uv, scale)
    init = pnp_init(g.psm, g.q, g.jaw, uv, K, CFG)
    assert init.ok.sum() >= 38
    ok = init.ok & bad.any(1)
    assert (init.n_inliers[ok] <= init.n_points[ok] - 2).all()
    t_err = np.linalg.norm(init.T_cam_shaft[init.ok, :3, 3] - g.T_cam_shaft[init.ok, :3, 3], axis=1)
    assert np.median(t_err) < 2e-3


def test_global_pnp_and_refinement_agree_at_three_times_the_resolution(synth):
    g = synth(80, seed=4)
    cp, T_cam_ref = _reported(g, seed=11)
    uv = _mismatched(g, mm=0.6, noise_px=0.4, seed=5)
    rng = np.random.default_rng(6)
    bad = rng.random(uv.shape[:2]) < 0.05
    uv[bad] += rng.uniform(60, 150, (int(bad.sum()), 2))  # gross outliers
    runs = []
    for f in (1.0, 3.0):
        K, u = _scaled(g.K, uv, f)
        glob = global_pnp(g.psm, cp, g.q, g.jaw, u, K, CFG)
        pri = init_from_prior(g.psm, glob.T_cam_ref, cp, g.q, g.jaw, u, K, CFG)
        runs.append((glob, pri))
        assert not (glob.inliers & bad).any()
        assert glob.n_inliers >= 0.9 * (glob.n_points - bad.sum())
        assert pri.refined.mean() > 0.9 and pri.init.ok.all()
    (g1, p1), (g3, p3) = runs
    assert g1.n_inliers == g3.n_inliers
    np.testing.assert_array_equal(p1.refined, p3.refined)
    assert np.degrees(rotation_angle(g1.T_cam_ref[:3, :3], g3.T_cam_ref[:3, :3])) < 1e-3
    assert np.degrees(rotation_angle(g1.T_cam_ref[:3, :3], T_cam_ref[:3, :3])) < 0.5


def test_a_config_with_the_replaced_pixel_gates_names_the_new_field():
    with pytest.raises(ConfigError, match=r"cfg.yaml: init.reproj_px .* use init.inlier_mm"):
        config_from_dict({"init": {"reproj_px": 8.0}}, "cfg.yaml")
    with pytest.raises(ConfigError, match=r"init.max_rms_px .* use init.mad_k"):
        config_from_dict({"init": {"max_rms_px": 6.0}})
    with pytest.raises(ConfigError, match=r"init.inlier_mm must be > 0"):
        InitConfig(inlier_mm=0.0)
    with pytest.raises(ConfigError, match=r"init.mad_k must be > 0"):
        InitConfig(mad_k=-1.0)


def test_global_pnp_from_the_jaw_tips_alone(synth):
    """Two labels a frame (the jaw tips, ``detect``'s default) still give the global fit its image scale."""
    g = synth(60, seed=7)
    cp, T_cam_ref = _reported(g, seed=12)
    uv = _mismatched(g, mm=0.3, noise_px=0.4, seed=8)
    tips = np.full_like(uv, np.nan)
    tips[:, 3:5] = uv[:, 3:5]
    glob = global_pnp(g.psm, cp, g.q, g.jaw, tips, g.K, CFG)
    assert glob.n_inliers >= 0.9 * glob.n_points
    assert np.degrees(rotation_angle(glob.T_cam_ref[:3, :3], T_cam_ref[:3, :3])) < 1.0
