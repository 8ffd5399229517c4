"""``evaluate``: the paper's protocol (Tables I and II) for one or several calibrations, with reports.

For each arm and video the calibration's ``T_cam_base`` is applied to the reported kinematics with no
refitting (:mod:`surgcalib.eval.tips`). On twin recordings (``ground_truth.json``) the errors against the
true tips, the oracle floor and the transform error are added (:mod:`surgcalib.eval.oracle`).

Outputs in ``out`` (``metrics.json`` layout in ``docs/calibration-format.md``): ``metrics.json``,
``metrics.md`` (paper-style tables with the paper's numbers beside them), ``errors_<arm>.csv`` (one row
per evaluated tip and frame), ``error_vs_frame_<arm>.png``,
``error_distribution_<arm>.png``, ``frame_strip.png``. :func:`compare` evaluates several calibrations on
the same recordings and writes one sub-folder each plus ``comparison.md``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from surgcalib.data.calibration_file import Calibration, read_calibration
from surgcalib.data.recording import DEFAULT_SIZE, LagSpec, Recording, load_recording
from surgcalib.errors import DataError
from surgcalib.eval.ground_truth import Truth, load_truth
from surgcalib.eval.oracle import OracleFit, fit_oracle, transform_error
from surgcalib.eval.report import format_comparison, metrics_markdown
from surgcalib.eval.result import Evaluation
from surgcalib.eval.tips import TipErrors, summarize, tip_errors
from surgcalib.io import atomic_write_json, atomic_write_text, json_safe

CalibrationLike = str | os.PathLike | Calibration
FORMAT = "surgcalib-metrics"


def parse_videos(spec: str | int | Iterable[int]) -> list[int]:
    """``"1-4"``, ``"1,3,5-6"``, ``3`` or ``[1, 2]`` -> sorted list of video numbers."""
    if isinstance(spec, int):
        return [spec]
    if not isinstance(spec, str):
        return sorted({int(v) for v in spec})
    out: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = part.split("-", 1)
                out.update(range(int(a), int(b) + 1))
            else:
                out.add(int(part))
        except ValueError as exc:
            raise DataError(f"videos: cannot parse {spec!r} (expected e.g. '1-4' or '0,2,5-7')") from exc
    if not out:
        raise DataError(f"videos: {spec!r} names no video")
    return sorted(out)


def _as_calibration(cal: CalibrationLike) -> Calibration:
    return cal if isinstance(cal, Calibration) else read_calibration(cal)


def _name(cal: Calibration, fallback: str) -> str:
    if cal.method:
        return cal.method
    return cal.path.parent.name if cal.path is not None else fallback


@dataclass
class _Data:
    """Recordings, truth and the oracle shared by every calibration evaluated on them."""

    root: Path
    videos: list[int]
    size: tuple[int, int]
    recordings: dict[int, Recording]
    truth: dict[int, Truth]
    arms: list[str]
    oracle: dict[str, OracleFit]
    oracle_errors: dict[str, dict[int, TipErrors]]


def _load_data(root: Path, videos: list[int], size: tuple[int, int], arms: Iterable[str] | None,
               lag: LagSpec | Mapping[int, LagSpec], progress: bool) -> _Data:
    recs: dict[int, Recording] = {}
    truth: dict[int, Truth] = {}
    for v in tqdm(videos, desc="load recordings", disable=not progress):
        lag_v = lag.get(v) if isinstance(lag, Mapping) and all(isinstance(k, int) for k in lag) else lag
        rec = load_recording(root, v, size=size, undistort=False, lag=lag_v, arms=arms)
        rec.require_labels("evaluate")
        recs[v] = rec
        t = load_truth(rec)
        if t is not None:
            truth[v] = t
    first = next(iter(recs.values()))
    arm_list = list(first.arms)
    size = first.size
    oracle: dict[str, OracleFit] = {}
    oracle_errors: dict[str, dict[int, TipErrors]] = {}
    if len(truth) == len(recs):
        for arm in arm_list:
            src = np.concatenate([recs[v].cp[arm][recs[v].valid[arm], :3, 3] for v in videos])
            dst = np.concatenate([truth[v].ee[arm][recs[v].valid[arm]] for v in videos])
            oracle[arm] = fit_oracle(src, dst)
            oracle_errors[arm] = {v: tip_errors(recs[v], arm, oracle[arm].T_cam_base, truth[v].tips[arm])
                                  for v in videos}
    return _Data(root, videos, size, recs, truth, arm_list, oracle, oracle_errors)


def _arm_section(errors: dict[int, TipErrors]) -> dict[str, Any]:
    section: dict[str, Any] = {str(v): summarize([e]) for v, e in errors.items()}
    section["overall"] = summarize(list(errors.values()))
    return section


def _metrics(name: str, cal: Calibration, data: _Data, errors: dict[str, dict[int, TipErrors]]) -> dict[str, Any]:
    m: dict[str, Any] = {"format": FORMAT, "version": 1, "calibration": name,
                         "calibration_file": None if cal.path is None else str(cal.path),
                         "data": str(data.root), "videos": data.videos, "size": list(data.size),
                         "arms": data.arms}
    for arm in data.arms:
        m[arm] = _arm_section(errors[arm])
    if data.oracle:
        m["oracle"] = {}
        m["T_error"] = {}
        for arm in data.arms:
            o = data.oracle[arm]
            sec = _arm_section(data.oracle_errors[arm])
            sec.update({"T_cam_base": o.T_cam_base.tolist(), "fit_rms_mm": o.rms_mm, "n_points": o.n_points,
                        "centroid_base_m": o.centroid_base.tolist()})
            m["oracle"][arm] = sec
            m["T_error"][arm] = transform_error(cal.arms[arm].T_cam_base, o).to_dict()
    m["skipped"] = {arm: {str(v): e.skipped for v, e in errors[arm].items()} for arm in data.arms}
    notes: list[str] = []
    for arm in data.arms:
        for e in errors[arm].values():
            notes += e.notes
    if not data.oracle:
        notes.append("no ground_truth.json in every video: no oracle floor, no error vs the true tips")
    m["notes"] = notes
    m["loader"] = {str(v): rec.report.to_dict() for v, rec in data.recordings.items()}
    return m


_CSV_COLUMNS = ("video", "frame", "tip", "px", "mm2d", "mm3d", "lateral_mm", "along_ray_mm", "mm3d_true",
                "pred_u", "pred_v", "label_u", "label_v")


def _write_csv(path: Path, errors: dict[int, TipErrors]) -> None:
    """One row per evaluated tip: the per-frame numbers behind every table and plot (empty = not measured)."""
    rows = [",".join(_CSV_COLUMNS)]
    for v, e in errors.items():
        for i, n in enumerate(e.frames):
            for t in range(2):
                vals = [e.px[i, t], e.mm2d[i, t], e.mm3d[i, t], e.lateral[i, t], e.along[i, t], e.mm3d_true[i, t],
                        *e.pred_uv[i, t], *e.label_uv[i, t]]
                rows.append(",".join([str(v), str(int(n)), str(t)] +
                                     ["" if not np.isfinite(x) else f"{x:.4f}" for x in vals]))
    atomic_write_text(path, "\n".join(rows) + "\n")


def _default_arms(arms: Iterable[str] | None, cals: list[Calibration]) -> list[str]:
    """The arms asked for, else those every calibration has (the loader then checks the data has them)."""
    if arms is not None:
        return list(arms)
    common = set.intersection(*(set(c.arms) for c in cals))
    if not common:
        raise DataError(f"the calibrations share no arm ({[sorted(c.arms) for c in cals]})")
    return sorted(common)


def _evaluate_one(cal: Calibration, name: str, data: _Data, out: Path | None, plots: bool) -> Evaluation:
    missing = [a for a in data.arms if a not in cal.arms]
    if missing:
        where = cal.path if cal.path is not None else name
        raise DataError(f"{where}: no T_cam_base for arm(s) {missing} (has {sorted(cal.arms)}); "
                        f"pass arms= to evaluate only the calibrated ones")
    truth_tips = {v: t.tips for v, t in data.truth.items()}
    errors = {arm: {v: tip_errors(data.recordings[v], arm, cal.arms[arm].T_cam_base,
                                  truth_tips.get(v, {}).get(arm))
                    for v in data.videos} for arm in data.arms}
    metrics = _metrics(name, cal, data, errors)
    ev = Evaluation(name, metrics, errors, data.oracle_errors, out)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "metrics.json", json_safe(metrics), indent=2, allow_nan=False)
        for arm in data.arms:
            _write_csv(out / f"errors_{arm}.csv", errors[arm])
        figures = []
        if plots:
            from surgcalib.eval import plots as plotting  # matplotlib only when drawing

            for arm in data.arms:
                figures.append(plotting.error_vs_frame(errors[arm], arm, out / f"error_vs_frame_{arm}.png",
                                                       data.oracle_errors.get(arm)))
                figures.append(plotting.error_distribution(errors[arm], arm, out / f"error_distribution_{arm}.png"))
            figures.append(plotting.frame_strip(data.recordings, errors, out / "frame_strip.png"))
        (out / "metrics.md").write_text(metrics_markdown(metrics, [f.name for f in figures]))
    return ev


def evaluate(root: str | os.PathLike, calibration: CalibrationLike, videos: str | Iterable[int],
             out: str | os.PathLike | None, size: tuple[int, int] = DEFAULT_SIZE, arms: Iterable[str] | None = None,
             lag: LagSpec | Mapping[int, LagSpec] = None, plots: bool = True, progress: bool = True) -> Evaluation:
    """Evaluate one calibration on ``videos`` of ``root`` and write the report to ``out``.

    Args:
        root: SurgPose-format data root.
        calibration: a ``calibration.json`` path or a :class:`~surgcalib.data.calibration_file.Calibration`.
        videos: ``"1-4"`` or a list of video numbers.
        out: report folder (``None``: compute only).
        size: working size the 2D errors are measured at (the paper's 640x512).
        arms: arms to evaluate (default: every arm the calibration has).
        lag: passed to :func:`~surgcalib.data.load_recording` (or ``{video: lag}``).
        plots: write the figures.
        progress: show progress bars.
    """
    cal = _as_calibration(calibration)
    arms = _default_arms(arms, [cal])
    data = _load_data(Path(root), parse_videos(videos), size, arms, lag, progress)
    return _evaluate_one(cal, _name(cal, "calibration"), data, None if out is None else Path(out), plots)


def compare(root: str | os.PathLike, calibrations: Mapping[str, CalibrationLike] | Iterable[CalibrationLike],
            videos: str | Iterable[int], out: str | os.PathLike | None, size: tuple[int, int] = DEFAULT_SIZE,
            arms: Iterable[str] | None = None, lag: LagSpec | Mapping[int, LagSpec] = None, plots: bool = True,
            progress: bool = True) -> dict[str, Evaluation]:
    """Evaluate several calibrations on the same recordings (loaded once).

    Writes ``out/<name>/`` per calibration (as :func:`evaluate`) and ``out/comparison.md`` (the table of
    :func:`surgcalib.eval.report.format_comparison`). Names are the mapping's keys, else each file's
    ``method`` (made unique).
    """
    if isinstance(calibrations, Mapping):
        cals = {str(k): _as_calibration(v) for k, v in calibrations.items()}
    else:
        cals = {}
        for i, c in enumerate(calibrations):
            cal = _as_calibration(c)
            name = _name(cal, f"calibration{i}")
            cals[name if name not in cals else f"{name}-{i}"] = cal
    if not cals:
        raise DataError("compare: no calibration given")
    arms = _default_arms(arms, list(cals.values()))
    data = _load_data(Path(root), parse_videos(videos), size, arms, lag, progress)
    base = None if out is None else Path(out)
    results = {name: _evaluate_one(cal, name, data, None if base is None else base / name, plots)
               for name, cal in cals.items()}
    if base is not None:
        (base / "comparison.md").write_text(format_comparison(results) + "\n")
    return results
