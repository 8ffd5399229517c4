"""load_recording on tiny hand-written SurgPose folders: every quirk of the real files, every bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml
from tiny_surgpose import blob_image, make_scene, write_folder, write_frames

from surgcalib.data import load_recording, read_calibration, write_calibration
from surgcalib.data.calibration_file import Calibration
from surgcalib.data.lag_file import LAG_FILE_NAME, write_lag_file
from surgcalib.errors import DataError


@pytest.fixture(scope="module")
def scene():
    return make_scene(n=8)


def test_basic_fields_and_units(tmp_path, scene):
    write_folder(tmp_path, scene, frames="png")
    rec = load_recording(tmp_path, 0, size=None)
    assert rec.n_frames == 8 and rec.arms == ("PSM1", "PSM3")
    np.testing.assert_allclose(rec.cp["PSM1"], scene.cp["PSM1"], atol=1e-12)
    np.testing.assert_allclose(rec.joints["PSM3"], scene.jp["PSM3"], atol=1e-12)
    np.testing.assert_allclose(rec.camera.T, scene.T, atol=1e-12)  # mm in the ini -> m
    np.testing.assert_allclose(rec.camera.K_left, scene.K_l)
    assert rec.kp_left.shape == (8, 21, 2)  # every arm's ids: PSM1 1-7, PSM3 8-14, PSM2 15-21
    # labels are the exact projections, ids at index id - 1
    X = scene.points_cam("PSM3", 2)[11]
    np.testing.assert_allclose(rec.kp_left[2, 10], scene.project(X, "left")[0], atol=1e-9)
    img = rec.frame(3)
    assert img.dtype == np.uint8 and img.shape == (200, 280, 3)
    # RGB in memory: the helper's images have R > G > B
    assert img[..., 0].mean() > img[..., 1].mean() > img[..., 2].mean()
    assert rec.mask(0) is None


def test_str_int_keys_null_and_missing_ids(tmp_path, scene):
    folder = write_folder(tmp_path, scene, frames="none", str_keys_kp=True)
    lab = yaml.safe_load((folder / "keypoints_left.yaml").read_text())
    lab["2"]["4"] = None  # null id
    del lab["3"]["12"]  # missing id
    lab["5"] = None  # a frame with no labels at all
    (folder / "keypoints_left.yaml").write_text(yaml.dump(lab))
    write_frames(folder, "left", [blob_image(scene.size, np.zeros((0, 2)))] * 8, "png")
    rec = load_recording(tmp_path, 0, size=None)
    assert np.isnan(rec.kp_left[2, 3]).all() and np.isfinite(rec.kp_left[2, 4]).all()
    assert np.isnan(rec.kp_left[3, 11]).all()
    assert np.isnan(rec.kp_left[5]).all()
    assert rec.report.arms["PSM1"].n_no_labels_left == 1
    assert rec.report.arms["PSM1"].n_tips_left == 6  # frames 2 and 5 lack a PSM1 tip
    assert rec.report.arms["PSM3"].n_tips_left == 6  # frames 3 and 5
    assert "no right frames" in " ".join(rec.report.notes)


def test_flow_style_yaml(tmp_path, scene):
    write_folder(tmp_path, scene, frames="png", flow_style=True)
    assert (tmp_path / "000000" / "api_cp_data.yaml").read_text().lstrip().startswith("{")
    rec = load_recording(tmp_path, 0, size=None)
    np.testing.assert_allclose(rec.cp["PSM3"], scene.cp["PSM3"], atol=1e-12)


@pytest.mark.parametrize("n_images", [6, 7, 9, 10])
def test_a_difference_of_up_to_two_frames_is_aligned_and_reported(tmp_path, n_images):
    scene = make_scene(n=8)
    write_folder(tmp_path, scene, frames="png", n_images=n_images)
    rec = load_recording(tmp_path, 0, size=None)
    assert rec.n_frames == min(n_images, 8)
    text = " ".join(rec.report.dropped)
    if n_images < 8:
        cut = "kinematics sample 7" if n_images == 7 else "kinematics samples 6..7"
        assert f"{cut}: no image frame" in text
    else:
        assert ("image frame 8 " if n_images == 9 else "image frames 8..9 ") in text
    np.testing.assert_allclose(rec.cp["PSM1"], scene.cp["PSM1"][:rec.n_frames], atol=1e-12)


def test_61_samples_60_frames_59_gripper_angles_load_with_notes(tmp_path):
    scene = make_scene(n=8)
    folder = write_folder(tmp_path, scene, frames="png", n_images=7)
    grip = {arm: scene.jaw[arm][1:-1].tolist() for arm in scene.arms}  # one short of SurgPose's M - 1
    (folder / "gripper_angle.yaml").write_text(yaml.dump(grip))
    rec = load_recording(tmp_path, 0, size=None)
    assert rec.n_frames == 7
    np.testing.assert_allclose(rec.jaw["PSM1"][1:], scene.jaw["PSM1"][1:7])
    assert np.isnan(rec.raw_jaw["PSM1"][7]) and np.isfinite(rec.jaw["PSM1"]).all()
    assert "no angle for sample 7 (NaN)" in rec.report.arms["PSM3"].jaw_source
    long = {arm: scene.jaw[arm].tolist() + [0.1, 0.2] for arm in scene.arms}
    (folder / "gripper_angle.yaml").write_text(yaml.dump(long))
    rec = load_recording(tmp_path, 0, size=None)
    assert "2 trailing value(s) past the kinematics dropped" in rec.report.arms["PSM1"].jaw_source
    np.testing.assert_allclose(rec.raw_jaw["PSM1"], scene.jaw["PSM1"])


def test_no_labels_loads_with_a_flag_and_a_note(tmp_path, scene):
    folder = write_folder(tmp_path, scene, frames="png")
    for side in ("left", "right"):
        (folder / f"keypoints_{side}.yaml").unlink()
    rec = load_recording(tmp_path, 0, size=None)
    assert not rec.has_labels and not rec.report.has_labels and rec.report.to_dict()["has_labels"] is False
    assert np.isnan(rec.kp_left).all() and np.isnan(rec.kp_right).all() and rec.kp_left.shape == (8, 21, 2)
    assert "no keypoints_left.yaml" in " ".join(rec.report.lines())
    assert rec.report.arms["PSM1"].n_no_labels_left == 8
    with pytest.raises(DataError, match=r"000000: no keypoints_left\.yaml: evaluate needs the recording's keypoint labels"):
        rec.require_labels("evaluate")
    assert load_recording(tmp_path, 0, size=None, undistort=True).has_labels is False
    write_folder(tmp_path, scene, frames="png")
    load_recording(tmp_path, 0).require_labels("evaluate")  # labelled: no error


def test_psm2_loads_with_its_own_ids_and_other_arms_are_left_out(tmp_path):
    scene = make_scene(n=8, arms=("PSM1", "PSM2"))
    folder = write_folder(tmp_path, scene, frames="png")
    rec = load_recording(tmp_path, 0, size=None)
    assert rec.arms == ("PSM1", "PSM2") and rec.keypoint_ids("PSM2") == tuple(range(15, 22))
    assert rec.tip_ids("PSM2") == (18, 19)
    X = scene.points_cam("PSM2", 2)[18]
    np.testing.assert_allclose(rec.kp_left[2, 17], scene.project(X, "left")[0], atol=1e-9)
    assert np.isnan(rec.kp_left[:, 7:14]).all()
    assert rec.report.arms["PSM2"].n_tips_left == 8
    # an arm without keypoints (an ECM) in the kinematics is left out with a note, refused when asked for
    for name in ("api_cp_data.yaml", "api_jp_data.yaml"):
        data = yaml.safe_load((folder / name).read_text())
        for entry in data.values():
            entry["ECM"] = entry["PSM1"]
        (folder / name).write_text(yaml.dump(data))
    rec = load_recording(tmp_path, 0, size=None)
    assert rec.arms == ("PSM1", "PSM2") and "not loaded: ECM" in " ".join(rec.report.notes)
    with pytest.raises(DataError, match="'ECM' is not an instrument arm surgcalib knows"):
        load_recording(tmp_path, 0, size=None, arms=["ECM"])


@pytest.mark.parametrize("transpose", [False, True])
def test_R_versus_RT_decided_by_epipolar_error(tmp_path, scene, transpose):
    write_folder(tmp_path, scene, frames="png", transpose_R=transpose)
    rec = load_recording(tmp_path, 0)
    d = rec.report.stereo
    assert d.choice == ("R^T" if transpose else "R")
    np.testing.assert_allclose(rec.camera.R, scene.R, atol=1e-12)
    assert min(d.epipolar_px_R, d.epipolar_px_RT) < 0.01 and max(d.epipolar_px_R, d.epipolar_px_RT) > 1.0
    assert d.n_pairs == 8 * 14


def test_gripper_angle_root_level_and_absent(tmp_path, scene):
    write_folder(tmp_path, scene, video=3, frames="png", gripper="root")
    rec = load_recording(tmp_path, 3, size=None)
    np.testing.assert_allclose(rec.jaw["PSM1"][1:], scene.jaw["PSM1"][1:])
    assert rec.jaw["PSM1"][0] == rec.jaw["PSM1"][1]  # N-1 values: the first is prepended
    assert "prepended" in rec.report.arms["PSM1"].jaw_source
    write_folder(tmp_path / "b", scene, frames="png", gripper=None)
    rec = load_recording(tmp_path / "b", 0, size=None)
    assert rec.jaw["PSM1"] is None and "assumed closed" in rec.report.arms["PSM1"].jaw_source


@pytest.mark.parametrize("layout", ["png", "png-flat", "mp4"])
def test_frame_layouts(tmp_path, scene, layout):
    write_folder(tmp_path, scene, frames=layout)
    rec = load_recording(tmp_path, 0, size=None)
    assert rec.n_frames == 8
    img = rec.frame(6, "right")
    ref = blob_image(scene.size, rec.kp_right[6][np.isfinite(rec.kp_right[6, :, 0])])
    tol = 1 if layout != "mp4" else 12  # mp4 is lossy
    assert np.abs(img.astype(int) - ref.astype(int)).mean() < tol
    # random access backwards and forwards returns the same images
    frames = [rec.frame(n).copy() for n in (5, 1, 7, 2, 3)]
    rec.close()
    again = [rec.frame(n) for n in (5, 1, 7, 2, 3)]
    for a, b in zip(frames, again):
        np.testing.assert_array_equal(a, b)


def _centroid(gray: np.ndarray) -> np.ndarray:
    g = gray.astype(np.float64) - np.median(gray)
    g[g < 0] = 0
    yy, xx = np.mgrid[0 : g.shape[0], 0 : g.shape[1]]
    return np.array([(g * xx).sum() / g.sum(), (g * yy).sum() / g.sum()])


def test_anisotropic_resize_scales_K_with_pixel_centres(tmp_path):
    scene = make_scene(n=2, size=(350, 240), distortion=False)
    folder = write_folder(tmp_path, scene, frames="none")
    X = np.array([0.004, -0.003, 0.1])
    uv_raw = scene.project(X, "left")[0]
    img = blob_image(scene.size, uv_raw[None], sigma=3.0, background=0)
    write_frames(folder, "left", [img, img], "png")
    rec = load_recording(tmp_path, 0, size=(160, 128))  # sx = 0.457, sy = 0.533
    K = rec.camera.K_left
    uv = K @ X
    uv = uv[:2] / uv[2]
    np.testing.assert_allclose(_centroid(rec.frame(0)[..., 0]), uv, atol=0.05)
    # the labels follow the same rule
    kp = rec.kp_left[0, 3]
    raw_kp = scene.project(scene.points_cam("PSM1", 0)[4], "left")[0]
    np.testing.assert_allclose(kp, [(raw_kp[0] + 0.5) * 160 / 350 - 0.5, (raw_kp[1] + 0.5) * 128 / 240 - 0.5])


def test_undistort_frames_labels_and_masks(tmp_path):
    scene = make_scene(n=2, size=(320, 240), distortion=True)
    folder = write_folder(tmp_path, scene, frames="none")
    X = np.array([0.03, -0.022, 0.1])  # far off-centre: distortion moves it by several px
    uv_raw = scene.project(X, "left")[0]
    write_frames(folder, "left", [blob_image(scene.size, uv_raw[None], sigma=3.0, background=0)] * 2, "png")
    (folder / "masks_left").mkdir()
    mask = np.zeros((240, 320), np.uint8)
    mask[100:140, 150:200] = 3
    for n in range(2):
        cv2.imwrite(str(folder / "masks_left" / f"frame{n}.png"), mask)
    rec = load_recording(tmp_path, 0, size=(256, 200), undistort=True)
    assert not np.any(rec.camera.dist_left)
    K = rec.camera.K_left
    uv = K @ X
    uv = uv[:2] / uv[2]
    distorted = load_recording(tmp_path, 0, size=(256, 200)).kp_left[0, 3]
    assert np.linalg.norm(uv - _centroid(rec.frame(0)[..., 0])) < 0.3
    # labels: undistorted = pinhole projection with the same K
    Xt = scene.points_cam("PSM1", 0)[4]
    p = K @ Xt
    np.testing.assert_allclose(rec.kp_left[0, 3], p[:2] / p[2], atol=1e-3)
    assert np.linalg.norm(rec.kp_left[0, 3] - distorted) > 0.02
    # the off-centre blob moved by several pixels, so the check above is not vacuous
    raw_at_working = (uv_raw + 0.5) * [256 / 320, 200 / 240] - 0.5
    assert np.linalg.norm(uv - raw_at_working) > 2.0
    m = rec.mask(1)
    assert m.shape == (200, 256) and set(np.unique(m)) <= {0, 3} and (m == 3).sum() > 500


def test_lag_pairs_image_n_with_sample_n_plus_L(tmp_path, scene):
    write_folder(tmp_path, scene, frames="png")
    rec = load_recording(tmp_path, 0, size=None, lag={"PSM1": 2, "PSM3": -1})
    assert rec.lag == {"PSM1": 2, "PSM3": -1}
    np.testing.assert_allclose(rec.cp["PSM1"][3], scene.cp["PSM1"][5])
    assert rec.valid["PSM1"].tolist() == [True] * 6 + [False] * 2
    assert np.isnan(rec.cp["PSM1"][7]).all()
    np.testing.assert_allclose(rec.joints["PSM3"][1], scene.jp["PSM3"][0])
    assert not rec.valid["PSM3"][0]
    assert rec.report.arms["PSM1"].n_unpaired == 2 and rec.report.arms["PSM1"].n_unused_samples == 2
    # a lag file in the folder is picked up when lag=None, and an explicit lag overrides it
    write_lag_file(tmp_path / "000000" / LAG_FILE_NAME, {"PSM1": 1, "PSM3": 0})
    assert load_recording(tmp_path, 0, size=None).lag == {"PSM1": 1, "PSM3": 0}
    assert load_recording(tmp_path, 0, size=None, lag=0).lag == {"PSM1": 0, "PSM3": 0}


def test_arms_selection(tmp_path, scene):
    write_folder(tmp_path, scene, frames="png")
    rec = load_recording(tmp_path, 0, arms=["PSM3"])
    assert rec.arms == ("PSM3",) and set(rec.cp) == {"PSM3"}
    with pytest.raises(DataError, match="PSM2 not in api_cp_data"):
        load_recording(tmp_path, 0, arms=["PSM2"])


# ------------------------------------------------------------------ bad input


def _folder(tmp_path, scene, **kw):
    return write_folder(tmp_path, scene, frames="png", **kw)


def test_missing_file(tmp_path, scene):
    folder = _folder(tmp_path, scene)
    (folder / "api_jp_data.yaml").unlink()
    with pytest.raises(DataError, match=r"api_jp_data\.yaml: file not found"):
        load_recording(tmp_path, 0)
    with pytest.raises(DataError, match="000007: trajectory folder not found"):
        load_recording(tmp_path, 7)


def test_truncated_video(tmp_path):
    scene = make_scene(n=8)
    write_folder(tmp_path, scene, frames="mp4", n_images=5)
    with pytest.raises(DataError, match=r"left_video\.mp4: 5 frames but 8 kinematics samples.*truncated"):
        load_recording(tmp_path, 0)


def test_more_frames_than_kinematics(tmp_path):
    scene = make_scene(n=8)
    folder = write_folder(tmp_path, scene, frames="none", n_images=8)
    write_frames(folder, "left", [blob_image(scene.size, np.zeros((0, 2)))] * 11, "png")
    with pytest.raises(DataError, match="hold 8 samples but .* has 11 frames"):
        load_recording(tmp_path, 0)


def test_malformed_yaml_names_line(tmp_path, scene):
    folder = _folder(tmp_path, scene)
    lines = (folder / "api_cp_data.yaml").read_text().splitlines()
    lines[4] = "    - [1.0, 2.0}"  # unbalanced brackets on line 5
    (folder / "api_cp_data.yaml").write_text("\n".join(lines))
    with pytest.raises(DataError, match=r"api_cp_data\.yaml: malformed YAML at line 5, column \d+: did not find expected"):
        load_recording(tmp_path, 0)


def test_mismatched_kinematics_lengths(tmp_path, scene):
    folder = _folder(tmp_path, scene)
    jp = yaml.safe_load((folder / "api_jp_data.yaml").read_text())
    del jp["7"]
    (folder / "api_jp_data.yaml").write_text(yaml.dump(jp))
    rec = load_recording(tmp_path, 0)  # one sample short: cut and reported
    assert rec.n_frames == 7
    assert "sample 7 of api_cp_data.yaml (api_cp_data.yaml has 8, api_jp_data.yaml 7)" in rec.report.dropped
    for k in ("6", "5"):
        del jp[k]
    (folder / "api_jp_data.yaml").write_text(yaml.dump(jp))
    with pytest.raises(DataError, match="api_cp_data.yaml has 8 frames but api_jp_data.yaml has 5"):
        load_recording(tmp_path, 0)
    del jp["3"]
    (folder / "api_jp_data.yaml").write_text(yaml.dump(jp))
    with pytest.raises(DataError, match=r"api_jp_data\.yaml: frame 3 is missing"):
        load_recording(tmp_path, 0)


def test_gaps_in_kinematics_unpair_their_frames(tmp_path, scene):
    """A NaN joint or a null pose is a gap: that frame unpaired and reported; inf is still an error."""
    folder = _folder(tmp_path, scene)
    jp = yaml.safe_load((folder / "api_jp_data.yaml").read_text())
    cp = yaml.safe_load((folder / "api_cp_data.yaml").read_text())
    jp["4"]["PSM3"][2] = float("nan")
    cp["6"]["PSM1"] = None
    (folder / "api_jp_data.yaml").write_text(yaml.dump(jp))
    (folder / "api_cp_data.yaml").write_text(yaml.dump(cp))
    rec = load_recording(tmp_path, 0)
    assert not rec.valid["PSM3"][4] and rec.valid["PSM3"].sum() == rec.n_frames - 1
    assert not rec.valid["PSM1"][6] and np.isnan(rec.cp["PSM1"][6]).all()
    assert any(n.startswith("PSM3: 1 kinematics sample(s) without a value") and "first 4" in n for n in rec.report.notes)
    assert any(n.startswith("PSM1: 1 kinematics sample(s) without a value") for n in rec.report.notes)
    shifted = load_recording(tmp_path, 0, lag=1)  # the gap moves with the pairing
    assert not shifted.valid["PSM3"][3] and shifted.valid["PSM3"][4]
    jp["4"]["PSM3"][2] = float("inf")
    (folder / "api_jp_data.yaml").write_text(yaml.dump(jp))
    with pytest.raises(DataError, match=r"api_jp_data\.yaml: frame 4, PSM3: joints holds inf"):
        load_recording(tmp_path, 0)


def test_ecm_and_one_file_arms_are_left_out_with_a_note(tmp_path, scene):
    """An ECM entry (4 joints) is not read; an arm in one kinematics file only is not loaded; both said."""
    folder = _folder(tmp_path, scene)
    jp = yaml.safe_load((folder / "api_jp_data.yaml").read_text())
    cp = yaml.safe_load((folder / "api_cp_data.yaml").read_text())
    for k in jp:
        jp[k]["ECM"] = [0.1, 0.2, 0.05, 0.3]
        cp[k]["ECM"] = {"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0, 0]}
        del jp[k]["PSM3"]
    (folder / "api_jp_data.yaml").write_text(yaml.dump(jp))
    (folder / "api_cp_data.yaml").write_text(yaml.dump(cp))
    rec = load_recording(tmp_path, 0)
    assert rec.arms == ("PSM1",)
    assert "not loaded: ECM (not instrument arms: PSM1, PSM2, PSM3)" in rec.report.notes
    assert "not loaded: PSM3 (only in api_cp_data.yaml; an arm needs both kinematics files)" in rec.report.notes
    with pytest.raises(DataError, match="arm PSM3 not in api_cp_data.yaml/api_jp_data.yaml"):
        load_recording(tmp_path, 0, arms=["PSM3"])


def test_gripper_gaps_take_the_nearest_value(tmp_path, scene):
    folder = _folder(tmp_path, scene)
    grip = yaml.safe_load((folder / "gripper_angle.yaml").read_text())
    values = list(grip["PSM1"])
    values[2] = None
    values[3] = float("nan")
    grip["PSM1"] = values
    (folder / "gripper_angle.yaml").write_text(yaml.dump(grip))
    rec = load_recording(tmp_path, 0)
    raw = rec.raw_jaw["PSM1"]
    assert np.isfinite(raw).all() and "2 NaN value(s) took their nearest recorded neighbour's" in (
        rec.report.arms["PSM1"].jaw_source)
    grip["PSM1"] = [None] * len(values)
    (folder / "gripper_angle.yaml").write_text(yaml.dump(grip))
    rec = load_recording(tmp_path, 0)
    assert rec.raw_jaw["PSM1"] is None and "every PSM1 value" in rec.report.arms["PSM1"].jaw_source


def test_wrong_size_rotation(tmp_path, scene):
    folder = _folder(tmp_path, scene)
    cp = yaml.safe_load((folder / "api_cp_data.yaml").read_text())
    cp["6"]["PSM1"]["R"] = cp["6"]["PSM1"]["R"][:8]
    (folder / "api_cp_data.yaml").write_text(yaml.dump(cp))
    with pytest.raises(DataError, match=r"frame 6, PSM1: R has 8 values, expected 9"):
        load_recording(tmp_path, 0)


def test_bad_keypoint_entry_and_bad_ini(tmp_path, scene):
    folder = _folder(tmp_path, scene)
    lab = yaml.safe_load((folder / "keypoints_right.yaml").read_text())
    lab[2][3] = [1.0, 2.0, 3.0]
    (folder / "keypoints_right.yaml").write_text(yaml.dump(lab))
    with pytest.raises(DataError, match=r"keypoints_right\.yaml: frame 2, id 3: expected \[x, y\]"):
        load_recording(tmp_path, 0)
    ini = (folder / "StereoCalibrationDVRK.ini").read_text().replace("fc_y=", "fc_yy=", 1)
    (folder / "StereoCalibrationDVRK.ini").write_text(ini)
    with pytest.raises(DataError, match=r"\[StereoLeft\] has no 'fc_y'"):
        load_recording(tmp_path, 0)


def test_gripper_angle_wrong_length(tmp_path, scene):
    folder = _folder(tmp_path, scene)
    (folder / "gripper_angle.yaml").write_text(yaml.dump({"PSM1": [0.1, 0.2], "PSM3": [0.1] * 7}))
    with pytest.raises(DataError, match="PSM1 has 2 gripper angles, expected 7"):
        load_recording(tmp_path, 0)


def test_calibration_file_round_trip_and_errors(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [0.01, -0.02, 0.1]
    cal = Calibration.from_transforms({"PSM1": T}, method="test", note="x")
    path = write_calibration(tmp_path / "cal.json", cal)
    back = read_calibration(path)
    np.testing.assert_allclose(back.arms["PSM1"].T_cam_base, T)
    assert back.method == "test" and back.extra["note"] == "x"
    obj = json.loads(path.read_text())
    assert obj["format"] == "surgcalib-calibration" and obj["version"] == 1
    np.testing.assert_allclose(obj["arms"]["PSM1"]["dvrk_base_frame"], np.diag([-1, -1, 1, 1]) @ T)
    (tmp_path / "min.json").write_text(json.dumps({"arms": {"PSM3": {"T_cam_base": T.tolist()}}}))
    assert set(read_calibration(tmp_path / "min.json").arms) == {"PSM3"}
    bad = T.copy()
    bad[0, 0] = 2.0
    (tmp_path / "bad.json").write_text(json.dumps({"arms": {"PSM1": {"T_cam_base": bad.tolist()}}}))
    with pytest.raises(DataError, match="bad.json: arm 'PSM1': T_cam_base's rotation block is not a rotation"):
        read_calibration(tmp_path / "bad.json")
    (tmp_path / "short.json").write_text(json.dumps({"arms": {"PSM1": {"T_cam_base": [[1, 0, 0]]}}}))
    with pytest.raises(DataError, match="must be 4x4"):
        read_calibration(tmp_path / "short.json")


def test_video_cut_short_on_disk(tmp_path):
    """A file whose header promises more frames than it holds: named, never silently shortened."""
    scene = make_scene(n=8)
    folder = write_folder(tmp_path, scene, frames="mp4")
    path = folder / "regular" / "left_video.mp4"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"left_video\.mp4: (cannot open video|cannot decode frame|\d+ frames but)"):
        load_recording(tmp_path, 0)


def test_recording_pickles_with_an_open_video(tmp_path, scene):
    import pickle

    write_folder(tmp_path, scene, frames="mp4")
    rec = load_recording(tmp_path, 0, size=(140, 100))
    first = rec.frame(2).copy()
    back = pickle.loads(pickle.dumps(rec))
    np.testing.assert_array_equal(back.frame(2), first)
    np.testing.assert_array_equal(back.kp_left, rec.kp_left)


def test_right_labels_optional(tmp_path, scene):
    folder = write_folder(tmp_path, scene, frames="png")
    (folder / "keypoints_right.yaml").unlink()
    rec = load_recording(tmp_path, 0, size=None)
    assert np.isnan(rec.kp_right).all() and np.isfinite(rec.kp_left).any() and rec.has_labels
    assert rec.report.stereo.n_pairs == 0 and "no keypoints_right.yaml" in " ".join(rec.report.notes)


def test_second_arm_labelled_with_surgpose_ids_is_psm2(tmp_path, scene):
    """A PSM1 + PSM2 rig whose labeller followed SurgPose's table (ids 8-14 for the other arm): the ids are
    read as PSM2's, and the report says so; PSM2's own ids are read as they are."""
    folder = _folder(tmp_path, scene)
    for name in ("api_cp_data.yaml", "api_jp_data.yaml", "gripper_angle.yaml"):
        text = (folder / name).read_text()
        (folder / name).write_text(text.replace("PSM3", "PSM2"))
    rec = load_recording(tmp_path, 0)
    assert rec.arms == ("PSM1", "PSM2")
    psm2 = np.asarray(rec.keypoint_ids("PSM2")) - 1
    assert np.isfinite(rec.kp_left[:, psm2, 0]).any() and not np.isfinite(rec.kp_left[:, 7:14]).any()
    assert any("ids 8-14 read as PSM2's" in n for n in rec.report.notes)
    assert rec.report.arms["PSM2"].n_tips_left > 0
    own = _folder(tmp_path / "own", scene)  # labels already at PSM2's ids: unchanged, no note
    for name in ("api_cp_data.yaml", "api_jp_data.yaml", "gripper_angle.yaml"):
        (own / name).write_text((folder / name).read_text())
    lab = yaml.safe_load((own / "keypoints_left.yaml").read_text())
    for frame in lab.values():
        for kid in [k for k in (frame or {}) if 8 <= int(k) <= 14]:
            frame[int(kid) + 7] = frame.pop(kid)
    (own / "keypoints_left.yaml").write_text(yaml.dump(lab))
    rec2 = load_recording(tmp_path / "own", 0)
    assert not any("read as PSM2's" in n and "keypoints_left" in n for n in rec2.report.notes)
    assert np.allclose(np.nan_to_num(rec2.kp_left[:, psm2]), np.nan_to_num(rec.kp_left[:, psm2]))
    three = _folder(tmp_path / "three", scene)  # PSM1, PSM2 and PSM3 in the files; PSM3 not loaded
    for name in ("api_cp_data.yaml", "api_jp_data.yaml"):
        data = yaml.safe_load((three / name).read_text())
        for frame in data.values():
            frame["PSM2"] = frame["PSM3"]
        (three / name).write_text(yaml.dump(data))
    rec3 = load_recording(tmp_path / "three", 0, arms=["PSM1", "PSM2"])
    assert np.isfinite(rec3.kp_left[:, 7:14]).any() and not np.isfinite(rec3.kp_left[:, psm2]).any()
    assert not any("read as PSM2's" in n for n in rec3.report.notes)


def test_ini_with_a_byte_order_mark_loads(tmp_path, scene):
    folder = _folder(tmp_path, scene)
    ini = folder / "StereoCalibrationDVRK.ini"
    plain = load_recording(tmp_path, 0).camera.K_left
    ini.write_bytes(b"\xef\xbb\xbf" + ini.read_bytes())
    assert np.allclose(load_recording(tmp_path, 0).camera.K_left, plain)


def test_incomplete_frame_folder_gives_way_to_the_video(tmp_path):
    """Only some frames extracted beside the mp4 (a labeller's subset): the video is read, the report says
    why the folder was skipped; a right video that cannot be read is left out with its reason."""
    scene = make_scene(n=8)
    folder = write_folder(tmp_path, scene, frames="mp4")
    part = folder / "regular" / "left"
    part.mkdir(parents=True, exist_ok=True)
    for n in (0, 3):
        cv2.imwrite(str(part / f"frame{n}.png"), np.zeros((scene.size[1], scene.size[0], 3), np.uint8))
    rec = load_recording(tmp_path, 0)
    assert rec.report.frame_sources["left"].endswith("left_video.mp4") and rec.n_frames == 8
    assert any(n.startswith("left frames: skipped") and "frame1.png is missing" in n for n in rec.report.notes)
    right = next(p for p in (folder / "regular" / "right_video.mp4", folder / "right_video.mp4") if p.is_file())
    right.write_bytes(b"not a video")
    rec = load_recording(tmp_path, 0)
    assert rec.report.frame_sources["right"] is None
    assert any(n.startswith("right frames not used:") for n in rec.report.notes)


def test_ini_rational_terms_may_skip_one(tmp_path, scene):
    """kc_6 and kc_7 written without kc_5: the 8-term model with k4 = 0, not the 5-term one."""
    folder = _folder(tmp_path, scene)
    ini = folder / "StereoCalibrationDVRK.ini"
    lines = [ln for ln in ini.read_text().splitlines() if not ln.startswith("kc_5")]
    lines = [ln.replace("kc_6=0.0", "kc_6=0.01") for ln in lines]
    ini.write_text("\n".join(lines))
    d = load_recording(tmp_path, 0, size=None).camera.dist_left
    assert len(d) == 8 and d[5] == 0.0 and d[6] == pytest.approx(0.01)
