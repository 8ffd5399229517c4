"""``surgcalib evaluate``: the paper's evaluation of one or several calibration.json files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from surgcalib.cli import app
from surgcalib.cli._options import parse_size
from surgcalib.errors import SurgcalibError


@app.command("evaluate")
def evaluate_cmd(
    data: Annotated[Path, typer.Argument(help="SurgPose-format data root (holds 000000/, 000001/, ...).")],
    calibration: Annotated[list[Path], typer.Option(
        "--calibration", "-c",
        help="calibration.json to evaluate; repeat to compare several side by side (NAME=PATH names a row).")],
    videos: Annotated[str, typer.Option(help="Videos to evaluate, e.g. 1-4 or 1,3,5-7.")] = "1-4",
    out: Annotated[Path, typer.Option(help="Report folder (metrics.json, metrics.md, plots).")] = Path("out/evaluate"),
    size: Annotated[str, typer.Option(help="Working size WxH the 2D errors are measured at.")] = "640x512",
    arms: Annotated[Optional[str], typer.Option(help="Comma-separated arms (default: those every calibration has).")] = None,
    lag: Annotated[Optional[int], typer.Option(
        help="Lag in frames for every arm and video (default: each folder's surgcalib_lag.json, else 0).")] = None,
    plots: Annotated[bool, typer.Option(help="Write the figures.")] = True,
) -> None:
    """Apply each calibration's T_cam_base to the reported kinematics of VIDEOS (no refitting) and report
    the tool-tip errors as in the paper's Tables I and II (plus the oracle floor on twin data)."""
    from surgcalib.eval import compare, evaluate, format_comparison

    arm_list = None if arms is None else [a.strip() for a in arms.split(",") if a.strip()]
    try:
        if len(calibration) == 1 and "=" not in str(calibration[0]):
            ev = evaluate(data, calibration[0], videos, out, size=parse_size(size), arms=arm_list, lag=lag, plots=plots)
            results = {ev.name: ev}
            written = out
        else:
            texts = [str(c) for c in calibration]
            if not any("=" in t for t in texts):
                cals: dict[str, Path] | list[Path] = [Path(t) for t in texts]  # named by their "method"
            else:
                cals = {}
                for i, text in enumerate(texts):
                    name, path = text.split("=", 1) if "=" in text else (Path(text).parent.name or f"cal{i}", text)
                    cals[name if name not in cals else f"{name}-{i}"] = Path(path)
            results = compare(data, cals, videos, out, size=parse_size(size), arms=arm_list, lag=lag, plots=plots)
            written = out
    except SurgcalibError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(format_comparison(results))
    typer.echo(f"\nreport: {written}/" + ("metrics.md" if len(results) == 1 else "comparison.md (and one folder each)"))
