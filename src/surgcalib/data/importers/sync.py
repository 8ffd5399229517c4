"""Pairing time-stamped kinematics with image frames by header stamp (nearest sample or interpolated).

Every stream is first sorted by stamp with repeated stamps dropped (kept: the first received), since
dVRK topics arrive with gaps, duplicates and out-of-order receive times. An image frame at stamp ``t``:

- ``nearest``: takes the sample closest to ``t``; paired when ``|stamp - t| <= tolerance``.
- ``interpolate``: a sample at ``t`` exactly is taken as it is; otherwise the samples just before and
  just after ``t``, both within the tolerance, are blended linearly at ``t`` (joints, jaw, translation;
  the rotation by spherical interpolation).

The offset recorded per frame is ``stamp - t`` of the sample taken (``nearest``) or of the closer of the
two blended samples (``interpolate``), in milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from surgcalib.errors import ConfigError

PAIRING_MODES = ("nearest", "interpolate")


@dataclass(frozen=True)
class Stream:
    """One topic's samples: ``stamps [M]`` (int ns, increasing) and ``values [M, ...]``; ``pose``: the values
    are ``[M, 4, 4]`` rigid transforms; ``duplicates``: samples dropped for a repeated stamp."""

    stamps: np.ndarray
    values: np.ndarray
    pose: bool = False
    duplicates: int = 0

    @classmethod
    def of(cls, stamps: list[int] | np.ndarray, values: list | np.ndarray, pose: bool = False) -> Stream:
        """Samples in receive order -> sorted by stamp, the first of each repeated stamp kept."""
        stamps = np.asarray(stamps, dtype=np.int64)
        values = np.asarray(values, dtype=np.float64)
        order = np.argsort(stamps, kind="stable")
        stamps, values = stamps[order], values[order]
        keep = np.ones(len(stamps), bool)
        keep[1:] = stamps[1:] != stamps[:-1]
        return cls(stamps[keep], values[keep], pose, int((~keep).sum()))

    def rate_hz(self) -> float | None:
        """Median sample rate (Hz) from the stamps; None with fewer than two samples."""
        if len(self.stamps) < 2:
            return None
        return float(1e9 / np.median(np.diff(self.stamps)))


@dataclass(frozen=True)
class Paired:
    """A stream at the image stamps: ``values [N, ...]`` (NaN where not ``ok``), ``offset_ms [N]``."""

    values: np.ndarray
    offset_ms: np.ndarray
    ok: np.ndarray


def check_mode(mode: str) -> str:
    """``mode`` if it is one of :data:`PAIRING_MODES`, else a :class:`ConfigError`."""
    if mode not in PAIRING_MODES:
        raise ConfigError(f"--pairing must be one of {', '.join(PAIRING_MODES)}, got {mode!r}")
    return mode


def pair_stream(stream: Stream, t: np.ndarray, mode: str, tolerance_ns: int) -> Paired:
    """``stream`` at image stamps ``t [N]`` (int ns) by ``mode`` (module docstring)."""
    check_mode(mode)
    s, t = stream.stamps, np.asarray(t, dtype=np.int64)
    n, m = len(t), len(s)
    out = np.full((n, *stream.values.shape[1:]), np.nan)
    if m == 0:
        return Paired(out, np.full(n, np.nan), np.zeros(n, bool))
    hi = np.clip(np.searchsorted(s, t, side="left"), 0, m - 1)  # first sample >= t (or the last)
    lo = np.clip(hi - 1, 0, m - 1)
    d_hi, d_lo = s[hi] - t, s[lo] - t
    near = np.where(np.abs(d_lo) < np.abs(d_hi), lo, hi)
    offset = (s[near] - t).astype(np.float64)
    exact = offset == 0
    if mode == "nearest":
        ok = np.abs(offset) <= tolerance_ns
        out[ok] = stream.values[near[ok]]
        return Paired(out, offset / 1e6, ok)
    between = (d_lo < 0) & (d_hi > 0) & (-d_lo <= tolerance_ns) & (d_hi <= tolerance_ns)
    ok = exact | between
    out[exact] = stream.values[near[exact]]
    idx = np.flatnonzero(between & ~exact)
    if idx.size:
        w = (t[idx] - s[lo[idx]]) / (s[hi[idx]] - s[lo[idx]])
        out[idx] = _blend(stream.values[lo[idx]], stream.values[hi[idx]], w, stream.pose)
    return Paired(out, offset / 1e6, ok)


def _blend(a: np.ndarray, b: np.ndarray, w: np.ndarray, pose: bool) -> np.ndarray:
    """``a + w (b - a)`` per row; for poses the rotation by slerp and the translation linearly."""
    if not pose:
        return a + w.reshape(-1, *([1] * (a.ndim - 1))) * (b - a)
    Ra, Rb = Rotation.from_matrix(a[:, :3, :3]), Rotation.from_matrix(b[:, :3, :3])
    step = Rotation.from_rotvec((Ra.inv() * Rb).as_rotvec() * w[:, None])
    out = np.tile(np.eye(4), (len(w), 1, 1))
    out[:, :3, :3] = (Ra * step).as_matrix()
    out[:, :3, 3] = a[:, :3, 3] + w[:, None] * (b[:, :3, 3] - a[:, :3, 3])
    return out


def match_right(left: np.ndarray, right: np.ndarray, tolerance_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """For each left stamp the index of the nearest right stamp (``right`` sorted) and whether it is
    within the tolerance."""
    if len(right) == 0:
        return np.zeros(len(left), np.int64), np.zeros(len(left), bool)
    hi = np.clip(np.searchsorted(right, left), 0, len(right) - 1)
    lo = np.clip(hi - 1, 0, len(right) - 1)
    near = np.where(np.abs(right[lo] - left) < np.abs(right[hi] - left), lo, hi)
    return near, np.abs(right[near] - left) <= tolerance_ns
