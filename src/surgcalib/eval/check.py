"""``check``: does a calibration still hold on a new recording of the same rig?

Per arm, the kinematics of the new recording under the calibration's ``T_cam_base`` are compared with its
observed jaw tips (labels, or a detections file as ``surgcalib detect`` writes), frame by frame, with the
measure the calibration recorded on its own frames (:mod:`surgcalib.calib.reprojection`;
``calibration.json`` ``arms.<ARM>.reprojection``, rescaled when the working size differs). Then:

- **level**: the median per-frame error over the recording (robust to a detector's occasional miss);
- **limit**: the calibration's own 95 % band, the per-frame error that 95 % of its own frames stayed
  within: what the kinematics' pose-dependent errors and the keypoint noise alone produce;
- **trend**: a robust slope (Theil-Sen, px per 100 frames, 95 % interval) and the one change point that
  best splits the series into two levels (least absolute deviations; each side at least
  :data:`CHANGE_MIN_SHARE` of the frames), kept when the two levels differ by
  more than the band's own spread (p95 - p50, at least :data:`MIN_SHIFT_PX`) and a rank test says
  p < :data:`CHANGE_P`; a running median for the figure;
- **verdict**: it holds when the level is within the limit and no change point leaves the later part of
  the recording above it; otherwise "recalibrate", with how many times the limit, and since when.

An arm with fewer than :data:`MIN_FRAMES` measurable frames is not checked (``holds`` None).
The lag of the new recording is its own (``load_recording``'s lag file, else 0; or estimated here
from its keypoints, :func:`surgcalib.data.lag.estimate_lag`), not the calibration video's.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from surgcalib.calib.reprojection import BAND_QUANTILES, recording_reprojection_px
from surgcalib.data.calibration_file import Calibration, read_calibration
from surgcalib.data.frames import parse_frames
from surgcalib.data.recording import DEFAULT_SIZE, Recording, load_recording
from surgcalib.errors import DataError

#: measurable frames an arm needs to be checked
MIN_FRAMES = 10
#: frames of the running median
RUNNING_WINDOW = 15
#: p-value a change point's rank test must reach
CHANGE_P = 1e-3
#: share of the checked frames each side of a change point holds at least
CHANGE_MIN_SHARE = 0.2
#: smallest level shift (px) a change point must show
MIN_SHIFT_PX = 1.0
#: points the slope and the change point are computed on at most (evenly subsampled beyond)
MAX_POINTS = 400


@dataclass
class Trend:
    """How an arm's per-frame error evolves over the recording.

    Attributes:
        slope_px_per_100: Theil-Sen slope (px per 100 frames); ``slope_ci``: its 95 % interval.
        rise_px: the slope's change over the checked frames (px).
        change_frame: recording frame where the error's level changes, or None.
        before_px, after_px: median error before / from ``change_frame`` (None without a change).
        change_p: the rank test's p-value of the best split (None when too few frames to split).
        running_median: ``[F]`` running median of the per-frame error (px).
        direction: ``"growing"``, ``"falling"`` or ``"steady"``.
    """

    slope_px_per_100: float
    slope_ci: tuple[float, float]
    rise_px: float
    change_frame: int | None
    before_px: float | None
    after_px: float | None
    change_p: float | None
    running_median: np.ndarray
    direction: str

    def describe(self) -> str:
        """The trend in words."""
        if self.change_frame is not None:
            word = "growing" if self.after_px > self.before_px else "falling"
            return f"{word} since frame {self.change_frame} ({self.before_px:.1f} px before, {self.after_px:.1f} px after)"
        if self.direction != "steady":
            return f"{self.direction} by {self.slope_px_per_100:+.2f} px per 100 frames"
        return f"steady ({self.slope_px_per_100:+.2f} px per 100 frames)"


@dataclass
class ArmCheck:
    """The check of one arm.

    Attributes:
        arm: which.
        frames: ``[F]`` recording frames with a measurable error; ``errors_px``: ``[F]`` their errors.
        band: the calibration's band at this working size (``calibration.json`` keys).
        limit_px: the band's 95 % value; level_px / mean_px: median / mean per-frame error (None: not checked).
        trend: :class:`Trend` (None: not checked).
        holds: True / False, None when not checked.
        verdict: one sentence a person can act on.
    """

    arm: str
    frames: np.ndarray
    errors_px: np.ndarray
    band: dict[str, Any]
    limit_px: float
    level_px: float | None
    mean_px: float | None
    trend: Trend | None
    holds: bool | None
    verdict: str

    def to_dict(self) -> dict[str, Any]:
        """``check.json``'s entry of the arm."""
        out = {k: getattr(self, k) for k in ("arm", "band", "limit_px", "level_px", "mean_px", "holds", "verdict")}
        out["ratio"] = None if self.level_px is None else self.level_px / self.limit_px
        out["n_frames"] = len(self.frames)
        if self.trend is not None:
            t = dataclasses.asdict(self.trend)
            t.pop("running_median")
            out["trend"] = t
        out["frames"] = self.frames.tolist()
        out["errors_px"] = self.errors_px.tolist()
        return out


