"""``check``: does a calibration still hold on a new recording of the same rig?

Per arm, the kinematics of the new recording under the calibration's ``T_cam_base`` are compared with its
observed jaw tips (labels, or a detections file as ``surgcalib detect`` writes), frame by frame, with the
measure the calibration recorded on its own frames (:mod:`surgcalib.calib.reprojection`;
``calibration.json`` ``arms.<ARM>.reprojection``, rescaled when the working size differs). Then:

- **level**: the median per-frame error over the recording (robust to a detector's occasional miss);
- **limit**: the calibration's own 95 % band, the per-frame error that 95 % of its own frames stayed
  within: what the kinematics' pose-dependent errors and the keypoint noise alone produce;
- **trend**: a robust slope and the one change point that splits the series into two levels, kept when
  they differ by more than the band's own spread (:mod:`surgcalib.eval.check_trend`);
- **bias**: the mean signed residuals of the left view and the disparity against the calibration's own,
  alone, after the band's pose model, and together (:mod:`surgcalib.eval.check_bias`). A changed
  calibration moves every frame the same way, which the error's spread hides but the mean shows;
- **verdict**: it holds when the level is within the limit, no change point leaves the later part of the
  recording above it and no component is biased, alone or jointly; otherwise "recalibrate", with how many
  times the limit (or the standard error), and since when.

A band without ``bias`` (an older ``calibration.json``) is checked on the level and trend alone, and
the result's notes say so; without right keypoints (or a band without the disparity) the bias is the
left view's, also noted.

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

from surgcalib.calib.pose_bias import MIN_BLOCKS as POSE_MIN_BLOCKS
from surgcalib.calib.reprojection import BAND_QUANTILES, MIN_BLOCKS, recording_residuals
from surgcalib.data.calibration_file import Calibration, read_calibration
from surgcalib.data.frames import parse_frames
from surgcalib.data.recording import DEFAULT_SIZE, Recording, load_recording
from surgcalib.errors import DataError
from surgcalib.eval.check_bias import (
    bias_shifts,
    bias_words,
    flagged,
    joint_shift,
    joint_words,
)
from surgcalib.eval.check_trend import MIN_FRAMES, Trend, trend


@dataclass
class ArmCheck:
    """The check of one arm.

    Attributes:
        arm: which.
        frames: ``[F]`` recording frames with a measurable error; ``errors_px``: ``[F]`` their errors.
        band: the calibration's band at this working size (``calibration.json`` keys).
        limit_px: the band's 95 % value; level_px / mean_px: median / mean per-frame error (None: not checked).
        trend: :class:`Trend` (None: not checked).
        bias: per tested component (:data:`~surgcalib.calib.reprojection.TESTED` that both have) its
            :func:`~surgcalib.calib.reprojection.bias_shift`, and per pose model of the band
            ``<component>_pose`` (:func:`~surgcalib.eval.check_bias.bias_shifts`); empty for a band without a bias.
        views: ``"stereo"`` (the disparity tested), ``"left"`` (the left view's bias only) or
            ``"level only"`` (a band without a bias).
        joint: :func:`~surgcalib.eval.check_bias.joint_shift` of ``bias`` (None: fewer than two of its components).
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
    bias: dict[str, dict[str, Any]] = field(default_factory=dict)
    views: str = "level only"
    joint: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """``check.json``'s entry of the arm."""
        out = {k: getattr(self, k) for k in ("arm", "band", "limit_px", "level_px", "mean_px", "holds", "verdict",
                                           "bias", "views", "joint")}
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
    out = _scaled(b, scale)
    out["size"] = [int(size[0]), int(size[1])]
    return out


def _scaled(d: dict[str, Any], scale: float) -> dict[str, Any]:
    """``d`` with every number (or list of numbers) under a ``*_px`` key, nested too, times ``scale``, and
    under a ``*_px2`` key (a variance) times ``scale`` squared."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = _scaled(v, scale)
        elif k.endswith(("_px", "_px2")) and v is not None and not isinstance(v, (str, bool)):
            s = scale ** 2 if k.endswith("_px2") else scale
            out[k] = (np.asarray(v, np.float64) * s).tolist() if isinstance(v, list) else float(v) * s
        else:
            out[k] = v
    return out


def default_size(cal: Calibration) -> tuple[int, int]:
    """The working size of the calibration's bands (the first arm's), else the default working size."""
    for arm in cal.arms.values():
        b = arm.extra.get("reprojection")
        if isinstance(b, dict) and isinstance(b.get("size"), list) and len(b["size"]) == 2:
            return int(b["size"][0]), int(b["size"][1])
    return DEFAULT_SIZE


def verdict(arm: str, level: float, mean: float, n: int, limit: float, tr: Trend,
            shifts: dict[str, dict[str, Any]] | None = None) -> tuple[bool, str]:
    """Whether ``arm`` holds and the sentence that says so (module docstring)."""
    shifts = shifts or {}
    late = tr.change_frame is not None and tr.after_px > limit >= tr.before_px
    hit = flagged(shifts)
    joint = joint_shift(shifts)
    biased = bool(hit) or bool(joint and joint["flagged"])
    words = bias_words(shifts, hit) if hit or not biased else joint_words(joint, shifts)
    if level <= limit and not late:
        inside = (f"{level:.1f} px median (mean {mean:.1f} px, {n} frames), within the calibration's own "
                  f"95 % band ({limit:.1f} px)")
        if not biased:
            return True, f"{arm} holds: {inside}{'; ' + words if words else ''}; {tr.describe()}"
        return False, f"recalibrate {arm}: {words}; {inside}; {tr.describe()}"
    worst = tr.after_px if late else level
    since = f" since frame {tr.change_frame}" if late else ""
    return False, (f"recalibrate {arm}: {worst:.1f} px median{since}, "
                   f"{worst / limit:.1f}x its band (95 % of the calibration's own frames within {limit:.1f} px; "
                   f"{n} frames, mean {mean:.1f} px){'; ' + words if words else ''}; {tr.describe()}")


def _views(shifts: dict[str, dict[str, Any]]) -> str:
    if "disparity_x" in shifts:
        return "stereo"
    return "left" if shifts else "level only"


def check_arm(rec: Recording, cal: Calibration, arm: str, keypoints: np.ndarray | None = None,
              frames: np.ndarray | None = None, keypoints_right: np.ndarray | None = None) -> ArmCheck:
    """The check of ``arm`` on the loaded recording ``rec`` (module docstring)."""
    b = band_at(cal, arm, rec.size)
    res = recording_residuals(rec, arm, cal.arms[arm].T_cam_base, keypoints, keypoints_right)
    e = res.error
    sel = np.ones(len(e), bool)
    if frames is not None:
        sel[:] = False
        sel[frames] = True
    use = np.isfinite(e) & sel
    f = np.flatnonzero(use)
    ef = e[f]
    limit = float(b["p95_px"])
    if len(f) < MIN_FRAMES:
        return ArmCheck(arm, f, ef, b, limit, None, None, None, None,
                        f"{arm} not checked: {len(f)} frames with paired kinematics and an observed tip "
                        f"(needs {MIN_FRAMES})")
    tr = trend(f, ef, b)
    level, mean = float(np.median(ef)), float(np.mean(ef))
    shifts = bias_shifts(b, {k: np.where(sel, v, np.nan) for k, v in res.components().items()}, res.pose)
    holds, text = verdict(arm, level, mean, len(f), limit, tr, shifts)
    if cal.arms[arm].extra.get("well_posed") is False:
        text += ("; note: the calibration's own fit was poorly conditioned (too little motion), so its "
                 "transform may not carry over to other poses: recalibrate on a video with more motion")
    return ArmCheck(arm, f, ef, b, limit, level, mean, tr, holds, text, shifts, _views(shifts), joint_shift(shifts))


def _view_notes(checks: dict[str, ArmCheck]) -> list[str]:
    """What each arm's check could not use: a band without a bias or a pose model, or no right view."""
    notes = []
    for arm, c in checks.items():
        if c.trend is None:
            continue
        if "bias" not in c.band:
            notes.append(f"{arm}: the calibration's band has no signed residuals (written by an older "
                         "surgcalib): checked on the left view's error level and trend only; calibrate again "
                         "for the bias and right-view check")
            continue
        block = c.band["bias"].get("block_frames")
        if not c.bias:
            notes.append(f"{arm}: too few frames for a mean signed residual's standard error (blocks of "
                         f"{block} frames, at least {MIN_BLOCKS} with a tip observed): "
                         "checked on the error level and trend only")
            continue
        if not isinstance(c.band["bias"].get("pose"), dict):
            notes.append(f"{arm}: the calibration's band has no pose model (fewer than {POSE_MIN_BLOCKS} blocks of "
                         f"{block} frames with a tip observed, or written by an older surgcalib): the left "
                         "view's mean is tested as it is, against its wide limit")
        if c.views == "left":
            why = ("the calibration's band has no right view" if "disparity_x" not in c.band["bias"]
                   else "this recording has no right keypoints (labels, or --keypoints-right)")
            notes.append(f"{arm}: left-only check ({why}): a shift along the viewing ray is barely seen")
    return notes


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
                 frames: str | None = None, keypoints_right: np.ndarray | None = None) -> CheckResult:
    """Check every arm of ``arms`` (default: those the calibration and the recording share) on ``rec``;
    the right view with ``keypoints_right``, else with the right labels when ``keypoints`` is None."""
    names = arms if arms is not None else [a for a in rec.arms if a in calibration.arms]
    missing = [a for a in names if a not in calibration.arms or a not in rec.arms]
    if missing or not names:
        raise DataError(f"{_where(calibration)}: cannot check arm(s) {missing or names}: the calibration has "
                        f"{sorted(calibration.arms)}, the recording {list(rec.arms)}")
    sel = None if frames is None else parse_frames(frames, rec.n_frames)
    checks = {a: check_arm(rec, calibration, a, keypoints, sel, keypoints_right) for a in names}
    return CheckResult(rec.video, checks, rec.size, keypoint_source, _where(calibration),
                       {a: int(rec.lag[a]) for a in names}, rec.report.lag_source,
                       _lag_notes(rec, calibration) + _view_notes(checks))


