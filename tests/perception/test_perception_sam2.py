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
from surgcalib.perception.sam2 import (
    build_prompts,
    build_sam2_predictor,
    masks_from_logits,
    segment_video,
)


class FakeVideoPredictor:
    """A stand-in for ``sam2.sam2_video_predictor.SAM2VideoPredictor`` (sam2 1.1.0), returning given 'true' masks.

    Modelled on the real class as run by ``benchmarks/sam2_check.py``: the same signatures (checked
    against the real one by ``test_stand_in_matches_the_real_interface`` where sam2 is installed), a
    JPEG folder of ``<int>.jpg`` frames sorted by integer stem (RuntimeError when empty), numpy or tensor
    clicks converted to float32/int32 tensors, ``(frame_idx, obj_ids, logits)`` with float32 logits
    ``[n_obj, 1, H, W]`` at the video's resolution, the state's own ``obj_ids`` list, a RuntimeError when
    propagating with no clicks, and nothing yielded by a backward pass from frame 0.

    With ``images`` given, each JPEG is matched to the nearest of them, so that a session over part of
    the video answers with that part's masks (as the real model answers from the folder's content).
    """

    def __init__(self, true_masks: list[np.ndarray], images: list[np.ndarray] | None = None):
        self.true = true_masks
        self.images = images
        self.calls: list[dict] = []
        self.propagations: list[tuple[int, bool]] = []
        self.sessions: list[list[int]] = []

    def init_state(self, video_path, offload_video_to_cpu=False, offload_state_to_cpu=False, async_loading_frames=False):
        names = [p for p in os.listdir(video_path) if os.path.splitext(p)[-1] in (".jpg", ".jpeg", ".JPG", ".JPEG")]
        names.sort(key=lambda p: int(os.path.splitext(p)[0]))
        if not names:
            raise RuntimeError(f"no images found in {video_path}")
        frames = [cv2.cvtColor(cv2.imread(os.path.join(video_path, n)), cv2.COLOR_BGR2RGB) for n in names]
        if self.images is None:
            ids = list(range(len(frames)))
        else:
            ids = [int(np.argmin([np.abs(f.astype(np.float32) - im).mean() for im in self.images])) for f in frames]
        self.sessions.append(ids)
        return {"num_frames": len(names), "video_height": frames[0].shape[0], "video_width": frames[0].shape[1],
                "obj_ids": [], "ids": ids, "cond": {}, "tracking": False}

    def add_new_points_or_box(self, inference_state, frame_idx, obj_id, points=None, labels=None,
                              clear_old_points=True, normalize_coords=True, box=None):
        if (points is not None) != (labels is not None):
            raise ValueError("points and labels must be provided together")
        if points is None and box is None:
            raise ValueError("at least one of points or box must be provided as input")
        points = torch.as_tensor(points, dtype=torch.float32)
        labels = torch.as_tensor(labels, dtype=torch.int32)
        self.calls.append({"frame": frame_idx, "obj_id": obj_id, "points": points.numpy(), "labels": labels.numpy(),
                           "session": len(self.sessions) - 1})
        if obj_id not in inference_state["obj_ids"]:
            inference_state["obj_ids"] = inference_state["obj_ids"] + [obj_id]
        inference_state["cond"].setdefault(obj_id, set()).add(frame_idx)
        return frame_idx, inference_state["obj_ids"], self._logits(inference_state, frame_idx)

    def _logits(self, state, f):
        out = []
        for oid in state["obj_ids"]:
            inside = self.true[state["ids"][f]] == oid
            lg = np.where(inside, 4.0, -4.0).astype(np.float32)
            if oid == 1:
                lg[0:2, 0:2] = 4.0  # a 4-pixel speck the post-processing must drop
            out.append(lg)
        return torch.from_numpy(np.stack(out)[:, None])  # [n_obj, 1, H, W]

    def propagate_in_video(self, inference_state, start_frame_idx=None, max_frame_num_to_track=None, reverse=False):
        if not inference_state["obj_ids"]:
            raise RuntimeError("No input points or masks are provided for any object; please add inputs first.")
        if start_frame_idx is None:
            start_frame_idx = min(min(c) for c in inference_state["cond"].values())
        self.propagations.append((start_frame_idx, reverse))
        n = inference_state["num_frames"]
        span = n if max_frame_num_to_track is None else max_frame_num_to_track
        if reverse:
            order = range(start_frame_idx, max(start_frame_idx - span, 0) - 1, -1) if start_frame_idx > 0 else []
        else:
            order = range(start_frame_idx, min(start_frame_idx + span, n - 1) + 1)
        for f in order:
            yield f, inference_state["obj_ids"], self._logits(inference_state, f)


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
    # an arm with fewer than min_points everywhere is prompted where it has the most points
    kp = rec.kp_left.copy()
    kp[:, 2:5] = np.nan  # PSM1: only the shaft and wrist dots left (ids 1, 2)...
    kp[2, 1] = np.nan  # ...and only the shaft dot on frame 2
    few = build_prompts(kp, rec.size, arms=["PSM1", "PSM3"], negatives=False)
    assert [(p.frame, p.obj_id, len(p.points)) for p in few] == [(1, 1, 2), (1, 3, 6)]
    kp[1] = np.nan  # frame 1 has nothing: frame 3 (two PSM1 points), not frame 2 (one)
    few = build_prompts(kp, rec.size, arms=["PSM1"])
    assert [(p.frame, len(p.points)) for p in few] == [(3, 2)]
    kp[:, :7] = np.nan
    assert build_prompts(kp, rec.size, arms=["PSM1"]) == []
    with pytest.raises(ConfigError, match="unknown arm"):
        build_prompts(rec.kp_left, rec.size, arms=["PSM4"])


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


