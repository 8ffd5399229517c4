"""The dVRK output: the base-frame algebra (the dVRK prepends base-frame to the whole chain), the files
it reads (recorded base frames, import.json) and writes (console and suj-fixed forms), and a twin
recording whose recorded base frame is known, calibrated with and without it."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from surgcalib.calib.dvrk_output import (
    ASSUMED_NO_BASE_FRAME,
    DvrkOptions,
    console_snippet,
    plan_dvrk_output,
    read_base_frames,
    recorded_cp_kind,
    suj_fixed_entry,
)
from surgcalib.cli import load_commands
from surgcalib.data import load_recording
from surgcalib.data.calibration_file import (
    ArmCalibration,
    Calibration,
    read_calibration,
    write_calibration,
)
from surgcalib.errors import ConfigError, DataError
from surgcalib.geometry.se3 import so3_exp
from surgcalib.kinematics import PSM

FLIP = np.diag([-1.0, -1.0, 1.0, 1.0])


def rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = so3_exp(torch.tensor(rotvec, dtype=torch.float64)).numpy()
    T[:3, 3] = t
    return T


#: a set-up-joint-like base frame: 40 degrees and 25 cm from the arm's own base
B_SUJ = rigid([0.3, -0.5, 0.4], [0.12, -0.18, 0.09])


def test_pasted_base_frame_maps_local_poses_to_the_camera():
    """measured_cp = B @ local, T_cam_base maps measured_cp's frame: the base frame to paste is
    diag(-1,-1,1,1) @ T_cam_base @ B, and the dVRK then reports base_frame @ local in the dVRK camera."""
    T_cam_local = rigid([2.0, 0.3, -0.4], [0.05, -0.02, 0.1])
    local = [rigid([0.1 * k, -0.2, 0.05 * k], [0.01 * k, 0.02, 0.12]) for k in range(5)]
    T_cam_base = T_cam_local @ np.linalg.inv(B_SUJ)  # what a calibration against B @ local estimates
    arm = ArmCalibration(T_cam_base, recorded_base_frame=B_SUJ)
    for L in local:
        np.testing.assert_allclose(T_cam_base @ (B_SUJ @ L), T_cam_local @ L, atol=1e-12)
        np.testing.assert_allclose(FLIP @ arm.dvrk_base_frame @ L, T_cam_local @ L, atol=1e-12)
    naive = ArmCalibration(T_cam_base)  # no recorded base frame: only right if B was the identity
    np.testing.assert_allclose(naive.dvrk_base_frame, FLIP @ T_cam_base)
    assert np.abs(naive.dvrk_base_frame - arm.dvrk_base_frame).max() > 0.1


def test_snippets_are_the_forms_dvrk_files_take():
    F = rigid([0.1, 0.2, 0.3], [0.01, 0.02, 0.03])
    snip = console_snippet(F, "jhu_daVinci")
    assert list(snip) == ["base-frame"] and list(snip["base-frame"]) == ["reference-frame", "transform"]
    assert snip["base-frame"]["reference-frame"] == "jhu_daVinci"
    np.testing.assert_allclose(snip["base-frame"]["transform"], F)
    ecm = rigid([0.0, 0.4, 0.0], [0.0, 0.0, 0.05])
    entry = suj_fixed_entry("PSM2", F, ecm)
    assert list(entry) == ["name", "measured_cp"] and entry["name"] == "PSM2"
    np.testing.assert_allclose(entry["measured_cp"], ecm @ F)


def test_calibration_file_keeps_the_recorded_base_frame_and_reads_old_files(tmp_path):
    T = rigid([0.2, 0.1, -0.3], [0.01, -0.02, 0.15])
    cal = Calibration.from_transforms({"PSM1": T, "PSM2": T}, method="pnp-kabsch")
    cal.arms["PSM1"].recorded_base_frame = B_SUJ
    cal.arms["PSM1"].base_frame_assumption = "recorded"
    cal.arms["PSM2"].base_frame_assumption = ASSUMED_NO_BASE_FRAME
    path = write_calibration(tmp_path / "calibration.json", cal)
    obj = json.loads(path.read_text())
    np.testing.assert_allclose(obj["arms"]["PSM1"]["dvrk_base_frame"], FLIP @ T @ B_SUJ)
    np.testing.assert_allclose(obj["arms"]["PSM2"]["dvrk_base_frame"], FLIP @ T)
    assert "recorded_base_frame" not in obj["arms"]["PSM2"]
    back = read_calibration(path)
    np.testing.assert_allclose(back.arms["PSM1"].recorded_base_frame, B_SUJ)
    assert back.arms["PSM1"].base_frame_assumption == "recorded" and back.arms["PSM2"].recorded_base_frame is None
    assert back.arms["PSM1"].extra == {} and back.to_dict() == obj
    old = tmp_path / "old.json"  # written before the recorded base frame existed
    old.write_text(json.dumps({"arms": {"PSM1": {"T_cam_base": T.tolist(), "dvrk_base_frame": (FLIP @ T).tolist()}}}))
    arm = read_calibration(old).arms["PSM1"]
    assert arm.recorded_base_frame is None and arm.base_frame_assumption is None
    np.testing.assert_allclose(arm.dvrk_base_frame, FLIP @ T)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"arms": {"PSM1": {"T_cam_base": T.tolist(), "recorded_base_frame": [[1, 0], [0, 1]]}}}))
    with pytest.raises(DataError, match=r"bad.json: arm 'PSM1': recorded_base_frame must be 4x4"):
        read_calibration(bad)


def test_recorded_base_frames_in_every_accepted_form(tmp_path):
    B2 = rigid([0.0, 0.1, 0.0], [0.0, 0.05, 0.0])
    forms = {
        "list.json": B_SUJ.tolist(),
        "object.json": {"reference-frame": "ECM", "transform": B_SUJ.tolist()},
        "wrapped.json": {"base-frame": {"reference-frame": "ECM", "transform": B_SUJ.tolist()}},
    }
    for name, obj in forms.items():
        (tmp_path / name).write_text(json.dumps(obj))
        np.testing.assert_allclose(read_base_frames(tmp_path / name, ["PSM1"])["PSM1"].T, B_SUJ)
    assert read_base_frames(tmp_path / "object.json", ["PSM1"])["PSM1"].reference == "ECM"
    (tmp_path / "map.json").write_text(json.dumps({"PSM1": B_SUJ.tolist(),
                                                   "PSM2": {"reference_frame": "ECM", "transform": B2.tolist()}}))
    both = read_base_frames(tmp_path / "map.json", ["PSM1", "PSM2"])
    np.testing.assert_allclose(both["PSM2"].T, B2)
    console = ('/* console */ {"arms": [{"name": "PSM1", "type": "PSM", // a comment\n'
               ' "base-frame": {"reference-frame": "ECM", "transform": ' + json.dumps(B2.tolist()) + '}},'
               ' {"name": "MTML"}]}')
    (tmp_path / "console.json").write_text(console)
    np.testing.assert_allclose(read_base_frames(tmp_path / "console.json", ["PSM1"])["PSM1"].T, B2)


def test_recorded_base_frame_errors_name_the_file_and_the_arm(tmp_path):
    one = tmp_path / "one.json"
    one.write_text(json.dumps(B_SUJ.tolist()))
    with pytest.raises(ConfigError, match=r"one.json: holds one base frame but 2 arms"):
        read_base_frames(one, ["PSM1", "PSM2"])
    (tmp_path / "map.json").write_text(json.dumps({"PSM1": B_SUJ.tolist()}))
    with pytest.raises(ConfigError, match=r"map.json: no base frame for PSM2 \(it has: PSM1\)"):
        read_base_frames(tmp_path / "map.json", ["PSM1", "PSM2"])
    sheared = B_SUJ.copy()
    sheared[0, 1] += 0.2
    (tmp_path / "shear.json").write_text(json.dumps({"PSM1": {"transform": sheared.tolist()}}))
    with pytest.raises(ConfigError, match=r"shear.json: PSM1.transform: the transform's rotation block"):
        read_base_frames(tmp_path / "shear.json", ["PSM1"])
    (tmp_path / "syntax.json").write_text('{"PSM1":\n  [[1, 0, 0, 0],, ]}')
    with pytest.raises(ConfigError, match=r"syntax.json: invalid JSON at line 2"):
        read_base_frames(tmp_path / "syntax.json", ["PSM1"])
    with pytest.raises(ConfigError, match=r"missing.json: cannot read"):
        read_base_frames(tmp_path / "missing.json", ["PSM1"])


def test_import_json_says_whether_a_base_frame_is_needed(tmp_path):
    assert recorded_cp_kind(tmp_path) is None
    plan = plan_dvrk_output(tmp_path, ["PSM1"])
    assert plan.arms["PSM1"].recorded is None and plan.arms["PSM1"].assumption == ASSUMED_NO_BASE_FRAME
    (tmp_path / "import.json").write_text(json.dumps({"cp": "local", "topics": {}}))
    plan = plan_dvrk_output(tmp_path, ["PSM1"])
    assert plan.arms["PSM1"].recorded is None and "local/measured_cp" in plan.arms["PSM1"].assumption
    bf = tmp_path / "bf.json"
    bf.write_text(json.dumps(B_SUJ.tolist()))
    with pytest.raises(ConfigError, match=r"import.json says the poses are local"):
        plan_dvrk_output(tmp_path, ["PSM1"], DvrkOptions(recorded_base_frame=bf))
    (tmp_path / "import.json").write_text(json.dumps({"cp": "world"}))
    with pytest.raises(DataError, match=r"import.json: 'cp' is 'world'"):
        recorded_cp_kind(tmp_path)


# --- a twin recording whose measured_cp had a known base frame -----------------------------------------

def _true_tip_poses(root, arm) -> np.ndarray:
    gt = json.loads((root / "000000" / "ground_truth.json").read_text())["arms"][arm]
    q, jaw = torch.tensor(gt["frames"]["joints"]), torch.tensor(gt["frames"]["jaw"])
    return (torch.tensor(gt["T_cam_rcm"]) @ PSM.classic_lnd().forward(q, jaw).T_rcm_tip).numpy()


@pytest.fixture(scope="module")
def recorded_with_base_frame(twin_recording_clean, tmp_path_factory):
    """The clean twin with every pose of ``api_cp_data.yaml`` rewritten as ``B_SUJ @ cp``: the file's
    original poses play the local ones, and the twin's own T_cam_base maps them into the camera."""
    root = tmp_path_factory.mktemp("twin_base_frame") / "data"
    shutil.copytree(twin_recording_clean, root)
    path = root / "000000" / "api_cp_data.yaml"
    cp = yaml.safe_load(path.read_text())
    for sample in cp.values():
        for pose in sample.values():
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = np.reshape(pose["R"], (3, 3)), pose["t"]
            T = B_SUJ @ T
            pose["R"], pose["t"] = T[:3, :3].reshape(-1).tolist(), T[:3, 3].tolist()
    path.write_text(yaml.safe_dump(cp))
    (root / "base_frame.json").write_text(json.dumps({"reference-frame": "ECM", "transform": B_SUJ.tolist()}))
    return root