@dataclass
class CheckResult:
    """The check of one recording against one calibration: per-arm :class:`ArmCheck` and what was used."""

    video: int
    arms: dict[str, ArmCheck]
    size: tuple[int, int]
    keypoints: str
    calibration: str
    lag: dict[str, int]
    lag_source: str
    notes: list[str] = field(default_factory=list)

    @property
    def holds(self) -> bool | None:
        """False when any arm fails, None when none fails but one could not be checked, else True."""
        states = [a.holds for a in self.arms.values()]
        return False if False in states else (None if None in states else True)

    def to_dict(self) -> dict[str, Any]:
        """The ``check.json`` object."""
        return {"format": "surgcalib-check", "version": 1, "video": self.video, "calibration": self.calibration,
                "keypoints": self.keypoints, "size": list(self.size), "lag": self.lag, "lag_source": self.lag_source,
                "holds": self.holds, "notes": self.notes, "arms": {a: c.to_dict() for a, c in self.arms.items()}}


def _where(cal: Calibration) -> str:
    return str(cal.path) if cal.path is not None else "calibration"


def band_at(cal: Calibration, arm: str, size: tuple[int, int]) -> dict[str, Any]:
    """``arm``'s recorded band (``arms.<ARM>.reprojection``), its pixels scaled to the width ``size[0]``."""
    b = cal.arms[arm].extra.get("reprojection")
    where = f"{_where(cal)}: arms.{arm}.reprojection"
    if not isinstance(b, dict):
        raise DataError(f"{where}: missing (calibrate records the calibration's own reprojection band there; "
                        "calibrate again with this surgcalib to check against it)")
    try:
        w = float(b["size"][0])
        values = {f"p{q}_px": b[f"p{q}_px"] for q in BAND_QUANTILES}
    except (KeyError, TypeError, IndexError) as exc:
        raise DataError(f"{where}: expected size [W, H] and p50_px..p95_px (docs/calibration-format.md)") from exc
    if any(not isinstance(v, (int, float)) for v in values.values()):
        raise DataError(f"{where}: the calibration had no measurable frame (p95_px is {values['p95_px']!r})")
    scale = size[0] / w
    out = dict(b)
    out.update({k: float(v) * scale for k, v in values.items()})
    if isinstance(b.get("mean_px"), (int, float)):
        out["mean_px"] = float(b["mean_px"]) * scale
    out["size"] = [int(size[0]), int(size[1])]
    return out


def default_size(cal: Calibration) -> tuple[int, int]:
    """The working size of the calibration's bands (the first arm's), else the default working size."""
    for arm in cal.arms.values():
        b = arm.extra.get("reprojection")
        if isinstance(b, dict) and isinstance(b.get("size"), list) and len(b["size"]) == 2:
            return int(b["size"][0]), int(b["size"][1])
    return DEFAULT_SIZE


def running_median(e: np.ndarray, window: int = RUNNING_WINDOW) -> np.ndarray:
    """``[F]`` centred running median (shorter windows at the ends)."""
    h = window // 2
    return np.array([np.median(e[max(0, i - h): i + h + 1]) for i in range(len(e))])


def _subsample(n: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, MAX_POINTS)).round().astype(int))


def change_point(e: np.ndarray, min_segment: int) -> tuple[int, float] | None:
    """``(k, p)``: the split ``e[:k] | e[k:]`` of least summed absolute deviation from the two medians, and
    the Mann-Whitney p-value of the two parts; None when ``e`` is too short to split."""
    from scipy.stats import mannwhitneyu

    n = len(e)
    if n < 2 * min_segment:
        return None
    candidates = np.unique(np.linspace(min_segment, n - min_segment, min(n, MAX_POINTS)).round().astype(int))
    cost = [np.abs(e[:k] - np.median(e[:k])).sum() + np.abs(e[k:] - np.median(e[k:])).sum() for k in candidates]
    k = int(candidates[int(np.argmin(cost))])
    return k, float(mannwhitneyu(e[:k], e[k:]).pvalue)


