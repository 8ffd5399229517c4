"""check's pose-corrected bias on a synthetic rig whose kinematic error grows with the pose (a 4 % scale
error in x): a new video over another part of the workspace moves the raw left mean beyond its limit,
which the pose model explains (the right calibration holds), and a changed calibration whose shift the
new poses happen to hide is still flagged."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from surgcalib.calib.reprojection import calibration_band
from surgcalib.data import Calibration
from surgcalib.data.stereo import StereoCamera
from surgcalib.data.surgpose import N_KEYPOINT_IDS, TIP_IDS
from surgcalib.eval.check import band_at, check_loaded
from surgcalib.eval.check_bias import BIAS_Z, EXPLAINED_Z
from surgcalib.kinematics.tips import predict_tips

F = 800.0
K = np.array([[F, 0, 320.0], [0, F, 256.0], [0, 0, 1]])
CAMERA = StereoCamera(K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-0.006, 0.0, 0.0]), (640, 512))
N = 200
SCALE_ERROR = 0.04


def recording(seed: int, x_range: tuple[float, float], scale_error: float = SCALE_ERROR,
              noise_px: float = 1.0) -> SimpleNamespace:
    """PSM1 with the true ``T_cam_base = I``, reported positions with ``x`` in ``x_range`` whose true ``x``
    is ``scale_error`` larger (a pose-dependent kinematic error), left labels with ``noise_px`` noise."""
    rng = np.random.default_rng(seed)
    cp = np.tile(np.eye(4), (N, 1, 1))
    cp[:, :3, 3] = np.column_stack([rng.uniform(*x_range, N), rng.uniform(-0.02, 0.02, N),
                                    rng.uniform(0.115, 0.125, N)])
    jaw = np.full(N, 0.5)
    true_cp = cp.copy()
    true_cp[:, 0, 3] *= 1 + scale_error
    kp = np.full((N, N_KEYPOINT_IDS, 2), np.nan)
    tips = predict_tips(np.eye(4), true_cp, jaw)
    kp[:, np.asarray(TIP_IDS["PSM1"]) - 1] = tips[..., :2] / tips[..., 2:] * F + K[:2, 2] + rng.normal(0, noise_px, (N, 2, 2))
    return SimpleNamespace(arms=("PSM1",), cp={"PSM1": cp}, jaw={"PSM1": jaw}, valid={"PSM1": np.ones(N, bool)},
                           kp_left=kp, kp_right=None, camera=CAMERA, size=(640, 512), lag={"PSM1": 0},
                           n_frames=N, video=1, report=SimpleNamespace(lag_source="lag file"))


@pytest.fixture(scope="module")
def rig():
    own = recording(0, (-0.03, 0.0))
    cal = Calibration.from_transforms({"PSM1": np.eye(4)}, method="truth")
    cal.arms["PSM1"].extra["reprojection"] = calibration_band(own, "PSM1", np.eye(4), np.arange(N))
    return cal, recording(1, (-0.015, 0.015))


def _without_pose_model(cal: Calibration) -> Calibration:
    """``cal`` as an older surgcalib wrote it: its band without the pose models."""
    band = dict(cal.arms["PSM1"].extra["reprojection"])
    band["bias"] = {k: v for k, v in band["bias"].items() if k != "pose"}
    out = Calibration.from_transforms({"PSM1": cal.arms["PSM1"].T_cam_base}, method="older")
    out.arms["PSM1"].extra["reprojection"] = band
    return out


def _moved(cal: Calibration, dx: float) -> Calibration:
    T = np.eye(4)
    T[0, 3] = dx
    out = Calibration.from_transforms({"PSM1": T}, method="changed")
    out.arms["PSM1"].extra["reprojection"] = cal.arms["PSM1"].extra["reprojection"]
    return out


def test_band_records_the_pose_models(rig):
    cal, _ = rig
    models = cal.arms["PSM1"].extra["reprojection"]["bias"]["pose"]
    assert set(models) == {"feature", "left_x", "left_y"}
    # the residual in x grows with x by SCALE_ERROR * F / depth px per m (intercept, then slopes per spread)
    spread = models["left_x"]["scale_m"][0]
    assert models["left_x"]["coef_px"][1] / spread == pytest.approx(SCALE_ERROR * F / 0.12, rel=0.1)


def test_pose_model_explains_the_new_poses(rig):
    """The raw left mean moves beyond its limit with the new poses; the pose model predicts it, so the
    right calibration holds. Without the model the same check says recalibrate."""
    cal, new = rig
    a = check_loaded(new, cal).arms["PSM1"]
    assert abs(a.bias["left_x"]["z"]) > BIAS_Z["left_x"] and abs(a.bias["left_x_pose"]["z"]) < EXPLAINED_Z
    assert a.holds is True and "what the kinematics' error at these poses predicts" in a.verdict, a.verdict
    assert check_loaded(new, _without_pose_model(cal)).arms["PSM1"].holds is False


def test_change_hidden_by_the_new_poses_is_flagged(rig):
    """A calibration moved by the raw mean's pose shift (0.6 mm): the raw left mean is back at the band's,
    the pose-corrected one is off, and the verdict says so."""
    cal, new = rig
    shift_px = check_loaded(new, cal).arms["PSM1"].bias["left_x"]["shift_px"]
    moved = check_loaded(new, _moved(cal, shift_px * 0.12 / F)).arms["PSM1"]
    assert abs(moved.bias["left_x"]["z"]) < 2 and abs(moved.bias["left_x_pose"]["z"]) > BIAS_Z["left_x_pose"]
    assert moved.holds is False and "left x at these poses" in moved.verdict, moved.verdict


def test_pose_model_scales_with_the_working_size(rig):
    cal, _ = rig
    half = band_at(cal, "PSM1", (320, 256))["bias"]["pose"]["left_x"]
    full = cal.arms["PSM1"].extra["reprojection"]["bias"]["pose"]["left_x"]
    assert half["coef_px"] == pytest.approx(np.asarray(full["coef_px"]) / 2)
    assert half["cov_px2"] == pytest.approx(np.asarray(full["cov_px2"]) / 4)
    assert half["scale_m"] == full["scale_m"] and half["residual"]["se_px"] == pytest.approx(full["residual"]["se_px"] / 2)


def test_band_without_a_pose_model_is_tested_raw_and_says_so(rig):
    cal, new = rig
    res = check_loaded(new, _without_pose_model(cal))
    assert "left_x" in res.arms["PSM1"].bias and "left_x_pose" not in res.arms["PSM1"].bias
    assert any("no pose model" in n for n in res.notes)
    assert not any("no pose model" in n for n in check_loaded(new, cal).notes)


def test_a_model_unsure_of_far_poses_explains_nothing():
    """No kinematic error, noisy labels over a narrow workspace, new poses 30-50 mm away: the line's
    prediction there is unsure, so a 1 mm change that the raw mean sees is still flagged."""
    own = recording(0, (-0.004, 0.004), scale_error=0.0, noise_px=6.0)
    cal = Calibration.from_transforms({"PSM1": np.eye(4)}, method="truth")
    cal.arms["PSM1"].extra["reprojection"] = calibration_band(own, "PSM1", np.eye(4), np.arange(N))
    new = recording(1, (0.03, 0.05), scale_error=0.0, noise_px=6.0)
    moved = check_loaded(new, _moved(cal, 0.001)).arms["PSM1"]
    assert abs(moved.bias["left_x"]["z"]) > BIAS_Z["left_x"]
    assert moved.bias["left_x_pose"]["prediction_se_px"] > abs(moved.bias["left_x_pose"]["predicted_shift_px"]) / 2
    assert moved.holds is False and "left x against" in moved.verdict, moved.verdict
