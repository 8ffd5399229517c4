"""``surgcalib evaluate``: the paper's evaluation of one or several calibration.json files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from surgcalib.cli import app
from surgcalib.cli._errors import reported_errors
from surgcalib.cli._options import ArmsOpt, DataArg, VideosOpt, out_option, parse_arms, parse_ids, parse_size, size_option


def _named(calibration: list[Path]) -> dict[str, Path] | list[Path]:
    """The ``-c`` values: a list (each named by its method) unless one is ``NAME=PATH``; then a mapping,
    the unnamed ones named by their folder."""
    texts = [str(c) for c in calibration]
    if not any("=" in t for t in texts):
        return [Path(t) for t in texts]
    cals: dict[str, Path] = {}
    for i, text in enumerate(texts):
        name, path = text.split("=", 1) if "=" in text else (Path(text).parent.name or f"cal{i}", text)
        cals[name if name not in cals else f"{name}-{i}"] = Path(path)
    return cals


@app.command("evaluate")
def evaluate_cmd(
    data: DataArg,
    calibration: Annotated[list[Path], typer.Option(
        "--calibration", "-c",
        help="calibration.json to evaluate; repeat to compare several side by side (NAME=PATH names a row).")],
    videos: VideosOpt,
    out: Annotated[Path, out_option("Report folder (metrics.json, metrics.md, plots; comparison.md for several).")],
    size: Annotated[str, size_option("Working size WxH the 2D errors are measured at.")] = "640x512",
    arms: ArmsOpt = None,
    lag: Annotated[Optional[int], typer.Option(
        help="Lag in frames for every arm and video (default: each folder's surgcalib_lag.json, else 0).")] = None,
    plots: Annotated[bool, typer.Option(help="Write the figures.")] = True,
) -> None:
    """Apply each calibration's T_cam_base to the reported kinematics of VIDEOS (no refitting) and report
    the tool-tip errors as in the paper's Tables I and II (plus the oracle floor on twin data)."""
    from surgcalib.eval import compare, evaluate, format_comparison

    vids, wh, arm_list = parse_ids(videos), parse_size(size), parse_arms(arms)
    with reported_errors():
        if len(calibration) == 1 and "=" not in str(calibration[0]):
            ev = evaluate(data, calibration[0], vids, out, size=wh, arms=arm_list, lag=lag, plots=plots)
            results = {ev.name: ev}
        else:
            results = compare(data, _named(calibration), vids, out, size=wh, arms=arm_list, lag=lag, plots=plots)
    typer.echo(format_comparison(results))
    typer.echo(f"\nreport: {out}/" + ("metrics.md" if len(results) == 1 else "comparison.md (and one folder each)"))
