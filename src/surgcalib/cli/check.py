"""``surgcalib check``: does a calibration still hold on a new recording? Exit 0 holds, 3 recalibrate."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from surgcalib.cli import app
from surgcalib.cli._errors import EXIT_CHECK_FAILED, EXIT_DATA, reported_errors
from surgcalib.cli._options import (
    ArmsOpt,
    DataArg,
    FramesOpt,
    VideoOpt,
    parse_arms,
    parse_frames,
    parse_size,
)


def _lag(text: str | None) -> int | str | None:
    """``--lag``: None (the recording's lag file, else 0), an integer, or ``estimate``."""
    if text is None or text == "estimate":
        return text
    try:
        return int(text)
    except ValueError:
        raise typer.BadParameter(f"--lag: expected an integer number of frames or 'estimate', got {text!r}") from None


@app.command("check")
def check_cmd(
    data: DataArg,
    video: VideoOpt,
    calibration: Annotated[Path, typer.Option("--calibration", "-c", help="calibration.json to check.")],
    keypoints: Annotated[str, typer.Option(
        "--keypoints", help="'labels' (the recording's) or a SurgPose-format keypoint YAML of detections "
                            "(what `surgcalib detect` writes).")] = "labels",
    keypoints_right: Annotated[Path | None, typer.Option(
        "--keypoints-right", help="The right view's detections file, with --keypoints FILE: the check then "
                                  "also tests the disparity (with labels the right labels are used).")] = None,
    arms: ArmsOpt = None,
    frames: FramesOpt = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Also write check.json, check.md and check_<arm>.png here.")] = None,
    size: Annotated[str | None, typer.Option(
        "--size", help="Working size WxH (default: the one the calibration's band was recorded at).")] = None,
    lag: Annotated[str | None, typer.Option(
        help="Lag in frames for every arm, or 'estimate' (from this recording's keypoints, applied when "
             "confident); default: the recording's surgcalib_lag.json, else 0.")] = None,
) -> None:
    """Compare the tip reprojection error of VIDEO's kinematics under the calibration with the band the
    calibration achieved on its own frames, per arm: level, trend, the mean signed residual of the left view
    and (stereo) of the disparity, and a verdict. Exit 0 when every arm
    holds, 3 when one needs recalibrating, 1 when an arm cannot be checked."""
    from surgcalib.eval.check import check

    parse_frames(frames, 0)
    wh = None if size is None else parse_size(size)
    lag_value = _lag(lag)
    with reported_errors():
        res = check(data, video, calibration, keypoints=keypoints, arms=parse_arms(arms), frames=frames,
                    size=wh, lag=lag_value, out=out, keypoints_right=keypoints_right)
    for note in res.notes:
        typer.echo(f"note: {note}")
    for c in res.arms.values():
        typer.echo(c.verdict)
    if out is not None:
        typer.echo(f"report: {out}/check.md")
    if res.holds is False:
        raise typer.Exit(EXIT_CHECK_FAILED)
    if res.holds is None:
        raise typer.Exit(EXIT_DATA)
