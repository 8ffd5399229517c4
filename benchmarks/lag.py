"""Lag-estimation benchmark: does ``surgcalib lag`` recover the lag the twin injects, and how sure is it?

For each (length, seed, lag, noise) it writes the labels and kinematics of one twin video
(``surgcalib.data.synth.write_twin`` with ``images=False``: nothing is rendered), estimates the lag of
every arm with :func:`surgcalib.data.lag.estimate_lag` (stereo labels, and optionally left labels only),
and records the estimate, the searched range, its sharpness, sub-frame offset, verdict and the time.
Results: ``benchmarks/results/lag/estimation.md``. A confident wrong lag is the failure that matters; a correct lag
flagged "not confident" is a miss.

    nice python benchmarks/lag.py                                  # defaults below
    python benchmarks/lag.py --seeds 0 --lags 7 --frames 60 --out -
"""

from __future__ import annotations

import argparse
import itertools
import platform
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "lag" / "estimation.md"


def run(seeds: list[int], lags: list[int], noises: list[str], lengths: list[int], size: tuple[int, int],
        max_lag: int, modes: list[str]) -> list[dict]:
    from surgcalib.data import load_recording
    from surgcalib.data.lag import estimate_lag
    from surgcalib.data.synth import write_twin

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for frames, noise, seed, lag in itertools.product(lengths, noises, seeds, lags):
            root = Path(tmp) / f"{frames}_{noise}_{seed}_{lag}"
            write_twin(root, videos=[0], frames=frames, size=size, seed=seed, noise=noise, lag=lag,
                       images=False, progress=False)
            rec = load_recording(root, 0, size=None, lag=0)
            for arm, mode in itertools.product(rec.arms, modes):
                r = rec
                if mode == "left only":
                    r = load_recording(root, 0, size=None, lag=0, arms=[arm])
                    r.kp_right[:] = np.nan
                t = time.perf_counter()
                est = estimate_lag(r, arm, max_lag=max_lag)
                rows.append({"frames": frames, "noise": noise, "seed": seed, "lag": lag, "arm": arm, "mode": mode,
                             "estimate": est.lag, "searched": est.searched, "sharpness": est.sharpness,
                             "threshold": est.threshold, "offset": est.offset, "confident": est.confident,
                             "reason": est.reason, "seconds": time.perf_counter() - t})
                print(rows[-1], flush=True)
    return rows


def _summary(sel: list[dict], label: str) -> str:
    err = np.array([abs(r["estimate"] - r["lag"]) for r in sel])
    conf = np.array([r["confident"] for r in sel])
    return (f"- {label}: {len(sel)} arm-videos; estimate exact {np.mean(err == 0):.0%}, within one frame "
            f"{np.mean(err <= 1):.0%}; confident {int(conf.sum())}, of which exact {int((conf & (err == 0)).sum())}, "
            f"**confident and wrong {int((conf & (err != 0)).sum())}**; not confident {int((~conf).sum())} "
            f"(of which exact {int((~conf & (err == 0)).sum())}).")


def markdown(rows: list[dict], args: argparse.Namespace) -> str:
    lines = ["# Lag estimation on twin recordings", "",
             f"Command: `nice python benchmarks/lag.py --seeds {' '.join(map(str, args.seeds))} --lags "
             f"{' '.join(map(str, args.lags))} --noise {' '.join(args.noise)} --frames "
             f"{' '.join(map(str, args.frames))} --size {args.size} --max-lag {args.max_lag} --modes "
             f"{' '.join(repr(m) if ' ' in m else m for m in args.modes)}`", "",
             f"Machine: 2-core CPU, no GPU ({platform.processor() or platform.machine()}), shared with other jobs "
             f"(times are wall-clock under that load); date {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC.", "",
             "Each candidate lag must pair max(30, 60 %) of the labelled frames, so the search is clamped "
             "(e.g. ±24 at 60 frames, ±36 at 90, ±80 at 200); 'offset' is the sub-frame position of the minimum.",
             "", "## Summary", ""]
    for frames in args.frames:
        for mode in args.modes:
            sel = [r for r in rows if r["frames"] == frames and r["mode"] == mode]
            if sel:
                lines.append(_summary(sel, f"{frames} frames, {mode}"))
    lines += ["", "## All runs", "",
              "| frames | noise | seed | true lag | arm | labels | estimate | error | searched | sharpness (needed) "
              "| offset | confident | why not | s |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["searched"]
        lines.append(f"| {r['frames']} | {r['noise']} | {r['seed']} | {r['lag']} | {r['arm']} | {r['mode']} | "
                     f"{r['estimate']} | {r['estimate'] - r['lag']:+d} | {lo:+d}..{hi:+d} | {r['sharpness']:.2f} "
                     f"({r['threshold']:.2f}) | {r['offset']:+.2f} | {'yes' if r['confident'] else 'no'} | "
                     f"{r['reason'].split(':')[0]} | {r['seconds']:.1f} |")
    lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--lags", type=int, nargs="+", default=[-4, 7, -19])
    ap.add_argument("--noise", nargs="+", default=["realistic"])
    ap.add_argument("--frames", type=int, nargs="+", default=[60, 90, 200])
    ap.add_argument("--size", default="320x256")
    ap.add_argument("--max-lag", type=int, default=90)
    ap.add_argument("--modes", nargs="+", default=["stereo"], choices=["stereo", "left only"])
    ap.add_argument("--out", default=str(RESULTS), help="results file, or - for stdout only")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    w, h = (int(v) for v in args.size.split("x"))
    rows = run(args.seeds, args.lags, args.noise, args.frames, (w, h), args.max_lag, args.modes)
    text = markdown(rows, args)
    print(text)
    if args.out != "-":
        from surgcalib.io import atomic_write_text

        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(Path(args.out), text)


if __name__ == "__main__":
    main()
