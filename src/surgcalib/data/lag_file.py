"""The lag file: per-arm video/kinematics lag (frames) that ``surgcalib lag`` writes and the loader reads.

Lag ``L`` of an arm: image frame ``n`` is paired with kinematics sample ``n + L`` (``docs/conventions.md``).
File ``<trajectory folder>/surgcalib_lag.json`` (picked up by ``load_recording(lag=None)``) or any path
passed as ``lag=``::

    {"format": "surgcalib-lag", "version": 1, "lags": {"PSM1": 12, "PSM3": 9},
     "estimate": {...diagnostics, optional...}}
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from surgcalib.errors import DataError
from surgcalib.io import atomic_write_json, read_json

LAG_FILE_NAME = "surgcalib_lag.json"
FORMAT = "surgcalib-lag"


def read_lag_file(path: Path) -> dict[str, int]:
    """``{arm: lag}`` from a lag file.

    Raises:
        DataError: missing file, invalid JSON, or a lag that is not an integer.
    """
    obj = read_json(path, "lag file")
    if not isinstance(obj, dict) or obj.get("format", FORMAT) != FORMAT or not isinstance(obj.get("lags"), dict):
        raise DataError(f"{path}: expected {{'format': '{FORMAT}', 'lags': {{arm: int}}}}")
    lags = {}
    for arm, value in obj["lags"].items():
        if isinstance(value, bool) or not isinstance(value, int):
            raise DataError(f"{path}: lag of {arm} is {value!r}, expected an integer number of frames")
        lags[str(arm)] = value
    return lags


def write_lag_file(path: Path, lags: dict[str, int], estimate: dict[str, Any] | None = None) -> Path:
    """Write ``{arm: lag}`` (and optional diagnostics) atomically; returns the path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    obj: dict[str, Any] = {"format": FORMAT, "version": 1, "lags": {k: int(v) for k, v in lags.items()}}
    if estimate is not None:
        obj["estimate"] = estimate
    return atomic_write_json(path, obj, indent=2)
