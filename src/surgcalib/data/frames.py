"""Frame selections: the one reader of ``start:stop:step`` specs shared by every command."""

from __future__ import annotations

import numpy as np

from surgcalib.errors import ConfigError


def parse_frames(spec: str | None, n_frames: int, option: str = "--frames") -> np.ndarray:
    """Frame indices of ``0..n_frames-1`` from ``"start:stop[:step]"`` (Python slice rules, any part
    optional) or a single frame ``"7"``; None or ``""`` selects every frame.

    Raises:
        ConfigError: a spec that is not of that form, naming ``option``.
    """
    if spec is None or spec == "":
        return np.arange(n_frames)
    parts = spec.split(":")
    try:
        if len(parts) > 3:
            raise ValueError
        vals = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise ConfigError(f"{option} {spec!r}: expected start:stop:step of integers, e.g. 0:1000:5") from None
    if len(vals) == 1:
        if vals[0] is None:
            return np.arange(n_frames)
        return np.array([vals[0]]) if 0 <= vals[0] < n_frames else np.array([], int)
    if len(vals) == 3 and vals[2] == 0:
        raise ConfigError(f"{option} {spec!r}: the step must not be 0")
    return np.arange(n_frames)[slice(*vals)]
