"""detect on any arm pairing: the network's right-/left-hand instruments written as the recording's arms
(PSM1 + PSM2: ids 1-5 and 15-19, mask values 1 and 2), and calibrate taking them as they are."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml
from perception_helpers import constant_model
from typer.testing import CliRunner

from surgcalib.cli import load_commands
from surgcalib.data import load_recording, read_calibration
from surgcalib.errors import DataError
from surgcalib.perception.detect import calibrated_arms
from surgcalib.perception.detector import Detector, FrameDetection
from surgcalib.perception.io import read_keypoints_yaml
from surgcalib.perception.layout import arm_layout
from surgcalib.perception.model import save_model

runner = CliRunner()
PSM1_IDS, PSM2_IDS = [1, 2, 3, 4, 5], [15, 16, 17, 18, 19]


def _mask_values(folder, frame):
    return set(np.unique(cv2.imread(str(folder / f"frame{frame}.png"), cv2.IMREAD_UNCHANGED)).tolist())


def _written(path):
    """frame -> the ids written with a point (not null)."""
    return {f: {i for i, uv in ids.items() if uv is not None} for f, ids in yaml.safe_load(path.read_text()).items()}


def test_arm_layouts():
    surgpose = arm_layout(["PSM1", "PSM3"])
    assert surgpose.arms == ("PSM1", "PSM3") and surgpose.ids == (1, 2, 3, 4, 5, 8, 9, 10, 11, 12)
    psm2 = arm_layout(["PSM2", "PSM1"])
    assert psm2.arms == ("PSM1", "PSM2") and psm2.ids == tuple(PSM1_IDS + PSM2_IDS)
    assert psm2.tip_ids == (4, 5, 18, 19) and surgpose.tip_ids == (4, 5, 11, 12)
    assert arm_layout(["PSM2"]).arms == ("PSM1", "PSM2")
    network = np.array([[0, 1, 3]], np.uint8)  # the network's values: SurgPose's arm numbers
    assert psm2.relabel_mask(network).tolist() == [[0, 1, 2]]
    assert surgpose.relabel_mask(network).tolist() == [[0, 1, 3]]
    with pytest.raises(DataError, match="rec/000001: PSM3 and PSM2 are both left-hand instruments"):
        arm_layout(["PSM1", "PSM2", "PSM3"], "rec/000001")


def test_detect_writes_psm2_ids_and_mask_value(unlabelled_psm2_twin, tmp_path):
    root, _ = unlabelled_psm2_twin
    app = load_commands()
    model = tmp_path / "m.pt"
    mf = constant_model([4.0] * 8, mask_class=2)  # every point confident; every pixel the left-hand instrument
    save_model(model, mf.model)
    det = tmp_path / "det"
    r = runner.invoke(app, ["detect", str(root), "--video", "0", "--model", str(model), "--out", str(det),
                            "--frames", "0:4", "--ids", "all", "--no-progress"])
    assert r.exit_code == 0, r.output
    folder = det / "000000"
    assert _written(folder / "keypoints_left.yaml") == {f: set(PSM1_IDS + PSM2_IDS) for f in range(4)}
    assert _mask_values(folder / "masks_left", 2) == {2}
    report = json.loads((folder / "detect.json").read_text())
    assert report["arms"] == ["PSM1", "PSM2"] and report["ids"] == PSM1_IDS + PSM2_IDS
    assert sorted(int(i) for i in report["null_fraction"]) == PSM1_IDS + PSM2_IDS
    # written again from detections.npz: 'tips' are this recording's tips
    r = runner.invoke(app, ["detect", str(root), "--video", "0", "--from", str(det), "--out", str(tmp_path / "tips"),
                            "--no-progress"])
    assert r.exit_code == 0, r.output
    assert _written(tmp_path / "tips" / "000000" / "keypoints_left.yaml") == {f: {4, 5, 18, 19} for f in range(4)}
    assert _mask_values(tmp_path / "tips" / "000000" / "masks_left", 3) == {2}
    # PSM3's ids are not this recording's
    r = runner.invoke(app, ["detect", str(root), "--video", "0", "--from", str(det), "--out", str(tmp_path / "bad"),
                            "--ids", "11,12", "--no-progress"])
    assert r.exit_code != 0 and "subset of [1, 2, 3, 4, 5, 15, 16, 17, 18, 19]" in r.output


def test_calibrate_takes_psm2_detections_as_written(unlabelled_psm2_twin, tmp_path, monkeypatch):
    """A detector that sees the true points (the twin's labels, put into the network's own order: the
    right-hand instrument at ids 1-5, the left-hand at 8-12) and right-/left-hand masks: what detect
    writes calibrates PSM2."""
    root, labels = unlabelled_psm2_twin
    n = load_recording(root, 0, size=None).n_frames
    truth = read_keypoints_yaml(labels, n)[:, np.array(PSM1_IDS + PSM2_IDS) - 1]

    def seeing(self, frames, batch_size=4):
        for k, image in frames:
            mask = np.zeros(image.shape[:2], np.uint8)
            mask[:, : image.shape[1] // 2], mask[:, image.shape[1] // 2:] = 3, 1  # network values
            uv = truth[k]
            yield FrameDetection(k, np.nan_to_num(uv), np.isfinite(uv[:, 0]).astype(float), mask)

    monkeypatch.setattr(Detector, "run", seeing)
    model = tmp_path / "m.pt"
    save_model(model, constant_model([0.0] * 8).model)
    app = load_commands()
    det = tmp_path / "det"
    r = runner.invoke(app, ["detect", str(root), "--video", "0", "--model", str(model), "--out", str(det),
                            "--ids", "all", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert _mask_values(det / "000000" / "masks_left", 0) == {1, 2}
    r = runner.invoke(app, ["calibrate", str(root), "--video", "0", "--out", str(tmp_path / "cal"),
                            "--method", "pnp-kabsch", "--keypoints", str(det / "000000" / "keypoints_left.yaml"),
                            "--masks", str(det)])
    assert r.exit_code == 0, r.output
    cal = read_calibration(tmp_path / "cal" / "calibration.json")
    assert sorted(cal.arms) == ["PSM1", "PSM2"]
    assert calibrated_arms(load_recording(root, 0, size=None), cal) == ["PSM1", "PSM2"]  # what guides the tips
    gt = json.loads((root / "000000" / "ground_truth.json").read_text())["arms"]["PSM2"]
    true = np.array(gt["frames"]["T_cam_tip"])[:, :3, 3]
    rep = load_recording(root, 0).cp["PSM2"][:, :3, 3]
    T = cal.arms["PSM2"].T_cam_base
    err = np.linalg.norm(rep @ T[:3, :3].T + T[:3, 3] - true, axis=1).mean()
    assert err < 0.015 and err < 0.5 * np.linalg.norm(rep - true, axis=1).mean()
