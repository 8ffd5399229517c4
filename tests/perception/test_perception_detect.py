"""detect: SurgPose-format output at the raw size, confidences, nulls below threshold, masks."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch
import yaml
from perception_helpers import TINY_REFINER, DrawnRecording, PeakRefiner, constant_model

from surgcalib.arms import N_KEYPOINT_IDS
from surgcalib.errors import DataError
from surgcalib.perception.detect import (
    RAW_FILE,
    Detector,
    RawDetections,
    detect_recording,
    redetect_recording,
)
from surgcalib.perception.io import read_keypoints_yaml
from surgcalib.perception.layout import DETECTED_IDS
from surgcalib.perception.model import ModelFile
from surgcalib.perception.window import apply_affine, invert_affine, window_affine


def test_detect_writes_surgpose_yaml_at_raw_size(tmp_path):
    rec = DrawnRecording(n_frames=3, size=(96, 80))
    bias = [4.0] * 8
    bias[1] = -4.0  # PSM1 wrist dot (id 2): confidence 0.018 -> null
    res = detect_recording(Detector(constant_model(bias)), rec, tmp_path / "det", threshold=0.3, progress=False)
    data = yaml.safe_load(res.keypoints_path.read_text())
    assert sorted(data) == [0, 1, 2]
    assert all(sorted(v) == sorted(DETECTED_IDS) for v in data.values())
    assert data[0][2] is None and all(data[f][i] is not None for f in data for i in DETECTED_IDS if i != 2)
    # a constant heatmap peaks at grid cell (0, 0): input pixel (0.5, 0.5) of 64x64, i.e. raw (1.0, 0.75)
    np.testing.assert_allclose(data[1][1], [(1.0) * 96 / 64 - 0.5, (1.0) * 80 / 64 - 0.5], atol=0.01)
    conf = yaml.safe_load(res.confidence_path.read_text())
    assert conf[0][2] == pytest.approx(torch.sigmoid(torch.tensor(-4.0)).item(), abs=1e-3)
    assert conf[0][1] == pytest.approx(torch.sigmoid(torch.tensor(4.0)).item(), abs=1e-3)
    arr = read_keypoints_yaml(res.keypoints_path, 3)
    assert arr.shape == (3, N_KEYPOINT_IDS, 2) and np.isnan(arr[:, 1]).all() and np.isfinite(arr[:, 0]).all()
    m = cv2.imread(str(res.masks_dir / "frame2.png"), cv2.IMREAD_UNCHANGED)
    assert m.shape == (80, 96) and m.dtype == np.uint8 and set(np.unique(m).tolist()) == {1}
    report = json.loads((tmp_path / "det" / "detect.json").read_text())
    assert report["frames_per_s"] > 0 and report["null_fraction"]["2"] == 1.0
    # everything below threshold -> every point null; mask class 2 is written as arm number 3
    res2 = detect_recording(Detector(constant_model([-6.0] * 8, mask_class=2)), rec, tmp_path / "d2",
                            frames=[1], progress=False)
    data2 = yaml.safe_load(res2.keypoints_path.read_text())
    assert list(data2) == [1] and all(v is None for v in data2[1].values())
    assert set(np.unique(cv2.imread(str(res2.masks_dir / "frame1.png"), cv2.IMREAD_UNCHANGED)).tolist()) == {3}


def test_tip_ids_stay_with_their_jaw_across_frames(monkeypatch):
    det = Detector(constant_model([0.0] * 8))
    k4, k5 = DETECTED_IDS.index(4), DETECTED_IDS.index(5)

    def fake_predict(images):
        out = []
        for im in images:
            n = int(im[0, 0, 0])
            uv = np.zeros((len(DETECTED_IDS), 2))
            a, b = np.array([10.0 + n, 5.0]), np.array([40.0 - n, 5.0])
            uv[k4], uv[k5] = (a, b) if n % 2 == 0 else (b, a)  # the network's order flips every frame
            out.append((uv, np.ones(len(DETECTED_IDS)), np.zeros(im.shape[:2], np.uint8), None))
        return out

    monkeypatch.setattr(det, "predict", fake_predict)
    frames = [(n, np.full((8, 8, 3), n, np.uint8)) for n in range(5)]
    dets = list(det.run(frames, batch_size=2))
    xs = [d.uv[k4, 0] for d in dets]
    assert xs == [10.0, 11.0, 12.0, 13.0, 14.0]


def test_the_tip_refiner_replaces_the_tips_of_arms_in_view():
    """PSM1's tips (confident) move to the refiner's peaks mapped back to the frame; PSM3's (confidence
    below REFINE_MIN_CONFIDENCE: out of view) keep the main network's."""
    bias = [0.0] * 8
    bias[3], bias[7] = 2.0, -6.0  # tip channels: PSM1 p = 0.88, PSM3 p = 0.0025
    main = constant_model(bias)
    img = np.random.default_rng(0).integers(0, 255, (128, 128, 3), dtype=np.uint8)  # = the refiner's frame size
    (uv0, conf0, _, _), = Detector(main).predict([img])
    with_ref = ModelFile(main.model, main.config, refiner=PeakRefiner([(20, 9), (5, 27)]).eval())
    (uv, conf, _, _), = Detector(with_ref, mirror_tips=False).predict([img])
    k = [DETECTED_IDS.index(i) for i in (4, 5, 11, 12)]
    A = window_affine(uv0[k[:2]].mean(0), 1.0, 0.0, TINY_REFINER.crop_size)  # zoom 2 x 64 px input = 128 px
    np.testing.assert_allclose(uv[k[:2]], apply_affine(invert_affine(A), np.array([[20.0, 9.0], [5.0, 27.0]])),
                               atol=1e-4)
    np.testing.assert_allclose(conf[k[:2]], torch.sigmoid(torch.tensor([3.0, 1.0])).numpy(), atol=1e-6)
    np.testing.assert_array_equal(uv[k[2:]], uv0[k[2:]])
    np.testing.assert_array_equal(conf[k[2:]], conf0[k[2:]])
    others = [j for j in range(len(DETECTED_IDS)) if j not in k]
    np.testing.assert_array_equal(uv[others], uv0[others])


