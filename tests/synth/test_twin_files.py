"""The twin's folders, read back with PyYAML, configparser, json and OpenCV only (not the project loader)."""

from __future__ import annotations

import configparser
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

TWIN_SIZE = (320, 256)  # as the twin_recording fixture in tests/conftest.py
TWIN_FRAMES = 24

FILES = ["keypoints_left.yaml", "keypoints_right.yaml", "bbox_left.json", "bbox_right.json", "api_cp_data.yaml",
         "api_jp_data.yaml", "gripper_angle.yaml", "StereoCalibrationDVRK.ini", "regular/left_video.mp4",
         "regular/right_video.mp4", "ground_truth.json"]


def _load(path: Path):
    with open(path) as f:
        return yaml.safe_load(f)


def test_layout_and_formats(twin_recording: Path) -> None:
    assert sorted(p.name for p in twin_recording.iterdir()) == ["000000", "000001"]
    W, H = TWIN_SIZE
    N = TWIN_FRAMES
    for folder in sorted(twin_recording.iterdir()):
        for name in FILES:
            assert (folder / name).is_file(), f"{folder / name} missing"
        for side in ("left", "right"):
            assert sorted(int(p.stem[5:]) for p in (folder / f"masks_{side}").glob("frame*.png")) == list(range(N))
            kp = _load(folder / f"keypoints_{side}.yaml")
            assert sorted(kp) == list(range(N))  # int frame keys
            for frame, pts in kp.items():
                assert set(pts) <= set(range(1, 15))
                assert {1, 2, 3, 4, 5, 8, 9, 10, 11, 12} <= set(pts)  # present, maybe null
                for v in pts.values():
                    if v is not None:
                        assert len(v) == 2 and all(float(x).is_integer() for x in v)
                        assert 0 <= v[0] <= W - 1 and 0 <= v[1] <= H - 1
            bb = json.loads((folder / f"bbox_{side}.json").read_text())
            assert sorted(bb, key=int) == [str(n) for n in range(N)]
            for entry in bb.values():
                assert set(entry) == {"obj1", "obj2"}
                for box in entry.values():
                    assert box is None or (len(box) == 4 and all(isinstance(x, int) for x in box))
            cap = cv2.VideoCapture(str(folder / "regular" / f"{side}_video.mp4"))
            assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == N
            assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (W, H)
            assert abs(cap.get(cv2.CAP_PROP_FPS) - 30.0) < 1e-6
            ok, img = cap.read()
            assert ok and img.shape == (H, W, 3)
            cap.release()
            m = cv2.imread(str(folder / f"masks_{side}" / "frame0.png"), cv2.IMREAD_UNCHANGED)
            assert m.dtype == np.uint8 and m.shape == (H, W) and set(np.unique(m)) <= {0, 1, 3}
        cp = _load(folder / "api_cp_data.yaml")
        assert sorted(cp, key=int) == [str(n) for n in range(N)]  # string frame keys
        for entry in cp.values():
            assert set(entry) == {"PSM1", "PSM3"}
            for arm in entry.values():
                R = np.array(arm["R"]).reshape(3, 3)
                assert len(arm["t"]) == 3
                np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        jp = _load(folder / "api_jp_data.yaml")
        assert sorted(jp, key=int) == [str(n) for n in range(N)]
        q = np.array([jp[str(n)]["PSM1"] for n in range(N)])
        assert q.shape == (N, 6) and (q[:, 2] > 0.05).all() and (q[:, 2] < 0.24).all()  # insertion in metres
        grip = _load(folder / "gripper_angle.yaml")
        assert set(grip) == {"PSM1", "PSM3"} and all(len(v) == N - 1 for v in grip.values())
        ini = configparser.ConfigParser()
        ini.read(folder / "StereoCalibrationDVRK.ini")
        for sec in ("StereoLeft", "StereoRight"):
            assert (int(ini[sec]["res_x"]), int(ini[sec]["res_y"])) == (W, H)
            for k in ["fc_x", "fc_y", "cc_x", "cc_y"] + [f"kc_{i}" for i in range(8)]:
                float(ini[sec][k])
        T = np.array([float(ini["StereoRight"][f"T_{i}"]) for i in range(3)])
        assert 5.0 < np.linalg.norm(T) < 7.0  # millimetres


def test_ini_matches_ground_truth(twin_recording: Path) -> None:
    """The ini's R is the OpenCV R transposed (MATLAB export), T in mm; intrinsics as in ground truth."""
    folder = twin_recording / "000000"
    gt = json.loads((folder / "ground_truth.json").read_text())
    cam = gt["camera"]
    ini = configparser.ConfigParser()
    ini.read(folder / "StereoCalibrationDVRK.ini")
    s = ini["StereoRight"]
    R_ini = np.array([float(s[f"R_{i}"]) for i in range(9)]).reshape(3, 3)
    assert gt["ini_R_convention"] == "transposed"
    np.testing.assert_allclose(R_ini.T, np.array(cam["R"]), atol=1e-9)
    np.testing.assert_allclose([float(s[f"T_{i}"]) * 1e-3 for i in range(3)], cam["T"], atol=1e-9)
    K = np.array(cam["K_left"])
    left = ini["StereoLeft"]
    np.testing.assert_allclose([float(left[k]) for k in ("fc_x", "fc_y", "cc_x", "cc_y")],
                               [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], atol=1e-6)


