"""check: the per-frame measure by hand, the band's rescaling, trend and change point on made-up series,
and on a twin the true transform holding while a 3 mm shift is flagged (library and command, exit codes)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from surgcalib.calib.reprojection import calibration_band, tip_reprojection_px
from surgcalib.cli import app, load_commands
from surgcalib.data import (
    Calibration,
    load_recording,
    read_calibration,
    write_calibration,
)
from surgcalib.errors import DataError
from surgcalib.eval.check import band_at, check, trend

K = np.array([[500.0, 0, 200.0], [0, 500.0, 150.0], [0, 0, 1]])


def _band(p50=2.0, p95=4.0, size=(640, 512)):
    return {"size": list(size), "n_frames": 50, "mean_px": p50, "p50_px": p50, "p75_px": 3.0, "p90_px": 3.5,
            "p95_px": p95}


def test_tip_reprojection_by_hand():
    """Tool-tip frame at 10 cm on the optical axis, jaw closed: both tips project to (200, 150 + 500 L / z)."""
    cp = np.tile(np.eye(4), (3, 1, 1))
    cp[:, 2, 3] = 0.1
    from surgcalib.kinematics.tips import predict_tips

    uv = predict_tips(np.eye(4), cp, None)
    u0 = np.stack([K[0, 0] * uv[..., 0] / uv[..., 2] + K[0, 2], K[1, 1] * uv[..., 1] / uv[..., 2] + K[1, 2]], -1)
    obs = u0.copy()
    obs[0] += [3.0, 4.0]                     # both tips 5 px off
    obs[1, 0] = np.nan                       # one tip missing: the other one 2 px off
    obs[1, 1] += [0.0, 2.0]
    obs[2] = np.nan                          # nothing observed
    e = tip_reprojection_px(np.eye(4), cp, None, np.ones(3, bool), obs, K, None)
    assert e[0] == pytest.approx(5.0)
    assert e[1] == pytest.approx(2.0)
    assert np.isnan(e[2])
    swapped = obs[[0]][:, ::-1]              # another labeller's tip ids: the same error
    assert tip_reprojection_px(np.eye(4), cp[:1], None, np.ones(1, bool), swapped, K, None)[0] == pytest.approx(5.0)
    assert np.isnan(tip_reprojection_px(np.eye(4), cp[:1], None, np.zeros(1, bool), obs[:1], K, None)[0])


def test_band_rescaled_and_missing_band_named():
    cal = Calibration.from_transforms({"PSM1": np.eye(4), "PSM3": np.eye(4)})
    cal.arms["PSM1"].extra["reprojection"] = _band()
    b = band_at(cal, "PSM1", (320, 256))
    assert b["p95_px"] == pytest.approx(2.0) and b["p50_px"] == pytest.approx(1.0) and b["size"] == [320, 256]
    with pytest.raises(DataError, match=r"arms.PSM3.reprojection"):
        band_at(cal, "PSM3", (640, 512))


def test_trend_finds_a_step_and_not_noise():
    rng = np.random.default_rng(0)
    frames = np.arange(300)
    flat = 2.0 + rng.normal(0, 0.5, 300).clip(-1.5)
    t = trend(frames, flat, _band())
    assert t.change_frame is None and t.direction == "steady"
    step = flat + np.where(frames >= 200, 12.0, 0.0)
    t = trend(frames, step, _band())
    assert abs(t.change_frame - 200) <= 2 and t.after_px > t.before_px + 10
    assert "growing since frame" in t.describe()
    drift = flat + frames * 0.05
    t = trend(frames, drift, _band())
    assert t.direction == "growing" and t.slope_px_per_100 == pytest.approx(5.0, abs=0.5)


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    """Two 80-frame twin videos without images (labels, kinematics, truth), no kinematic error, a lag of 4
    frames and no lag file; a calibration of the true T_cam_base with its band measured on video 0."""
    from surgcalib.data.synth import write_twin

    root = tmp_path_factory.mktemp("check_twin")
    write_twin(root, videos=[0, 1], frames=80, size=(640, 512), seed=3, noise="none", images=False,
               progress=False, threads=1, lag=4)
    truth = json.loads((root / "000000" / "ground_truth.json").read_text())
    Ts = {a: np.asarray(truth["arms"][a]["T_cam_base"]) for a in truth["arms"]}
    lag = int(truth["lag"])
    rec = load_recording(root, 0, size=(640, 512), undistort=True, lag=lag)
    cal = Calibration.from_transforms(Ts, method="truth", data={"video": 0, "lag": dict.fromkeys(Ts, lag)})
    for a in rec.arms:
        cal.arms[a].extra["reprojection"] = calibration_band(rec, a, Ts[a], np.arange(rec.n_frames))
    good = write_calibration(root / "good.json", cal)
    shifted = Calibration.from_transforms({a: T.copy() for a, T in Ts.items()}, method="shifted")
    for a in rec.arms:
        shifted.arms[a].T_cam_base[0, 3] += 0.003
        shifted.arms[a].extra = dict(cal.arms[a].extra)
    bad = write_calibration(root / "shifted.json", shifted)
    return root, good, bad, lag


def test_true_transform_holds_and_shift_is_flagged(twin, tmp_path):
    root, good, bad, lag = twin
    res = check(root, 1, good, lag=lag, out=tmp_path / "good")
    assert res.holds is True, [a.verdict for a in res.arms.values()]
    for a in res.arms.values():
        assert a.verdict.startswith(f"{a.arm} holds:") and a.level_px <= a.limit_px
    assert (tmp_path / "good" / "check.md").is_file() and (tmp_path / "good" / "check_PSM1.png").is_file()
    saved = json.loads((tmp_path / "good" / "check.json").read_text())
    assert saved["holds"] is True and saved["arms"]["PSM1"]["n_frames"] == len(res.arms["PSM1"].frames)
    res = check(root, 1, bad, lag=lag)
    assert res.holds is False
    for a in res.arms.values():
        assert a.verdict.startswith(f"recalibrate {a.arm}:") and a.level_px > 2 * a.limit_px
        assert "poorly conditioned" not in a.verdict
    cal = read_calibration(bad)
    cal.arms["PSM1"].extra["well_posed"] = False
    assert "calibration's own fit was poorly conditioned" in check(root, 1, cal, lag=lag).arms["PSM1"].verdict


def test_cli_exit_codes(twin, tmp_path):
    root, good, bad, lag = twin
    load_commands()
    runner = CliRunner()
    ok = runner.invoke(app, ["check", str(root), "--video", "1", "-c", str(good), "--lag", str(lag)])
    assert ok.exit_code == 0, ok.output
    assert "PSM1 holds" in ok.output
    fail = runner.invoke(app, ["check", str(root), "--video", "1", "-c", str(bad), "--lag", str(lag),
                               "--arms", "PSM1"])
    assert fail.exit_code == 3 and "recalibrate PSM1" in fail.output
    few = runner.invoke(app, ["check", str(root), "--video", "1", "-c", str(good), "--lag", str(lag),
                              "--frames", "0:5"])
    assert few.exit_code == 1 and "not checked" in few.output
    usage = runner.invoke(app, ["check", str(root), "--video", "1", "-c", str(good), "--lag", "soon"])
    assert usage.exit_code == 2
    missing = runner.invoke(app, ["check", str(root), "--video", "1", "-c", str(tmp_path / "none.json")])
    assert missing.exit_code == 1 and "calibration file not found" in missing.output


def test_lag_of_the_new_recording(twin):
    """Without a lag file the recording is paired at 0 and the check says the calibration video had 4;
    ``lag="estimate"`` applies the recording's own where the estimate is confident, else 0."""
    root, good, _, lag = twin
    res = check(root, 1, good, arms=["PSM1"])
    assert res.lag == {"PSM1": 0} and any("lag was 4 frames" in n for n in res.notes)
    res = check(root, 1, good, lag="estimate")
    applied = [a for a in res.lag if f"{a}: lag estimated +4 frames, applied" in res.notes]
    assert applied, res.notes
    assert all(res.lag[a] == (lag if a in applied else 0) for a in res.lag)
    assert all(res.arms[a].holds for a in applied)


