"""Two other weightings of the hand-eye fit, against the pipeline's, on the refined poses of existing cells.

For each ``robustness.py`` cell given (the twin in ``WORK/twins/<case>``, the calibration's checkpoints in
``WORK/cells/<case>/surgcalib``), the pipeline's own candidate (the refined jaw pivots, the frames its
relative IoU rule keeps, IoU weights, the shaft-frame axes where the points alone are not well posed) is
fitted three ways and each fit scored on the twin's videos 1-2 as ``robustness.py`` scores a calibration:

- ``pipeline``: :func:`surgcalib.calib.handeye.fit_hand_eye` as the hand-eye stage calls it;
- ``lateral``: each residual split into its part along the camera ray through the refined pivot and the
  part across it, the along-ray part weighted by the squared ratio of the two parts' robust scales
  (re-estimated each round, at most 1), separately for the frames whose depth the stereo labels measure
  and the others; the outlier rule on the weighted residual; solved by Levenberg-Marquardt from the
  pipeline's fit. A monocular pose is far less certain along its ray than across it;
- ``shaft axis``: where the pipeline fits the frame axes, only the shaft direction (z) of them, which the
  roll joint's errors do not turn.

Usage: ``python benchmarks/handeye_weighting.py --cells W1:CASE1 W2:CASE2 ... --out PAGE.md``
"""

from __future__ import annotations

import argparse
import sys
import time
import types
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from surgcalib.calib.checkpoint import checkpoint_path
from surgcalib.calib.handeye import FrameAxes, fit_hand_eye, inlier_rule
from surgcalib.calib.reported import shaft_axes
from surgcalib.calib.stages import frame_iou, relative_iou_frames
from surgcalib.data.calibration_file import Calibration, write_calibration
from surgcalib.data.recording import load_recording
from surgcalib.kinematics import PSM

from _twin import depth_measured, run_lines, write_page  # beside this script
from robustness import ARMS, score  # beside this script

MAD_K = 3.0
"""``handeye.mad_k`` and ``handeye.iou_mad_k``'s defaults."""
MEDIAN_2D, MEDIAN_1D = 1.1774, 0.6745
"""Median of the norm of a unit 2D normal vector and of the absolute value of a unit normal."""


def _solve(T0, pb, pc, w, lam, u, axes: FrameAxes | None, lam_axes) -> np.ndarray:
    """The transform minimising the lateral + weighted along-ray residuals (and the axis terms), near ``T0``."""
    sw, sl = np.sqrt(w), np.sqrt(lam)

    def transform(x):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix() @ T0[:3, :3]
        T[:3, 3] = x[3:] + T0[:3, 3]
        return T

    def residuals(x):
        T = transform(x)
        e = pb @ T[:3, :3].T + T[:3, 3] - pc
        a = (e * u).sum(1)
        out = [(sw[:, None] * (e - a[:, None] * u + (sl * a)[:, None] * u)).ravel()]
        if axes is not None:
            for k in range(axes.base.shape[1]):
                r = np.nan_to_num(axes.base[:, k] @ T[:3, :3].T - axes.cam[:, k])
                out.append((np.sqrt(lam_axes[k]) * sw[:, None] * r).ravel())
        return np.concatenate(out)

    return transform(least_squares(residuals, np.zeros(6), method="lm").x)


def lateral_fit(p_base, p_cam, cand, w, measured, start, axes: FrameAxes | None) -> np.ndarray:
    """The ``lateral`` weighting of the module docstring, from the pipeline's fit ``start``."""
    T, inl = start.T_cam_base, start.inliers.copy()
    use_axes = axes if start.axis_weights else None
    u = p_cam / np.linalg.norm(p_cam, axis=1, keepdims=True)
    lam = np.ones(len(p_cam))
    for _ in range(30):
        e = p_base @ T[:3, :3].T + T[:3, 3] - p_cam
        a = (e * u).sum(1)
        lat = np.linalg.norm(e - a[:, None] * u, axis=1)
        s_lat = np.nanmedian(lat[inl]) / MEDIAN_2D
        lam_new = np.ones(len(p_cam))
        for group in (measured, ~measured):
            sel = inl & group
            if sel.sum() >= 3:
                s_ray = np.median(np.abs(a[sel])) / MEDIAN_1D
                lam_new[group] = np.clip((s_lat / max(s_ray, 1e-9)) ** 2, 1e-4, 1.0)
        z = np.where(cand, np.sqrt(lat ** 2 + lam_new * a ** 2), np.nan)
        new, _ = inlier_rule(z, inl, cand, MAD_K)
        if np.array_equal(new, inl) and np.allclose(lam_new, lam, rtol=1e-3):
            break
        inl, lam = new, lam_new
        lam_axes = None
        if use_axes is not None:
            d = np.linalg.norm(use_axes.base @ T[:3, :3].T - use_axes.cam, axis=-1)[inl]
            lam_axes = [np.median(z[inl]) ** 2 / max(np.nanmedian(d[:, k]) ** 2, 1e-12) for k in range(d.shape[1])]
        sub = None if use_axes is None else FrameAxes(use_axes.base[inl], use_axes.cam[inl])
        T = _solve(T, p_base[inl], p_cam[inl], w[inl], lam[inl], u[inl], sub, lam_axes)
    return T