def test_the_tip_refiner_sees_each_arms_own_mask():
    """The window's fourth channel is the main network's mask probability of the arm it refines: with
    PSM3's class everywhere, PSM1's window shows no mask and PSM3's a full one (inside the frame); with
    ``mirror_tips`` the refiner also sees both windows mirrored."""

    class Recorder(PeakRefiner):
        def forward(self, window):
            self.seen = window.clone()
            return super().forward(window)

    bias = [0.0] * 8
    bias[3], bias[7] = 2.0, 2.0  # both arms in view
    main = constant_model(bias, mask_class=2)
    ref = Recorder([(20, 9), (5, 27)], dataclasses.replace(TINY_REFINER, mask_blur=0.0)).eval()
    img = np.random.default_rng(0).integers(0, 255, (128, 128, 3), dtype=np.uint8)
    Detector(ModelFile(main.model, main.config, refiner=ref)).predict([img])
    assert ref.seen.shape == (4, 4, 32, 32)  # (PSM1, PSM3) windows, then mirrored
    torch.testing.assert_close(ref.seen[2:], ref.seen[:2].flip(-1))
    Detector(ModelFile(main.model, main.config, refiner=ref), mirror_tips=False).predict([img])
    assert ref.seen.shape == (2, 4, 32, 32)
    inside = ref.seen[:, 3, 16:24, 16:24]  # the tips are at the frame's corner: this part is on the frame
    assert inside[0].max() < 0.01 and inside[1].min() > 0.95  # softmax(5, 0, 0) = 0.987



