"""Pieces the twin calibration benchmarks share (``calib.py``, ``robustness.py``, the diagnostics beside
them): the working tree's commit, CPU time, writing a twin only when it is not on disk yet, the figures of
an evaluation, a twin's true shaft frames, the frames whose depth the stereo labels measure, a page's
command and machine lines, and the results page written atomically."""

from __future__ import annotations

import resource
import shlex
import subprocess
import time
from pathlib import Path

import numpy as np
import torch

from surgcalib.arms import ARM_ID_OFFSETS
from surgcalib.calib.stereo_init import N_EXACT, RightLabels
from surgcalib.data.synth import write_twin
from surgcalib.io import atomic_write_json, atomic_write_text
from surgcalib.kinematics import PSM

from machine import machine  # beside this script

#: The tip-error figures read from an evaluation (``metrics[arm]["overall"]``).
KEYS = ("tip_2d_px_mean", "tip_2d_px_median", "tip_2d_mm_mean", "tip_3d_mm_mean", "tip_3d_mm_median",
        "tip_3d_true_mm_mean")


def cpu_s() -> float:
    """CPU seconds (user + system) this process has used."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def commit() -> str:
    """``git describe``-like tag of the working tree the benchmark runs from (``+dirty`` with local edits)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()
        code = ["--", "src", "benchmarks", ":(exclude)benchmarks/results"]  # results pages are outputs, not code
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", *code], capture_output=True,
                               text=True, cwd=Path(__file__).resolve().parent.parent).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def ensure_twin(root: Path, videos: list[int], **kwargs) -> float:
    """Write twin ``videos`` into ``root`` (``write_twin(root, videos, **kwargs)``) unless the last one's
    ``ground_truth.json`` is there already (it is written last); returns the seconds spent writing."""
    if (root / f"{videos[-1]:06d}" / "ground_truth.json").is_file():
        return 0.0
    t0 = time.perf_counter()
    write_twin(root, videos=videos, **kwargs)
    return time.perf_counter() - t0


def method_metrics(metrics: dict) -> dict:
    """``{arm: {KEYS..., rot_deg, trans_mm}}`` of one calibration's evaluation metrics."""
    return {arm: {**{k: metrics[arm]["overall"][k] for k in KEYS},
                  "rot_deg": metrics["T_error"][arm]["rotation_deg"],
                  "trans_mm": metrics["T_error"][arm]["translation_mm_at_centroid"]}
            for arm in metrics["T_error"]}


def oracle_metrics(metrics: dict) -> dict:
    """``{arm: {KEYS...}}`` of the rigid oracle (the floor) in an evaluation's metrics."""
    return {arm: {k: metrics["oracle"][arm]["overall"][k] for k in KEYS} for arm in metrics["T_error"]}


def true_shaft_frames(truth: dict, psm: PSM, n: int | None = None) -> np.ndarray:
    """``[N, 4, 4]`` the true ``T_cam_shaft`` of the first ``n`` image frames (all: None) of one arm's entry
    of a twin's ``ground_truth.json`` (its true joints and ``T_cam_rcm``)."""
    q = torch.as_tensor(np.asarray(truth["frames"]["joints"], np.float64)[:n])
    return (torch.as_tensor(np.asarray(truth["T_cam_rcm"], np.float64)) @ psm.shaft_frame(q[:, :4])).numpy()


def depth_measured(rec, arm: str, frames: np.ndarray) -> np.ndarray:
    """``[len(frames)]`` bool: the arm's jaw pivot or tips' midpoint is labelled in both views of the
    recording ``rec`` at ``frames``, so the triangulation measures the frame's depth."""
    off = ARM_ID_OFFSETS[arm]
    tri = RightLabels(rec.kp_right[frames, off:off + 7], rec.camera).triangulated(rec.kp_left[frames, off:off + 7])
    return np.isfinite(tri[:, :N_EXACT]).all(-1).any(1)


def run_lines(script: str, argv: list[str], wall_s: float) -> list[str]:
    """A page's command and machine lines: how to rerun it, and where, when and on which commit it ran."""
    return [f"- Command: `python benchmarks/{script} {shlex.join(argv)}`",
            (f"- Machine: {machine()}; {time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC; commit {commit()}; "
             f"wall time {wall_s / 60:.1f} min")]


def write_page(out: Path, lines: list[str], data) -> None:
    """Write the markdown page ``out`` and ``data`` as the JSON beside it, each atomically."""
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, "\n".join(lines) + "\n")
    atomic_write_json(out.with_suffix(".json"), data, indent=1, default=float, end="")
