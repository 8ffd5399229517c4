"""The pose model of a residual component: it recovers a line in the pose, its jackknife standard error
of a prediction matches the spread of predictions over repeated noise, grows away from the calibration's
workspace, and needs enough blocks."""

from __future__ import annotations

import numpy as np
import pytest

from surgcalib.calib.pose_bias import MIN_BLOCKS, fit_pose_model, predicted_px, prediction_se_px, tip_midpoints
from surgcalib.kinematics.tips import predict_tips

N, BLOCK = 200, 20
SLOPES = np.array([300.0, -150.0, 80.0])        # px per m


def _poses(rng: np.random.Generator, n: int = N, centre=(0.0, 0.0, 0.12), half: float = 0.02) -> np.ndarray:
    return np.asarray(centre) + rng.uniform(-half, half, (n, 3))


def test_recovers_a_line_and_predicts_it():
    rng = np.random.default_rng(0)
    pose = _poses(rng)
    values = 2.0 + (pose - [0, 0, 0.12]) @ SLOPES + rng.normal(0, 0.5, N)
    values[::17] = np.nan
    model = fit_pose_model(pose, values, BLOCK)
    assert model["n_blocks"] == N // BLOCK
    elsewhere = _poses(rng, 50, centre=(0.01, -0.01, 0.125))
    truth = 2.0 + (elsewhere - [0, 0, 0.12]) @ SLOPES
    assert predicted_px(model, elsewhere) == pytest.approx(truth, abs=0.3)
    assert np.isnan(predicted_px(model, np.full((1, 3), np.nan))).all()


def test_prediction_error_matches_repeated_noise_and_grows_away():
    """Over 300 noise draws the predicted mean at a shifted workspace spreads as the jackknife says
    (within 35 %); the same model's standard error is larger further from the calibration's poses."""
    rng = np.random.default_rng(1)
    pose = _poses(rng)
    near, far = _poses(rng, 100, centre=(0.005, 0, 0.12)), _poses(rng, 100, centre=(0.04, 0, 0.12))
    preds, ses = [], []
    for _ in range(300):
        values = (pose - [0, 0, 0.12]) @ SLOPES + rng.normal(0, 1.0, N)
        model = fit_pose_model(pose, values, BLOCK)
        preds.append(predicted_px(model, far).mean())
        ses.append(prediction_se_px(model, far))
    assert np.mean(ses) == pytest.approx(np.std(preds), rel=0.35)
    assert prediction_se_px(model, far) > 2 * prediction_se_px(model, near)


def test_needs_enough_blocks():
    rng = np.random.default_rng(2)
    n = BLOCK * (MIN_BLOCKS - 1)
    assert fit_pose_model(_poses(rng, n), rng.normal(size=n), BLOCK) is None
    assert fit_pose_model(_poses(rng, n + BLOCK), rng.normal(size=n + BLOCK), BLOCK) is not None


def test_feature_is_the_reported_tip_midpoint():
    cp = np.tile(np.eye(4), (3, 1, 1))
    cp[:, :3, 3] = [[0.01, 0, 0.1], [0, 0.02, 0.1], [0, 0, 0.11]]
    jaw = np.full(3, 0.3)
    mid = tip_midpoints(cp, jaw, np.array([True, True, False]))
    assert mid[:2] == pytest.approx(predict_tips(np.eye(4), cp[:2], jaw[:2]).mean(axis=1))
    assert np.isnan(mid[2]).all()