def trend(frames: np.ndarray, e: np.ndarray, band: dict[str, Any]) -> Trend:
    """The :class:`Trend` of per-frame errors ``e`` at recording ``frames`` against ``band``."""
    from scipy.stats import theilslopes

    spread = max(band["p95_px"] - band["p50_px"], MIN_SHIFT_PX)
    idx = _subsample(len(e))
    slope, _, lo, hi = theilslopes(e[idx], frames[idx], 0.95)
    rise = float(slope * (frames[-1] - frames[0]))
    direction = "steady"
    if (lo > 0 or hi < 0) and abs(rise) >= spread:
        direction = "growing" if slope > 0 else "falling"
    split = change_point(e, max(MIN_FRAMES, int(CHANGE_MIN_SHARE * len(e))))
    at, before, after, p = None, None, None, None
    if split is not None:
        k, p = split
        b, a = float(np.median(e[:k])), float(np.median(e[k:]))
        if p < CHANGE_P and abs(a - b) >= spread:
            at, before, after = int(frames[k]), b, a
    return Trend(float(slope * 100), (float(lo * 100), float(hi * 100)), rise, at, before, after, p,
                 running_median(e), direction)


def verdict(arm: str, level: float, mean: float, n: int, limit: float, tr: Trend) -> tuple[bool, str]:
    """Whether ``arm`` holds and the sentence that says so (module docstring)."""
    late = tr.change_frame is not None and tr.after_px > limit >= tr.before_px
    if level <= limit and not late:
        return True, (f"{arm} holds: {level:.1f} px median (mean {mean:.1f} px, {n} frames), within the "
                      f"calibration's own 95 % band ({limit:.1f} px); {tr.describe()}")
    worst = tr.after_px if late else level
    since = f" since frame {tr.change_frame}" if late else ""
    return False, (f"recalibrate {arm}: {worst:.1f} px median{since}, "
                   f"{worst / limit:.1f}x its band (95 % of the calibration's own frames within {limit:.1f} px; "
                   f"{n} frames, mean {mean:.1f} px); {tr.describe()}")


def check_arm(rec: Recording, cal: Calibration, arm: str, keypoints: np.ndarray | None = None,
              frames: np.ndarray | None = None) -> ArmCheck:
    """The check of ``arm`` on the loaded recording ``rec`` (module docstring)."""
    b = band_at(cal, arm, rec.size)
    e = recording_reprojection_px(rec, arm, cal.arms[arm].T_cam_base, keypoints)
    use = np.isfinite(e)
    if frames is not None:
        sel = np.zeros(len(e), bool)
        sel[frames] = True
        use &= sel
    f = np.flatnonzero(use)
    ef = e[f]
    limit = float(b["p95_px"])
    if len(f) < MIN_FRAMES:
        return ArmCheck(arm, f, ef, b, limit, None, None, None, None,
                        f"{arm} not checked: {len(f)} frames with paired kinematics and an observed tip "
                        f"(needs {MIN_FRAMES})")
    tr = trend(f, ef, b)
    level, mean = float(np.median(ef)), float(np.mean(ef))
    holds, text = verdict(arm, level, mean, len(f), limit, tr)
    if cal.arms[arm].extra.get("well_posed") is False:
        text += ("; note: the calibration's own fit was poorly conditioned (too little motion), so its "
                 "transform may not carry over to other poses: recalibrate on a video with more motion")
    return ArmCheck(arm, f, ef, b, limit, level, mean, tr, holds, text)


def _lag_notes(rec: Recording, cal: Calibration) -> list[str]:
    recorded = cal.extra.get("data", {}).get("lag", {}) if isinstance(cal.extra.get("data"), dict) else {}
    notes = []
    for arm in rec.arms:
        if rec.report.lag_source == "none (0)" and recorded.get(arm, 0) != 0:
            notes.append(f"{arm}: the calibration video's lag was {recorded[arm]} frames; this recording has no lag "
                         f"file, so 0 was used: run `surgcalib lag` on it (or --lag estimate) if it has a lag")
    return notes


