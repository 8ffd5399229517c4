"""The SAM 2 adapter's own code path, driven through a stand-in with SAM2VideoPredictor's interface."""

from __future__ import annotations

import os
import sys

import cv2
import numpy as np
import pytest
import torch
from perception_helpers import DrawnRecording

from surgcalib.errors import ConfigError, SurgcalibError
from surgcalib.perception.sam2 import build_prompts, build_sam2_predictor, masks_from_logits, segment_video


class FakeVideoPredictor:
    """Implements init_state / add_new_points_or_box / propagate_in_video as SAM 2 1.x does (signatures,
    JPEG-folder input, per-object logits at the video resolution), returning given 'true' masks."""

    def __init__(self, true_masks: list[np.ndarray]):
        self.true = true_masks
        self.calls: list[dict] = []
        self.propagations: list[tuple[int, bool]] = []

    def init_state(self, video_path, offload_video_to_cpu=False, offload_state_to_cpu=False, async_loading_frames=False):
        names = [p for p in os.listdir(video_path) if os.path.splitext(p)[-1] in (".jpg", ".jpeg")]
        names.sort(key=lambda p: int(os.path.splitext(p)[0]))
        first = cv2.imread(os.path.join(video_path, names[0]))
        return {"num_frames": len(names), "video_height": first.shape[0], "video_width": first.shape[1],
                "obj_ids": [], "names": names}

    def add_new_points_or_box(self, inference_state, frame_idx, obj_id, points=None, labels=None,
                              clear_old_points=True, normalize_coords=True, box=None):
        if (points is None) != (labels is None):
            raise ValueError("points and labels must be provided together")
        self.calls.append({"frame": frame_idx, "obj_id": obj_id, "points": np.asarray(points),
                           "labels": np.asarray(labels)})
        if obj_id not in inference_state["obj_ids"]:
            inference_state["obj_ids"].append(obj_id)
        return frame_idx, list(inference_state["obj_ids"]), self._logits(inference_state, frame_idx)

    def _logits(self, state, f):
        out = []
        for oid in state["obj_ids"]:
            inside = self.true[f] == oid
            lg = np.where(inside, 4.0, -4.0).astype(np.float32)
            if oid == 1:
                lg[0:2, 0:2] = 4.0  # a 4-pixel speck the post-processing must drop
            out.append(lg)
        return torch.from_numpy(np.stack(out)[:, None])  # [n_obj, 1, H, W]

    def propagate_in_video(self, inference_state, start_frame_idx=None, max_frame_num_to_track=None, reverse=False):
        self.propagations.append((start_frame_idx, reverse))
        n = inference_state["num_frames"]
        order = range(start_frame_idx, -1, -1) if reverse else range(start_frame_idx, n)
        for f in order:
            yield f, list(inference_state["obj_ids"]), self._logits(inference_state, f)


def test_prompts_per_arm_from_keypoints():
    rec = DrawnRecording(n_frames=4, size=(96, 80))
    prompts = build_prompts(rec.kp_left, rec.size)
    assert [(p.frame, p.obj_id) for p in prompts] == [(1, 1), (1, 3)]  # frame 0 skipped (labels may be off)
    for p in prompts:
        pos, neg = p.points[p.labels == 1], p.points[p.labels == 0]
        assert len(pos) == 6 and len(neg) == 5  # 5 keypoints + shaft click; the other arm's 5 as negatives
        own = cv2.dilate((rec.masks[1] == p.obj_id).astype(np.uint8), np.ones((5, 5), np.uint8))
        assert all(own[int(round(y)), int(round(x))] for x, y in pos), "positive clicks must be on the arm"
    every = build_prompts(rec.kp_left, rec.size, arms=["PSM3"], every=2)
    assert [p.frame for p in every] == [1, 3]
    with pytest.raises(ConfigError, match="unknown arm"):
        build_prompts(rec.kp_left, rec.size, arms=["PSM2"])


def test_masks_from_logits_resolves_overlap_and_specks():
    lg = np.full((2, 10, 10), -1.0, np.float32)
    lg[0, 2:8, 2:8] = 2.0
    lg[1, 4:10, 4:10] = 3.0  # overlaps obj 1; more confident there
    lg[0, 0, 9] = 5.0  # isolated pixel
    m = masks_from_logits(lg, [1, 3], min_area=3)
    assert m[3, 3] == 1 and m[5, 5] == 3 and m[9, 9] == 3 and m[0, 9] == 0 and m[0, 0] == 0


def test_segment_video_writes_masks_for_every_frame(tmp_path):
    rec = DrawnRecording(n_frames=5, size=(96, 80))
    pred = FakeVideoPredictor(rec.masks)
    res = segment_video(pred, rec.iter_frames(), rec.kp_left, tmp_path / "seg", min_area=10, progress=False)
    assert res.n_frames == 5
    assert {c["obj_id"] for c in pred.calls} == {1, 3} and {c["frame"] for c in pred.calls} == {1}
    assert all(c["points"].dtype == np.float32 and c["labels"].dtype == np.int32 for c in pred.calls)
    assert pred.propagations == [(1, False), (1, True)]  # forwards, then back to frame 0
    for n in range(5):
        m = cv2.imread(str(tmp_path / "seg" / "masks_left" / f"frame{n}.png"), cv2.IMREAD_UNCHANGED)
        assert m.shape == (80, 96)
        np.testing.assert_array_equal(m, rec.masks[n])  # speck removed, values 0/1/3
    assert (tmp_path / "seg" / "segment.json").is_file()
    assert res.empty_frames == {"PSM1": 0, "PSM3": 0}


def test_segment_needs_prompts(tmp_path):
    rec = DrawnRecording(n_frames=3)
    with pytest.raises(SurgcalibError, match="no frame has enough keypoints"):
        segment_video(FakeVideoPredictor(rec.masks), rec.iter_frames(), np.full((3, 14, 2), np.nan),
                      tmp_path / "s", progress=False)


def test_build_predictor_errors(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match="checkpoint not found"):
        build_sam2_predictor(tmp_path / "nope.pt")
    ckpt = tmp_path / "sam2.1_hiera_large.pt"
    ckpt.write_bytes(b"x")
    monkeypatch.setitem(sys.modules, "sam2", None)  # as on a machine without SAM 2
    monkeypatch.setitem(sys.modules, "sam2.build_sam", None)
    with pytest.raises(SurgcalibError, match="SAM 2 is not usable here"):
        build_sam2_predictor(ckpt)
