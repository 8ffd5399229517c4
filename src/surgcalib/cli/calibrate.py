"""``surgcalib calibrate``: hand-eye calibration of each arm from one video (the SurgCalib method)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from surgcalib.cli import app
from surgcalib.cli._errors import reported_errors
from surgcalib.cli._options import (
    ArmsOpt,
    DataArg,
    FramesOpt,
    MasksOpt,
    VideoOpt,
    mask_folder,
    out_option,
    parse_arms,
    parse_frames,
    parse_size,
    right_keypoints_file,
    right_mask_folder,
    size_option,
)


#: Calibration methods.
Method = Literal["surgcalib", "pnp-kabsch"]
#: Which images the refinement compares.
Views = Literal["auto", "left", "stereo"]
#: Where the renderer runs.
Device = Literal["cpu", "cuda"]


@app.command("calibrate")
def calibrate_cmd(
    data: DataArg,
    video: VideoOpt,
    out: Annotated[Path, out_option("Output folder (calibration.json, dvrk_base_frame_<arm>.json, diagnostics/).")],
    arms: ArmsOpt = None,
    keypoints: Annotated[str, typer.Option(
        "--keypoints", help="'labels' (the recording's) or a SurgPose-format keypoint YAML of detections.")] = "labels",
    masks: MasksOpt = None,
    method: Annotated[Optional[Method], typer.Option(
        "--method", help="surgcalib (default), or the keypoint-only baseline pnp-kabsch; overrides the config file's.")] = None,
    size: Annotated[str, size_option()] = "640x512",
    frames: FramesOpt = None,
    device: Annotated[Device, typer.Option(
        "--device", help="cpu (numba renderer) or cuda (gsplat renderer; needs a GPU and surgcalib[cuda]).")] = "cpu",
    config: Annotated[Optional[Path], typer.Option("--config", help="CalibConfig sections in JSON or YAML (docs/calibration.md).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue a killed run from OUT/checkpoint/.")] = False,
    views: Annotated[Optional[Views], typer.Option(
        "--views", help="left, stereo (each frame's pose refined in both images; docs/calibration.md) or auto "
        "(stereo when the recording has right frames and right masks or keypoints); overrides the config file's.")] = None,
    masks_right: Annotated[Optional[Path], typer.Option(
        "--masks-right", help="Root of the right view's masks: MASKS/<video:06d>/masks_right/frame{N}.png "
        "(default: the --masks root's masks_right/ where it has one; without --masks, the recording's).")] = None,
    keypoints_right: Annotated[Optional[str], typer.Option(
        "--keypoints-right", help="The right view's detections, SurgPose YAML (default: keypoints_right.yaml "
        "beside a --keypoints keypoints_left.yaml, as detect writes; with the labels, the recording's).")] = None,
    recorded_base_frame: Annotated[Optional[Path], typer.Option(
        "--recorded-base-frame", help="JSON of each arm's dVRK base frame in effect while recording (a 4x4 list or "
        "{\"reference-frame\": ..., \"transform\": 4x4}; {\"PSM1\": ..., ...} for several arms): the pasted "
        "base-frame is then diag(-1,-1,1,1) @ T_cam_base @ it. Not needed for local/measured_cp recordings. "
        "docs/dvrk-output.md.")] = None,
    camera_frame: Annotated[str, typer.Option(
        "--camera-frame", help="The reference-frame name of the written base-frame.")] = "camera",
    ecm_local_cp: Annotated[Optional[Path], typer.Option(
        "--ecm-local-cp", help="JSON 4x4 of the ECM's local/measured_cp while recording: also writes "
        "suj_fixed_<arm>.json, the arm's entry for a suj-fixed.json.")] = None,
    arm_json: Annotated[Optional[str], typer.Option(
        "--arm-json", help="The dVRK's arm file (e.g. PSM.json, PSM_Si.json) of every arm, or per arm: "
        "PSM1=a.json,PSM2=b.json (a file without ARM= is for the arms not named). Needs --tool-json for the "
        "same arms. Default: the Classic PSM.")] = None,
    tool_json: Annotated[Optional[str], typer.Option(
        "--tool-json", help="The dVRK's tool file (e.g. LARGE_NEEDLE_DRIVER_420006.json), as --arm-json: one "
        "for every arm or ARM=FILE per arm. Default: the LND 400006.")] = None,
) -> None:
    """Estimate T_cam_base per arm (arm's reported frame -> left OpenCV camera) and write OUT/calibration.json."""
    from surgcalib.calib.config import CalibConfig, load_config
    from surgcalib.calib.dvrk_output import DvrkOptions
    from surgcalib.calib.run import run_calibration

    parse_frames(frames, 0)  # the slice's form, checked before any data is read
    with reported_errors():
        flags = ({} if method is None else {"method": method}) | ({} if views is None else {"views": views})
        cfg = load_config(config, flags) if config else CalibConfig().updated(flags, "--method/--views")
        res = run_calibration(data, video, out, arms=parse_arms(arms), keypoints=keypoints,
                              masks=mask_folder(masks, video), config=cfg, size=parse_size(size), frames=frames,
                              resume=resume, device=device,
                              keypoints_right=right_keypoints_file(keypoints_right, keypoints),
                              masks_right=right_mask_folder(masks_right, masks, video),
                              dvrk=DvrkOptions(recorded_base_frame, camera_frame, ecm_local_cp),
                              arm_json=arm_json, tool_json=tool_json)
    _report(res)


def _report(res) -> None:
    """Print what the run found per arm and what it wrote."""
    from surgcalib.calib.summary_page import conditioning_warning, decisions

    typer.echo(res.keypoint_note)
    for arm, r in res.result.arms.items():
        t = r.T_cam_base[:3, 3] * 1e3
        typer.echo(f"{arm}: {int(r.used.sum())}/{len(r.frames)} frames used "
                   f"(PnP failures {r.init.failures or 'none'}), {int(r.fit.inliers.sum())} hand-eye inliers, "
                   f"Kabsch rms {r.fit.rms * 1e3:.2f} mm, t = [{t[0]:.1f}, {t[1]:.1f}, {t[2]:.1f}] mm, "
                   f"{r.renders} renders, {sum(r.timings.values()):.0f} s")
        for what, note in decisions({**r.init_summary, "selection": r.selection}):
            typer.echo(f"{arm}: {what}: {note}")
        if r.uncertainty is not None:
            u = r.uncertainty
            typer.echo(f"{arm}: uncertainty (bootstrap over frames plus an error every frame shares, "
                       f"1-sigma / 95 %): "
                       f"rotation {u.rotation_deg(0.6827):.2f} / {u.rotation_deg(0.95):.2f} deg, translation at the "
                       f"workspace centroid {u.translation_mm(0.6827):.2f} / {u.translation_mm(0.95):.2f} mm, "
                       f"predicted tip error {u.tip_error_mm():.2f} mm RMS (on this video's workspace)")
        shared = None if r.uncertainty is None else {"shared": r.uncertainty.shared.to_dict()}
        warning = conditioning_warning(r.fit, shared)
        if warning:
            typer.echo(f"{arm}: WARNING: {warning}")
    for arm, why in res.result.failed.items():
        typer.echo(f"{arm}: NOT calibrated: {why}")
    for arm, note in res.dvrk_notes.items():
        typer.echo(f"{arm}: dVRK base-frame: {note}")
    files = [str(p) for paths in res.dvrk_snippets.values() for p in paths]
    typer.echo(f"wrote {res.calibration}, {', '.join(files)} and {res.diagnostics}/ (read first: "
               f"{res.diagnostics}/index.md)")
