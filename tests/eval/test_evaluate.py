"""evaluate(): hand-computed errors on a tiny case, the oracle floor on clean twin data, comparisons, CLI."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
from tiny_surgpose import TinyScene, ini_text, make_T, rot  # noqa: E402

from surgcalib.cli import app, load_commands  # noqa: E402
from surgcalib.data import Calibration, load_recording, write_calibration  # noqa: E402
from surgcalib.eval import compare, evaluate, format_comparison, parse_videos  # noqa: E402
from surgcalib.eval.oracle import OracleFit, transform_error  # noqa: E402

F, W, H = 500.0, 400, 300
L = 0.0102
JAW = np.pi / 3  # tips at (0, ±L/2, L cos 30°) in the tool-tip frame


def _project(X, T=np.zeros(3)):
    X = np.asarray(X, dtype=float) + T
    return [float(F * X[0] / X[2] + 200.0), float(F * X[1] / X[2] + 150.0)]


@pytest.fixture()
def hand_case(tmp_path):
    """One arm (PSM1), 3 frames, pinhole cameras, T_cam_base = identity, tool-tip frame = camera axes at 10 cm.

    Frame 0: left labels = 1 mm lateral (+x) on tip A and 2 mm deeper (+z) on tip B, written in swapped
    order in the left file only (the right file pairs them by id: re-paired by epipolar error); frame 1: no right labels; frame 2: tip B unlabelled.
    """
    K = np.array([[F, 0, 200.0], [0, F, 150.0], [0, 0, 1]])
    scene = TinyScene(size=(W, H), K_l=K, dist_l=np.zeros(5), K_r=K, dist_r=np.zeros(5), R=np.eye(3),
                      T=np.array([-0.005, 0.0, 0.0]), T_cam_base={}, cp={}, jp={}, jaw={})
    folder = tmp_path / "000000"
    folder.mkdir()
    (folder / "StereoCalibrationDVRK.ini").write_text(ini_text(scene))
    z = 0.1 + L * np.cos(JAW / 2)
    A, B = np.array([0.0, L / 2, z]), np.array([0.0, -L / 2, z])
    A_lab, B_lab = A + [0.001, 0, 0], B + [0, 0, 0.002]
    T_r = scene.T
    left = {0: {4: _project(B_lab), 5: _project(A_lab)}, 1: {4: _project(A_lab), 5: _project(B_lab)},
            2: {4: _project(A_lab), 5: None}}
    right = {0: {4: _project(A_lab, T_r), 5: _project(B_lab, T_r)}, 1: {}, 2: {4: _project(A_lab, T_r)}}
    (folder / "keypoints_left.yaml").write_text(yaml.dump(left))
    (folder / "keypoints_right.yaml").write_text(yaml.dump(right))
    pose = {"R": np.eye(3).reshape(-1).tolist(), "t": [0.0, 0.0, 0.1]}
    (folder / "api_cp_data.yaml").write_text(yaml.dump({str(k): {"PSM1": pose} for k in range(3)}))
    (folder / "api_jp_data.yaml").write_text(yaml.dump({str(k): {"PSM1": [0.0, 0, 0.1, 0, 0, 0]} for k in range(3)}))
    (folder / "gripper_angle.yaml").write_text(yaml.dump({"PSM1": [JAW, JAW]}))
    (folder / "left").mkdir()
    import cv2

    for n in range(3):
        cv2.imwrite(str(folder / "left" / f"frame{n}.png"), np.zeros((H, W, 3), np.uint8))
    return tmp_path, A, B, A_lab, B_lab


def test_hand_computed_errors(hand_case, tmp_path):
    root, A, B, A_lab, B_lab = hand_case
    cal = Calibration.from_transforms({"PSM1": np.eye(4)}, method="identity")
    ev = evaluate(root, cal, [0], tmp_path / "out", size=None, plots=False, progress=False)
    m = ev.metrics["PSM1"]
    # by hand: tip A moved 1 mm in x at depth z -> F * 1mm / z px; tip B 2 mm deeper -> change of y/z
    z = A[2]
    px_A = F * 0.001 / z
    px_B = F * (L / 2) * (1 / z - 1 / (z + 0.002))
    e = ev.errors["PSM1"][0]
    assert e.frames.tolist() == [0, 1]  # frame 2 lacks tip B on the left
    assert e.skipped["tips not both labelled (left)"] == 1
    np.testing.assert_allclose(sorted(e.px[0]), sorted([px_A, px_B]), rtol=1e-9)
    np.testing.assert_allclose(sorted(e.px[1]), sorted([px_A, px_B]), rtol=1e-9)
    assert m["0"]["tip_2d_px_mean"] == pytest.approx((px_A + px_B) / 2, rel=1e-9)
    assert m["0"]["tip_2d_px_median"] == pytest.approx((px_A + px_B) / 2, rel=1e-9)
    # mm = px * Z / fx with Z the triangulated depth of the labelled tip (frame 0 only: frame 1 has no right labels)
    mm_A, mm_B = px_A * A_lab[2] / F * 1000, px_B * B_lab[2] / F * 1000
    np.testing.assert_allclose(sorted(e.mm2d[0]), sorted([mm_A, mm_B]), rtol=1e-6)
    assert np.isnan(e.mm2d[1]).all() and np.isnan(e.mm3d[1]).all()
    assert m["0"]["tip_2d_mm_mean"] == pytest.approx((mm_A + mm_B) / 2, rel=1e-6)
    assert mm_A == pytest.approx(1.0, rel=1e-9)  # a lateral 1 mm at the same depth is 1 mm
    # 3D: 1 mm and 2 mm; split along the ray through the labelled tip
    assert m["0"]["tip_3d_mm_mean"] == pytest.approx(1.5, rel=1e-6)
    rB = B_lab / np.linalg.norm(B_lab)
    along_B = 0.002 * rB[2] * 1000
    lateral_B = np.linalg.norm(np.array([0, 0, -0.002]) - (-0.002 * rB[2]) * rB) * 1000
    rA = A_lab / np.linalg.norm(A_lab)
    along_A = abs(-0.001 * rA[0]) * 1000
    lateral_A = np.sqrt(1.0 - along_A**2)
    assert m["0"]["tip_3d_along_ray_mm_mean"] == pytest.approx((along_A + along_B) / 2, rel=1e-5)
    assert m["0"]["tip_3d_lateral_mm_mean"] == pytest.approx((lateral_A + lateral_B) / 2, rel=1e-5)
    assert m["0"]["n_frames"] == 2 and m["0"]["n_frames_3d"] == 1
    assert m["0"]["tip_3d_true_mm_mean"] is None  # no ground truth in a hand-written folder
    assert "oracle" not in ev.metrics
    text = (tmp_path / "out" / "metrics.md").read_text()
    assert "Table I" in text and "11.33 / 1.90" in text and "4.75" in text  # the paper's PSM1 (right) numbers
    csv = (tmp_path / "out" / "errors_PSM1.csv").read_text().splitlines()
    assert csv[0].startswith("video,frame,tip,px,mm2d,mm3d") and len(csv) == 1 + 2 * 2  # 2 frames x 2 tips
    assert sorted(float(r.split(",")[3]) for r in csv[1:3]) == pytest.approx(sorted([px_A, px_B]), rel=1e-4)
    raw = (tmp_path / "out" / "metrics.json").read_text()
    assert "NaN" not in raw and "Infinity" not in raw  # strict JSON
    on_disk = json.loads(raw)
    assert on_disk["PSM1"]["overall"]["n_frames"] == 2


def test_jaw_assumed_closed_without_gripper_file(hand_case, tmp_path):
    root = hand_case[0]
    (root / "000000" / "gripper_angle.yaml").unlink()
    cal = Calibration.from_transforms({"PSM1": np.eye(4)})
    ev = evaluate(root, cal, "0", None, size=None, plots=False, progress=False)
    assert any("assumed closed" in n for n in ev.metrics["notes"])
    # closed jaws: both predicted tips at (0, 0, 0.1 + L)
    np.testing.assert_allclose(ev.errors["PSM1"][0].pred_cam[0], [[0, 0, 0.1 + L]] * 2, atol=1e-12)


def test_parse_videos():
    assert parse_videos("1-4") == [1, 2, 3, 4]
    assert parse_videos("0,3,5-6") == [0, 3, 5, 6]
    assert parse_videos([2, 1]) == [1, 2]


def _truth_calibration(root: Path) -> Calibration:
    gt = json.loads((root / "000000" / "ground_truth.json").read_text())
    return Calibration.from_transforms({a: np.array(gt["arms"][a]["T_cam_base"]) for a in gt["arms"]}, method="truth")


def test_oracle_floor_is_zero_on_clean_twin(twin_recording_clean, tmp_path):
    cal = _truth_calibration(twin_recording_clean)
    ev = evaluate(twin_recording_clean, cal, "0-1", tmp_path / "rep", size=(320, 256), progress=False)
    m = ev.metrics
    for arm in ("PSM1", "PSM3"):
        o = m["oracle"][arm]
        assert o["fit_rms_mm"] < 1e-6
        # frame 0's jaw is the prepended second value (gripper_angle.yaml holds N-1 values): not exactly zero
        assert o["overall"]["tip_3d_true_mm_mean"] < 0.01
        assert m[arm]["overall"]["tip_3d_true_mm_median"] < 1e-6  # true T_cam_base, noise-free kinematics
        assert m[arm]["overall"]["tip_3d_true_mm_mean"] < 0.01
        assert m["T_error"][arm]["rotation_deg"] < 1e-6 and m["T_error"][arm]["translation_mm_at_centroid"] < 1e-6
        np.testing.assert_allclose(o["T_cam_base"], cal.arms[arm].T_cam_base, atol=1e-8)
        # labels are rounded, noisy pixels: the 2D error vs labels is about a pixel, not zero
        assert 0.1 < m[arm]["overall"]["tip_2d_px_mean"] < 3.0
        assert m[arm]["overall"]["n_frames"] > 10
    names = {p.name for p in (tmp_path / "rep").iterdir()}
    assert {"metrics.json", "metrics.md", "frame_strip.png", "error_vs_frame_PSM1.png",
            "error_distribution_PSM3.png"} <= names
    assert "Oracle floor" in (tmp_path / "rep" / "metrics.md").read_text()


def test_compare_and_transform_error(twin_recording_clean, tmp_path):
    truth = _truth_calibration(twin_recording_clean)
    # perturb: 1 degree about the camera's x axis around the workspace centroid of PSM1
    rec = load_recording(twin_recording_clean, 0, size=(320, 256))
    c_cam = truth.arms["PSM1"].T_cam_base @ np.append(rec.cp["PSM1"][:, :3, 3].mean(0), 1.0)
    D = make_T(np.eye(3), c_cam[:3]) @ make_T(rot("x", 1.0), [0, 0, 0]) @ make_T(np.eye(3), -c_cam[:3])
    shifted = {a: cal.T_cam_base.copy() for a, cal in truth.arms.items()}
    shifted["PSM1"] = D @ shifted["PSM1"]
    shifted["PSM3"][:3, 3] += [0.002, 0.0, 0.0]  # 2 mm
    path = write_calibration(tmp_path / "pert" / "calibration.json", Calibration.from_transforms(shifted, method="perturbed"))
    res = compare(twin_recording_clean, {"truth": truth, "perturbed": path}, [0, 1], tmp_path / "cmp", size=(320, 256),
                  plots=False, progress=False)
    te = res["perturbed"].metrics["T_error"]
    assert te["PSM1"]["rotation_deg"] == pytest.approx(1.0, abs=1e-6)
    assert te["PSM3"]["rotation_deg"] < 1e-6
    assert te["PSM3"]["translation_mm_at_centroid"] == pytest.approx(2.0, abs=1e-6)
    assert res["perturbed"].metrics["PSM3"]["overall"]["tip_3d_true_mm_median"] == pytest.approx(2.0, abs=1e-6)
    table = format_comparison(res)
    assert "| truth |" in table and "| perturbed |" in table and "oracle floor" in table and "paper" in table
    assert (tmp_path / "cmp" / "comparison.md").read_text().strip() == table
    assert (tmp_path / "cmp" / "perturbed" / "metrics.json").is_file()


def test_arms_default_to_the_calibrated_ones(twin_recording_clean):
    truth = _truth_calibration(twin_recording_clean)
    only3 = Calibration.from_transforms({"PSM3": truth.arms["PSM3"].T_cam_base})
    ev = evaluate(twin_recording_clean, only3, [0], None, size=(320, 256), plots=False, progress=False)
    assert ev.metrics["arms"] == ["PSM3"] and "PSM1" not in ev.metrics
    table = format_comparison({"x": ev})
    assert "PSM3 (L)" in table and "PSM1 (R)" not in table


def test_evaluate_cli(twin_recording_clean, tmp_path):
    cal = write_calibration(tmp_path / "c" / "calibration.json", _truth_calibration(twin_recording_clean))
    load_commands()
    r = CliRunner().invoke(app, ["evaluate", str(twin_recording_clean), "-c", str(cal), "--videos", "0",
                                 "--out", str(tmp_path / "o"), "--size", "320x256", "--no-plots"])
    assert r.exit_code == 0, r.output
    assert "oracle floor" in r.output and (tmp_path / "o" / "metrics.md").is_file()
    other = _truth_calibration(twin_recording_clean)
    other.method = "shifted"
    other.arms["PSM1"].T_cam_base[:3, 3] += 0.001
    cal2 = write_calibration(tmp_path / "d" / "calibration.json", other)
    r = CliRunner().invoke(app, ["evaluate", str(twin_recording_clean), "-c", str(cal), "-c", f"mine={cal2}",
                                 "--videos", "0", "--out", str(tmp_path / "two"), "--size", "320x256", "--no-plots"])
    assert r.exit_code == 0, r.output
    assert "| c |" in r.output and "| mine |" in r.output  # unnamed: its folder; NAME=PATH: the name
    assert (tmp_path / "two" / "mine" / "metrics.json").is_file() and (tmp_path / "two" / "comparison.md").is_file()
    r = CliRunner().invoke(app, ["evaluate", str(twin_recording_clean), "-c", str(tmp_path / "missing.json"),
                                 "--videos", "0", "--out", str(tmp_path / "o2")])
    assert r.exit_code == 1 and "calibration file not found" in r.output  # a data error


def test_triangulation_repairs_swapped_tips_along_the_epipolar_line():
    """Tips side by side horizontally: the epipolar error cannot see a swap, the tips' separation can."""
    from surgcalib.data.stereo import StereoCamera
    from surgcalib.eval.tips import triangulate_tips

    K = np.array([[F, 0, 200.0], [0, F, 150.0], [0, 0, 1]])
    cam = StereoCamera(K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-0.006, 0.0, 0.0]), (W, H))
    X = np.array([[[-0.004, 0.001, 0.1], [0.004, 0.001, 0.1]]])  # same row in both images: a tie on epipolar error
    left = np.array([[_project(p) for p in X[0]]])
    right = np.array([[_project(p, cam.T) for p in X[0]]])
    np.testing.assert_allclose(triangulate_tips(cam, left, right), X, atol=1e-9)
    np.testing.assert_allclose(triangulate_tips(cam, left, right[:, ::-1]), X, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 0.3, 3.0])
def test_transform_error_angle_matches_scipy_down_to_zero(angle):
    """The rotation error is the geodesic angle (scipy's), accurate near 0 where arccos of the trace
    loses about 1e-6 degrees to rounding."""
    R_o = Rotation.random(random_state=3).as_matrix()
    axis = np.array([0.48, -0.6, 0.64])
    D = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis))
    T, T_o = np.eye(4), np.eye(4)
    T_o[:3, :3] = R_o
    T[:3, :3] = (D * Rotation.from_matrix(R_o)).as_matrix()
    T[:3, 3] = [0.001, 0.0, 0.0]
    te = transform_error(T, OracleFit(T_o, 0.0, np.zeros(3), 3))
    want = np.degrees(Rotation.from_matrix(T[:3, :3] @ R_o.T).magnitude())
    assert te.rotation_deg == pytest.approx(want, abs=1e-12)
    assert te.rotation_deg == pytest.approx(np.degrees(angle), abs=1e-10)
    assert te.translation_mm == pytest.approx(1.0, abs=1e-9)  # the centroid is the base origin here
