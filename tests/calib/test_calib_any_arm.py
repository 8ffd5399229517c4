"""A lab's own recording: PSM1 + PSM2, no labels (keypoints from a file), the dVRK's own arm/tool JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from surgcalib.calib.sources import kinematics_from_files
from surgcalib.cli import load_commands
from surgcalib.data import load_recording, read_calibration
from surgcalib.errors import ConfigError, DataError
from surgcalib.kinematics import PSM

runner = CliRunner()


def _pivot_errors(root, cal, arm):
    """Mean distance (m) of the reported jaw pivots mapped by ``cal`` and by the identity to the true ones."""
    gt = json.loads((root / "000000" / "ground_truth.json").read_text())["arms"][arm]
    true = np.array(gt["frames"]["T_cam_tip"])[:, :3, 3]
    rep = load_recording(root, 0).cp[arm][:, :3, 3]
    T = cal.arms[arm].T_cam_base
    return (np.linalg.norm(rep @ T[:3, :3].T + T[:3, 3] - true, axis=1).mean(),
            np.linalg.norm(rep - true, axis=1).mean())


def _calibrate(root, out, *extra):
    return runner.invoke(load_commands(), ["calibrate", str(root), "--video", "0", "--out", str(out),
                                           "--method", "pnp-kabsch", *extra])


def test_psm2_without_labels_calibrates_from_a_keypoint_file(unlabelled_psm2_twin, tmp_path):
    root, det = unlabelled_psm2_twin
    rec = load_recording(root, 0)
    assert rec.arms == ("PSM1", "PSM2") and not rec.has_labels
    r = _calibrate(root, tmp_path / "cal", "--keypoints", str(det))
    assert r.exit_code == 0, r.output
    cal = read_calibration(tmp_path / "cal" / "calibration.json")
    assert sorted(cal.arms) == ["PSM1", "PSM2"]
    assert cal.extra["kinematics"] == {"PSM1": "Classic PSM + LND 400006", "PSM2": "Classic PSM + LND 400006"}
    err, naive = _pivot_errors(root, cal, "PSM2")
    assert err < 0.5 * naive and err < 0.015
    assert (tmp_path / "cal" / "dvrk_base_frame_PSM2.json").is_file()


def test_calibrating_from_missing_labels_says_so_and_leaves_no_folder(unlabelled_psm2_twin, tmp_path):
    root, _ = unlabelled_psm2_twin
    r = _calibrate(root, tmp_path / "cal")
    assert r.exit_code == 1
    assert "000000: no keypoints_left.yaml: calibrate with --keypoints labels" in r.output
    assert not (tmp_path / "cal").exists()


def test_the_dvrks_own_classic_files_give_the_builtin_result(unlabelled_psm2_twin, tmp_path, shared_dir):
    root, det = unlabelled_psm2_twin
    dvrk = shared_dir / "dvrk"
    r = _calibrate(root, tmp_path / "own", "--keypoints", str(det), "--arm-json", str(dvrk / "PSM.json"),
                   "--tool-json", str(dvrk / "LARGE_NEEDLE_DRIVER_400006.json"))
    assert r.exit_code == 0, r.output
    r = _calibrate(root, tmp_path / "builtin", "--keypoints", str(det))
    assert r.exit_code == 0, r.output
    own, builtin = (read_calibration(tmp_path / d / "calibration.json") for d in ("own", "builtin"))
    for arm in ("PSM1", "PSM2"):
        np.testing.assert_allclose(own.arms[arm].T_cam_base, builtin.arms[arm].T_cam_base, atol=1e-9)
    assert own.extra["kinematics"]["PSM2"] == "PSM.json + LARGE_NEEDLE_DRIVER_400006.json"


def test_per_arm_files_reach_each_arms_model(unlabelled_psm2_twin, tmp_path, shared_dir, monkeypatch):
    from surgcalib.calib import pipeline
    from surgcalib.calib.config import CalibConfig
    from surgcalib.calib.run import run_calibration
    from surgcalib.calib.state import ArmContext

    root, det = unlabelled_psm2_twin
    dvrk = shared_dir / "dvrk"
    si, lnd = dvrk / "PSM_Si.json", dvrk / "LARGE_NEEDLE_DRIVER_420006.json"
    r = _calibrate(root, tmp_path / "si", "--keypoints", str(det), "--arm-json", f"PSM2={si},{dvrk / 'PSM.json'}",
                   "--tool-json", f"PSM2={lnd},{dvrk / 'LARGE_NEEDLE_DRIVER_400006.json'}")
    assert r.exit_code == 0, r.output
    cal = read_calibration(tmp_path / "si" / "calibration.json")
    assert cal.extra["kinematics"] == {"PSM1": "PSM.json + LARGE_NEEDLE_DRIVER_400006.json",
                                       "PSM2": "PSM_Si.json + LARGE_NEEDLE_DRIVER_420006.json"}
    # each arm's stages run with its own model
    seen = {}

    def context(recording, inputs, frames, cfg, psm, *args, **kw):
        seen[inputs.arm] = psm.name
        return ArmContext(recording, inputs, frames, cfg, psm, *args, **kw)

    monkeypatch.setattr(pipeline, "ArmContext", context)
    run_calibration(root, 0, tmp_path / "api", keypoints=str(det), config=CalibConfig(method="pnp-kabsch"),
                    arm_json=f"PSM2={si}", tool_json=f"PSM2={lnd}", plots=False)
    assert seen == {"PSM1": "Classic PSM + LND 400006", "PSM2": "PSM_Si.json + LARGE_NEEDLE_DRIVER_420006.json"}
    models = kinematics_from_files(f"PSM2={si}", f"PSM2={lnd}", ["PSM1", "PSM2"])
    assert list(models) == ["PSM2"]
    q = np.array([0.1, -0.2, 0.12, 0.3, 0.2, -0.1])
    np.testing.assert_allclose(models["PSM2"].measured_cp(q).numpy(), PSM.si_lnd().measured_cp(q).numpy(), atol=1e-12)


def test_kinematics_files_refuse_what_does_not_go_together(unlabelled_psm2_twin, tmp_path, shared_dir):
    root, det = unlabelled_psm2_twin
    arm = shared_dir / "dvrk" / "PSM.json"
    with pytest.raises(ConfigError, match="--arm-json gives PSM1 a file but --tool-json does not"):
        kinematics_from_files(str(arm), None, ["PSM1"])
    with pytest.raises(ConfigError, match="PSM3 is not an arm of this calibration"):
        kinematics_from_files(f"PSM3={arm}", f"PSM3={arm}", ["PSM1", "PSM2"])
    with pytest.raises(ConfigError, match="at most one file without an arm name"):
        kinematics_from_files(f"{arm},{arm}", str(arm), ["PSM1"])
    r = _calibrate(root, tmp_path / "bad", "--keypoints", str(det), "--arm-json", str(tmp_path / "nope.json"),
                   "--tool-json", str(arm))
    assert r.exit_code == 2 and "nope.json" in r.output and not (tmp_path / "bad").exists()


def test_evaluate_and_segment_from_labels_name_the_missing_file(unlabelled_psm2_twin, tmp_path):
    root, det = unlabelled_psm2_twin
    r = _calibrate(root, tmp_path / "cal", "--keypoints", str(det))
    assert r.exit_code == 0, r.output
    r = runner.invoke(load_commands(), ["evaluate", str(root), "-c", str(tmp_path / "cal" / "calibration.json"),
                                        "--videos", "0", "--out", str(tmp_path / "report")])
    assert r.exit_code == 1 and "no keypoints_left.yaml: evaluate needs the recording's keypoint labels" in r.output
    assert not (tmp_path / "report").exists()
    r = runner.invoke(load_commands(), ["segment", str(root), "--video", "0", "--checkpoint", str(tmp_path / "s.pt"),
                                        "--out", str(tmp_path / "masks")])
    assert r.exit_code == 1 and "no keypoints_left.yaml: segment --prompts labels" in r.output
    assert not (tmp_path / "masks").exists()


def test_lag_from_a_keypoint_file_on_a_recording_without_labels(unlabelled_psm2_twin, tmp_path):
    root, det = unlabelled_psm2_twin
    r = runner.invoke(load_commands(), ["lag", str(root), "--video", "0", "--max-lag", "3"])
    assert r.exit_code == 1 and "no keypoints_left.yaml: lag from the labels" in r.output
    r = runner.invoke(load_commands(), ["lag", str(root), "--video", "0", "--max-lag", "3", "--keypoints", str(det),
                                        "--out", str(tmp_path / "lag.json")])
    assert r.exit_code == 0, r.output
    assert "PSM2: lag" in r.output and json.loads((tmp_path / "lag.json").read_text())["lags"].keys() == {"PSM1", "PSM2"}
    rec = load_recording(root, 0)
    with pytest.raises(DataError, match=r"left keypoints of shape \(2, 3\)"):
        rec.with_keypoints(np.zeros((2, 3)))


def test_the_surgcalib_method_calibrates_psm2_on_a_tiny_clip(tmp_path):
    from surgcalib.calib.config import CalibConfig
    from surgcalib.calib.run import run_calibration
    from surgcalib.data.synth import write_twin

    small = {"render_size": [160, 128], "threads": 1, "model": {"n_gaussians": 1000},
             "phase1": {"epochs": 2, "steps": 2}, "phase2": {"max_iters": 3, "patience": 2},
             "optim": {"batch_size": 12}, "handeye": {"select": True}}
    root = tmp_path / "twin"
    write_twin(root, videos=[0], frames=24, size=(320, 256), seed=2, arms=("PSM1", "PSM2"), fps=6.0,
               progress=False, threads=1)
    res = run_calibration(root, 0, tmp_path / "cal", arms=["PSM2"], config=CalibConfig().updated(small, "small"),
                          size=(320, 256), frames="0:24:2", plots=False)
    r = res.result.arms["PSM2"]
    assert r.renders > 0 and not res.result.failed
    err, naive = _pivot_errors(root, read_calibration(res.calibration), "PSM2")
    assert err < 0.2 * naive and err < 0.01, (err, naive)
