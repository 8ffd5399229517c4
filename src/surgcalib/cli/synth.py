"""``surgcalib synth``: write digital-twin recordings in the SurgPose layout with ground truth."""

from __future__ import annotations

from pathlib import Path

import typer

from surgcalib.cli import app
from surgcalib.cli._options import parse_ids, parse_size
from surgcalib.errors import SurgcalibError


@app.command("synth")
def synth(
    out: Path = typer.Argument(..., help="Root folder; videos are written to OUT/000000, OUT/000001, ..."),
    videos: str = typer.Option("0-4", help="Video indices: '0-4', '0,3' or '2'. One session (camera, arm "
                               "placement, hand-eye, error parameters) is shared by all of them."),
    frames: int = typer.Option(1000, help="Frames per video."),
    fps: float = typer.Option(30.0, help="Frame rate (SurgPose: 30). Motion is defined in seconds, so 6 fps "
                              "shows in N frames what every 5th frame of a 5N-frame 30 fps video shows."),
    size: str = typer.Option("640x512", help="Image size WxH (SurgPose's native size is 1400x986)."),
    arms: str = typer.Option("PSM1,PSM3", help="Arms: PSM1 (right-hand instrument), PSM3 (left-hand)."),
    seed: int = typer.Option(0, help="Random seed: the same seed writes the same bytes (videos aside)."),
    noise: str = typer.Option("realistic", help="Kinematic error: none | low | realistic | severe."),
    lag: int | None = typer.Option(None, help="Video/kinematics lag L: image frame n pairs with kinematics sample "
                                   "n + L. Default 0, or the world's lag when the lag axis is varied."),
    dots: str = typer.Option("exact", help="Keypoint dots: exact (at the keypoint table of docs/conventions.md) "
                             "or jittered (shaft/wrist/pivot dots moved by sub-mm to mm, tips fixed)."),
    markers: str = typer.Option("uv", help="Keypoint markers in the images: uv (none seen: SurgPose paints "
                                "them with UV-reactive paint that its white-light videos do not show; the "
                                "keypoints are labelled all the same) or visible (coloured dots)."),
    images: str = typer.Option("all", help="Videos to render: 'all', 'none' or indices like '0'. The others "
                               "are evaluation-only: same labels, kinematics and truth, grey frames, no masks."),
    vary: str = typer.Option("none", help="World variation: none (the twin's own world) | low | realistic | "
                             "severe, drawn from --seed (docs/twin.md)."),
    vary_axes: str = typer.Option("all", help="Axes to vary: 'all' or a comma list of geometry, conventions, "
                                  "appearance, camera, motion, kinematics, labels, lag."),
    world: Path | None = typer.Option(None, help="World config (YAML or JSON: the World as a mapping, as written "
                                      "under 'world' in ground_truth.json); instead of --vary."),
) -> None:
    """Write digital-twin recordings: SurgPose files + masks_{left,right}/ + ground_truth.json."""
    from surgcalib.data.synth import write_twin
    from surgcalib.data.synth.world import load_world

    try:
        vids = parse_ids(videos, "--videos")
        if images in ("all", "none"):
            render: bool | list[int] = images == "all"
        else:
            render = parse_ids(images, "--images")
        paths = write_twin(out, videos=vids, frames=frames, size=parse_size(size),
                           arms=[a.strip() for a in arms.split(",") if a.strip()], seed=seed, noise=noise, lag=lag, dots=dots,
                           fps=fps, images=render, markers=markers, vary=vary, vary_axes=vary_axes,
                           world=None if world is None else load_world(world))
    except SurgcalibError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    for p in paths:
        typer.echo(f"wrote {p}")
