"""Where a calibration's depth error comes from: per arm and stage, the jaw pivots against the twin's truth.

Reads a robustness/stereo benchmark cell (the twin's ``ground_truth.json`` and the calibration's
``checkpoint/<arm>.pt``) and prints, per stage (init, phase1, phase2), the mean along-ray error of the
per-frame jaw pivots (mm; positive = too far), its spread, the median lateral error and the median depth
ratio. A bias that the initialisation sets and the refinement keeps shows as the same along-ray figure at
every stage.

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
from surgcalib.eval.ground_truth import load_truth


def stage_rows(twin: Path, cell: Path) -> list[str]:
    """One line per arm and stage (see the module docstring)."""
    rec = load_recording(twin, 0, size=(640, 512), undistort=True)
    truth = load_truth(rec)
    lines = []
    for arm in rec.arms:
        path = checkpoint_path(cell, arm)
        if not path.is_file():
            continue
        st = torch.load(path, map_location="cpu", weights_only=False)["state"]
        used = np.flatnonzero(rec.valid[arm])[st.init.ok]
        true = truth.ee[arm][used]
        ray = true / np.linalg.norm(true, axis=1, keepdims=True)
        for stage in ("init", "phase1", "phase2"):
            if stage not in st.pivots:
                continue
            p = st.pivots[stage]
            along = ((p - true) * ray).sum(1)
            lateral = np.linalg.norm(p - true - along[:, None] * ray, axis=1)
            ratio = np.linalg.norm(p, axis=1) / np.linalg.norm(true, axis=1)
            lines.append(f"{arm} {stage:7s} along-ray {along.mean() * 1e3:+.2f} mm (sd {along.std() * 1e3:.2f}), "
                         f"lateral {np.median(lateral) * 1e3:.2f} mm, depth ratio {np.median(ratio):.4f}, "
                         f"depth {np.median(true[:, 2]) * 1e3:.0f} mm")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("twin", type=Path, help="WORK/twins/<case> of a benchmark run")
    ap.add_argument("cell", type=Path, help="WORK/cells/<case>/surgcalib of the same run")
    args = ap.parse_args()
    print("\n".join(stage_rows(args.twin, args.cell)))


if __name__ == "__main__":
    main()
