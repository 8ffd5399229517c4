"""Markdown reports: ``metrics.md`` laid out like the paper's Tables I and II, and the comparison table.

Millimetres and pixels only here (``docs/conventions.md``: units at the edges). The paper's "L" is the
left-hand instrument (PSM3) and "R" the right-hand one (PSM1).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from surgcalib.eval.paper import OVERALL, PAPER_SIDE, TABLE_2D, TABLE_3D
from surgcalib.eval.result import Evaluation

_ORDER = ("PSM3", "PSM1")  # the paper lists L (PSM3) before R (PSM1)


def _f(x: float | None, digits: int = 2) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def _arm_label(arm: str) -> str:
    side = PAPER_SIDE.get(arm)
    return f"{arm} ({side[0].upper()})" if side else arm


def _arms(metrics: Mapping[str, Any]) -> list[str]:
    arms = list(metrics["arms"])
    return sorted(arms, key=lambda a: _ORDER.index(a) if a in _ORDER else len(_ORDER))


def _pairs(sec: Mapping[str, Any], cols: list[str], a: str, b: str) -> str:
    return " | ".join(f"{_f(sec[v][a])} / {_f(sec[v][b])}" for v in cols)


def _table_2d(metrics: Mapping[str, Any]) -> list[str]:
    videos = [str(v) for v in metrics["videos"]]
    head = "| | " + " | ".join(f"Video {v}" for v in videos) + " | Overall |"
    lines = ["### Table I: tool-tip 2D reprojection error (px / mm)", "", head,
             "|---" * (len(videos) + 2) + "|"]
    for arm in _arms(metrics):
        sec = metrics[arm]
        lab = _arm_label(arm)
        cols = videos + ["overall"]
        lines.append(f"| Avg. Err. {lab} | " + _pairs(sec, cols, "tip_2d_px_mean", "tip_2d_mm_mean") + " |")
        lines.append(f"| Mdn. Err. {lab} | " + _pairs(sec, cols, "tip_2d_px_median", "tip_2d_mm_median") + " |")
        if sec["overall"].get("tip_2d_true_px_mean") is not None:
            lines.append(f"| vs true tips avg. (px) {lab} | " + " | ".join(
                _f(sec[v]["tip_2d_true_px_mean"]) for v in cols) + " |")
        if "oracle" in metrics:
            lines.append(f"| Oracle floor avg. {lab} | "
                         + _pairs(metrics["oracle"][arm], cols, "tip_2d_px_mean", "tip_2d_mm_mean") + " |")
        if arm in TABLE_2D:
            paper = [f"{TABLE_2D[arm][int(v)][0]:.2f} / {TABLE_2D[arm][int(v)][1]:.2f}" if int(v) in TABLE_2D[arm]
                     else "–" for v in videos]
            overall = f"{OVERALL[arm][0]:.2f} / {OVERALL[arm][1]:.2f}"
            lines.append(f"| *Paper avg. {lab}* | " + " | ".join(paper) + f" | *{overall}* |")
    return lines


def _table_3d(metrics: Mapping[str, Any]) -> list[str]:
    videos = [str(v) for v in metrics["videos"]]
    cols = videos + ["overall"]
    lines = ["### Table II: tool-tip 3D error vs stereo-triangulated labels (mm)", "",
             "| | " + " | ".join(f"Video {v}" for v in videos) + " | Overall |", "|---" * (len(videos) + 2) + "|"]
    for arm in _arms(metrics):
        sec = metrics[arm]
        lab = _arm_label(arm)
        rows = [("Avg. Err.", "tip_3d_mm_mean"), ("Mdn. Err.", "tip_3d_mm_median"),
                ("lateral avg.", "tip_3d_lateral_mm_mean"), ("along-ray avg.", "tip_3d_along_ray_mm_mean")]
        for title, key in rows:
            lines.append(f"| {title} {lab} | " + " | ".join(_f(sec[v][key]) for v in cols) + " |")
        if sec["overall"].get("tip_3d_true_mm_mean") is not None:
            lines.append(f"| vs true tips avg. {lab} | " + " | ".join(_f(sec[v]["tip_3d_true_mm_mean"]) for v in cols) + " |")
        if "oracle" in metrics:
            o = metrics["oracle"][arm]
            lines.append(f"| Oracle floor avg. {lab} | " + " | ".join(_f(o[v]["tip_3d_mm_mean"]) for v in cols) + " |")
            lines.append(f"| Oracle vs true tips {lab} | " + " | ".join(_f(o[v]["tip_3d_true_mm_mean"]) for v in cols) + " |")
        if arm in TABLE_3D:
            paper = [f"{TABLE_3D[arm][int(v)][0]:.2f}" if int(v) in TABLE_3D[arm] else "–" for v in videos]
            lines.append(f"| *Paper avg. {lab}* | " + " | ".join(paper) + f" | *{OVERALL[arm][2]:.2f}* |")
    return lines


def metrics_markdown(metrics: Mapping[str, Any], figures: list[str] | None = None) -> str:
    """The ``metrics.md`` text for one ``metrics.json`` object."""
    lines = [f"# Evaluation of `{metrics['calibration']}`", "",
             f"- data: `{metrics['data']}`, videos {', '.join(str(v) for v in metrics['videos'])}, "
             f"images at {metrics['size'][0]}x{metrics['size'][1]} (raw frames resized, distortion kept)",
             f"- calibration file: `{metrics.get('calibration_file')}`",
             "- protocol: T_cam_base applied to the reported measured_cp with no refitting; jaw tips "
             "(10.2 mm) by forward kinematics; tips matched order-free; mm = px · Z / f_x with Z the "
             "triangulated tip depth. Paper numbers (SurgPose, calibrated on video 0) are for reference: "
             "they are not the same recordings unless the data is SurgPose.", ""]
    lines += _table_2d(metrics) + [""] + _table_3d(metrics)
    lines += ["", "The triangulated labels' depth is noisy (stereo baseline ~6 mm: a pixel of disparity error is "
              "mm in depth), so the 3D error is split into its part along the camera ray through the labelled tip "
              "(mostly label noise) and the lateral part (mostly calibration error).", ""]
    if "T_error" in metrics:
        lines += ["### Calibration error vs the oracle transform (best rigid fit on the true end-effector positions)",
                  "", "| arm | rotation (deg) | translation at workspace centroid (mm) | oracle fit RMS (mm) |",
                  "|---|---|---|---|"]
        for arm in _arms(metrics):
            te = metrics["T_error"][arm]
            lines.append(f"| {_arm_label(arm)} | {te['rotation_deg']:.3f} | {te['translation_mm_at_centroid']:.2f} | "
                         f"{metrics['oracle'][arm]['fit_rms_mm']:.2f} |")
        lines.append("")
    lines += ["### Frames", "", "| arm | video | evaluated | with 3D labels | skipped (reason: count) |",
              "|---|---|---|---|---|"]
    for arm in _arms(metrics):
        for v in [str(x) for x in metrics["videos"]]:
            s = metrics[arm][v]
            why = ", ".join(f"{k}: {c}" for k, c in metrics["skipped"][arm][v].items() if c) or "none"
            lines.append(f"| {arm} | {v} | {s['n_frames']} | {s['n_frames_3d']} | {why} |")
    lines.append("")
    if metrics.get("loader"):
        lines += ["### Data (what the loader decided)", "", "| video | frames | stereo R | lag (frames) | dropped |",
                  "|---|---|---|---|---|"]
        for v, rep in metrics["loader"].items():
            st = rep["stereo"]
            stereo = (f"{st['choice']} ({_f(st['epipolar_px_R'])} vs {_f(st['epipolar_px_RT'])} px)"
                      if st["n_pairs"] else "as written (no labelled pairs)")
            lags = ", ".join(f"{a} {r['lag']:+d}" for a, r in rep["arms"].items())
            lines.append(f"| {v} | {rep['n_frames']} | {stereo} | {lags} ({rep['lag_source']}) | "
                         f"{'; '.join(rep['dropped']) or 'nothing'} |")
        lines.append("")
    if metrics.get("notes"):
        lines += ["### Notes", ""] + [f"- {n}" for n in dict.fromkeys(metrics["notes"])] + [""]
    if figures:
        lines += ["### Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    return "\n".join(lines)


def format_comparison(results: Mapping[str, Evaluation]) -> str:
    """One table comparing several calibrations on the same recordings (overall per arm).

    Columns: 2D mean px / mm, 3D mean / median mm, 3D vs truth (twin), rotation and translation error vs
    the oracle (twin); an oracle-floor row and the paper's numbers per arm.
    """
    first = next(iter(results.values())).metrics
    twin = "oracle" in first
    head = ["calibration", "arm", "2D px (mean)", "2D mm (mean)", "3D mm (mean)", "3D mm (median)"]
    if twin:
        head += ["3D vs truth mm", "R err (deg)", "t err (mm)"]
    lines = [f"Videos {', '.join(str(v) for v in first['videos'])} of `{first['data']}` at "
             f"{first['size'][0]}x{first['size'][1]}", "",
             "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for arm in _arms(first):
        for name, ev in results.items():
            o = ev.metrics[arm]["overall"]
            row = [name, _arm_label(arm), _f(o["tip_2d_px_mean"]), _f(o["tip_2d_mm_mean"]), _f(o["tip_3d_mm_mean"]),
                   _f(o["tip_3d_mm_median"])]
            if twin:
                te = ev.metrics["T_error"][arm]
                row += [_f(o["tip_3d_true_mm_mean"]), _f(te["rotation_deg"], 3), _f(te["translation_mm_at_centroid"])]
            lines.append("| " + " | ".join(row) + " |")
        if twin:
            o = first["oracle"][arm]["overall"]
            lines.append("| " + " | ".join(["oracle floor", _arm_label(arm), _f(o["tip_2d_px_mean"]),
                                            _f(o["tip_2d_mm_mean"]), _f(o["tip_3d_mm_mean"]), _f(o["tip_3d_mm_median"]),
                                            _f(o["tip_3d_true_mm_mean"]), "0", "0"]) + " |")
        if arm in OVERALL:
            p = OVERALL[arm]
            row = ["*paper (SurgPose)*", _arm_label(arm), f"{p[0]:.2f}", f"{p[1]:.2f}", f"{p[2]:.2f}", "–"]
            lines.append("| " + " | ".join(row + (["–", "–", "–"] if twin else [])) + " |")
    return "\n".join(lines)
