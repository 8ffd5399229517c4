"""What a person checks a calibration by: ``DIR/diagnostics/`` tables, JSON and the paper's pictures.

- ``frames_<arm>.csv``: per tried frame, PnP outcome, final loss terms, mask IoU, phase-2 iterations,
  distance of the shaft line to the RCM, hand-eye residual and inlier flag.
- ``summary.json``: per arm the RCM point per stage with its residuals, the hand-eye fit (rms,
  threshold, residuals), PnP failure counts, phase histories, timings per stage, render counts; the
  config used; which keypoints and masks were used.
- ``config.json``: the :class:`CalibConfig` of the run.
- Pictures: ``trajectory_<arm>.png`` (end-effector trajectories: reported in its own frame, refined in
  the camera, reported mapped by T_cam_base), ``rcm_<arm>.png`` (shaft centrelines around the RCM after
  phase 1 and after phase 2), ``overlay_<arm>.png`` (a strip of frames with the refined silhouette).
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from surgcalib.io import atomic_path, atomic_write_json, json_safe


def frame_table(r) -> list[dict[str, Any]]:
    """Rows of ``frames_<arm>.csv`` for one :class:`ArmResult`."""
    used_pos = np.full(len(r.frames), -1)
    used_pos[np.flatnonzero(r.used)] = np.arange(int(r.used.sum()))
    rows = []
    for i, n in enumerate(r.frames):
        row: dict[str, Any] = {"frame": int(n), "pnp_ok": bool(r.init.ok[i]),
                               "pnp_rms_px": r.init.rms_px[i], "pnp_tips_swapped": bool(r.init.swapped[i]),
                               "n_keypoints": int(r.init.n_points[i])}
        j = used_pos[i]
        for k in ("silh", "px", "kpt", "joint", "rcm", "total", "iou"):
            if k in r.terms:
                row[f"loss_{k}" if k != "iou" else "mask_iou"] = r.terms[k][j] if j >= 0 else np.nan
        if r.iterations is not None:
            row["phase2_iterations"] = int(r.iterations[j]) if j >= 0 else 0
        if "phase2_frozen" in r.rcm:
            row["rcm_line_distance_mm"] = r.rcm["phase2_frozen"].residuals[j] * 1e3 if j >= 0 else np.nan
        row["kabsch_residual_mm"] = r.fit.residuals[i] * 1e3
        row["kabsch_inlier"] = bool(r.fit.inliers[i])
        rows.append(row)
    return rows


def summary(result) -> dict[str, Any]:
    """The content of ``summary.json``."""
    arms = {}
    for name, r in result.arms.items():
        arms[name] = {
            "T_cam_base": r.T_cam_base, "n_frames_tried": len(r.frames), "n_frames_used": int(r.used.sum()),
            "pnp_failures": r.init.failures,
            "init": r.init_summary,
            "rcm": {stage: {"point_cam_m": e.point, "median_residual_mm": float(np.median(e.residuals) * 1e3),
                            "inliers": int(e.inliers.sum()), "residuals_mm": e.residuals * 1e3}
                    for stage, e in r.rcm.items()},
            "kabsch": {"rms_mm": r.fit.rms * 1e3, "threshold_mm": r.fit.threshold * 1e3,
                       "inlier_spread_mm": r.fit.spread * 1e3, "well_posed": r.fit.well_posed,
                       "inliers": int(r.fit.inliers.sum()), "iterations": r.fit.iterations,
                       "rule": "out: residual > median + k*1.4826*MAD (iterated), or mask IoU < median - "
                               "iou_mad_k*1.4826*MAD of the arm's IoUs, or the initialisation failed; "
                               "weights = mask IoU"},
            "selection": r.selection,
            "history": r.history, "timings_s": r.timings, "renders": r.renders,
        }
    return {"method": result.config.method, "init": result.config.init_method,
            "keypoints": result.keypoint_source,
            "masks": result.mask_source, "config": result.config.to_dict(), "timings_s": result.timings,
            "camera": result.camera, "arms": arms}


def write_diagnostics(result, out: str | Path, recording=None, plots: bool = True) -> Path:
    """Write ``out/diagnostics/`` for a :class:`CalibrationResult`; returns the folder."""
    d = Path(out) / "diagnostics"
    d.mkdir(parents=True, exist_ok=True)
    atomic_write_json(d / "config.json", result.config.to_dict(), indent=2)
    atomic_write_json(d / "summary.json", json_safe(summary(result)), indent=2)
    for name, r in result.arms.items():
        rows = frame_table(r)
        if rows:
            with atomic_path(d / f"frames_{name}.csv") as tmp, open(tmp, "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=list(rows[0]))
                w.writeheader()
                for row in rows:
                    w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        if plots:
            plot_trajectories(r, d / f"trajectory_{name}.png")
            if "phase1" in r.shaft:
                plot_rcm(r, d / f"rcm_{name}.png")
            if r.overlays and recording is not None:
                plot_overlays(r, recording, d / f"overlay_{name}.png")
    return d


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectories(r, path: Path) -> None:
    """End-effector trajectories (mm): reported (own frame), refined and reported mapped (camera)."""
    plt = _plt()
    T = r.T_cam_base
    base = r.p_base
    mapped = base @ T[:3, :3].T + T[:3, 3]
    fig = plt.figure(figsize=(11, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot(*(base * 1e3).T, ".-", ms=2, lw=0.5, color="0.4")
    ax.set_title(f"{r.arm}: reported (arm's reported frame)")
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    ok = np.isfinite(r.p_cam).all(1)
    ax2.plot(*(r.p_cam[ok] * 1e3).T, ".", ms=3, color="tab:orange", label="refined (image)")
    out = ok & ~r.fit.inliers
    if out.any():
        ax2.plot(*(r.p_cam[out] * 1e3).T, "x", ms=5, color="tab:red", label="excluded")
    ax2.plot(*(mapped * 1e3).T, "-", lw=0.8, color="tab:blue", label="reported · T_cam_base")
    ax2.set_title(f"camera frame, Kabsch rms {r.fit.rms * 1e3:.2f} mm")
    ax2.legend(fontsize=7)
    for a in (ax, ax2):
        a.set_xlabel("x mm"), a.set_ylabel("y mm"), a.set_zlabel("z mm")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_rcm(r, path: Path) -> None:
    """Shaft centrelines near the RCM after phase 1 and phase 2 (the paper's RCM figure)."""
    plt = _plt()
    fig = plt.figure(figsize=(11, 5))
    for k, stage in enumerate(("phase1", "phase2")):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        est = r.rcm[stage]
        p = est.point
        T = r.shaft[stage]
        o, dvec = T[:, :3, 3], T[:, :3, 2]
        s = ((p - o) * dvec).sum(1)  # position of the closest point along each line
        for i in range(len(T)):
            seg = o[i] + np.outer(np.linspace(s[i] - 0.03, s[i] + 0.03, 2), dvec[i])
            ax.plot(*((seg - p) * 1e3).T, lw=0.6, color="tab:green" if est.inliers[i] else "tab:red")
        ax.scatter([0], [0], [0], color="tab:blue", s=30)
        ax.set_xlim(-15, 15), ax.set_ylim(-15, 15), ax.set_zlim(-15, 15)
        ax.set_title(f"after {stage.replace('phase', 'phase ')}: median line-RCM "
                     f"{np.median(est.residuals) * 1e3:.2f} mm")
        ax.set_xlabel("x mm"), ax.set_ylabel("y mm"), ax.set_zlabel("z mm")
    fig.suptitle(f"{r.arm}: shaft centrelines around the RCM (blue; red = outlier lines)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_overlays(r, recording, path: Path) -> None:
    """A strip of frames with the refined silhouette (green contour + tint) over the image."""
    tiles = []
    for n, alpha in sorted(r.overlays.items()):
        img = np.asarray(recording.frame(int(n))).copy()
        a = cv2.resize(alpha.astype(np.float32), (img.shape[1], img.shape[0]), interpolation=cv2.INTER_LINEAR)
        tint = img.astype(np.float32)
        tint[..., 1] = tint[..., 1] * (1 - 0.5 * a) + 255 * 0.5 * a
        out = tint.clip(0, 255).astype(np.uint8)
        contours, _ = cv2.findContours((a > 0.5).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, (0, 255, 0), 1)
        cv2.putText(out, f"frame {n}", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 0), 2)
        tiles.append(cv2.resize(out, (out.shape[1] // 2, out.shape[0] // 2), interpolation=cv2.INTER_AREA))
    strip = np.concatenate(tiles, axis=1)
    cv2.imwrite(str(path), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
