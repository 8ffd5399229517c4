"""Where a calibration's depth error comes from: per arm and stage, the jaw pivots against the twin's truth.

Reads a robustness/stereo benchmark cell (the twin's ``ground_truth.json`` and the calibration's
``checkpoint/<arm>.pt``) and prints, per stage (init, phase1, phase2), the mean along-ray error of the
per-frame jaw pivots (mm; positive = too far), its spread, the median lateral error, the median depth
ratio, and the median angle between each frame's shaft axis and the true one (deg; in brackets the
angle between the two axes' directions across the viewing ray, which the image shows); then the median
along-ray error of the frames whose jaw pivot or tips' midpoint is labelled in both views (their depth
measured by triangulation) and of the others. A bias that the initialisation sets and the refinement keeps
shows as the same figure at every stage.

Usage: ``python benchmarks/stage_depth.py TWIN_ROOT CELL_DIR`` with ``TWIN_ROOT`` = ``WORK/twins/<case>``
and ``CELL_DIR`` = ``WORK/cells/<case>/surgcalib`` of ``benchmarks/robustness.py --work WORK``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from surgcalib.calib.checkpoint import checkpoint_path
from surgcalib.data import load_recording
from surgcalib.eval.ground_truth import GROUND_TRUTH_NAME, load_truth
from surgcalib.io import read_json
from surgcalib.kinematics import PSM

from _twin import depth_measured, true_shaft_frames  # beside this script


def _across(v: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """``v [N, 3]`` without its component along ``ray [N, 3]`` (unit), normalised."""
    w = v - (v * ray).sum(1, keepdims=True) * ray
    return w / np.linalg.norm(w, axis=1, keepdims=True)


def _median_mm(v: np.ndarray) -> str:
    return f"{np.median(v) * 1e3:+.1f} mm" if len(v) else "-"


def stage_rows(twin: Path, cell: Path) -> list[str]:
    """One line per arm and stage (see the module docstring)."""
    rec = load_recording(twin, 0, size=(640, 512), undistort=True)
    truth = load_truth(rec)
    gt = read_json(twin / "000000" / GROUND_TRUTH_NAME, "ground truth")  # the true joints, for the shaft axes
    psm = PSM.classic_lnd()
    lines = []
    for arm in rec.arms:
        path = checkpoint_path(cell, arm)
        if not path.is_file():
            continue
        st = torch.load(path, map_location="cpu", weights_only=False)["state"]
        used = np.flatnonzero(rec.valid[arm])[st.init.ok]
        true = truth.ee[arm][used]
        axis = true_shaft_frames(gt["arms"][arm], psm)[used, :3, 2]
        measured = depth_measured(rec, arm, used)
        ray = true / np.linalg.norm(true, axis=1, keepdims=True)
        for stage in ("init", "phase1", "phase2"):
            if stage not in st.pivots:
                continue
            p = st.pivots[stage]
            along = ((p - true) * ray).sum(1)
            lateral = np.linalg.norm(p - true - along[:, None] * ray, axis=1)
            ratio = np.linalg.norm(p, axis=1) / np.linalg.norm(true, axis=1)
            est = st.shaft[stage][:, :3, 2]
            tilt = np.degrees(np.arccos(np.clip((est * axis).sum(1), -1.0, 1.0)))
            across = np.degrees(np.arccos(np.clip((_across(est, ray) * _across(axis, ray)).sum(1), -1.0, 1.0)))
            lines.append(f"{arm} {stage:7s} along-ray {along.mean() * 1e3:+.2f} mm (sd {along.std() * 1e3:.2f}), "
                         f"lateral {np.median(lateral) * 1e3:.2f} mm, depth ratio {np.median(ratio):.4f}, "
                         f"depth {np.median(true[:, 2]) * 1e3:.0f} mm, shaft axis {np.median(tilt):.1f} deg "
                         f"({np.median(across):.1f} across the ray); "
                         f"{_median_mm(along[measured])} on the {int(measured.sum())} frames with a measured depth, "
                         f"{_median_mm(along[~measured])} on the {int((~measured).sum())} without")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("twin", type=Path, help="WORK/twins/<case> of a benchmark run")
    ap.add_argument("cell", type=Path, help="WORK/cells/<case>/surgcalib of the same run")
    args = ap.parse_args()
    print("\n".join(stage_rows(args.twin, args.cell)))


if __name__ == "__main__":
    main()
