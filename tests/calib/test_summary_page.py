"""diagnostics/index.md: the decisions, frames and uncertainty in words, and the page a calibration writes."""

from __future__ import annotations

import json
import re
from types import SimpleNamespace

import numpy as np

from surgcalib.calib.summary_page import decisions, frames_lines, uncertainty_lines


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
