"""Lag-estimation benchmark: does ``surgcalib lag`` find the exact lag on the twin's family of worlds, and
does it say "not confident" rather than give a wrong one?

For each (world variant, length, seed) it writes the labels and kinematics of one twin video
(``surgcalib.data.synth.write_twin`` with ``images=False``: nothing is rendered) and estimates the lag
of every arm with :func:`surgcalib.data.lag.estimate_lag` at its defaults (``max_lag`` 90). A variant
is one world axis (``docs/twin.md``) at one level, or all axes at once, or the twin's own world
(``none``). The lag is the world's where the ``lag`` axis is varied, else one drawn per run from
``±MAX_DRAWN_LAG`` (never 0). Each arm-video is one of: confident and exact, confident and wrong (the
failure that matters), not confident and exact, not confident and one frame off, not confident and
further off. Results: ``benchmarks/results/lag/``.

    nice python benchmarks/lag.py --seeds 10 11 --out benchmarks/results/lag/worlds.md
    python benchmarks/lag.py --seeds 0 --axes motion --levels severe --frames 60 --out -
    nice python benchmarks/lag.py --seeds 10 --frames 200 --rows f200.json   # one length per process, then
    python benchmarks/lag.py --from-rows f60.json f200.json --out benchmarks/results/lag/worlds.md
"""

from __future__ import annotations

import argparse
import itertools
import platform
import tempfile
import time
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "lag" / "worlds.md"
#: lags drawn for variants whose lag axis is not varied: 1..MAX_DRAWN_LAG frames either way
MAX_DRAWN_LAG = 24
#: outcome columns, in table order
OUTCOMES = ("exact", "WRONG", "nc exact", "nc ±1", "nc far")


def variants(axes: list[str], levels: list[str]) -> list[tuple[str, str]]:
    """``(axis, level)`` pairs: ``("-", "none")`` once, then every axis (and ``all``) at every level."""
    out = [("-", "none")] if "none" in levels else []
    return out + [(a, lv) for a, lv in itertools.product(axes, levels) if lv != "none"]


def drawn_lag(seed: int, frames: int, axis: str, level: str) -> int | None:
    """The run's lag: None (the world's) where the lag axis is varied, else a non-zero draw."""
    if level != "none" and axis in ("lag", "all"):
        return None
    rng = np.random.default_rng([seed, frames, sum(map(ord, axis + level))])
    return int(rng.choice([-1, 1]) * rng.integers(1, MAX_DRAWN_LAG + 1))


def outcome(est, lag: int) -> str:
    """The run's column of :data:`OUTCOMES`."""
    err = abs(est.lag - lag)
    if est.confident:
        return "exact" if err == 0 else "WRONG"
    return "nc exact" if err == 0 else "nc ±1" if err == 1 else "nc far"


def run_one(tmp: Path, axis: str, level: str, frames: int, seed: int, size: tuple[int, int]) -> list[dict]:
    """Estimate both arms' lags on one twin video."""
    import json

    from surgcalib.data import load_recording
    from surgcalib.data.lag import estimate_lag
    from surgcalib.data.synth import write_twin

    root = tmp / f"{axis}_{level}_{frames}_{seed}"
    write_twin(root, videos=[0], frames=frames, size=size, seed=seed, lag=drawn_lag(seed, frames, axis, level),
               images=False, progress=False, vary=level, vary_axes="all" if axis == "-" else axis)
    lag = int(json.loads((root / "000000" / "ground_truth.json").read_text())["lag"])
    rec = load_recording(root, 0, size=None, lag=0)
    rows = []
    for arm in rec.arms:
        t = time.perf_counter()
        est = estimate_lag(rec, arm)
        rows.append({"axis": axis, "level": level, "frames": frames, "seed": seed, "arm": arm, "lag": lag,
                     "estimate": est.lag, "runner_up": est.runner_up, "margin": est.margin,
                     "threshold": est.threshold, "blocks": est.blocks, "offset": est.offset, "offset_se": est.offset_se,
                     "confident": est.confident, "reason": est.reason, "outcome": outcome(est, lag),
                     "seconds": time.perf_counter() - t})
    rec.close()
    return rows


def run(axes: list[str], levels: list[str], lengths: list[int], seeds: list[int], size: tuple[int, int]) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for (axis, level), frames, seed in itertools.product(variants(axes, levels), lengths, seeds):
            for r in run_one(Path(tmp), axis, level, frames, seed, size):
                rows.append(r)
                print({k: r[k] for k in ("axis", "level", "frames", "seed", "arm", "lag", "estimate", "margin", "offset_se",
                                         "threshold", "offset", "outcome")}, flush=True)
    return rows


def _counts(sel: list[dict]) -> str:
    c = Counter(r["outcome"] for r in sel)
    return " | ".join(f"**{c[o]}**" if o == "WRONG" and c[o] else str(c[o]) for o in OUTCOMES)


