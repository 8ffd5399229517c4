"""``surgcalib import``: a lab's own recording (ROS bag, or video + CSV) as a SurgPose trajectory folder."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from surgcalib.cli import app
from surgcalib.cli._errors import reported_errors
from surgcalib.cli._options import ArmsOpt, ProgressOpt, VideoOpt, out_option, parse_arms


#: How kinematics are paired with an image (``surgcalib.data.importers.sync``).
Pairing = Literal["nearest", "interpolate"]
#: Which pose topic fills ``api_cp_data.yaml``.
CpFrame = Literal["reported", "local"]

SourceArg = Annotated[Path, typer.Argument(
    help="A ROS 1 .bag, a ROS 2 bag folder (or its .db3/.mcap), or with --csv the left camera's video.",
    metavar="SOURCE", show_default=False)]


@app.command("import")
def import_command(
    data: SourceArg,
    out: Annotated[Path, out_option("Data root to write OUT/<video:06d>/ into (SurgPose layout + import.json).")],
    video: VideoOpt,
    arms: ArmsOpt = None,
    cp: Annotated[CpFrame, typer.Option(
        help="api_cp_data.yaml from /ARM/measured_cp (reported: with the recording's base frame) or "
             "/ARM/local/measured_cp (local: the arm's own base). Bags only.")] = "reported",
    topics: Annotated[Optional[Path], typer.Option(
        help="JSON/YAML file naming topics (arms.ARM.measured_js|jaw|measured_cp, left|right.image|camera_info); "
             "the rest are found by their dVRK names. Bags only.")] = None,
    pairing: Annotated[Pairing, typer.Option(
        help="Kinematics at an image's stamp: the nearest sample, or interpolated between the two around it.")]
    = "nearest",
    tolerance_ms: Annotated[float, typer.Option(
        "--tolerance-ms", help="Largest stamp difference paired across; images without kinematics within it "
                               "are dropped (counted in import.json).")] = 20.0,
    csv: Annotated[Optional[Path], typer.Option(
        help="Kinematics CSV (columns in docs/importing.md): SOURCE is then the left video.")] = None,
    camera: Annotated[Optional[Path], typer.Option(
        help="With --csv: StereoCalibrationDVRK.ini, or a YAML/JSON {left: ..., right: ...} of ROS "
             "camera-calibration YAMLs.")] = None,
    right_video: Annotated[Optional[Path], typer.Option(
        "--right-video", help="With --csv: the right camera's video (same frame times as the left).")] = None,
    frame_times: Annotated[Optional[Path], typer.Option(
        "--frame-times", help="With --csv: CSV with a 'time' column (s), one row per video frame.")] = None,
    time_offset: Annotated[float, typer.Option(
        "--time-offset", help="With --csv and no --frame-times: the CSV time (s) of video frame 0; frame n "
                              "is at offset + n / fps.")] = 0.0,
    progress: ProgressOpt = True,
) -> None:
    """Import a ROS bag (ROS 1 or 2) or a video + CSV as OUT/<video:06d>/ in the SurgPose layout."""
    from surgcalib.data.importers import import_bag, import_csv

    arm_list = parse_arms(arms)
    if csv is None:
        given = [n for n, v in (("--camera", camera), ("--right-video", right_video),
                                ("--frame-times", frame_times)) if v is not None]
        if given:
            raise typer.BadParameter(f"{', '.join(given)} go with --csv (a video + CSV import)")
        with reported_errors():
            folder = import_bag(data, out, video, arms=arm_list, cp=cp, topics=topics,
                                pairing=pairing, tolerance_ms=tolerance_ms, progress=progress)
    else:
        if topics is not None or cp != "reported":
            raise typer.BadParameter("--topics and --cp are for bags; a CSV names its own columns")
        if camera is None:
            raise typer.BadParameter("--csv needs --camera (the stereo calibration)")
        with reported_errors():
            folder = import_csv(data, csv, camera, out, video, right_video=right_video, frame_times=frame_times,
                                time_offset_s=time_offset, arms=arm_list, pairing=pairing,
                                tolerance_ms=tolerance_ms, progress=progress)
    typer.echo(f"wrote {folder} (what was paired and dropped: {folder / 'import.json'})")
