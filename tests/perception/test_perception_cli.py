"""train-perception -> detect -> (calibrate's readers), and segment, on a twin recording through the CLI."""

from __future__ import annotations

import json

import numpy as np
import yaml
from perception_helpers import TINY, TINY_REFINER
from test_perception_sam2 import FakeVideoPredictor
from typer.testing import CliRunner

from surgcalib.arms import N_KEYPOINT_IDS
from surgcalib.calib.sources import keypoints_from_file, mask_reader
from surgcalib.cli import load_commands
from surgcalib.data import Calibration, load_recording, write_calibration
from surgcalib.dataclass_io import to_dict
from surgcalib.eval.ground_truth import load_truth
from surgcalib.perception.model import load_model
from surgcalib.perception.prior import PriorConfig

runner = CliRunner()


def test_train_then_detect_feeds_calibrate(twin_recording, tmp_path):
    app = load_commands()
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump({"model": {k: list(v) if isinstance(v, tuple) else v for k, v in TINY.items()},
                                   "epochs": 2, "batch_size": 4, "frame_step": 3, "threads": 1,
                                   "tip_refiner": {"epochs": 1, "refiner": to_dict(TINY_REFINER)}}))
    model = tmp_path / "m.pt"
    r = runner.invoke(app, ["train-perception", str(twin_recording), "--videos", "0", "--out", str(model),
                            "--config", str(cfg), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "2/2 epochs" in r.output
    mf = load_model(model)
    info = mf.train_info
    assert info["data"]["videos"] == [0] and info["n_frames"] == 8 and info["n_frames_with_mask"] == 8
    assert mf.refiner is not None and len(info["tip_refiner_history"]) == 1
    # resuming a finished run trains nothing more and keeps the file valid
    r = runner.invoke(app, ["train-perception", str(twin_recording), "--videos", "0", "--out", str(model),
                            "--config", str(cfg), "--resume", "--no-progress"])
    assert r.exit_code == 0, r.output

    out = tmp_path / "det"  # a root: this video's files go to det/000001/
    r = runner.invoke(app, ["detect", str(twin_recording), "--video", "1", "--model", str(model), "--out", str(out),
                            "--frames", "0:24:2", "--ids", "all", "--no-progress"])
    assert r.exit_code == 0, r.output
    rec = load_recording(twin_recording, 1, size=(640, 512))  # calibrate's working size, not the raw 320x256
    kp = keypoints_from_file(out / "000001" / "keypoints_left.yaml", rec)
    assert kp.shape == (rec.n_frames, N_KEYPOINT_IDS, 2)
    det = yaml.safe_load((out / "000001" / "keypoints_left.yaml").read_text())
    assert sorted(det) == list(range(0, 24, 2))
    conf = yaml.safe_load((out / "000001" / "keypoints_left_confidence.yaml").read_text())
    for f, ids in det.items():  # nulls exactly where confidence < threshold; coordinates rescaled 2x
        for i, uv in ids.items():
            assert (uv is None) == (conf[f][i] < 0.3)
            if uv is not None:
                np.testing.assert_allclose(kp[f, i - 1], [(uv[0] + 0.5) * 2 - 0.5, (uv[1] + 0.5) * 2 - 0.5])
    m = mask_reader(out / "000001" / "masks_left", rec)(4)
    assert m.shape == (512, 640) and set(np.unique(m).tolist()) <= {0, 1, 3}
    report = json.loads((out / "000001" / "detect.json").read_text())
    assert report["n_frames"] == 12 and report["tip_refiner"] and report["mirror_tips"]
    # --views auto: the twin has a right video, detected into its own files for calibrate's right view
    right = yaml.safe_load((out / "000001" / "keypoints_right.yaml").read_text())
    right_conf = yaml.safe_load((out / "000001" / "keypoints_right_confidence.yaml").read_text())
    assert sorted(right) == sorted(det) and right_conf != conf  # the other image, not a copy of the left
    assert json.loads((out / "000001" / "detect_right.json").read_text())["side"] == "right"
    assert mask_reader(out / "000001" / "masks_right", rec, "right")(4).shape == (512, 640)
    # without mirrored windows; every point written (threshold 0), then the tips alone (the default)
    base = ["detect", str(twin_recording), "--video", "1", "--model", str(model), "--frames", "0:4", "--no-mirror-tips",
            "--threshold", "0", "--no-progress"]
    r = runner.invoke(app, base + ["--out", str(tmp_path / "det2"), "--ids", "all", "--views", "left"])
    assert r.exit_code == 0, r.output
    assert not (tmp_path / "det2" / "000001" / "keypoints_right.yaml").exists()
    assert not json.loads((tmp_path / "det2" / "000001" / "detect.json").read_text())["mirror_tips"]
    r = runner.invoke(app, base + ["--out", str(tmp_path / "det3")])
    assert r.exit_code == 0, r.output
    every = yaml.safe_load((tmp_path / "det2" / "000001" / "keypoints_left.yaml").read_text())
    tips = yaml.safe_load((tmp_path / "det3" / "000001" / "keypoints_left.yaml").read_text())
    assert json.loads((tmp_path / "det3" / "000001" / "detect.json").read_text())["ids"] == [4, 5, 11, 12]
    for f in every:
        assert all(every[f][i] is not None for i in every[f])
        assert tips[f] == {i: (uv if i in (4, 5, 11, 12) else None) for i, uv in every[f].items()}
    r = runner.invoke(app, base + ["--out", str(tmp_path / "det4"), "--ids", "3,6"])
    assert r.exit_code != 0 and "ids to write" in r.output
    # a second pass with a calibration (here the twin's own hand-eye) guiding the tip refiner
    cal = write_calibration(tmp_path / "cal.json", Calibration.from_transforms(load_truth(rec).T_cam_base))
    r = runner.invoke(app, base + ["--out", str(tmp_path / "det5"), "--calibration", str(cal), "--prior-sigma", "12",
                                   "--prior-sigma-rel", "6"])
    assert r.exit_code == 0, r.output
    info = json.loads((tmp_path / "det5" / "000001" / "detect.json").read_text())["tip_prior"]
    assert sorted(info.pop("shift_px")) == ["PSM1", "PSM3"] and info.pop("prior_s") >= 0
    assert sorted(info.pop("chosen")) == ["PSM1", "PSM3"]
    assert info == {"calibration": str(cal), "arms": ["PSM1", "PSM3"], "sigma": 12.0, "sigma_rel": 6.0, "place": True,
                    "gate": PriorConfig.gate, "merge": PriorConfig.merge, "px_scale": 0.5}
    r = runner.invoke(app, base + ["--out", str(tmp_path / "det6"), "--calibration", str(cal), "--prior-sigma", "0"])
    assert r.exit_code != 0 and "sigmas and gate must be > 0" in r.output
    # the same second pass from the plain run's detections.npz, without the model
    again = ["detect", str(twin_recording), "--video", "1", "--from", str(tmp_path / "det3"), "--threshold", "0",
             "--no-progress", "--out", str(tmp_path / "det7"), "--calibration", str(cal), "--prior-sigma", "12",
             "--prior-sigma-rel", "6"]
    r = runner.invoke(app, again)
    assert r.exit_code == 0 and "(detected at" in r.output, r.output
    kp5, kp7 = (tmp_path / d / "000001" / "keypoints_left.yaml" for d in ("det5", "det7"))
    assert kp7.read_text() == kp5.read_text()
    assert sorted(p.name for p in (tmp_path / "det7" / "000001" / "masks_left").iterdir()) == [f"frame{n}.png" for n in range(4)]
    r = runner.invoke(app, again + ["--model", str(model)])
    assert r.exit_code != 0 and "give --model (detect) or --from" in r.output


def test_detect_help_gives_the_tip_priors_defaults():
    """The help's defaults are written out (the CLI does not import the perception code to read them)."""
    r = runner.invoke(load_commands(), ["detect", "--help"], env={"COLUMNS": "300"})
    assert r.exit_code == 0
    assert f"(default {PriorConfig.sigma:g})" in r.output and f"(default {PriorConfig.sigma_rel:g})" in r.output


def test_segment_command_with_a_stand_in_predictor(twin_recording, tmp_path, monkeypatch):
    import surgcalib.perception.sam2 as sam2_mod

    app = load_commands()
    r = runner.invoke(app, ["segment", str(twin_recording), "--video", "0", "--checkpoint", str(tmp_path / "no.pt"),
                            "--out", str(tmp_path / "seg0"), "--no-progress"])
    assert r.exit_code == 2 and "checkpoint not found" in r.output  # a ConfigError: usage
    rec = load_recording(twin_recording, 0, size=None)
    true = [rec.mask(n) for n in range(rec.n_frames)]
    monkeypatch.setattr(sam2_mod, "build_sam2_predictor", lambda ckpt, cfg, device: FakeVideoPredictor(true))
    ckpt = tmp_path / "sam2.pt"
    ckpt.write_bytes(b"x")
    r = runner.invoke(app, ["segment", str(twin_recording), "--video", "0", "--checkpoint", str(ckpt),
                            "--out", str(tmp_path / "seg"), "--min-area", "0", "--no-progress"])
    assert r.exit_code == 0, r.output
    read = mask_reader(tmp_path / "seg" / "000000" / "masks_left", rec)
    for n in (0, 5, rec.n_frames - 1):
        want = true[n].copy()
        want[0:2, 0:2] = np.where(want[0:2, 0:2] == 3, 3, 1)  # the stand-in's speck for PSM1 (kept: min-area 0)
        np.testing.assert_array_equal(read(n), want)
