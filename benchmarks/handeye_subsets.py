"""Which frames a cell's hand-eye fit needs: all of them, or only those whose depth the stereo labels measure.

Reads a ``robustness.py`` cell (the twin in ``WORK/twins/<case>``, the calibration's checkpoints in
``WORK/cells/<case>/surgcalib``) and fits ``T_cam_base`` to the refined jaw pivots by the plain weighted
Kabsch-Umeyama of :func:`surgcalib.calib.handeye.fit_hand_eye` (points only, its outlier rule) twice per
arm: on every refined frame, and on the frames where the jaw pivot or the tips' midpoint is labelled in
both views (whose depth the triangulation measures). Each fit is scored on the twin's videos 1-2 as
``robustness.py`` scores a calibration. A frame whose depth nothing measured takes it from the kinematic
prior; the comparison shows whether leaving such frames out helps.

Usage: ``python benchmarks/handeye_subsets.py --work W --case s24_all_realistic_90f --out PAGE.md``
"""

from __future__ import annotations

import argparse
import sys
import time
import types
from pathlib import Path

import numpy as np
import torch

from surgcalib.calib.checkpoint import checkpoint_path
from surgcalib.calib.handeye import fit_hand_eye
from surgcalib.data.calibration_file import Calibration, write_calibration
from surgcalib.data.recording import load_recording

from _twin import depth_measured, run_lines, write_page  # beside this script
from robustness import ARMS, score  # beside this script

MAD_K = 3.0
"""The outlier rule of the fits (``handeye.mad_k``'s default)."""


def arm_rows(twin: Path, rec, cell: Path, arm: str, out: Path) -> list[dict]:
    """The two fits of ``arm`` (module docstring) of the twin's loaded video 0 ``rec``, scored."""
    st = torch.load(checkpoint_path(cell, arm), map_location="cpu", weights_only=False)["state"]
    frames = np.flatnonzero(rec.valid[arm])
    measured = depth_measured(rec, arm, frames)
    p_base = rec.cp[arm][frames][:, :3, 3]
    rows = []
    for name, cand in (("all refined frames", st.used.copy()), ("depth measured", st.used & measured)):
        fit = fit_hand_eye(p_base, st.p_cam(), candidates=cand, mad_k=MAD_K, context=f"{arm} ({name})")
        path = write_calibration(out / f"{arm}_{name.replace(' ', '_')}.json",
                                 Calibration.from_transforms({arm: fit.T_cam_base}, method=name))
        runs = {name: {"arms": {arm: {}}, "failed": {}, "calibration": str(path)}}
        score(twin, runs, types.SimpleNamespace(videos=3, work_size=(640, 512)))
        got = runs[name]["arms"][arm]
        rows.append({"arm": arm, "frames": name, "n": int(cand.sum()), "inliers": int(fit.inliers.sum()),
                     "ratio": got.get("ratio"), "rot_deg": got.get("rot_deg"), "trans_mm": got.get("trans_mm")})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="a robustness.py --work folder")
    ap.add_argument("--case", required=True, help="a case of it, e.g. s24_all_realistic_90f")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "handeye_subsets" / "page.md")
    args = ap.parse_args(argv)
    argv = list(sys.argv[1:] if argv is None else argv)
    t0 = time.perf_counter()
    twin, cell = args.work / "twins" / args.case, args.work / "cells" / args.case / "surgcalib"
    scratch = args.work / "handeye_subsets" / args.case
    scratch.mkdir(parents=True, exist_ok=True)
    rec = load_recording(twin, 0, size=(640, 512), undistort=True)
    rows = [r for arm in ARMS if checkpoint_path(cell, arm).is_file()
            for r in arm_rows(twin, rec, cell, arm, scratch)]
    lines = [f"# Hand-eye fits of {args.case}'s refined pivots on all frames and on those with a measured depth", "",
             *run_lines("handeye_subsets.py", argv, time.perf_counter() - t0),
             ("- The plain point fit (`fit_hand_eye`, outlier rule k = 3, no frame axes or weights), scored on the "
              "twin's videos 1-2: ratio to the oracle floor, T error (deg, mm at the workspace centroid)."), "",
             "| arm | frames | tried | inliers | ratio | T deg | T mm |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['arm']} | {r['frames']} | {r['n']} | {r['inliers']} | {r['ratio']:.2f} | {r['rot_deg']:.2f} | "
              f"{r['trans_mm']:.2f} |" for r in rows]
    write_page(args.out, lines, rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
