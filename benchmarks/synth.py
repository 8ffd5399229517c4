"""Digital-twin benchmark: how fast ``surgcalib synth`` writes recordings, and where the time goes.

For each size it times the session set-up (camera rays through the distortion model, the tissue, its
shading) and writing one video of ``--frames`` stereo frames end to end (ray casting, shading, blur,
noise, labels with occlusion rays, masks, mp4 encoding, YAML/JSON), then reports seconds per stereo
pair, plus the per-stage split measured on the same frames. numba compile time is excluded (warm-up).

    nice python benchmarks/synth.py                  # 640x512 and 1400x986 -> benchmarks/results/synth.md
    python benchmarks/synth.py --sizes 320x256 --frames 10 --out -
    python benchmarks/synth.py --demo                # also the demo's 2 videos x 150 frames at 640x512
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "synth.md"


def stage_split(size: tuple[int, int], frames: int) -> dict[str, float]:
    """Mean seconds per stereo pair of ray casting + shading, finishing, and label visibility rays."""
    from surgcalib.data.synth.labels import OCCLUSION_TOL
    from surgcalib.data.synth.scene import ArmState, finish
    from surgcalib.data.synth.writer import make_session, simulate_video

    s = make_session(0, size)
    tr = simulate_video(s, 0, frames)
    rng = np.random.default_rng(0)
    t = {"render (ray cast + shade)": 0.0, "finish (blur, noise, tone)": 0.0, "label occlusion rays": 0.0}
    for n in range(frames):
        for side in ("left", "right"):
            st = [ArmState(label=s.arms[a].label, parts=tr[a].parts[n], keypoints=tr[a].keypoints[n],
                           shaft_length=float(tr[a].shaft_len[n])) for a in s.arms]
            t0 = time.perf_counter()
            v = s.scene.render(st, side)
            t1 = time.perf_counter()
            finish(v, s.scene.grids[side], st, side, s.imperfections, rng, size[0] / 640)
            t2 = time.perf_counter()
            for i in range(len(st)):
                s.scene.visible(st, i, side, OCCLUSION_TOL)
            t3 = time.perf_counter()
            t["render (ray cast + shade)"] += t1 - t0
            t["finish (blur, noise, tone)"] += t2 - t1
            t["label occlusion rays"] += t3 - t2
    return {k: v / frames for k, v in t.items()}


def run(size: tuple[int, int], frames: int, videos: int = 1) -> dict[str, float]:
    from surgcalib.data.synth import write_twin
    from surgcalib.data.synth.writer import make_session

    with tempfile.TemporaryDirectory() as tmp:
        write_twin(tmp, videos=[0], frames=2, size=size, progress=False)  # warm-up (numba, imports)
        t0 = time.perf_counter()
        make_session(0, size)
        t_session = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_twin(tmp, videos=range(videos), frames=frames, size=size, progress=False)
        t_total = time.perf_counter() - t0
    per = (t_total - t_session) / (frames * videos)
    return {"session_s": t_session, "total_s": t_total, "per_pair_s": per}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="640x512,1400x986")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--demo", action="store_true", help="also time 2 videos x 150 frames at 640x512")
    ap.add_argument("--out", default=str(RESULTS), help="results file, or - for stdout")
    args = ap.parse_args()
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    sizes = [tuple(int(x) for x in s.split("x")) for s in args.sizes.split(",")]
    load0 = os.getloadavg()[0]
    rows, splits = [], []
    for size in sizes:
        r = run(size, args.frames)
        rows.append((f"{size[0]}x{size[1]}", f"1 x {args.frames}", r))
        splits.append((size, stage_split(size, min(args.frames, 10))))
        print(rows[-1], flush=True)
    if args.demo:
        r = run((640, 512), 150, videos=2)
        rows.append(("640x512", "2 x 150 (demo)", r))
        print(rows[-1], flush=True)
    load1 = os.getloadavg()[0]
    lines = [
        "# Digital twin (`surgcalib synth`) generation speed",
        "",
        f"- Command: `nice python benchmarks/synth.py --sizes {args.sizes} --frames {args.frames}"
        f"{' --demo' if args.demo else ''}`",
        f"- Machine: 2-core CPU, no GPU ({platform.processor() or platform.machine()}), one thread "
        f"(torch, numba); load average {load0:.1f} at start, {load1:.1f} at end (the machine is shared: "
        "with load above 2 the figures are pessimistic).",
        f"- Date: {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        "- One stereo pair = both camera images rendered, finished and encoded, both masks, labels with "
        "occlusion rays, and its share of the YAML/JSON files. Session = camera rays, tissue, shading "
        "(once per run, shared by all videos).",
        "",
        "| size | videos x frames | session set-up (s) | total (s) | per stereo pair (s) |",
        "|---|---|---|---|---|",
    ]
    for size, vf, r in rows:
        lines.append(f"| {size} | {vf} | {r['session_s']:.2f} | {r['total_s']:.1f} | {r['per_pair_s']:.3f} |")
    lines += ["", "Per-stage split (s per stereo pair, mean over up to 10 frames):", "",
              "| size | " + " | ".join(splits[0][1]) + " |", "|---|" + "---|" * len(splits[0][1])]
    for size, sp in splits:
        lines.append(f"| {size[0]}x{size[1]} | " + " | ".join(f"{v:.3f}" for v in sp.values()) + " |")
    text = "\n".join(lines) + "\n"
    if args.out == "-":
        print(text)
    else:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".tmp")
        tmp.write_text(text)
        os.replace(tmp, out)
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