def estimated_lag(root: str | os.PathLike, video: int, size: tuple[int, int], arms: list[str] | None,
                  keypoints: str | os.PathLike | None) -> tuple[dict[str, int], list[str]]:
    """Per arm the lag estimated from the recording's keypoints (applied when confident, else 0), and notes."""
    from surgcalib.data.lag import estimate_lag

    rec = load_recording(root, video, size=size, undistort=True, lag=0, arms=arms)
    if keypoints is not None:
        rec = dataclasses.replace(rec, kp_left=rec.read_keypoints(keypoints, "left"))
    lags, notes = {}, []
    for arm in rec.arms:
        est = estimate_lag(rec, arm)
        lags[arm] = est.lag if est.confident else 0
        notes.append(f"{arm}: lag estimated {est.lag:+d} frames, " +
                     ("applied" if est.confident else f"not confident ({est.reason}): 0 used"))
    rec.close()
    return lags, notes


def load_check_recording(root: str | os.PathLike, video: int, calibration: Calibration,
                         size: tuple[int, int] | None = None, lag: int | dict[str, int] | None = None,
                         arms: list[str] | None = None) -> Recording:
    """The new recording as ``check`` reads it: undistorted (as ``calibrate``), at the bands' working size
    unless ``size`` is given, with its own lag (``lag=None``: its lag file, else 0)."""
    return load_recording(root, video, size=size or default_size(calibration), undistort=True, lag=lag,
                          arms=arms or sorted(calibration.arms))


def check_loaded(rec: Recording, calibration: Calibration, keypoints: np.ndarray | None = None,
                 keypoint_source: str = "labels", arms: list[str] | None = None,
                 frames: str | None = None) -> CheckResult:
    """Check every arm of ``arms`` (default: those the calibration and the recording share) on ``rec``."""
    names = arms if arms is not None else [a for a in rec.arms if a in calibration.arms]
    missing = [a for a in names if a not in calibration.arms or a not in rec.arms]
    if missing or not names:
        raise DataError(f"{_where(calibration)}: cannot check arm(s) {missing or names}: the calibration has "
                        f"{sorted(calibration.arms)}, the recording {list(rec.arms)}")
    sel = None if frames is None else parse_frames(frames, rec.n_frames)
    checks = {a: check_arm(rec, calibration, a, keypoints, sel) for a in names}
    return CheckResult(rec.video, checks, rec.size, keypoint_source, _where(calibration),
                       {a: int(rec.lag[a]) for a in names}, rec.report.lag_source, _lag_notes(rec, calibration))


def check(root: str | os.PathLike, video: int, calibration: str | os.PathLike | Calibration,
          keypoints: str | os.PathLike = "labels", arms: list[str] | None = None, frames: str | None = None,
          size: tuple[int, int] | None = None, lag: int | str | None = None,
          out: str | os.PathLike | None = None, plots: bool = True) -> CheckResult:
    """Check ``calibration`` on trajectory ``video`` of ``root`` (module docstring); write ``out`` if given.

    Args:
        keypoints: ``"labels"`` (the recording's) or a SurgPose-format keypoint YAML of detections.
        size: working size (default: the one the calibration's bands were recorded at).
        lag: None (the recording's lag file, else 0), frames for every arm, or ``"estimate"`` (from the
            recording's keypoints, applied when confident).
        out: folder for ``check.json``, ``check.md`` and ``check_<arm>.png`` (:mod:`surgcalib.eval.check_report`).
    """
    cal = calibration if isinstance(calibration, Calibration) else read_calibration(calibration)
    size = size or default_size(cal)
    kp_file = None if keypoints == "labels" else Path(keypoints)
    notes: list[str] = []
    if lag == "estimate":
        lag, notes = estimated_lag(root, video, size, arms or sorted(cal.arms), kp_file)
    elif isinstance(lag, str):
        raise DataError(f"lag: expected an integer number of frames or 'estimate', got {lag!r}")
    rec = load_check_recording(root, video, cal, size, lag, arms)
    kp = None if kp_file is None else rec.read_keypoints(kp_file, "left")
    source = "labels (keypoints_left.yaml)" if kp_file is None else f"detections file {kp_file}"
    result = check_loaded(rec, cal, kp, source, arms, frames)
    result.notes = notes + result.notes
    rec.close()
    if out is not None:
        from surgcalib.eval.check_report import write_check

        write_check(result, Path(out), plots=plots)
    return result