def test_detections_with_and_without_the_right_view(twin, tmp_path):
    """A detections file for the left view alone gives a left-only check (said in the notes); with the
    right view's file the disparity is tested too, as with the labels."""
    root, good, _, lag = twin
    left, right = root / "000001" / "keypoints_left.yaml", root / "000001" / "keypoints_right.yaml"
    mono = check(root, 1, good, keypoints=left, lag=lag, arms=["PSM3"])
    assert mono.arms["PSM3"].views == "left" and "disparity_x" not in mono.arms["PSM3"].bias
    assert any("this recording has no right keypoints" in n for n in mono.notes)
    both = check(root, 1, good, keypoints=left, keypoints_right=right, lag=lag, arms=["PSM3"])
    assert both.arms["PSM3"].views == "stereo" and both.holds is True, both.arms["PSM3"].verdict
    assert check(root, 1, good, lag=lag, arms=["PSM3"]).arms["PSM3"].views == "stereo"
    load_commands()
    out = CliRunner().invoke(app, ["check", str(root), "--video", "1", "-c", str(good), "--lag", str(lag),
                                   "--arms", "PSM3", "--keypoints", str(left), "--keypoints-right", str(right),
                                   "--out", str(tmp_path / "o")])
    assert out.exit_code == 0, out.output
    assert "| stereo | left_x" in (tmp_path / "o" / "check.md").read_text()
