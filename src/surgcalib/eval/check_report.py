"""What ``surgcalib check --out DIR`` writes: ``check.json``, ``check.md`` and ``check_<arm>.png``.

``check.json`` is :meth:`surgcalib.eval.check.CheckResult.to_dict` (per arm the band, limit, level,
trend, the mean signed residuals' offsets, verdict and the per-frame errors); ``check.md`` the verdicts,
the figures and per arm the views used and the offsets; ``check_<arm>.png``
the per-frame error against the frame with its running median, the calibration's band (median and 95 %)
and the change point.
"""

from __future__ import annotations

from pathlib import Path

from surgcalib.io import atomic_path, atomic_write_json, atomic_write_text, json_safe


def plot_arm(c, video: int, path: Path) -> Path:
    """``check_<arm>.png`` of one :class:`~surgcalib.eval.check.ArmCheck`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.plot(c.frames, c.errors_px, ".", ms=3, color="0.55", label="per frame")
    if c.trend is not None:
        ax.plot(c.frames, c.trend.running_median, lw=1.4, color="C0", label="running median")
        if c.trend.change_frame is not None:
            ax.axvline(c.trend.change_frame, color="C3", ls=":", label=f"change at frame {c.trend.change_frame}")
    ax.axhline(c.band["p50_px"], color="C2", lw=0.8, ls="--", label="calibration's median")
    ax.axhline(c.limit_px, color="C2", lw=1.2, label="calibration's 95 % band")
    ax.set_xlabel("frame")
    ax.set_ylabel("tip reprojection error (px)")
    ax.set_title(f"{c.arm}, video {video}: {'holds' if c.holds else 'recalibrate' if c.holds is False else 'not checked'}",
                 fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def _offsets(c) -> str:
    """The tested components' mean offsets, each with its size in standard errors, and their joint test."""
    text = ", ".join(f"{k} {b['shift_px']:+.2f} ({b['z']:+.1f})" for k, b in c.bias.items()) or "none recorded"
    if c.joint is not None:
        text += f"; joint chi-square {c.joint['chi2']:.1f} (limit {c.joint['limit']:.1f})"
    return text


def markdown(result, figures: dict[str, str]) -> str:
    """``check.md``: the verdict per arm, the numbers behind it and the figures."""
    state = {True: "HOLDS", False: "RECALIBRATE", None: "NOT CHECKED"}[result.holds]
    lines = [f"# check of {result.calibration} on video {result.video}: {state}", "",
             (f"- keypoints: {result.keypoints}; working size {result.size[0]}x{result.size[1]}; lag "
             f"{result.lag} (from {result.lag_source})"), *[f"- {n}" for n in result.notes], "",
             ("| arm | verdict | median px | mean px | band p50 / p95 px | slope px/100 frames (95 %) | change | "
              "views | mean offset px (x standard error) per component; their joint test |"),
             "|---|---|---|---|---|---|---|---|---|"]
    for arm, c in result.arms.items():
        if c.trend is None:
            lines.append(f"| {arm} | not checked | | | {c.band['p50_px']:.1f} / {c.limit_px:.1f} | | | | |")
            continue
        t = c.trend
        change = "none" if t.change_frame is None else f"frame {t.change_frame}: {t.before_px:.1f} -> {t.after_px:.1f} px"
        lines.append(f"| {arm} | {'holds' if c.holds else 'recalibrate'} | {c.level_px:.1f} | {c.mean_px:.1f} | "
                     f"{c.band['p50_px']:.1f} / {c.limit_px:.1f} | {t.slope_px_per_100:+.2f} "
                     f"({t.slope_ci[0]:+.2f}, {t.slope_ci[1]:+.2f}) | {change} | {c.views} | {_offsets(c)} |")
    lines.append("")
    for arm, c in result.arms.items():
        lines.append(f"- {c.verdict}")
        if arm in figures:
            lines += ["", f"![{arm}]({figures[arm]})", ""]
    return "\n".join(lines) + "\n"


def write_check(result, out: Path, plots: bool = True) -> Path:
    """Write ``out/check.json``, ``out/check.md`` and (``plots``) ``out/check_<arm>.png``; returns ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "check.json", json_safe(result.to_dict()), indent=1)
    figures = {}
    if plots:
        for arm, c in result.arms.items():
            if len(c.frames):
                figures[arm] = plot_arm(c, result.video, out / f"check_{arm}.png").name
    atomic_write_text(out / "check.md", markdown(result, figures))
    return out

