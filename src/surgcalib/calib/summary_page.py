"""``DIR/diagnostics/index.md``: the one page a person reads first after ``calibrate``.

Per arm, from what ``calibration.json`` records and the run's :class:`~surgcalib.calib.result.ArmResult`:

- the verdict: ``T_cam_base`` (translation), the estimate returned and why (the held-out comparison of
  :mod:`surgcalib.calib.select`, with each candidate's held-out keypoint error), and a warning when the
  fit is poorly conditioned;
- the other decisions that change the result (initialisation fallback, jaw length, insertion
  correction, views), each in the words ``calibrate`` prints;
- the frames: tried, used (initialisation succeeded; failures by reason), hand-eye inliers, and why the
  others were left out (residual above the cut-off, or mask IoU below the arm's own);
- the uncertainty of ``T_cam_base`` when the calibration has one (``uncertainty``), and the band
  ``surgcalib check`` compares new recordings with (``reprojection``);
- the pictures ``diagnostics`` drew: the overlay strip, the trajectories, the RCM lines.

Markdown with relative image links (renders on GitHub, in editors, or with any markdown viewer).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from surgcalib.io import atomic_write_text

PICTURES = (("overlay", "refined silhouette over the image (a strip of frames)"),
            ("trajectory", "end-effector trajectories: reported, refined, reported mapped by T_cam_base"),
            ("rcm", "shaft centrelines around the RCM after phase 1 and phase 2"))


def decisions(extra: dict[str, Any]) -> list[tuple[str, str]]:
    """The decisions a calibration made that change its result, in words, from an arm's
    ``calibration.json`` entry (or an ``ArmResult``'s ``init_summary`` plus ``selection``)."""
    out = []
    if "init_fallback" in extra:
        out.append(("initialisation", extra["init_fallback"]))
    for key, what in (("jaw_length", "jaw length"), ("init_depth_scale", "initial depth"),
                      ("shaft_from_mask", "shaft direction"),
                      ("init_insertion", "insertion correction"), ("views", "views")):
        if isinstance(extra.get(key), dict) and "reason" in extra[key]:
            out.append((what, str(extra[key]["reason"]).removeprefix(f"{what}: ")))
    sel = extra.get("selection")
    if sel:
        out.append((f"returned the {sel['returned']} estimate", sel["reason"]))
    return out


def _selection_table(sel: dict[str, Any]) -> list[str]:
    scores = sel.get("scores") or {}
    if not scores:
        return []
    lines = ["| candidate | held-out mean px | median px | frames |", "|---|---|---|---|"]
    for name, s in scores.items():
        mark = " (returned)" if name == sel.get("returned") else ""
        lines.append(f"| {name}{mark} | {_num(s.get('mean_px'))} | {_num(s.get('median_px'))} | {s.get('frames', '')} |")
    return [*lines, ""]


def _num(v: Any, fmt: str = ".2f") -> str:
    return format(v, fmt) if isinstance(v, (int, float)) else "–"


def frames_lines(r) -> list[str]:
    """Frames tried, used, kept by the hand-eye fit, and why the others were left out."""
    n, used, inl = len(r.frames), int(r.used.sum()), int(r.fit.inliers.sum())
    out = [f"- frames: {n} tried, {used} used (initialisation succeeded), {inl} kept by the hand-eye fit"]
    if r.init.failures:
        out.append("  - not used, initialisation failed: " + ", ".join(f"{k}: {v}" for k, v in r.init.failures.items()))
    dropped = r.used & ~r.fit.inliers
    if dropped.any():
        res = np.asarray(r.fit.residuals)
        high = dropped & np.isfinite(res) & (res > r.fit.threshold)
        out.append(f"  - left out of the fit: {int(high.sum())} with a residual above the cut-off "
                   f"({r.fit.threshold * 1e3:.2f} mm = median + k·1.4826·MAD), {int((dropped & ~high).sum())} "
                   "with a mask IoU below the arm's own cut-off (median - k·1.4826·MAD)")
    return out


def uncertainty_lines(u: dict[str, Any] | None) -> list[str]:
    """The uncertainty of ``T_cam_base`` (the ``uncertainty`` entry), or a line saying there is none."""
    if not isinstance(u, dict):
        return ["- uncertainty: none recorded for this calibration"]
    rot, tr, tip = u.get("rotation_deg", {}), u.get("translation_mm", {}), u.get("tip_error_mm", {})
    return [(f"- uncertainty ({u.get('method', 'bootstrap')}): rotation {_num(rot.get('1sigma'))}° (1-sigma), "
            f"{_num(rot.get('95'))}° (95 %); translation at the workspace centroid {_num(tr.get('1sigma'))} mm "
            f"(1-sigma), {_num(tr.get('95'))} mm (95 %); predicted tip error {_num(tip.get('rms'))} mm RMS, "
            f"{_num(tip.get('95'))} mm (95 %)")]


def band_lines(b: dict[str, Any] | None) -> list[str]:
    """The reprojection band ``surgcalib check`` compares with."""
    if not isinstance(b, dict) or b.get("p95_px") is None:
        return []
    w, h = b["size"]
    return [(f"- kinematics under T_cam_base on its own {b['n_frames']} frames: tip reprojection "
            f"{_num(b['p50_px'], '.1f')} px median, {_num(b['p95_px'], '.1f')} px for 95 % of the frames ({w}x{h}): "
            "the band `surgcalib check` compares a new recording with")]


def conditioning_warning(fit, uncertainty: dict[str, Any] | None) -> str | None:
    """What a poorly conditioned hand-eye fit means for the user (None when it is well posed): the motion
    was too small, and where the fit took its rotation from the frames' axes, that those axes' shared error
    (a roll the images show consistently wrong) is beyond what the recording can check, so the uncertainty
    holds only the size it assumes for it (``uncertainty.shared.axis_deg``)."""
    if fit.well_posed:
        return None
    text = (f"poorly conditioned fit ({int(fit.inliers.sum())} inliers; spread of the kept positions "
            f"{', '.join(f'{v * 1e3:.1f}' for v in fit.spread)} mm; needs 5 mm along every axis): use more frames "
            "or a video with more motion")
    if fit.axis_weights:
        shared = (uncertainty or {}).get("shared") or {}
        assumed = (f": the uncertainty assumes {_num(shared.get('axis_deg'), 'g')}° of it"
                   if isinstance(shared.get("axis_deg"), (int, float)) else "")
        text += ("; the rotation then rests on each frame's shaft axes as the images show them, and an error of "
                 "them that every frame shares (the instrument's roll read wrong alike in every frame) is "
                 f"beyond what this recording can check{assumed}")
    return text


def glance_row(name: str, r, extra: dict[str, Any], method: str) -> str:
    """One row of the page's first table: the arm's result at a glance."""
    sel = extra.get("selection") or {}
    u = extra.get("uncertainty") if isinstance(extra.get("uncertainty"), dict) else {}
    b = extra.get("reprojection") if isinstance(extra.get("reprojection"), dict) else {}
    unc = (f"{_num(u.get('rotation_deg', {}).get('95'))}° / {_num(u.get('translation_mm', {}).get('95'))} mm"
           if u else "–")
    state = "poorly conditioned: use more frames or more motion" if not r.fit.well_posed else "well posed"
    return (f"| {name} | {sel.get('returned', method)} | "
            f"{int(r.fit.inliers.sum())} / {len(r.frames)} | {r.fit.rms * 1e3:.2f} | "
            f"{_num(b.get('p50_px'), '.1f')} / {_num(b.get('p95_px'), '.1f')} | {unc} | {state} |")


def arm_section(name: str, r, extra: dict[str, Any], folder: Path) -> list[str]:
    """The page's section of one arm."""
    t = r.T_cam_base[:3, 3] * 1e3
    lines = [f"## {name}", "",
             (f"- T_cam_base: t = [{t[0]:.1f}, {t[1]:.1f}, {t[2]:.1f}] mm (the arm's reported frame -> left camera; "
             f"the 4x4 in `calibration.json`); hand-eye rms {r.fit.rms * 1e3:.2f} mm")]
    warning = conditioning_warning(r.fit, extra.get("uncertainty"))
    if warning:
        lines.append(f"- **WARNING: {warning}**")
    lines += [f"- {what}: {why}" for what, why in decisions(extra)]
    lines += ["", *_selection_table(extra.get("selection") or {})]
    lines += frames_lines(r) + uncertainty_lines(extra.get("uncertainty")) + band_lines(extra.get("reprojection"))
    lines.append("")
    for stem, caption in PICTURES:
        if (folder / f"{stem}_{name}.png").is_file():
            lines += [f"{caption}:", "", f"![{stem} {name}]({stem}_{name}.png)", ""]
    return lines


def write_summary_page(result, calibration, folder: str | Path, data: dict[str, Any] | None = None) -> Path:
    """Write ``folder/index.md`` for a :class:`CalibrationResult` and the ``Calibration`` written from it."""
    folder = Path(folder)
    d = data or {}
    lines = [f"# Calibration: {result.config.method}" + (f", video {d['video']} of {d['root']}" if d else ""), "",
             f"- keypoints: {result.keypoint_source}; masks: {result.mask_source}; frames: {d.get('frames', 'all')}"
             + (f"; lag {d['lag']}" if "lag" in d else ""),
             (f"- wall time {sum(result.timings.values()):.0f} s; details: `summary.json`, `frames_<arm>.csv`, "
             "`config.json` beside this page; the result: `../calibration.json`")]
    lines += [f"- **{arm}: NOT calibrated**: {why}" for arm, why in result.failed.items()]
    lines += ["", ("| arm | estimate returned | frames kept / tried | hand-eye rms mm | tip reprojection px "
              "(median / 95 %) | uncertainty 95 % (rotation / translation) | fit |"), "|---|---|---|---|---|---|---|"]
    lines += [glance_row(name, r, calibration.arms[name].extra, result.config.method) for name, r in result.arms.items()]
    lines.append("")
    for name, r in result.arms.items():
        lines += arm_section(name, r, calibration.arms[name].extra, folder)
    root, video = d.get("root", "DATA"), "N"
    lines += ["## Later: does it still hold?", "",
              (f"`surgcalib check {root} --video {video} --calibration <this folder>/../calibration.json` on a new "
              "recording of the same rig compares its tip reprojection with the band above (exit 0 holds, 3 "
              "recalibrate; docs/check.md)."), ""]
    return atomic_write_text(folder / "index.md", "\n".join(lines))
