"""``surgcalib lag``: estimate the video/kinematics lag of each arm of one trajectory."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from surgcalib.cli import app
from surgcalib.cli._errors import reported_errors
from surgcalib.cli._options import ArmsOpt, DataArg, VideoOpt, parse_arms


def _curve(lags, score, best: int, half_width: int = 10) -> str:
    """A small text plot of the score around the winner."""
    import numpy as np

    sel = np.flatnonzero(np.abs(lags - best) <= half_width)
    vals = score[sel]
    finite = vals[np.isfinite(vals)]
    if not finite.size:
        return ""
    lo, hi = float(finite.min()), float(finite.max())
    rows = []
    for i, v in zip(sel, vals):
        bar = "" if not np.isfinite(v) else "#" * (1 + int(round(30 * (v - lo) / max(hi - lo, 1e-9))))
        mark = " <" if lags[i] == best else ""
        rows.append(f"    {int(lags[i]):+4d}  {'   nan' if not np.isfinite(v) else f'{v:6.2f}'} px  {bar}{mark}")
    return "\n".join(rows)


@app.command("lag")
def lag_cmd(
    data: DataArg,
    video: VideoOpt,
    arms: ArmsOpt = None,
    max_lag: Annotated[int, typer.Option(help="Search lags -MAX..MAX frames (only those that pair enough of the labelled frames).")] = 90,
    write: Annotated[bool, typer.Option(
        help="Write DATA/<video>/surgcalib_lag.json, which load_recording (and so calibrate/evaluate) then "
             "applies by default.")] = False,
    out: Annotated[Optional[Path], typer.Option(
        "--out", help="Write the lag file here instead of DATA/<video>/surgcalib_lag.json.")] = None,
    keypoints: Annotated[Optional[Path], typer.Option(
        "--keypoints", help="A SurgPose-format keypoint YAML of the left camera (e.g. from `surgcalib detect`) "
        "to estimate from instead of the recording's labels (a recording without labels needs it).")] = None,
) -> None:
    """Estimate, per arm, the lag L (image frame n pairs with kinematics sample n + L) from the labels
    (or --keypoints)."""
    import numpy as np

    from surgcalib.data import load_recording
    from surgcalib.data.lag import estimate_lag
    from surgcalib.data.lag_file import LAG_FILE_NAME, write_lag_file

    arm_list = parse_arms(arms)
    with reported_errors():
        rec = load_recording(data, video, size=None, lag=0, arms=arm_list)
        if keypoints is not None:
            rec = rec.with_keypoints(rec.read_keypoints(keypoints))
        else:
            rec.require_labels("lag from the labels (or --keypoints FILE of detections)")
        estimates = {arm: estimate_lag(rec, arm, max_lag=max_lag, progress=True) for arm in rec.arms}
    for arm, est in estimates.items():
        best = int(np.flatnonzero(est.lags == est.lag)[0])
        verdict = "confident" if est.confident else f"NOT confident ({est.reason}): do not apply it blindly"
        lo, hi = est.searched
        clamp = (f" (not ±{max_lag}: larger lags pair fewer than {est.min_overlap} of the "
                 f"{est.n_frames_observed} labelled frames)") if est.clamped else ""
        runner = "" if est.runner_up is None else (f", margin over {est.runner_up:+d}: t = {est.margin:.1f} "
                                                  f"(needs {est.threshold:.1f})")
        typer.echo(f"{arm}: lag {est.lag:+d} frames ({est.lag / 30.0:+.2f} s at 30 fps), residual "
                   f"{est.score_px[best]:.2f} px RMS{runner}: {verdict}; {est.n_frames_observed} labelled "
                   f"frames; searched {lo:+d}..{hi:+d}{clamp}")
        typer.echo(_curve(est.lags, est.score_px, est.lag))
    if write or out is not None:
        path = out if out is not None else rec.folder / LAG_FILE_NAME
        with reported_errors():
            write_lag_file(path, {a: e.lag for a, e in estimates.items()},
                           {a: e.to_dict() for a, e in estimates.items()})
        typer.echo(f"wrote {path}" + ("" if out is not None else " (load_recording applies it when lag is not given)"))
