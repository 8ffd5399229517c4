"""diagnostics/index.md: the decisions, frames and uncertainty in words, and the page a calibration writes."""

from __future__ import annotations

import json
import re
from types import SimpleNamespace

import numpy as np

from surgcalib.calib.handeye import FrameAxes, fit_hand_eye
from surgcalib.calib.summary_page import conditioning_warning, decisions, frames_lines, uncertainty_lines


def test_decisions_in_words():
    extra = {"init_fallback": "per-frame EPnP, since ...", "jaw_length": {"reason": "not identified"},
             "init_depth_scale": {"reason": "scale 0.92"},
             "init_insertion": {"reason": "kept at 0"}, "views": {"reason": "views: stereo (auto)"},
             "selection": {"returned": "surgcalib", "reason": "better"}}
    assert decisions(extra) == [("initialisation", "per-frame EPnP, since ..."), ("jaw length", "not identified"),
                                ("initial depth", "scale 0.92"),
                                ("insertion correction", "kept at 0"), ("views", "stereo (auto)"),
                                ("returned the surgcalib estimate", "better")]
    assert decisions({}) == []


def test_frames_left_out_by_reason():
    """Six frames: one failed initialisation, one residual outlier, one IoU outlier, three kept."""
    r = SimpleNamespace(frames=np.arange(6), used=np.array([0, 1, 1, 1, 1, 1], bool),
                        init=SimpleNamespace(failures={"too few keypoints": 1}),
                        fit=SimpleNamespace(inliers=np.array([0, 0, 0, 1, 1, 1], bool), threshold=0.002,
                                            residuals=np.array([np.nan, 0.005, 0.001, 0.001, 0.001, 0.001])))
    text = "\n".join(frames_lines(r))
    assert "6 tried, 5 used" in text and "3 kept" in text and "too few keypoints: 1" in text
    assert "1 with a residual above the cut-off (2.00 mm" in text and "1 with a mask IoU below" in text


def test_a_poorly_conditioned_fit_says_what_its_rotation_rests_on():
    """A clip whose pivots lie on a 2 mm line: the fit takes its rotation from the frame axes, and the
    warning says that a roll error every frame shares is beyond the recording, at the size assumed."""
    rng = np.random.default_rng(3)
    p_base = np.c_[np.linspace(0, 0.002, 30), np.zeros(30), np.zeros(30)] + rng.normal(0, 1e-5, (30, 3))
    p_cam = p_base + [0.0, 0.0, 0.12]
    axes = np.tile(np.eye(3), (30, 1, 1))
    still = fit_hand_eye(p_base, p_cam, axes=FrameAxes(axes, axes))
    assert not still.well_posed and still.axis_weights
    text = conditioning_warning(still, {"shared": {"axis_deg": 3.0}})
    assert text.startswith("poorly conditioned fit (30 inliers; spread of the kept positions 0.6,")
    assert "roll read wrong alike in every frame" in text and text.endswith("the uncertainty assumes 3° of it")
    assert "assumes" not in conditioning_warning(still, None)  # no uncertainty stage: no size to quote
    points_only = fit_hand_eye(p_base, p_cam)
    assert "roll" not in conditioning_warning(points_only, None)
    wide = rng.normal(0, 0.02, (30, 3))
    assert conditioning_warning(fit_hand_eye(wide, wide + [0.0, 0.0, 0.12]), None) is None


def test_uncertainty_lines():
    assert "none recorded" in uncertainty_lines(None)[0]
    u = {"rotation_deg": {"1sigma": 0.2, "95": 0.5}, "translation_mm": {"1sigma": 0.3, "95": 0.7},
         "tip_error_mm": {"rms": 0.4, "95": 0.9}}
    line = uncertainty_lines(u)[0]
    assert "0.50° (95 %)" in line and "0.70 mm (95 %)" in line and "0.90 mm (95 %)" in line


def test_calibrate_writes_the_page(twin_recording, tmp_path):
    from surgcalib.calib.config import CalibConfig
    from surgcalib.calib.run import run_calibration

    out = tmp_path / "cal"
    run_calibration(twin_recording, 0, out, config=CalibConfig(method="pnp-kabsch"), size=(320, 256))
    page = (out / "diagnostics" / "index.md").read_text()
    cal = json.loads((out / "calibration.json").read_text())
    for arm, entry in cal["arms"].items():
        band = entry["reprojection"]
        assert band["size"] == [320, 256] and band["n_frames"] > 0 and band["p50_px"] <= band["p95_px"]
        assert f"## {arm}" in page
        assert re.search(rf"\| {arm} \| pnp-kabsch \| \d+ / \d+ \|", page)
        assert f"{band['p50_px']:.1f} px median, {band['p95_px']:.1f} px for 95 %" in page
        if "uncertainty" not in entry:
            assert "uncertainty: none recorded" in page
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", page):
        assert (out / "diagnostics" / link).is_file(), link
    assert "trajectory_" in page and "surgcalib check" in page