def test_gripper_and_joints_are_reported_not_true(twin_recording: Path, twin_recording_clean: Path) -> None:
    """With noise, reported joints differ from truth by dVRK-like amounts; without, they equal it."""
    for root, noisy in ((twin_recording, True), (twin_recording_clean, False)):
        folder = root / "000000"
        gt = json.loads((folder / "ground_truth.json").read_text())
        jp = _load(folder / "api_jp_data.yaml")
        grip = _load(folder / "gripper_angle.yaml")
        for arm in ("PSM1", "PSM3"):
            q_rep = np.array([jp[str(n)][arm] for n in range(TWIN_FRAMES)])
            q_true = np.array(gt["arms"][arm]["frames"]["joints"])
            jaw_true = np.array(gt["arms"][arm]["frames"]["jaw"])
            err = q_rep - q_true
            if noisy:
                off = np.degrees(np.abs(err[:, :2].mean(0)))
                assert ((off > 0.8) & (off < 3.5)).all(), off
                assert 1.5e-3 < abs(err[:, 2].mean()) < 8e-3
                assert np.degrees(np.abs(err[:, 3:]).max()) < 10.0
            else:
                np.testing.assert_allclose(err, 0.0, atol=1e-12)
                np.testing.assert_allclose(grip[arm], jaw_true[1:], atol=1e-12)


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    from surgcalib.data.synth import write_twin

    a, b = tmp_path / "a", tmp_path / "b"
    for out, threads in ((a, 1), (b, 2)):  # and the threads do not change the bytes
        write_twin(out, videos=[3], frames=3, size=(160, 128), seed=7, noise="realistic", progress=False,
                   threads=threads)
    fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    fb = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert fa == fb and (Path("000003") / "ground_truth.json") in fa
    for rel in fa:
        if rel.suffix != ".mp4":
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    c = tmp_path / "c"
    write_twin(c, videos=[3], frames=3, size=(160, 128), seed=8, noise="realistic", progress=False)
    assert (c / "000003" / "api_jp_data.yaml").read_bytes() != (a / "000003" / "api_jp_data.yaml").read_bytes()


def test_evaluation_only_videos_have_the_same_labels_kinematics_and_truth(tmp_path: Path) -> None:
    import json

    from surgcalib.data import load_recording
    from surgcalib.data.synth import write_twin

    full, lite = tmp_path / "full", tmp_path / "lite"
    write_twin(full, videos=[0, 1], frames=4, size=(160, 128), seed=5, progress=False)
    write_twin(lite, videos=[0, 1], frames=4, size=(160, 128), seed=5, progress=False, images=[0])
    # video 0 rendered in both: identical files (videos aside)
    for rel in sorted(p.relative_to(full / "000000") for p in (full / "000000").rglob("*") if p.is_file()):
        if rel.suffix != ".mp4":
            assert (lite / "000000" / rel).read_bytes() == (full / "000000" / rel).read_bytes(), rel
    a, b = full / "000001", lite / "000001"
    assert not (b / "masks_left").exists() and not (b / "bbox_left.json").exists()
    for name in ("keypoints_left.yaml", "keypoints_right.yaml", "api_cp_data.yaml", "api_jp_data.yaml",
                 "gripper_angle.yaml", "StereoCalibrationDVRK.ini"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    ga, gb = json.loads((a / "ground_truth.json").read_text()), json.loads((b / "ground_truth.json").read_text())
    assert ga.pop("images") is True and gb.pop("images") is False and ga == gb
    # the loader reads it (grey frames, no masks), with the same labels as the rendered one
    ra, rb = load_recording(full, 1, size=(160, 128)), load_recording(lite, 1, size=(160, 128))
    assert rb.n_frames == ra.n_frames == 4 and not rb.has_masks("left")
    np.testing.assert_array_equal(rb.kp_left, ra.kp_left)
    assert np.ptp(rb.frame(2)) <= 8  # flat grey (up to the codec)


def test_a_psm2_twin_has_its_ids_masks_and_place(tmp_path: Path) -> None:
    from surgcalib.data.synth import write_twin
    from surgcalib.errors import SurgcalibError

    write_twin(tmp_path / "p2", videos=[0], frames=3, size=(160, 128), seed=4, arms=("PSM1", "PSM2"), progress=False)
    write_twin(tmp_path / "p3", videos=[0], frames=3, size=(160, 128), seed=4, progress=False)
    folder = tmp_path / "p2" / "000000"
    ids = {i for frame in _load(folder / "keypoints_left.yaml").values() for i in frame}
    assert ids <= set(range(1, 8)) | set(range(15, 22)) and {18, 19} & ids
    values = set()
    for n in range(3):
        values |= set(np.unique(cv2.imread(str(folder / "masks_left" / f"frame{n}.png"), cv2.IMREAD_UNCHANGED)).tolist())
    assert values == {0, 1, 2}
    assert set(_load(folder / "api_jp_data.yaml")["0"]) == {"PSM1", "PSM2"}
    g2 = json.loads((folder / "ground_truth.json").read_text())["arms"]
    g3 = json.loads((tmp_path / "p3" / "000000" / "ground_truth.json").read_text())["arms"]
    assert g2["PSM1"]["T_cam_base"] == g3["PSM1"]["T_cam_base"]  # adding PSM2 leaves the seed's PSM1 as it was
    assert g2["PSM2"]["hand"] == g3["PSM3"]["hand"] == "left" and g2["PSM2"]["label"] == 2
    with pytest.raises(SurgcalibError, match="PSM2 and PSM3 are both placed as the left-hand instrument"):
        write_twin(tmp_path / "x", videos=[0], frames=3, size=(160, 128), arms=("PSM1", "PSM2", "PSM3"), progress=False)
    with pytest.raises(SurgcalibError, match="arms must be distinct arms of PSM1, PSM2, PSM3"):
        write_twin(tmp_path / "x", videos=[0], frames=3, size=(160, 128), arms=("PSM4",), progress=False)
    assert not (tmp_path / "x").exists()  # a refused twin leaves no folder behind
