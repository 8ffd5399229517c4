"""Lag-estimation benchmark: does ``surgcalib lag`` recover the lag the twin injects, and how sure is it?

For each (seed, lag, noise) it writes one twin video (``surgcalib.data.synth.write_twin``), estimates the
lag of every arm with :func:`surgcalib.data.lag.estimate_lag` (stereo labels, and left labels only),
and records the estimate, its sharpness and the time. Results: ``benchmarks/results/lag.md``.

    nice python benchmarks/lag.py                                  # defaults below
    python benchmarks/lag.py --seeds 0 --lags 7 --frames 60 --out -
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "lag.md"


def run(seeds: list[int], lags: list[int], noises: list[str], frames: int, size: tuple[int, int],
        max_lag: int) -> list[dict]:
    from surgcalib.data import load_recording
    from surgcalib.data.lag import estimate_lag
    from surgcalib.data.synth import write_twin

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for noise in noises:
            for seed in seeds:
                for lag in lags:
                    root = Path(tmp) / f"{noise}_{seed}_{lag}"
                    write_twin(root, videos=[0], frames=frames, size=size, seed=seed, noise=noise, lag=lag,
                               progress=False)
                    rec = load_recording(root, 0, size=None, lag=0)
                    for arm in rec.arms:
                        for mode in ("stereo", "left only"):
                            r = rec
                            if mode == "left only":
                                r = load_recording(root, 0, size=None, lag=0, arms=[arm])
                                r.kp_right[:] = np.nan
                            t = time.perf_counter()
                            est = estimate_lag(r, arm, max_lag=max_lag)
                            rows.append({"noise": noise, "seed": seed, "lag": lag, "arm": arm, "mode": mode,
                                         "estimate": est.lag, "sharpness": est.sharpness,
                                         "confident": est.confident, "seconds": time.perf_counter() - t})
                            print(rows[-1], flush=True)
    return rows


def markdown(rows: list[dict], args: argparse.Namespace) -> str:
    lines = ["# Lag estimation on twin recordings", "",
             f"Command: `python benchmarks/lag.py --seeds {' '.join(map(str, args.seeds))} --lags "
             f"{' '.join(map(str, args.lags))} --noise {' '.join(args.noise)} --frames {args.frames} --size "
             f"{args.size} --max-lag {args.max_lag}`", "",
             f"Machine: 2-core CPU, no GPU ({platform.processor() or platform.machine()}), shared with other jobs; "
             f"date {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC.", "",
             "| noise | seed | true lag | arm | labels | estimate | error | sharpness | confident | s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['noise']} | {r['seed']} | {r['lag']} | {r['arm']} | {r['mode']} | {r['estimate']} | "
                     f"{r['estimate'] - r['lag']:+d} | {r['sharpness']:.2f} | {'yes' if r['confident'] else 'no'} | "
                     f"{r['seconds']:.1f} |")
    lines.append("")
    for mode in ("stereo", "left only"):
        sel = [r for r in rows if r["mode"] == mode]
        if not sel:
            continue
        err = np.array([abs(r["estimate"] - r["lag"]) for r in sel])
        conf = [r for r in sel if r["confident"]]
        cerr = np.array([abs(r["estimate"] - r["lag"]) for r in conf]) if conf else np.zeros(0)
        lines.append(f"- {mode}: exact {np.mean(err == 0):.0%}, within one frame {np.mean(err <= 1):.0%} of "
                     f"{len(sel)} arm-videos; confident {len(conf)}, of which exact "
                     f"{(np.mean(cerr == 0) if cerr.size else float('nan')):.0%}, max error "
                     f"{int(cerr.max()) if cerr.size else 0}.")
    lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--lags", type=int, nargs="+", default=[-9, 23])
    ap.add_argument("--noise", nargs="+", default=["realistic"])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--size", default="320x256")
    ap.add_argument("--max-lag", type=int, default=60)
    ap.add_argument("--out", default=str(RESULTS), help="results file, or - for stdout only")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    w, h = (int(v) for v in args.size.split("x"))
    rows = run(args.seeds, args.lags, args.noise, args.frames, (w, h), args.max_lag)
    text = markdown(rows, args)
    print(text)
    if args.out != "-":
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(args.out).with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(args.out)


if __name__ == "__main__":
    main()