def arm_rows(twin: Path, rec, cell: Path, arm: str, scratch: Path, case: str) -> list[dict]:
    """The three fits of ``arm`` (module docstring), scored."""
    st = torch.load(checkpoint_path(cell, arm), map_location="cpu", weights_only=False)["state"]
    frames = np.flatnonzero(rec.valid[arm])
    p_base, p_cam = rec.cp[arm][frames][:, :3, 3], st.p_cam()
    iou = frame_iou(st)
    w = np.where(np.isfinite(iou), iou, 0.0)
    cand = st.used & relative_iou_frames(iou, MAD_K)
    jaw = None if rec.jaw[arm] is None else np.asarray(rec.jaw[arm], np.float64)[frames]  # fk zeroes NaN
    axes = FrameAxes(shaft_axes(PSM.classic_lnd(), np.asarray(rec.cp[arm], np.float64)[frames],
                                np.asarray(rec.joints[arm], np.float64)[frames], jaw), st.axes_cam("phase2"))
    start = fit_hand_eye(p_base, p_cam, candidates=cand, weights=w, mad_k=MAD_K, axes=axes)
    fits = {"pipeline": start.T_cam_base,
            "lateral": lateral_fit(p_base, p_cam, cand, w, depth_measured(rec, arm, frames), start, axes)}
    if start.axis_weights:
        fits["shaft axis"] = fit_hand_eye(p_base, p_cam, candidates=cand, weights=w, mad_k=MAD_K,
                                          axes=FrameAxes(axes.base[:, 2:], axes.cam[:, 2:])).T_cam_base
    runs = {}
    for name, T in fits.items():
        path = write_calibration(scratch / f"{arm}_{name.replace(' ', '_')}.json",
                                 Calibration.from_transforms({arm: T}, method=name))
        runs[name] = {"arms": {arm: {}}, "failed": {}, "calibration": str(path)}
    score(twin, runs, types.SimpleNamespace(videos=3, work_size=(640, 512)))
    return [{"case": case, "arm": arm, "fit": name, "axes": bool(start.axis_weights),
             **{k: runs[name]["arms"][arm].get(k) for k in ("ratio", "rot_deg", "trans_mm")}} for name in runs]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", nargs="+", required=True, help="WORK:CASE of robustness.py cells")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "handeye_weighting" / "page.md")
    args = ap.parse_args(argv)
    argv = list(sys.argv[1:] if argv is None else argv)
    t0 = time.perf_counter()
    rows = []
    for spec in args.cells:
        work, case = spec.rsplit(":", 1)
        twin, cell = Path(work) / "twins" / case, Path(work) / "cells" / case / "surgcalib"
        scratch = Path(work) / "handeye_weighting" / case
        scratch.mkdir(parents=True, exist_ok=True)
        rec = load_recording(twin, 0, size=(640, 512), undistort=True)
        rows += [r for arm in ARMS if checkpoint_path(cell, arm).is_file()
                 for r in arm_rows(twin, rec, cell, arm, scratch, f"{Path(work).name}/{case}")]
    title = "# The hand-eye fit's weighting: the pipeline's, along-ray residuals down-weighted, the shaft axis alone"
    lines = [title, "",
             *run_lines("handeye_weighting.py", argv, time.perf_counter() - t0),
             ("- Fits of the module docstring on each cell's refined poses, scored on the twin's videos 1-2: ratio to "
              "the oracle floor, T error (deg, mm at the workspace centroid); `axes`: the pipeline fits the frame axes "
              "there (the points alone are not well posed). Each cell is named by its work folder and case."), "",
             "| cell | arm | axes | fit | ratio | T deg | T mm |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['case']} | {r['arm']} | {'yes' if r['axes'] else 'no'} | {r['fit']} | {r['ratio']:.3f} | "
              f"{r['rot_deg']:.2f} | {r['trans_mm']:.2f} |" for r in rows]
    lines += ["", ("Per fit, over the arms it was made on: mean figures, and the arms where its ratio is more than "
                   "1 % better or worse than the pipeline's:"), "",
              "| fit | arms | ratio | T deg | T mm | better | worse |", "|---|---|---|---|---|---|---|"]
    pipeline = {(r["case"], r["arm"]): r["ratio"] for r in rows if r["fit"] == "pipeline"}
    for name, only_axes in [(n, False) for n in dict.fromkeys(r["fit"] for r in rows)] + [("pipeline", True),
                                                                                          ("lateral", True)]:
        sel = [r for r in rows if r["fit"] == name and (r["axes"] or not only_axes)]
        base = np.array([pipeline[(r["case"], r["arm"])] for r in sel])
        ratio = np.array([r["ratio"] for r in sel])
        lines.append(f"| {name}{' (arms with axes)' if only_axes else ''} | {len(sel)} | {ratio.mean():.3f} | "
                     f"{np.mean([r['rot_deg'] for r in sel]):.2f} | {np.mean([r['trans_mm'] for r in sel]):.2f} | "
                     f"{int((ratio < 0.99 * base).sum())} | {int((ratio > 1.01 * base).sum())} |")
    write_page(args.out, lines, rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