def check(root: str | os.PathLike, video: int, calibration: str | os.PathLike | Calibration,
          keypoints: str | os.PathLike = "labels", arms: list[str] | None = None, frames: str | None = None,
          size: tuple[int, int] | None = None, lag: int | str | None = None,
          out: str | os.PathLike | None = None, plots: bool = True,
          keypoints_right: str | os.PathLike | None = None) -> CheckResult:
    """Check ``calibration`` on trajectory ``video`` of ``root`` (module docstring); write ``out`` if given.

    Args:
        keypoints: ``"labels"`` (the recording's, both views) or a SurgPose-format keypoint YAML of detections.
        keypoints_right: the right view's detections file (with detections for ``keypoints``; without
            it such a check is left-only).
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
    kp_r = None if keypoints_right is None else rec.read_keypoints(Path(keypoints_right), "right")
    source = "labels (keypoints_left.yaml, keypoints_right.yaml)" if kp_file is None else f"detections file {kp_file}"
    if kp_r is not None:
        source += f", right view {keypoints_right}"
    result = check_loaded(rec, cal, kp, source, arms, frames, kp_r)
    result.notes = notes + result.notes
    rec.close()
    if out is not None:
        from surgcalib.eval.check_report import write_check

        write_check(result, Path(out), plots=plots)
    return result
