"""The uncertainty of the hand-eye fit: coverage on synthetic problems with known noise (independent, correlated,
an error shared along the trajectory, one shared by every frame), the shared term's normal matrix against
the fit's own Monte-Carlo covariance, the numpy fit against the torch one, and the ``calibration.json``
round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.handeye import FrameAxes, fit_hand_eye
from surgcalib.calib.uncertainty import HandEyeProblem, SharedError, block_indices, bootstrap, delta
from surgcalib.data.calibration_file import Calibration, read_calibration, write_calibration
from surgcalib.errors import ConfigError
from surgcalib.geometry.se3 import so3_exp


def draw(rng: np.random.Generator, n: int = 40, sigma: float = 1e-3, rho: float = 0.0):
    """A known ``T`` and pivots along a loop, observed with Gaussian AR(1) noise of correlation ``rho``."""
    T = np.eye(4)
    T[:3, :3] = so3_exp(torch.as_tensor(rng.normal(size=3))).numpy()
    T[:3, 3] = [0.01, -0.02, 0.12]
    t = np.linspace(0, 2 * np.pi, n)
    p_base = np.stack([0.03 * np.cos(t), 0.02 * np.sin(2 * t), 0.01 * np.sin(t)], 1) + 0.005 * rng.normal(size=(n, 3))
    z = rng.normal(size=(n, 3)) * sigma
    e = z.copy()
    for i in range(1, n):
        e[i] = rho * e[i - 1] + np.sqrt(1 - rho ** 2) * z[i]
    return T, HandEyeProblem(p_base, p_base @ T[:3, :3].T + T[:3, 3] + e, np.ones(n, bool))


def coverage(rho: float, block: int, draws: int, n_boot: int) -> np.ndarray:
    """``[2]`` share of draws whose true ``T`` is inside the 95 % interval (rotation, translation)."""
    rng = np.random.default_rng(3)
    hits = []
    for k in range(draws):
        T, problem = draw(rng, rho=rho)
        hits.append(bootstrap(problem, problem.fit(), n_boot=n_boot, block=block, seed=k).contains(T))
    return np.mean(hits, axis=0)


def test_interval_covers_the_truth_with_independent_noise():
    cov = coverage(rho=0.0, block=1, draws=40, n_boot=60)
    assert np.all(cov >= 0.85), cov


def test_blocks_keep_correlated_frames_together():
    # strongly correlated noise: single-frame resampling claims far too narrow intervals, blocks much less so
    single, blocks = coverage(0.9, 1, 12, 40), coverage(0.9, 10, 12, 40)
    assert single.mean() < 0.5
    assert blocks.mean() > single.mean() + 0.2


def drifting(rng: np.random.Generator, n: int = 60, drift: float = 1.5e-3):
    """:func:`draw` plus an error common to stretches of ~20 frames: slow sinusoids of random phase per axis
    (a pose-dependent bias the rigid fit of one stretch absorbs differently from another's)."""
    T, problem = draw(rng, n=n)
    k = rng.uniform(0.5, 1.5, size=3) * np.pi / 20
    problem.p_cam = problem.p_cam + drift * np.sin(np.arange(n)[:, None] * k + rng.uniform(0, 2 * np.pi, 3))
    return T, problem


def drift_coverage(scale: float, inflation: float, draws: int = 20) -> np.ndarray:
    """``[2]`` coverage of the true ``T`` under the drifting error: default block and segments, the factors
    ``scale`` (systematic term) and ``inflation`` (bootstrap)."""
    unc = CalibConfig().uncertainty
    rng = np.random.default_rng(5)
    hits = []
    for k in range(draws):
        T, problem = drifting(rng)
        u = bootstrap(problem, problem.fit(), n_boot=40, block=unc.block, seed=k, segments=unc.segments,
                      scale=scale, inflation=inflation)
        hits.append(u.contains(T))
    return np.mean(hits, axis=0)


def test_the_segments_term_covers_an_error_shared_along_the_trajectory():
    # the bootstrap alone cannot see an error common to stretches longer than its blocks (the segments'
    # term is an option: the defaults carry the shared term instead, docs/decisions/0013)
    plain, with_segments = drift_coverage(0.0, 1.0), drift_coverage(1.0, 1.5)
    assert plain[0] < 0.7, plain
    assert np.all(with_segments >= 0.75) and with_segments[0] >= plain[0] + 0.2, (plain, with_segments)


def test_the_segments_term_is_what_the_interval_adds_to_the_bootstrap():
    T, problem = drifting(np.random.default_rng(4))
    u = bootstrap(problem, problem.fit(), n_boot=60, block=5, seed=0, segments=3, scale=1.0)
    assert len(u.segment_deltas) == 3
    assert np.trace(u.systematic[:3, :3]) > np.trace(np.cov(u.boot, rowvar=False)[:3, :3])
    expected = np.trace((np.cov(u.boot, rowvar=False) + u.systematic)[:3, :3])
    assert np.trace(u.covariance[:3, :3]) == pytest.approx(expected, rel=0.5)
    plain = u.with_scale(0.0)
    np.testing.assert_array_equal(plain.deltas, u.boot)
    assert plain.rotation_deg(0.95) < u.rotation_deg(0.95) < u.with_scale(2.0).rotation_deg(0.95)


def warped(rng: np.random.Generator, size: float = 1.5e-3):
    """:func:`draw` with an error shared by every frame: a random affine warp of the pivots about their
    centroid and a common offset, both about ``size`` at the pivots (an instrument model of the wrong size,
    a constant kinematic error), which no resampling of the frames can see."""
    T, problem = draw(rng)
    c = problem.p_base.mean(axis=0)
    lever = np.sqrt(np.mean(np.sum((problem.p_base - c) ** 2, axis=1)))
    A = rng.normal(size=(3, 3)) * size / lever / np.sqrt(3)
    problem.p_cam = problem.p_cam + (problem.p_base - c) @ A.T + rng.normal(size=3) * size
    return T, problem


def test_the_shared_term_covers_an_error_every_frame_shares():
    rng = np.random.default_rng(11)
    plain, shared = [], []
    for k in range(20):
        T, problem = warped(rng)
        u = bootstrap(problem, problem.fit(), n_boot=40, block=5, seed=k, segments=3,
                      shared=SharedError(1.5, 1.5))
        plain.append(u.with_scale(0.0).contains(T))
        shared.append(u.contains(T))
    plain, shared = np.mean(plain, axis=0), np.mean(shared, axis=0)
    assert np.all(plain < 0.6), plain
    assert np.all(shared >= 0.85), shared


def test_the_shared_rotation_is_a_single_frames_fit_covariance():
    # warp² M_p⁻¹ is N times the covariance of the fit of N frames under independent noise σ: the normal
    # matrix is the fit's own (Monte Carlo of the numpy fit, no outliers at this noise)
    rng = np.random.default_rng(12)
    T, problem = draw(rng, n=60, sigma=0.0)
    fit = problem.fit()
    sigma = 2e-4
    u = bootstrap(problem, fit, n_boot=20, block=5, seed=0, shared=SharedError(sigma * 1e3, sigma * 1e3))
    exact = problem.p_cam.copy()
    reps = []
    for _ in range(400):
        problem.p_cam = exact + rng.normal(size=exact.shape) * sigma
        reps.append(delta(problem.fit().T_cam_base, fit.T_cam_base, u.centroid_base))
    mc = np.cov(np.asarray(reps), rowvar=False) * len(exact)
    cov = u.shared_covariance
    np.testing.assert_allclose(cov[:3, :3], mc[:3, :3], rtol=0.25, atol=0.1 * np.abs(mc[:3, :3]).max())
    np.testing.assert_allclose(cov[3:, 3:], mc[3:, 3:], rtol=0.25, atol=0.1 * np.abs(mc[3:, 3:]).max())


def thin(rng: np.random.Generator, width: float, n: int = 40):
    """Pivots along a line ``width`` wide across it, with each frame's shaft axis (exact) for the fit."""
    T, _ = draw(rng, n=n)
    p_base = np.stack([np.linspace(-0.02, 0.02, n), width * rng.normal(size=n), width * rng.normal(size=n)], 1)
    d = np.stack([np.zeros(n), np.sin(np.linspace(0, 1, n)), np.cos(np.linspace(0, 1, n))], 1)[:, None]
    axes = FrameAxes(d, d @ T[:3, :3].T)
    p_cam = p_base @ T[:3, :3].T + T[:3, 3] + 1e-4 * rng.normal(size=(n, 3))
    return HandEyeProblem(p_base, p_cam, np.ones(n, bool), axes=axes)


def test_the_shared_rotation_follows_the_levers_and_the_axes_bound_it():
    rng = np.random.default_rng(13)
    wide, narrow = (thin(rng, w, 40) for w in (4e-3, 1e-3))
    rot = {}
    for name, problem in (("wide", wide), ("narrow", narrow)):
        fit = problem.fit()
        u = bootstrap(problem, fit, n_boot=200, block=5, seed=0)
        rot[name] = u.with_scale(0.0, 0.0, SharedError(0.0, 0.3)).rotation_deg(0.95)  # the shared term alone
        if name == "narrow":
            assert fit.axis_weights, "a 1 mm wide clip is fitted with its axes"
            rot["axes"] = u.with_scale(0.0, 0.0, SharedError(0.0, 0.3, 1.0)).rotation_deg(0.95)
    # a four times thinner workspace: the rotation about its long axis is about four times less certain
    assert 2.5 < rot["narrow"] / rot["wide"] < 6.0, rot
    # the axes' shared error (1 deg) bounds it near the 2.8 deg a 3-D Gaussian of 1 deg per axis has at 95 %
    assert rot["axes"] < 3.5 < rot["narrow"] / 5, rot


def test_numpy_fit_matches_the_hand_eye_fit():
    rng = np.random.default_rng(0)
    T, problem = draw(rng)
    problem.p_cam[5] += 0.02  # an outlier the rule must drop the same way
    problem.weights = rng.uniform(0.5, 1.0, len(problem.p_base))
    ref = fit_hand_eye(problem.p_base, problem.p_cam, weights=problem.weights)
    got = problem.fit()
    np.testing.assert_allclose(got.T_cam_base, ref.T_cam_base, atol=1e-9)
    assert np.array_equal(got.inliers, ref.inliers) and not got.inliers[5]


def test_block_indices_are_contiguous_runs():
    idx = block_indices(23, 5, np.random.default_rng(0))
    assert len(idx) == 23 and idx.min() >= 0 and idx.max() < 23
    runs = idx[:20].reshape(4, 5)
    assert np.all(np.diff(runs, axis=1) == 1)


def test_intervals_grow_with_the_level_and_the_tip_error_is_positive():
    T, problem = draw(np.random.default_rng(1))
    u = bootstrap(problem, problem.fit(), n_boot=50, block=5, seed=0)
    assert 0 < u.rotation_deg(0.6827) < u.rotation_deg(0.95)
    assert 0 < u.translation_mm(0.6827) < u.translation_mm(0.95)
    assert 0 < u.tip_error_mm() < u.tip_error_mm(0.99)
    assert u.covariance.shape == (6, 6)


def test_calibration_json_round_trip(tmp_path):
    T, problem = draw(np.random.default_rng(2))
    fit = problem.fit()
    u = bootstrap(problem, fit, n_boot=30, block=5, seed=0)
    cal = Calibration.from_transforms({"PSM1": fit.T_cam_base}, method="surgcalib")
    cal.arms["PSM1"].extra["uncertainty"] = u.to_dict()
    back = read_calibration(write_calibration(tmp_path / "calibration.json", cal)).arms["PSM1"].extra["uncertainty"]
    assert back["rotation_deg"]["95"] == pytest.approx(u.rotation_deg(0.95))
    assert back["translation_mm"]["1sigma"] == pytest.approx(u.translation_mm(0.6827))
    assert back["tip_error_mm"]["rms"] == pytest.approx(u.tip_error_mm())
    np.testing.assert_allclose(back["covariance"], u.covariance)
    assert back["n_boot"] == 30 and back["block"] == 5
    np.testing.assert_allclose(back["systematic_covariance"], u.systematic)
    shared = u.with_scale(1.0, 1.5, SharedError(0.2, 0.3, 1.0)).to_dict()
    assert shared["shared"] == {"offset_mm": 0.2, "warp_mm": 0.3, "axis_deg": 1.0}
    assert np.trace(shared["shared_covariance"]) > 0 == np.trace(back["shared_covariance"])


def test_config_section():
    cfg = CalibConfig().updated({"uncertainty": {"n_boot": 0, "block": 3, "segments": 2, "scale": 0.5}})
    assert cfg.uncertainty.n_boot == 0 and cfg.uncertainty.block == 3
    assert cfg.uncertainty.segments == 2 and cfg.uncertainty.scale == 0.5
    with pytest.raises(ConfigError, match="uncertainty.segments"):
        CalibConfig().updated({"uncertainty": {"segments": 0}})
    with pytest.raises(ConfigError, match="uncertainty.block"):
        CalibConfig().updated({"uncertainty": {"block": 0}})
    with pytest.raises(ConfigError, match="uncertainty.shared_warp_mm"):
        CalibConfig().updated({"uncertainty": {"shared_warp_mm": -0.1}})
