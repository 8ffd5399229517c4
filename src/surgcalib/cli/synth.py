"""``surgcalib synth``: write digital-twin recordings in the SurgPose layout with ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from surgcalib.cli import app
from surgcalib.cli._errors import reported_errors
from surgcalib.cli._options import out_option, parse_arms, parse_ids, parse_size, size_option
from surgcalib.errors import SurgcalibError


#: Kinematic error and world variation levels (``surgcalib.data.synth.errors.LEVELS``).
Level = Literal["none", "low", "realistic", "severe"]
#: Keypoint dot placement (``surgcalib.data.synth.writer.DOTS``).
Dots = Literal["exact", "jittered"]
#: Keypoint markers in the images (``surgcalib.data.synth.writer.MARKERS``).
Markers = Literal["uv", "visible"]


def _render_list(images: str) -> bool | list[int]:
    """``--images``: all, none or the indices of the videos to render."""
    return images == "all" if images in ("all", "none") else parse_ids(images, "--images")


@app.command("synth")
def synth(
    out: Annotated[Path, out_option("Root folder; videos are written to OUT/000000, OUT/000001, ...")],
    videos: Annotated[str, typer.Option(
        help="Video indices: '0-4', '0,3' or '2'. One session (camera, arm placement, hand-eye, error "
             "parameters) is shared by all of them.")] = "0-4",
    n_frames: Annotated[int, typer.Option("--n-frames", help="Frames per video.")] = 1000,
    fps: Annotated[float, typer.Option(
        help="Frame rate (SurgPose: 30). Motion is defined in seconds, so 6 fps shows in N frames what every "
             "5th frame of a 5N-frame 30 fps video shows.")] = 30.0,
    size: Annotated[str, size_option("Image size WxH (SurgPose's native size is 1400x986).")] = "640x512",
    arms: Annotated[str, typer.Option(help="Arms: PSM1 (right-hand instrument), PSM3 or PSM2 (left-hand).")] = "PSM1,PSM3",
    seed: Annotated[int, typer.Option(help="Random seed: the same seed writes the same bytes (videos aside).")] = 0,
    noise: Annotated[Level, typer.Option(help="Kinematic error.")] = "realistic",
    lag: Annotated[Optional[int], typer.Option(
        help="Video/kinematics lag L: image frame n pairs with kinematics sample n + L. Default 0, or the "
             "world's lag when the lag axis is varied.")] = None,
    dots: Annotated[Dots, typer.Option(
        help="Keypoint dots: exact (at the keypoint table of docs/conventions.md) or jittered "
             "(shaft/wrist/pivot dots moved by sub-mm to mm, tips fixed).")] = "exact",
    markers: Annotated[Markers, typer.Option(
        help="Keypoint markers in the images: uv (none seen: SurgPose paints them with UV-reactive paint that "
             "its white-light videos do not show; the keypoints are labelled all the same) or visible "
             "(coloured dots).")] = "uv",
    images: Annotated[str, typer.Option(
        help="Videos to render: 'all', 'none' or indices like '0'. The others are evaluation-only: same "
             "labels, kinematics and truth, grey frames, no masks.")] = "all",
    vary: Annotated[Level, typer.Option(
        help="World variation, drawn from --seed (docs/twin.md); none: the twin's own world.")] = "none",
    vary_axes: Annotated[str, typer.Option(
        help="Axes to vary: 'all' or a comma list of geometry, conventions, appearance, camera, motion, "
             "kinematics, labels, lag.")] = "all",
    world: Annotated[Optional[Path], typer.Option(
        help="World config (YAML or JSON: the World as a mapping, as written under 'world' in "
             "ground_truth.json); instead of --vary.")] = None,
) -> None:
    """Write digital-twin recordings: SurgPose files + masks_{left,right}/ + ground_truth.json."""
    from surgcalib.data.synth import write_twin
    from surgcalib.data.synth.world import load_world, parse_axes

    vids, wh, render = parse_ids(videos, "--videos"), parse_size(size), _render_list(images)
    if world is not None and vary != "none":
        raise typer.BadParameter("give --world or --vary, not both")
    try:
        parse_axes(vary_axes)
    except SurgcalibError as exc:
        raise typer.BadParameter(str(exc), param_hint="'--vary-axes'") from None
    with reported_errors():
        paths = write_twin(out, videos=vids, frames=n_frames, size=wh, arms=parse_arms(arms), seed=seed,
                           noise=noise, lag=lag, dots=dots, fps=fps, images=render,
                           markers=markers, vary=vary, vary_axes=vary_axes,
                           world=None if world is None else load_world(world))
    for p in paths:
        typer.echo(f"wrote {p}")
