"""check with the right view, on a synthetic stereo rig: a 3 mm shift along the viewing ray is flagged
through the disparity and not by the left view alone; the true transform holds; a band without the right
view or without signed residuals (an older calibration.json) still checks, left-only, and says so."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from surgcalib.calib.reprojection import bias, calibration_band, tip_residuals
from surgcalib.data import Calibration
from surgcalib.data.stereo import StereoCamera
from surgcalib.data.surgpose import N_KEYPOINT_IDS, TIP_IDS
from surgcalib.eval.check import check_loaded
from surgcalib.kinematics.tips import predict_tips

K = np.array([[800.0, 0, 320.0], [0, 800.0, 256.0], [0, 0, 1]])
CAMERA = StereoCamera(K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-0.006, 0.0, 0.0]), (640, 512))
N = 200


def _project(X: np.ndarray) -> np.ndarray:
    return X[..., :2] / X[..., 2:] * K[0, 0] + K[:2, 2]


def recording(seed: int) -> SimpleNamespace:
    """A recording of PSM1 with the true ``T_cam_base = I``: tool positions mirrored about the optical axis
    (frame pairs), a smooth pose-dependent kinematic error (1 mm), labels with 1 px noise in both views."""
    rng = np.random.default_rng(seed)
    half = np.column_stack([rng.uniform(-0.03, 0.03, (N // 2, 2)), rng.uniform(0.10, 0.14, N // 2)])
    pos = np.repeat(half, 2, axis=0)
    pos[1::2, :2] *= -1
    cp = np.tile(np.eye(4), (N, 1, 1))
    cp[:, :3, 3] = pos
    jaw = np.full(N, 0.5)
    walk = np.cumsum(rng.normal(0, 1, (N, 3)), axis=0)
    drift = (walk - walk.mean(0)) / walk.std(0) * 1e-3
    true_cp = cp.copy()
    true_cp[:, :3, 3] += drift
    tips = predict_tips(np.eye(4), true_cp, jaw)
    kp = {side: np.full((N, N_KEYPOINT_IDS, 2), np.nan) for side in ("left", "right")}
    ids = np.asarray(TIP_IDS["PSM1"]) - 1
    kp["left"][:, ids] = _project(tips) + rng.normal(0, 1.0, (N, 2, 2))
    kp["right"][:, ids] = _project(tips + CAMERA.T) + rng.normal(0, 1.0, (N, 2, 2))
    return SimpleNamespace(arms=("PSM1",), cp={"PSM1": cp}, jaw={"PSM1": jaw}, valid={"PSM1": np.ones(N, bool)},
                           kp_left=kp["left"], kp_right=kp["right"], camera=CAMERA, size=(640, 512),
                           lag={"PSM1": 0}, n_frames=N, video=1, report=SimpleNamespace(lag_source="lag file"))


@pytest.fixture(scope="module")
def rig():
    """The calibration of the true transform with its band on its own video (seed 0), a new video (seed 1)."""
    own = recording(0)
    cal = Calibration.from_transforms({"PSM1": np.eye(4)}, method="truth")
    cal.arms["PSM1"].extra["reprojection"] = calibration_band(own, "PSM1", np.eye(4), np.arange(N))
    return cal, recording(1)


def _with(cal: Calibration, T: np.ndarray, band_edit=None) -> Calibration:
    out = Calibration.from_transforms({"PSM1": T}, method="changed")
    band = dict(cal.arms["PSM1"].extra["reprojection"])
    out.arms["PSM1"].extra["reprojection"] = band_edit(band) if band_edit else band
    return out


def _along_ray() -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = 0.003
    return T


def _left_only(band: dict) -> dict:
    band.pop("right")
    band["bias"] = {k: v for k, v in band["bias"].items() if not k.startswith(("right", "disparity"))}
    return band


def test_band_records_both_views(rig):
    cal, _ = rig
    b = cal.arms["PSM1"].extra["reprojection"]
    assert b["right"]["n_frames"] == N and b["right"]["p95_px"] > b["right"]["p50_px"] > 0
    for k in ("left_x", "left_y", "right_x", "right_y", "disparity_x", "disparity_y"):
        assert b["bias"][k]["n_frames"] == N and b["bias"][k]["se_px"] > 0
        assert abs(b["bias"][k]["mean_px"]) < 4 * b["bias"][k]["se_px"] + 0.05


def test_along_ray_flagged_with_stereo_not_left_only(rig):
    cal, new = rig
    right = check_loaded(new, cal).arms["PSM1"]
    assert right.holds is True and right.views == "stereo", right.verdict
    assert right.verdict.startswith("PSM1 holds:") and "no bias" in right.verdict
    shifted = check_loaded(new, _with(cal, _along_ray())).arms["PSM1"]
    assert shifted.holds is False and shifted.verdict.startswith("recalibrate PSM1:"), shifted.verdict
    assert "disparity" in shifted.verdict and shifted.level_px <= shifted.limit_px
    assert shifted.bias["disparity_x"]["shift_px"] == pytest.approx(800 * 0.006 * 0.003 / 0.12 ** 2, rel=0.3)
    left = check_loaded(new, _with(cal, _along_ray(), _left_only))
    assert left.arms["PSM1"].holds is True and left.arms["PSM1"].views == "left", left.arms["PSM1"].verdict
    assert any("left-only check (the calibration's band has no right view)" in n for n in left.notes)


def test_recording_without_right_keypoints_is_left_only(rig):
    cal, new = rig
    mono = SimpleNamespace(**{**vars(new), "kp_right": np.full_like(new.kp_right, np.nan)})
    res = check_loaded(mono, _with(cal, _along_ray()))
    assert res.arms["PSM1"].views == "left" and res.arms["PSM1"].holds is True
    assert any("this recording has no right keypoints" in n for n in res.notes)


def test_old_band_without_bias_still_checks(rig):
    cal, new = rig
    def old(band):
        return {k: v for k, v in band.items() if k not in ("right", "bias")}

    res = check_loaded(new, _with(cal, np.eye(4), old))
    assert res.holds is True and res.arms["PSM1"].views == "level only" and not res.arms["PSM1"].bias
    assert any("no signed residuals" in n and "left view's error level and trend only" in n for n in res.notes)
    lateral = np.eye(4)
    lateral[0, 3] = 0.003
    assert check_loaded(new, _with(cal, lateral, old)).holds is False


def test_signed_residual_and_block_error_by_hand():
    """Tips 5 px right and 2 px down of the prediction -> residual (5, 2) in the left view, and in a right
    camera 6 mm to the side the same; the block standard error is that of the block means."""
    cp = np.tile(np.eye(4), (2, 1, 1))
    cp[:, 2, 3] = 0.1
    pred = predict_tips(np.eye(4), cp, np.full(2, 0.5))
    obs = _project(pred) + [5.0, 2.0]
    obs[1, 0] = np.nan
    e, r = tip_residuals(np.eye(4), cp, np.full(2, 0.5), np.ones(2, bool), obs, K, None)
    assert r == pytest.approx(np.array([[5.0, 2.0], [5.0, 2.0]])) and e == pytest.approx([np.hypot(5, 2)] * 2)
    obs_r = _project(pred + CAMERA.T) + [5.0, 2.0]
    _, r_r = tip_residuals(np.eye(4), cp, np.full(2, 0.5), np.ones(2, bool), obs_r, K, None, CAMERA.R, CAMERA.T)
    assert r_r == pytest.approx(np.array([[5.0, 2.0], [5.0, 2.0]]))
    values = np.repeat([1.0, 2.0, 3.0, 6.0], 20)
    b = bias(values, 20)
    assert b["mean_px"] == pytest.approx(3.0) and b["n_blocks"] == 4
    assert b["se_px"] == pytest.approx(np.std([1, 2, 3, 6], ddof=1) / 2)
