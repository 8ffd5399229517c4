"""``make demo``: the whole tool on a digital twin, in one command (``python -m surgcalib.demo --out DIR``).

1. Writes a twin (2 videos x 150 frames at 640x512 and 6 fps, ``realistic`` kinematic error) with
   :func:`surgcalib.data.synth.write_twin` into ``DIR/data`` (kept and reused when already there).
2. Calibrates on video 0 with the SurgCalib method (``DIR/surgcalib/``) and with the keypoint-only
   baseline ``pnp-kabsch`` (``DIR/pnp-kabsch/``).
3. Evaluates both on video 1 with the paper's protocol (``DIR/report/``): tip errors in 2D/3D, and on
   the twin the oracle floor and the T_cam_base error against the oracle transform.
4. Prints the paper-style comparison table and where the report is.

The demo's optimisation settings (:data:`DEMO_CONFIG`) trade accuracy for time so that the whole demo
fits in ~15 minutes on 2 CPU cores; ``docs/calibration.md`` gives the full settings and the evidence.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.run import run_calibration

DEMO_FRAMES = 150
DEMO_FPS = 6.0
"""The twin's frame rate for the demo: 150 frames at 6 fps show 25 s of motion, what every 5th frame of a
750-frame SurgPose video (30 fps) shows. At 30 fps, 150 frames are 5 s of motion: too little spread for
any hand-eye fit (the reported positions of such a clip span ~1-2 mm along their thinnest axis)."""
DEMO_FRAMES_SLICE = "::3"
DEMO_CONFIG = {"phase1": {"epochs": 2, "steps": 8}, "phase2": {"max_iters": 12, "patience": 4},
               "render_size": [320, 256]}
"""Overrides of :class:`CalibConfig` for the demo: fewer iterations (and every 3rd frame of video 0)."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m surgcalib.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    ap.add_argument("--n-frames", type=int, default=DEMO_FRAMES, help=f"frames per twin video (default {DEMO_FRAMES})")
    ap.add_argument("--frames", default=DEMO_FRAMES_SLICE,
                    help="frames of video 0 to calibrate on, start:stop:step (default every 3rd)")
    ap.add_argument("--seed", type=int, default=0, help="twin seed")
    ap.add_argument("--fps", type=float, default=DEMO_FPS, help="twin frame rate (motion is in seconds)")
    args = ap.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    data = out / "data"
    times: dict[str, float] = {}

    t0 = time.perf_counter()
    have = all((data / f"{v:06d}" / "ground_truth.json").is_file() for v in (0, 1))
    gt = json.loads((data / "000000" / "ground_truth.json").read_text()) if have else {}
    if (gt.get("n_frames"), gt.get("fps"), gt.get("seed")) == (args.n_frames, args.fps, args.seed):
        print(f"[1/4] twin: reusing {data}")
    else:
        from surgcalib.data.synth import write_twin

        print(f"[1/4] twin: writing 2 videos x {args.n_frames} frames at 640x512, {args.fps:g} fps "
              f"(realistic noise) to {data}")
        write_twin(data, videos=(0, 1), frames=args.n_frames, size=(640, 512), seed=args.seed,
                   noise="realistic", fps=args.fps)
    times["twin"] = time.perf_counter() - t0

    frames = args.frames
    cals = {}
    for i, method in enumerate(("surgcalib", "pnp-kabsch")):
        t0 = time.perf_counter()
        print(f"[{2 + i}/4] calibrate video 0 ({method}, frames {frames})")
        cfg = CalibConfig(method=method).updated(DEMO_CONFIG, "DEMO_CONFIG")
        res = run_calibration(data, 0, out / method, config=cfg, frames=frames)
        if i == 0:
            print("      " + res.keypoint_note)
        for arm, r in res.result.arms.items():
            print(f"      {arm}: {int(r.used.sum())}/{len(r.frames)} frames used, "
                  f"{int(r.fit.inliers.sum())} hand-eye inliers, Kabsch rms {r.fit.rms * 1e3:.2f} mm, "
                  f"{r.renders} renders" + ("" if r.fit.well_posed else
                                            f" (poorly conditioned: spread {r.fit.spread.min() * 1e3:.1f} mm)"))
        cals[method] = res.calibration
        times[method] = time.perf_counter() - t0

    from surgcalib.eval.evaluate import compare
    from surgcalib.eval.report import format_comparison

    t0 = time.perf_counter()
    print("[4/4] evaluate on video 1 (paper protocol)")
    results = compare(data, cals, videos=[1], out=out / "report")
    times["evaluate"] = time.perf_counter() - t0
    print()
    print(format_comparison(results))
    print()
    print("wall time: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items())
          + f" (total {sum(times.values()) / 60:.1f} min)")
    print(f"report: {out / 'report' / 'comparison.md'} (per method: {out / 'report'}/<method>/metrics.md); "
          f"calibrations and diagnostics: {out / 'surgcalib'}/, {out / 'pnp-kabsch'}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
