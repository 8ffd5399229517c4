"""YAML files of a SurgPose folder: reading with line-numbered errors and tolerant frame keys.

SurgPose's YAML files are written by PyYAML (block style); flow style is accepted too. Frame keys are
strings in some files (``api_cp_data.yaml``) and integers in others (``keypoints_*.yaml``); keypoint ids
likewise. Everything here normalises them to ``int``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from surgcalib.errors import DataError

try:  # the C loader is ~10x faster on 1000-frame files; same results
    _Loader: type = yaml.CSafeLoader
except AttributeError:  # pragma: no cover - PyYAML built without libyaml
    _Loader = yaml.SafeLoader


def load_yaml(path: Path) -> Any:
    """Parse one YAML file.

    Raises:
        DataError: the file is missing, or is not valid YAML (message names the line and column).
    """
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        with path.open("r") as fh:
            return yaml.load(fh, Loader=_Loader)  # noqa: S506 - a safe loader
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise DataError(f"{path}: malformed YAML{where}: {exc.problem or exc.context}") from exc
    except yaml.YAMLError as exc:
        raise DataError(f"{path}: malformed YAML: {exc}") from exc


def int_key(key: Any, path: Path, what: str) -> int:
    """``key`` (``3``, ``"3"``, ``"000003"``) as an int; :class:`DataError` otherwise."""
    if isinstance(key, bool):
        raise DataError(f"{path}: {what} key {key!r} is not an integer")
    if isinstance(key, int):
        return key
    if isinstance(key, float) and key.is_integer():
        return int(key)
    if isinstance(key, str):
        try:
            return int(key.strip())
        except ValueError:
            pass
    raise DataError(f"{path}: {what} key {key!r} is not an integer")


def frame_mapping(data: Any, path: Path) -> dict[int, Any]:
    """A top-level ``{frame: value}`` mapping with int frame keys (str or int on disk).

    Raises:
        DataError: not a mapping, a non-integer or negative key, or the same frame twice (``1`` and ``"1"``).
    """
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a mapping from frame index to values, got {type(data).__name__}")
    out: dict[int, Any] = {}
    for key, value in data.items():
        frame = int_key(key, path, "frame")
        if frame < 0:
            raise DataError(f"{path}: frame key {key!r} is negative")
        if frame in out:
            raise DataError(f"{path}: frame {frame} appears twice (as {key!r} and another spelling)")
        out[frame] = value
    return out


def contiguous_frames(frames: dict[int, Any], path: Path) -> int:
    """Check that frames are ``0 .. M-1`` with none missing; return ``M``.

    Raises:
        DataError: naming the first missing frame.
    """
    if not frames:
        raise DataError(f"{path}: no frames")
    count = max(frames) + 1
    if len(frames) != count:
        missing = next(i for i in range(count) if i not in frames)
        raise DataError(f"{path}: frame {missing} is missing (expected every frame 0..{count - 1})")
    return count
