"""The choice of the uncertainty's calibrated factors from choose pages of ``benchmarks/uncertainty.py``
(docs/decisions/0013-uncertainty-shared-error.md): reads the JSON beside each page (its cells, with every
setting of the grid scored per arm), pools them, and applies the rule: pooled coverage of the 95 % interval
>= ``--pooled`` for rotation and for translation, every page (regime) >= ``--each``; among the settings that
meet it, the narrowest (mean rotation interval over the passing settings' mean, plus the same for
translation). Prints a markdown table of the best ``--top`` settings.

    python benchmarks/uncertainty_choice.py benchmarks/results/uncertainty/choose_shared_60f.json \\
        benchmarks/results/uncertainty/choose_shared_60f_realistic.json \\
        benchmarks/results/uncertainty/choose_shared_200f_realistic.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def arm_rows(page: Path) -> list[dict]:
    """Every arm-cell of a page's JSON (one dict per arm with ``rot_deg``, ``trans_mm``, ``systematic``)."""
    return [fig for cell in json.loads(page.read_text()) for fig in cell["arms"].values()]


def coverage(rows: list[dict], key: str) -> tuple[float, float, float, float]:
    """``(rotation covered, translation covered, mean rotation 95 % deg, mean translation 95 % mm)``."""
    got = [r["systematic"][key] for r in rows]
    return (float(np.mean([r["rot_deg"] <= g["rot95"] for r, g in zip(rows, got)])),
            float(np.mean([r["trans_mm"] <= g["trans95"] for r, g in zip(rows, got)])),
            float(np.mean([g["rot95"] for g in got])), float(np.mean([g["trans95"] for g in got])))


def choose(pages: dict[str, list[dict]], pooled: float, each: float) -> list[tuple[str, tuple, dict]]:
    """The settings that meet the rule, narrowest first: ``(key, pooled figures, figures per page)``."""
    keys = set.intersection(*[{k for k in r["systematic"] if k != "cpu_s"} for rows in pages.values()
                              for r in rows])
    everything = [r for rows in pages.values() for r in rows]
    scored = [(k, coverage(everything, k), {p: coverage(rows, k) for p, rows in pages.items()}) for k in keys]
    ok = [s for s in scored if min(s[1][:2]) >= pooled and all(min(v[:2]) >= each for v in s[2].values())]
    if not ok:
        return []
    rot, trans = np.mean([s[1][2] for s in ok]), np.mean([s[1][3] for s in ok])
    return sorted(ok, key=lambda s: s[1][2] / rot + s[1][3] / trans)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pages", nargs="+", type=Path, help="the JSON of choose pages, one per regime")
    ap.add_argument("--pooled", type=float, default=0.95)
    ap.add_argument("--each", type=float, default=0.9)
    ap.add_argument("--top", type=int, default=10)
    args = ap.parse_args(argv)
    pages = {p.stem: arm_rows(p) for p in args.pages}
    best = choose(pages, args.pooled, args.each)
    print(f"{len(best)} settings meet the rule; arm-cells per page: "
          + ", ".join(f"{p} {len(rows)}" for p, rows in pages.items()))
    print("| segments/scale/inflation/offset mm/warp mm/axis deg | pooled rotation / translation covered | "
          "mean 95 % interval deg / mm | " + " | ".join(pages) + " |")
    print("|---" * (3 + len(pages)) + "|")
    for key, p, per in best[:args.top]:
        print(f"| {key} | {p[0]:.2f} / {p[1]:.2f} | {p[2]:.2f} / {p[3]:.2f} | "
              + " | ".join(f"{v[0]:.2f} / {v[1]:.2f}" for v in per.values()) + " |")


if __name__ == "__main__":
    main()