def test_segment_in_chunks(tmp_path):
    rec = DrawnRecording(n_frames=7, size=(96, 80), seed=3)
    pred = FakeVideoPredictor(rec.masks, rec.images)
    res = segment_video(pred, rec.iter_frames(), rec.kp_left, tmp_path / "seg", min_area=10, progress=False, chunk=3)
    assert pred.sessions == [[0, 1, 2], [3, 4, 5], [6]]  # each session sees only its own frames
    assert pred.propagations == [(1, False), (1, True), (1, False), (1, True), (0, False)]
    assert sorted({p.frame for p in res.prompts}) == [1, 4, 6]  # global frame numbers
    for n in range(7):
        m = cv2.imread(str(tmp_path / "seg" / "masks_left" / f"frame{n}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(m, rec.masks[n])
    # a chunk with no usable prompt gets empty masks instead of failing the video
    kp = rec.kp_left.copy()
    kp[3:6] = np.nan
    pred = FakeVideoPredictor(rec.masks, rec.images)
    res = segment_video(pred, rec.iter_frames(), kp, tmp_path / "seg2", min_area=10, progress=False, chunk=3)
    assert pred.sessions == [[0, 1, 2], [6]] and res.empty_frames == {"PSM1": 3, "PSM3": 3}
    assert not cv2.imread(str(tmp_path / "seg2" / "masks_left" / "frame4.png"), cv2.IMREAD_UNCHANGED).any()
    with pytest.raises(ConfigError, match="chunk"):
        segment_video(pred, rec.iter_frames(), kp, tmp_path / "seg3", progress=False, chunk=-1)


def test_frames_out_of_order_are_refused(tmp_path):
    rec = DrawnRecording(n_frames=3)
    frames = [(0, rec.images[0]), (2, rec.images[2])]
    with pytest.raises(SurgcalibError, match="in order"):
        segment_video(FakeVideoPredictor(rec.masks), frames, rec.kp_left, tmp_path / "s", progress=False)


@pytest.fixture
def fake_sam2_package(tmp_path, monkeypatch):
    """A ``sam2`` package laid out as the 1.1.0 release (configs/ tree, build_sam's checkpoint table),
    whose ``build_sam2_video_predictor`` records its arguments and returns a stand-in."""
    root = tmp_path / "pkgs" / "sam2"
    for cfg in ("configs/sam2.1/sam2.1_hiera_t.yaml", "configs/sam2.1/sam2.1_hiera_l.yaml",
                "configs/sam2/sam2_hiera_l.yaml", "configs/sam2.1_training/sam2.1_hiera_b+_MOSE_finetune.yaml"):
        (root / cfg).parent.mkdir(parents=True, exist_ok=True)
        (root / cfg).write_text("model: {}\n")
    (root / "__init__.py").write_text("")
    (root / "build_sam.py").write_text(
        "HF_MODEL_ID_TO_FILENAMES = {\n"
        "    'facebook/sam2.1-hiera-tiny': ('configs/sam2.1/sam2.1_hiera_t.yaml', 'sam2.1_hiera_tiny.pt'),\n"
        "    'facebook/sam2.1-hiera-large': ('configs/sam2.1/sam2.1_hiera_l.yaml', 'sam2.1_hiera_large.pt'),\n"
        "    'facebook/sam2-hiera-large': ('configs/sam2/sam2_hiera_l.yaml', 'sam2_hiera_large.pt'),\n"
        "}\n"
        "calls = []\n"
        "def build_sam2_video_predictor(config_file, ckpt_path=None, device='cuda', mode='eval', **kw):\n"
        "    calls.append((config_file, ckpt_path, device))\n"
        "    if open(ckpt_path, 'rb').read() != b'ok':\n"
        "        raise RuntimeError('Error(s) in loading state_dict for SAM2VideoPredictor:\\n\\tMissing key(s)')\n"
        "    return 'predictor'\n")
    for name in [m for m in sys.modules if m == "sam2" or m.startswith("sam2.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.syspath_prepend(str(root.parent))
    import sam2.build_sam

    yield sam2.build_sam
    for name in [m for m in sys.modules if m == "sam2" or m.startswith("sam2.")]:
        del sys.modules[name]  # the fake goes; monkeypatch then puts back a real sam2 if one was imported


def test_config_from_checkpoint_name_and_checked_names(fake_sam2_package, tmp_path):
    from surgcalib.perception.sam2_build import packaged_configs, resolve_model_cfg

    assert packaged_configs() == ["configs/sam2.1/sam2.1_hiera_l.yaml", "configs/sam2.1/sam2.1_hiera_t.yaml",
                                  "configs/sam2/sam2_hiera_l.yaml"]  # training configs are not model configs
    assert resolve_model_cfg(None, tmp_path / "sam2.1_hiera_tiny.pt") == "configs/sam2.1/sam2.1_hiera_t.yaml"
    assert resolve_model_cfg(None, "sam2_hiera_large.pt") == "configs/sam2/sam2_hiera_l.yaml"
    assert resolve_model_cfg("configs/sam2.1/sam2.1_hiera_l", "x.pt") == "configs/sam2.1/sam2.1_hiera_l.yaml"
    assert resolve_model_cfg("sam2.1_hiera_t.yaml", "x.pt") == "configs/sam2.1/sam2.1_hiera_t.yaml"
    with pytest.raises(ConfigError, match="cannot tell the SAM 2 config"):
        resolve_model_cfg(None, "my_finetune.pt")
    with pytest.raises(ConfigError, match="not one the installed sam2 package ships"):
        resolve_model_cfg("configs/sam2.1/sam2.1_hiera_xl.yaml", "x.pt")


def test_build_predictor_passes_config_checkpoint_and_device(fake_sam2_package, tmp_path):
    ckpt = tmp_path / "sam2.1_hiera_tiny.pt"
    ckpt.write_bytes(b"ok")
    assert build_sam2_predictor(ckpt, None, "cpu") == "predictor"
    assert fake_sam2_package.calls[-1] == ("configs/sam2.1/sam2.1_hiera_t.yaml", str(ckpt), "cpu")
    auto = "cuda" if torch.cuda.is_available() else "cpu"
    build_sam2_predictor(ckpt, "configs/sam2.1/sam2.1_hiera_l.yaml")
    assert fake_sam2_package.calls[-1] == ("configs/sam2.1/sam2.1_hiera_l.yaml", str(ckpt), auto)
    ckpt.write_bytes(b"not a checkpoint of this model")
    with pytest.raises(SurgcalibError, match="could not build .*RuntimeError: Error.*does --model-cfg match"):
        build_sam2_predictor(ckpt, None, "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no usable CUDA device"):
            build_sam2_predictor(ckpt, None, "cuda")


def test_build_predictor_errors(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match="checkpoint not found"):
        build_sam2_predictor(tmp_path / "nope.pt")
    ckpt = tmp_path / "sam2.1_hiera_large.pt"
    ckpt.write_bytes(b"x")
    monkeypatch.setitem(sys.modules, "sam2", None)  # as on a machine without SAM 2
    monkeypatch.setitem(sys.modules, "sam2.build_sam", None)
    with pytest.raises(SurgcalibError, match="SAM 2 is not usable here"):
        build_sam2_predictor(ckpt)


def test_stand_in_matches_the_real_interface():
    """Where SAM 2 is installed (not in CI), the stand-in's methods take the real ones' parameters."""
    import inspect

    real = pytest.importorskip("sam2.sam2_video_predictor", reason="sam2 not installed").SAM2VideoPredictor
    for name in ("init_state", "add_new_points_or_box", "propagate_in_video"):
        want = inspect.signature(inspect.unwrap(getattr(real, name)))
        got = inspect.signature(getattr(FakeVideoPredictor, name))
        assert [(p.name, p.default) for p in got.parameters.values()] == \
            [(p.name, p.default) for p in want.parameters.values()], name
