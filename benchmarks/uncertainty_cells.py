"""Coverage of the uncertainty that robustness calibrations carry: is the oracle inside the claimed 95 %?

``benchmarks/uncertainty.py`` measures the coverage on twins it calibrates itself (6 fps). Every
``benchmarks/robustness.py`` cell also carries the uncertainty its calibration claimed (the checkpoint's
:class:`~surgcalib.calib.uncertainty.Uncertainty`, ``calibration.json`` ``arms.<ARM>.uncertainty``), so its
work folders are a second, larger sample of the same question at any frame rate and length they were run
at, for no further calibration. Per surgcalib cell and arm: the rigid oracle of the twin's evaluation
videos (their true lags, as ``robustness.py`` scores), its rotation angle and its displacement of the
calibration's workspace centroid against the returned estimate (:meth:`Uncertainty.error`), and whether
each lies within the claimed 95 % and 1-sigma intervals (:meth:`Uncertainty.contains`). Coverage is
counted per frame rate, calibration length and conditioning (``well_posed``: the inliers spread over at
least 5 mm along every principal axis).

    python benchmarks/uncertainty_cells.py --work W1 W2 ... --role choose --out PAGE.md

The intervals are the cells' own, as their calibration wrote them (the commit of each robustness page).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from surgcalib.calib.checkpoint import checkpoint_path
from surgcalib.data.calibration_file import read_calibration
from surgcalib.data.recording import load_recording
from surgcalib.eval.ground_truth import load_truth
from surgcalib.eval.oracle import fit_oracle

from _twin import run_lines, write_page  # beside this script
from robustness import ARMS, true_lag  # beside this script

GOAL = (0.9, 0.99)
"""The share of calibrations whose truth the 95 % interval should hold (issue #30)."""
PAGES = Path(__file__).parent / "results" / "robustness"
"""Where the robustness pages are whose commands name the work folders (``--work``)."""


def source_pages(work: Path) -> list[str]:
    """The robustness pages whose command ran with ``--work`` ``work``: how its cells were made."""
    return sorted(f"robustness/{p.name}" for p in PAGES.glob("*.md")
                  if any(line.startswith("- Command:") and f"--work {work} " in line + " "
                         for line in p.read_text().splitlines()))


def oracles(twin: Path, videos: list[int], size: tuple[int, int]) -> dict[str, np.ndarray]:
    """Per arm the rigid oracle ``T_cam_base`` of the twin's ``videos`` (true lags, labels' frames)."""
    recs = {v: load_recording(twin, v, size=size, undistort=False, lag=true_lag(twin, v)) for v in videos}
    truth = {v: load_truth(r) for v, r in recs.items()}
    out = {}
    for arm in recs[videos[0]].arms:
        src = np.concatenate([r.cp[arm][r.valid[arm], :3, 3] for r in recs.values()])
        dst = np.concatenate([truth[v].ee[arm][r.valid[arm]] for v, r in recs.items()])
        out[arm] = fit_oracle(src, dst).T_cam_base
    for r in recs.values():
        r.close()
    return out


def work_rows(work: Path) -> list[dict]:
    """One row per surgcalib cell and arm of the robustness work folder ``work`` (module docstring)."""
    settings = json.loads((work / "settings.json").read_text())
    size, videos = tuple(settings["size"]), list(range(1, int(settings["videos"])))
    rows = []
    for case in sorted(p for p in (work / "cells").iterdir() if (p / "surgcalib" / "calibration.json").is_file()):
        cell = case / "surgcalib"
        cal = read_calibration(cell / "calibration.json")
        truth = oracles(work / "twins" / case.name, videos, size)
        frames = json.loads((cell / "cell.json").read_text())["frames"]
        for arm in ARMS:
            if arm not in cal.arms or not checkpoint_path(cell, arm).is_file():
                continue
            u = torch.load(checkpoint_path(cell, arm), map_location="cpu", weights_only=False)["state"].uncertainty
            if u is None or not np.allclose(u.T_cam_base, cal.arms[arm].T_cam_base):
                continue  # no uncertainty stage, or one of another estimate than the one returned
            deg, mm = u.error(truth[arm])
            rows.append({"work": work.name, "case": case.name, "arm": arm, "fps": float(settings["fps"]),
                         "frames": int(frames), "well_posed": bool(cal.arms[arm].extra.get("well_posed")),
                         "err_deg": deg, "err_mm": mm, "claim95_deg": u.rotation_deg(0.95),
                         "claim95_mm": u.translation_mm(0.95), "in95": list(u.contains(truth[arm], 0.95)),
                         "in68": list(u.contains(truth[arm], 0.683))})
    return rows


def _share(rows: list[dict], key: str, k: int) -> str:
    n = sum(r[key][k] for r in rows)
    return f"{n}/{len(rows)} ({n / len(rows):.2f})"


def table(rows: list[dict]) -> list[str]:
    """Coverage per frame rate, length and conditioning, then per frame rate, then overall."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        for g in ((r["fps"], r["frames"], "well posed" if r["well_posed"] else "poorly conditioned"),
                  (r["fps"], "all", "all"), ("all", "all", "all")):
            groups[g].append(r)
    lines = [("| fps | frames | fit | arms | rotation in 95 % | translation in 95 % | rotation in 68 % | "
              "translation in 68 % | mean error deg / mm | mean 95 % interval deg / mm |"),
             "|---|---|---|---|---|---|---|---|---|---|"]
    order = sorted(groups, key=lambda g: tuple((1, 0) if v == "all" else (0, v) for v in g[:2]) + (g[2],))
    for g in order:
        sel = groups[g]
        fps = g[0] if g[0] == "all" else f"{g[0]:g}"
        lines.append(f"| {fps} | {g[1]} | {g[2]} | {len(sel)} | {_share(sel, 'in95', 0)} | {_share(sel, 'in95', 1)} | "
                     f"{_share(sel, 'in68', 0)} | {_share(sel, 'in68', 1)} | "
                     f"{np.mean([r['err_deg'] for r in sel]):.2f} / {np.mean([r['err_mm'] for r in sel]):.2f} | "
                     f"{np.mean([r['claim95_deg'] for r in sel]):.2f} / {np.mean([r['claim95_mm'] for r in sel]):.2f} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", nargs="+", type=Path, required=True, help="robustness.py --work folders")
    ap.add_argument("--role", choices=("choose", "report"), required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    argv = list(sys.argv[1:] if argv is None else argv)
    t0 = time.perf_counter()
    torch.set_num_threads(1)
    rows = [r for w in args.work for r in work_rows(w)]
    missed = [r for r in rows if not all(r["in95"])]
    lines = ["# Coverage of the uncertainty the robustness calibrations carry (issue 30)", "",
             *run_lines("uncertainty_cells.py", argv, time.perf_counter() - t0),
             f"- Role: **{args.role}** (the seeds of the robustness pages whose work folders these are)",
             ("- Per surgcalib cell and arm: the rigid oracle of the twin's evaluation videos against the returned "
              "estimate (rotation angle; displacement of the calibration's workspace centroid), inside the "
              "interval the calibration claimed or not. The intervals are the cells' own (the robustness "
              "pages' commits); see the module docstring."), "",
             *(f"- `{w}`: the cells of {', '.join(source_pages(w)) or 'no page in results/robustness/'}"
               for w in args.work), "",
             f"Goal: the 95 % interval holds the oracle on a share in [{GOAL[0]}, {GOAL[1]}] of the calibrations.", "",
             *table(rows), "",
             "Calibrations whose 95 % interval misses the oracle (rotation or translation):", "",
             "| cell | arm | fit | error deg / mm | 95 % interval deg / mm |", "|---|---|---|---|---|"]
    lines += [f"| {r['work']}/{r['case']} | {r['arm']} | {'well posed' if r['well_posed'] else 'poorly conditioned'} | "
              f"{r['err_deg']:.2f} / {r['err_mm']:.2f} | {r['claim95_deg']:.2f} / {r['claim95_mm']:.2f} |"
              for r in missed]
    write_page(args.out, lines, rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
