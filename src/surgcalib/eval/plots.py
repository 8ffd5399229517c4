"""Figures of an evaluation: error vs frame, error distributions, and a strip of frames with the tips.

matplotlib with the Agg backend (no screen needed). Pixels and millimetres only (report edge).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from surgcalib.data.recording import Recording  # noqa: E402
from surgcalib.eval.tips import TipErrors  # noqa: E402

_LABEL_RGB = (60, 230, 60)  # labelled tips: green circles
_PRED_RGB = (255, 60, 200)  # reprojected tips: magenta crosses


def _tip_mean(x: np.ndarray) -> np.ndarray:
    """``[F, 2]`` -> ``[F]`` mean over the two tips, NaN where neither is measured (no warning)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=1) if len(x) else np.zeros(0)


def error_vs_frame(errors: dict[int, TipErrors], arm: str, path: Path,
                   oracle: dict[int, TipErrors] | None = None) -> Path:
    """One panel per video: mean 2D error of the two tips (px) and 3D error (mm) against the frame."""
    videos = list(errors)
    fig, axes = plt.subplots(len(videos), 1, figsize=(9, 2.4 * len(videos)), squeeze=False, sharex=False)
    for ax, v in zip(axes[:, 0], videos):
        e = errors[v]
        ax.plot(e.frames, _tip_mean(e.px), lw=0.8, marker=".", ms=3, color="C0", label="2D (px)")
        if oracle is not None and v in oracle:
            o = oracle[v]
            ax.plot(o.frames, _tip_mean(o.px), lw=0.6, color="0.6", label="oracle floor 2D (px)")
        ax.set_ylabel("px")
        ax.set_title(f"{arm}, video {v}", fontsize=9)
        ax2 = ax.twinx()
        ax2.plot(e.frames, _tip_mean(e.mm3d), lw=0.8, marker=".", ms=3, color="C3", label="3D vs triangulated (mm)")
        ax2.set_ylabel("mm", color="C3")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("frame")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def error_distribution(errors: dict[int, TipErrors], arm: str, path: Path) -> Path:
    """Box plots per video of the per-tip 2D (px) and 3D (mm) errors."""
    videos = list(errors)
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.5))
    px = [e.px[np.isfinite(e.px)] for e in errors.values()]
    mm = [e.mm3d[np.isfinite(e.mm3d)] for e in errors.values()]
    for ax, data, unit in ((a, px, "2D error (px)"), (b, mm, "3D error vs triangulated labels (mm)")):
        keep = [i for i, d in enumerate(data) if d.size]
        if keep:
            ax.boxplot([data[i] for i in keep], showfliers=True, flierprops={"markersize": 2})
            ax.set_xticks(range(1, len(keep) + 1), [f"video {videos[i]}" for i in keep])
        ax.set_ylabel(unit)
        ax.set_title(arm, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def frame_strip(recordings: dict[int, Recording], errors: dict[str, dict[int, TipErrors]], path: Path,
                per_video: int = 4, tile_width: int = 320) -> Path:
    """Rows = videos, columns = evenly spaced evaluated frames; labelled tips (green circles) and the
    calibration's reprojected tips (magenta crosses) of every arm, joined by a line per matched pair."""
    rows = []
    for v, rec in recordings.items():
        candidates = sorted(set().union(*[set(errors[a][v].frames.tolist()) for a in errors if v in errors[a]]))
        if not candidates:
            continue
        picks = [candidates[int(i)] for i in np.linspace(0, len(candidates) - 1, min(per_video, len(candidates)))]
        tiles = []
        for n in picks:
            img = np.ascontiguousarray(rec.frame(n)).copy()
            scale = max(1, round(img.shape[1] / 640))
            for arm, by_video in errors.items():
                e = by_video.get(v)
                if e is None:
                    continue
                hit = np.flatnonzero(e.frames == n)
                if not hit.size:
                    continue
                i = hit[0]
                for lab, pred in zip(e.label_uv[i], e.pred_uv[i]):
                    p0 = tuple(int(round(c)) for c in lab)
                    p1 = tuple(int(round(c)) for c in pred)
                    cv2.line(img, p0, p1, (255, 255, 255), 1, cv2.LINE_AA)
                    cv2.circle(img, p0, 5 * scale, _LABEL_RGB, 2, cv2.LINE_AA)
                    cv2.drawMarker(img, p1, _PRED_RGB, cv2.MARKER_CROSS, 10 * scale, 2, cv2.LINE_AA)
            cv2.putText(img, f"video {v} frame {n}", (8, 22 * scale), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale,
                        (255, 255, 255), 2, cv2.LINE_AA)
            h = int(round(img.shape[0] * tile_width / img.shape[1]))
            tiles.append(cv2.resize(img, (tile_width, h), interpolation=cv2.INTER_AREA))
        while len(tiles) < per_video:
            tiles.append(np.zeros_like(tiles[0]))
        rows.append(np.concatenate(tiles, axis=1))
    if not rows:
        rows = [np.zeros((64, tile_width, 3), np.uint8)]
    strip = np.concatenate(rows, axis=0)
    legend = np.zeros((28, strip.shape[1], 3), np.uint8)
    cv2.circle(legend, (14, 14), 6, _LABEL_RGB, 2, cv2.LINE_AA)
    cv2.putText(legend, "labelled tip", (26, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.drawMarker(legend, (160, 14), _PRED_RGB, cv2.MARKER_CROSS, 12, 2, cv2.LINE_AA)
    cv2.putText(legend, "reprojected tip (T_cam_base + kinematics)", (172, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (255, 255, 255), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate([strip, legend], axis=0), cv2.COLOR_RGB2BGR))
    return path
