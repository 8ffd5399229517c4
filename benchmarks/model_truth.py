"""What the model's dimensions cost: robustness twins calibrated with the model at its own dimensions and
at the world's (read from the twin's truth, which no calibration has).

A world of ``robustness.py`` draws the instrument's radii and lengths within ±20 % of the twin's default.
This script calibrates the cases' twins twice with the same settings: with the procedural model as
``calibrate`` builds it, and with the same model whose dimensions are scaled by the world's own ratios
to the twin's default (shaft, wrist and hub radii, the wrist's width, the jaw's length and width). The
difference in T_cam_base error and in the ratio to the oracle floor is what adapting the model's size to
a recording could at most give. The twins are read from ``--work`` (a ``robustness.py --work`` folder
with the same settings); the calibrations go to ``--work/model_truth/``.

Usage: ``python benchmarks/model_truth.py --work W --cases s11_all_realistic_200f,... --config JSON
--out benchmarks/results/model_truth/PAGE.md``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import types
from dataclasses import replace
from pathlib import Path

from surgcalib.calib.config import CalibConfig
from surgcalib.calib.pipeline import calibrate
from surgcalib.data.calibration_file import write_calibration
from surgcalib.data.recording import load_recording
from surgcalib.data.synth.lnd import DEFAULT_GEOMETRY
from surgcalib.instrument.build import procedural
from surgcalib.instrument.shapes import LNDGeometry

from _twin import run_lines, write_page  # beside this script
from robustness import score  # beside this script

#: the model's dimension -> the world's dimension whose ratio to the twin's default scales it
RATIOS = {"shaft_radius": "shaft_radius", "wrist_radius": "wrist_radius", "wrist_half_width": "wrist_half_width",
          "pitch_hub_radius": "clevis_pin_radius", "yaw_hub_radius": "yaw_prong_radius", "jaw_length": "jaw_length",
          "jaw_hub_radius": "yaw_prong_radius", "jaw_half_width": "jaw_width", "jaw_tip_half_width": "jaw_width"}


def world_geometry(twin: Path) -> LNDGeometry:
    """The model's geometry scaled to the twin's world (:data:`RATIOS`)."""
    world = json.loads((twin / "000000" / "ground_truth.json").read_text())["world"]["geometry"]
    g = LNDGeometry()
    return replace(g, **{k: getattr(g, k) * world[w] / getattr(DEFAULT_GEOMETRY, w) for k, w in RATIOS.items()})


def run(twin: Path, out: Path, cfg: CalibConfig, geometry: LNDGeometry | None) -> dict:
    """One calibration of the twin's video 0 (all its frames) with the model at ``geometry`` (None: the
    default), scored on videos 1-2 as ``robustness.py`` scores it."""
    model = procedural(n_gaussians=cfg.model.n_gaussians, seed=cfg.seed, size_factor=cfg.model.size_factor,
                       geometry=geometry)
    rec = load_recording(twin, 0, size=(640, 512), undistort=True)
    result = calibrate(rec, cfg, out=out, resume=True, model=model)
    path = write_calibration(out / "calibration.json", result.to_calibration())
    runs = {"surgcalib": {"arms": {a: {} for a in result.arms}, "failed": dict(result.failed),
                          "calibration": str(path)}}
    score(twin, runs, types.SimpleNamespace(videos=3, work_size=(640, 512)))
    return runs["surgcalib"]["arms"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="a robustness.py --work folder with the twins")
    ap.add_argument("--cases", required=True, help="comma-separated case names (folders of WORK/twins)")
    ap.add_argument("--config", default="{}", help="JSON nested CalibConfig overrides")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "model_truth" / "page.md")
    args = ap.parse_args(argv)
    argv = list(sys.argv[1:] if argv is None else argv)
    rows, t0 = [], time.perf_counter()
    for case in [c.strip() for c in args.cases.split(",") if c.strip()]:
        twin = args.work / "twins" / case
        seed = int(case.split("_")[0].removeprefix("s"))  # robustness.Case.name: s<seed>_<axis>_<level>_<N>f
        cfg = CalibConfig(seed=seed).updated(json.loads(args.config), "--config")  # as robustness.case_config
        got = {name: run(twin, args.work / "model_truth" / case / name, cfg, geo)
               for name, geo in (("model", None), ("world", world_geometry(twin)))}
        rows += [{"case": case, "arm": arm, **{f"{n}_{k}": got[n][arm].get(k) for n in got
                                                for k in ("ratio", "rot_deg", "trans_mm")}}
                 for arm in got["model"]]
    lines = ["# The model at the world's dimensions: what adapting its size could give", "",
             *run_lines("model_truth.py", argv, time.perf_counter() - t0),
             ("- Per arm: ratio to the oracle floor and T_cam_base error (deg, mm at the workspace centroid) "
              "with the model at its own dimensions and at the world's (read from the twin's truth)."), "",
             "| case | arm | ratio, model → world | T deg, model → world | T mm, model → world |",
             "|---|---|---|---|---|"]
    lines += [f"| {r['case']} | {r['arm']} | {r['model_ratio']:.3f} → {r['world_ratio']:.3f} | "
              f"{r['model_rot_deg']:.2f} → {r['world_rot_deg']:.2f} | {r['model_trans_mm']:.2f} → "
              f"{r['world_trans_mm']:.2f} |" for r in rows]
    write_page(args.out, lines, rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
