"""How far the transform goals are reachable on the twin: each method against the own floor, page by page.

Issue #28 asks for ``T_cam_base`` within 1° / 1 mm of the oracle at 200 frames, issue #30 within 0.5° /
0.5 mm with stereo. The oracle is the best rigid map of the *evaluation* videos; the ``own-floor`` run of
``benchmarks/robustness.py`` is the best rigid map of the *calibration* video's true jaw pivots onto its
reported ones, what a calibration that recovered every pose exactly would return. Where the two differ,
the kinematics' error is not rigid and changes with the workspace, and no calibration from that video can
meet the goal except by chance. This reads robustness pages (their JSON) and counts, per page, frame count
and method, the arm-calibrations within each goal.

    python benchmarks/goal_floor.py benchmarks/results/robustness/PAGE.json ... --out PAGE.md
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from _twin import run_lines, write_page  # beside this script

METHODS = ("surgcalib", "pnp-kabsch", "own-floor")
GOALS = ((1.0, 1.0), (0.5, 0.5))
"""(deg, mm) of the transform goals: issue #28's at 200 frames, issue #30's with stereo."""


def page_rows(path: Path) -> list[dict]:
    """Per frame count and method of one robustness page: arms, within 1.2x the floor, within each goal."""
    cells = json.loads(path.read_text())
    rows = []
    for frames in sorted({c["frames"] for c in cells}):
        for m in METHODS:
            arms = [a for c in cells if c["frames"] == frames and c["method"] == m for a in c["arms"].values()
                    if a.get("rot_deg") is not None]
            if not arms:
                continue
            row = {"page": path.stem, "frames": frames, "method": m, "arms": len(arms),
                   "ratio_1.2": sum(a.get("ratio") is not None and a["ratio"] <= 1.2 for a in arms)}
            for deg, mm in GOALS:
                row[f"T_{deg:g}_{mm:g}"] = sum(a["rot_deg"] <= deg and a["trans_mm"] <= mm for a in arms)
            rows.append(row)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pages", nargs="+", type=Path, help="robustness pages' JSON files")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    argv = list(sys.argv[1:] if argv is None else argv)
    t0 = time.perf_counter()
    rows = [r for p in args.pages for r in page_rows(p)]
    keys = [f"T_{d:g}_{m:g}" for d, m in GOALS]
    lines = ["# The transform goals against the own floor (issues 28 and 30)", "",
             *run_lines("goal_floor.py", argv, time.perf_counter() - t0),
             ("- Per robustness page, calibration length and method: the arm-calibrations within 1.2x the oracle "
              "floor, and with `T_cam_base` within 1° / 1 mm and within 0.5° / 0.5 mm of the oracle. `own-floor`: "
              "the best rigid map of the calibration video's exact poses (module docstring)."), "",
             "| page | frames | method | arms | within 1.2x | T within 1° / 1 mm | T within 0.5° / 0.5 mm |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['page']} | {r['frames']} | {r['method']} | {r['arms']} | {r['ratio_1.2']} | {r[keys[0]]} | "
              f"{r[keys[1]]} |" for r in rows]
    lines += ["", "Over the pages, per length and method:", "",
              "| frames | method | arms | within 1.2x | T within 1° / 1 mm | T within 0.5° / 0.5 mm |",
              "|---|---|---|---|---|---|"]
    for frames in sorted({r["frames"] for r in rows}):
        for m in METHODS:
            sel = [r for r in rows if r["frames"] == frames and r["method"] == m]
            if sel:
                tot = {k: sum(r[k] for r in sel) for k in ("arms", "ratio_1.2", *keys)}
                lines.append(f"| {frames} | {m} | {tot['arms']} | {tot['ratio_1.2']} | {tot[keys[0]]} | {tot[keys[1]]} |")
    write_page(args.out, lines, rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