def _confusion(rows: list[dict], lengths: list[int]) -> list[str]:
    """Per variant and length: counts of each outcome."""
    head = "| axis | level | " + " | ".join(f"{n} fr: {' / '.join(OUTCOMES)}" for n in lengths) + " |"
    lines = [head, "|---|---|" + "---|" * len(lengths)]
    for axis, level in dict.fromkeys((r["axis"], r["level"]) for r in rows):
        cells = []
        for n in lengths:
            sel = [r for r in rows if r["axis"] == axis and r["level"] == level and r["frames"] == n]
            cells.append(" / ".join(_counts(sel).split(" | ")) if sel else "")
        lines.append(f"| {axis} | {level} | " + " | ".join(cells) + " |")
    return lines


def commands(rows: list[dict], size: str) -> list[str]:
    """The command that produced each length's rows (one process per length can run beside the others)."""
    out = []
    for n in dict.fromkeys(r["frames"] for r in rows):
        sel = [r for r in rows if r["frames"] == n]
        seeds = " ".join(map(str, dict.fromkeys(r["seed"] for r in sel)))
        axes = " ".join(a for a in dict.fromkeys(r["axis"] for r in sel) if a != "-")
        levels = " ".join(dict.fromkeys(r["level"] for r in sel))
        out.append(f"nice python benchmarks/lag.py --seeds {seeds} --axes {axes} --levels {levels} --frames {n} "
                   f"--size {size}")
    return out


def markdown(rows: list[dict], size: str) -> str:
    cmds = commands(rows, size)
    lengths = list(dict.fromkeys(r["frames"] for r in rows))
    lines = ["# Lag estimation on the twin's family of worlds", "",
             f"Command: `{cmds[0]}`" + "".join(f"; `{c}`" for c in cmds[1:]), "",
             ("Pages of several lengths were run as one process per length, each writing its rows with "
              "`--rows`, and merged with `--from-rows`. The confidence rule was designed on seeds 0 and 1 "
              "(`docs/decisions/0008-lag-confidence.md`)."), "",
             (f"Machine: 2-core CPU, no GPU ({platform.processor() or platform.machine()}), shared with other "
              f"jobs (times are wall-clock under that load); date {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC."),
             "",
             ("Outcomes per arm-video: `exact` (confident, exact), `WRONG` (confident, not exact), `nc exact` / "
              "`nc ±1` / `nc far` (not confident; exact, one frame off, further off). Defaults of "
              "`estimate_lag` (`max_lag` 90, searched lags pair max(30, 60 %) of the labelled frames)."), "",
             "## Totals", "", "| frames | arm-videos | " + " | ".join(OUTCOMES) + " | median s |",
             "|---|---|" + "---|" * (len(OUTCOMES) + 1)]
    for n in lengths:
        sel = [r for r in rows if r["frames"] == n]
        if sel:
            lines.append(f"| {n} | {len(sel)} | {_counts(sel)} | {np.median([r['seconds'] for r in sel]):.1f} |")
    lines += ["", "## Per variant", ""] + _confusion(rows, lengths)
    lines += ["", "## Not exact or not confident", "",
              ("| axis | level | frames | seed | arm | lag | estimate | runner-up | margin t (needed) | "
               "offset ± se | why not |"), "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["outcome"] != "exact":
            ru = "" if r["runner_up"] is None else f"{r['runner_up']:+d}"
            lines.append(f"| {r['axis']} | {r['level']} | {r['frames']} | {r['seed']} | {r['arm']} | {r['lag']:+d} | "
                         f"{r['estimate']:+d} | {ru} | {r['margin']:.1f} ({r['threshold']:.1f}) | "
                         f"{r['offset']:+.2f} ± {r['offset_se']:.2f} | {r['reason'].split(':')[0] or 'confident'} |")
    lines.append("")
    return "\n".join(lines)


def main() -> None:
    from surgcalib.data.synth.world import AXES, VARY_LEVELS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[10, 11])
    ap.add_argument("--axes", nargs="+", default=[*AXES, "all"], choices=[*AXES, "all"])
    ap.add_argument("--levels", nargs="+", default=list(VARY_LEVELS), choices=VARY_LEVELS)
    ap.add_argument("--frames", type=int, nargs="+", default=[60, 90, 200])
    ap.add_argument("--size", default="320x256")
    ap.add_argument("--out", default=str(RESULTS), help="results file, or - for stdout only")
    ap.add_argument("--rows", default=None, help="also write every run's row here (JSON)")
    ap.add_argument("--from-rows", nargs="+", default=None,
                    help="no runs: the page of the rows these --rows files hold, in order")
    args = ap.parse_args()
    if args.from_rows:
        import json

        rows = [r for f in args.from_rows for r in json.loads(Path(f).read_text())]
    else:
        import torch

        torch.set_num_threads(1)
        w, h = (int(v) for v in args.size.split("x"))
        rows = run(args.axes, args.levels, args.frames, args.seeds, (w, h))
    text = markdown(rows, args.size)
    print(text)
    if args.rows:
        from surgcalib.io import atomic_write_json

        atomic_write_json(Path(args.rows), rows, indent=1)
    if args.out != "-":
        from surgcalib.io import atomic_write_text

        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(Path(args.out), text)


if __name__ == "__main__":
    main()