def _calibrate(root, out, *extra) -> tuple[str, np.ndarray]:
    args = ["calibrate", str(root), "--video", "0", "--out", str(out), "--method", "pnp-kabsch", "--arms", "PSM1",
            "--size", "320x256", "--frames", "0:24:2", "--camera-frame", "left_cam", *extra]
    r = CliRunner().invoke(load_commands(), args)
    assert r.exit_code == 0, r.output
    snippet = json.loads((out / "dvrk_base_frame_PSM1.json").read_text())
    assert list(snippet) == ["base-frame"] and snippet["base-frame"]["reference-frame"] == "left_cam"
    return r.output, np.asarray(snippet["base-frame"]["transform"])


def _tip_error(base_frame: np.ndarray, poses: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Tip position error (m) of the dVRK's measured_cp ``base_frame @ poses`` back in the OpenCV camera."""
    return np.linalg.norm((FLIP @ base_frame @ poses)[:, :3, 3] - true[:, :3, 3], axis=1)


def test_twin_with_a_recorded_base_frame(twin_recording_clean, recorded_with_base_frame, tmp_path):
    root = recorded_with_base_frame
    local = load_recording(twin_recording_clean, 0, arms=["PSM1"]).cp["PSM1"]  # the poses before B
    recorded = load_recording(root, 0, arms=["PSM1"]).cp["PSM1"]
    np.testing.assert_allclose(recorded, B_SUJ @ local, atol=1e-9)
    true = _true_tip_poses(root, "PSM1")

    out_b = tmp_path / "with"
    printed, F = _calibrate(root, out_b, "--recorded-base-frame", str(root / "base_frame.json"))
    assert "recorded with the base frame of" in printed and "'ECM'" in printed
    err = _tip_error(F, local, true)
    assert err.mean() < 0.01, err.mean()  # the pasted base frame on local/measured_cp: the true tips
    cal = read_calibration(out_b / "calibration.json")
    np.testing.assert_allclose(cal.arms["PSM1"].recorded_base_frame, B_SUJ)
    np.testing.assert_allclose(cal.arms["PSM1"].dvrk_base_frame, F)

    out_n = tmp_path / "without"
    printed, F0 = _calibrate(root, out_n)
    assert "ASSUMED: measured_cp was recorded without a base frame" in " ".join(printed.split())
    assert _tip_error(F0, B_SUJ @ local, true).mean() < 0.01  # right only where B stays prepended
    assert _tip_error(F0, local, true).mean() > 0.1  # pasted, it discards B
    cal0 = read_calibration(out_n / "calibration.json")
    assert cal0.arms["PSM1"].base_frame_assumption == ASSUMED_NO_BASE_FRAME
    np.testing.assert_allclose(cal0.arms["PSM1"].T_cam_base, cal.arms["PSM1"].T_cam_base, atol=1e-9)


def test_twin_suj_fixed_form(recorded_with_base_frame, tmp_path):
    root = recorded_with_base_frame
    ecm = rigid([0.0, 0.5, 0.1], [0.0, 0.01, 0.2])
    (tmp_path / "ecm.json").write_text(json.dumps(ecm.tolist()))
    _, F = _calibrate(root, tmp_path / "out", "--recorded-base-frame", str(root / "base_frame.json"),
                      "--ecm-local-cp", str(tmp_path / "ecm.json"))
    entry = json.loads((tmp_path / "out" / "suj_fixed_PSM1.json").read_text())
    assert entry["name"] == "PSM1"
    np.testing.assert_allclose(entry["measured_cp"], ecm @ F)


def test_version_option_prints_the_installed_version():
    from importlib.metadata import version

    r = CliRunner().invoke(load_commands(), ["--version"])
    assert r.exit_code == 0 and r.output.strip() == f"surgcalib {version('surgcalib')}"
