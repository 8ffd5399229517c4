"""``calibrate`` on a data folder: load, choose sources, run the pipeline, write everything.

:func:`run_calibration` is what ``surgcalib calibrate`` and ``surgcalib.demo`` call: it loads the
recording (undistorted, at the working size), picks keypoints (the recording's labels or a detections
file) and masks (``masks_left/`` or a folder), runs :func:`~surgcalib.calib.pipeline.calibrate`, and
writes ``DIR/calibration.json`` (docs/calibration-format.md), the dVRK snippets
(``DIR/dvrk_base_frame_<arm>.json``, :mod:`surgcalib.calib.dvrk_output`) and ``DIR/diagnostics/``.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.diagnostics import write_diagnostics
from surgcalib.calib.dvrk_output import DvrkOptions, apply_base_frames, plan_dvrk_output, write_dvrk_outputs
from surgcalib.calib.pipeline import CalibrationResult, calibrate, check_device
from surgcalib.calib.reprojection import calibration_band
from surgcalib.calib.sources import (
    keypoints_from_file,
    kinematics_from_files,
    mask_reader,
)
from surgcalib.calib.summary_page import write_summary_page
from surgcalib.data import Calibration, load_recording, write_calibration
from surgcalib.errors import DataError
from surgcalib.kinematics import PSM

LABELS_WARNING = ("keypoints: the recording's own labels of the calibration video. The paper calibrates "
                  "from a detector's keypoints (never from labels of the calibration video): use "
                  "--keypoints FILE (e.g. from `surgcalib detect`) for a result comparable to it.")


@dataclass
class RunOutput:
    """What :func:`run_calibration` wrote."""

    result: CalibrationResult
    calibration: Path
    dvrk_snippets: dict[str, list[Path]]
    diagnostics: Path
    keypoint_note: str
    dvrk_notes: dict[str, str]


def run_calibration(data: str | Path, video: int, out: str | Path, arms: list[str] | None = None,
                    keypoints: str = "labels", masks: str | Path | None = None,
                    config: CalibConfig | None = None, size: tuple[int, int] = (640, 512),
                    frames: str | None = None, resume: bool = False, device: str = "cpu",
                    plots: bool = True, dvrk: DvrkOptions | None = None, keypoints_right: str | None = None,
                    masks_right: str | Path | None = None, arm_json: str | None = None,
                    tool_json: str | None = None) -> RunOutput:
    """Calibrate ``data``'s trajectory ``video`` and write the results into ``out``.

    ``keypoints_right``, ``masks_right``: the right view's detections file and mask folder for
    ``views: stereo`` (default: the recording's right labels, when the left keypoints are labels, and
    ``masks_right/``).

    ``dvrk``: the recorded base frames and names the dVRK snippets are computed with (docs/dvrk-output.md).

    ``arm_json``, ``tool_json``: the dVRK's own arm and tool files, for every arm or per arm
    (:func:`~surgcalib.calib.sources.kinematics_from_files`); default the Classic PSM + LND 400006.

    ``out`` is created once the inputs have loaded, and removed again when the run fails before
    writing anything into it.
    """
    cfg = config or CalibConfig()
    check_device(device)
    out = Path(out)
    rec = load_recording(data, video, size=size, undistort=True, arms=arms)
    dvrk_plan = plan_dvrk_output(rec.folder, list(rec.arms), dvrk)
    kp, kp_src, kp_note, mask_fn, mask_src = _left_sources(rec, keypoints, masks, cfg)
    kp_right = None if keypoints_right is None else keypoints_from_file(keypoints_right, rec, "right")
    mask_right_fn = None if masks_right is None else mask_reader(masks_right, rec, "right")
    models = kinematics_from_files(arm_json, tool_json, list(rec.arms))
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        result = calibrate(rec, cfg, arms=arms, frames=frames, out=out, resume=resume, keypoint_source=kp_src,
                           kp_left=kp, mask_source=mask_src, mask_fn=mask_fn, device=device, kp_right=kp_right,
                           mask_right_fn=mask_right_fn, psm=models)
    except BaseException:
        if created and not any(p.is_file() for p in out.rglob("*")):
            shutil.rmtree(out)
        raise
    run = {"root": str(data), "video": int(video), "frames": frames or "all"}
    cal = _calibration(result, rec, (kp, kp_right), models, device, run)
    apply_base_frames(cal, dvrk_plan)
    cal_path = write_calibration(out / "calibration.json", cal)
    snippets = write_dvrk_outputs(out, cal, dvrk_plan)
    diag = write_diagnostics(result, out, rec, plots=plots)
    write_summary_page(result, cal, diag, cal.extra["data"])
    rec.close()
    notes = {arm: dvrk_plan.arms[arm].assumption for arm in cal.arms}
    return RunOutput(result, cal_path, snippets, diag, kp_note, notes)


def _left_sources(rec, keypoints: str, masks: str | Path | None, cfg: CalibConfig):
    """``(kp, kp_source, kp_note, mask_fn, mask_source)`` of the left view: labels or a detections file,
    ``masks_left/`` or a mask root (the surgcalib method refuses a recording with neither)."""
    if keypoints == "labels":
        rec.require_labels("calibrate with --keypoints labels (the default; or --keypoints FILE of detections, "
                           "e.g. from `surgcalib detect`)")
        kp, kp_note, kp_src = None, LABELS_WARNING, "labels (keypoints_left.yaml of the calibration video)"
    else:
        kp = keypoints_from_file(keypoints, rec)
        kp_src = f"detections file {keypoints}"
        kp_note = f"keypoints: {kp_src}"
    if masks is not None:
        return kp, kp_src, kp_note, mask_reader(masks, rec), f"folder {masks}"
    if cfg.method == "surgcalib" and not rec.has_masks("left"):
        raise DataError(f"{rec.folder}: no masks_left/ folder; the surgcalib method needs instrument "
                        "masks (--masks DIR, e.g. from `surgcalib detect` or `segment`), or use "
                        "--method pnp-kabsch")
    return kp, kp_src, kp_note, None, "masks_left/ of the recording"


def _calibration(result: CalibrationResult, rec, keypoints: tuple, models: dict, device: str,
                 data: dict) -> Calibration:
    """The calibration file's content: the result, each arm's reprojection band (from the ``(left, right)``
    keypoints the calibration used; ``None``: the labels) and kinematics, the run's device and data
    (``data`` gains the applied lags)."""
    kp, kp_right = keypoints
    cal = result.to_calibration()
    for arm, r in result.arms.items():
        cal.arms[arm].extra["reprojection"] = calibration_band(rec, arm, r.T_cam_base, r.frames, kp, kp_right)
    cal.extra["device"] = device
    default = PSM.classic_lnd().name
    cal.extra["kinematics"] = {a: (models[a].name if a in models else default) for a in result.arms}
    cal.extra["data"] = {**data, "lag": {a: int(rec.lag[a]) for a in result.arms}}
    return cal