def test_a_detection_is_written_again_from_its_own_output_without_the_network(tmp_path):
    """``detections.npz`` holds the detector's output before the threshold: ``redetect_recording`` writes
    the same files from it as a new run with that threshold, ids and frames would (masks copied)."""
    rec = DrawnRecording(n_frames=4, size=(96, 80))
    bias = [0.0] * 8
    bias[1], bias[3] = -1.0, 2.0  # id 2 at p = 0.27: null at 0.3, written at 0.2
    det = Detector(constant_model(bias))
    first = detect_recording(det, rec, tmp_path / "a", progress=False)
    raw = RawDetections.load(tmp_path / "a" / RAW_FILE, rec)
    assert raw.frames.tolist() == [0, 1, 2, 3] and raw.uv.shape == (4, len(DETECTED_IDS), 2) and raw.peaks is None
    again = redetect_recording(rec, tmp_path / "a", tmp_path / "b", frames=[1, 3], threshold=0.2, ids=[2, 4, 5])
    fresh = detect_recording(det, rec, tmp_path / "c", frames=[1, 3], threshold=0.2, ids=[2, 4, 5], progress=False)
    assert again.keypoints_path.read_text() == fresh.keypoints_path.read_text()
    assert again.confidence_path.read_text() == fresh.confidence_path.read_text()
    assert sorted(p.name for p in again.masks_dir.iterdir()) == ["frame1.png", "frame3.png"]
    assert (again.masks_dir / "frame3.png").read_bytes() == (first.masks_dir / "frame3.png").read_bytes()
    report = json.loads((tmp_path / "b" / "detect.json").read_text())
    assert report["from"] == str(tmp_path / "a") and report["frames_per_s"] == first.frames_per_s
    assert report["null_fraction"]["2"] == 0.0 and RawDetections.load(tmp_path / "b" / RAW_FILE, rec).frames.tolist() \
        == [1, 3]
    # in place, without masks: the raw file stays whole
    redetect_recording(rec, tmp_path / "a", tmp_path / "a", threshold=0.5, write_masks=False)
    assert RawDetections.load(tmp_path / "a" / RAW_FILE, rec).frames.tolist() == [0, 1, 2, 3]
    # without masks, into new folders
    for out in (detect_recording(det, rec, tmp_path / "new" / "d", write_masks=False, progress=False).out_dir,
                redetect_recording(rec, tmp_path / "a", tmp_path / "new" / "r", write_masks=False).out_dir):
        assert sorted(p.name for p in out.iterdir()) == ["detect.json", RAW_FILE, "keypoints_left.yaml",
                                                          "keypoints_left_confidence.yaml"]


def test_writing_a_detection_again_says_what_is_wrong_with_its_source(tmp_path):
    rec = DrawnRecording(n_frames=3, size=(96, 80))
    detect_recording(Detector(constant_model([0.0] * 8)), rec, tmp_path / "a", frames=[0, 1], progress=False)
    with pytest.raises(DataError, match=r"nowhere.*detections.npz: no such file"):
        redetect_recording(rec, tmp_path / "nowhere", tmp_path / "b")
    with pytest.raises(DataError, match="frame 2 was not detected"):
        redetect_recording(rec, tmp_path / "a", tmp_path / "b", frames=[1, 2])
    with pytest.raises(DataError, match="is of video 7 at 96x80, not of video 8 at 96x80"):
        redetect_recording(DrawnRecording(n_frames=3, size=(96, 80), video=8), tmp_path / "a", tmp_path / "b")
    with pytest.raises(DataError, match="frame 1 is not in video 7"):
        redetect_recording(DrawnRecording(n_frames=1, size=(96, 80)), tmp_path / "a", tmp_path / "b")
    (tmp_path / "a" / "masks_left" / "frame1.png").unlink()
    with pytest.raises(DataError, match=r"frame1.png: missing"):
        redetect_recording(rec, tmp_path / "a", tmp_path / "b")
    raw = RawDetections.load(tmp_path / "a" / RAW_FILE, rec)
    np.savez(tmp_path / "a" / RAW_FILE, frames=raw.frames, uv=raw.uv, confidence=raw.confidence, video=7,
             image_size=[96, 80], detected_ids=DETECTED_IDS, tip_own=np.zeros((2, 2, 2, 2)))
    with pytest.raises(DataError, match=r"lacks \['tip_candidates'\]"):
        redetect_recording(rec, tmp_path / "a", tmp_path / "b", write_masks=False)
    np.savez(tmp_path / "a" / RAW_FILE, frames=raw.frames, uv=raw.uv[:, :3], confidence=raw.confidence, video=7,
             image_size=[96, 80], detected_ids=DETECTED_IDS)
    with pytest.raises(DataError, match=r"uv has shape \(2, 3, 2\), expected \(2, 10, 2\)"):
        redetect_recording(rec, tmp_path / "a", tmp_path / "b", write_masks=False)
    for junk in (b"not an npz", b"PK\x03\x04 a truncated zip"):
        (tmp_path / "a" / RAW_FILE).write_bytes(junk)
        with pytest.raises(DataError, match="not a detections file"):
            redetect_recording(rec, tmp_path / "a", tmp_path / "b")
