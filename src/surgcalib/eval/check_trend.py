"""The trend of ``check``'s per-frame errors over a recording: a robust slope and one change point.

A Theil-Sen slope (px per 100 frames, with its 95 % interval) and the one change point that best splits
the series into two levels (least absolute deviations; each side at least :data:`CHANGE_MIN_SHARE` of the
frames), kept when the two levels differ by more than the band's own spread (p95 - p50, at least
:data:`MIN_SHIFT_PX`) and a rank test says p < :data:`CHANGE_P`; a running median for the figure.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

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
