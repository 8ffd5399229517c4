"""Atomic file writes: the one place surgcalib writes a file so that no reader ever sees half of it;
and :func:`read_json`, the one reader of the JSON files it writes.

Every writer here puts the data in a temporary file in the destination's own folder (so on the same
file system) and then ``os.replace``s it onto the destination. The destination therefore holds either
the complete old file or the complete new one, also when the process is killed mid-write. When writing
fails, the temporary file is removed, an existing destination is left untouched and the exception is
re-raised unchanged.

The rules, the same for every function in this module:

- The parent folder is **not** created: a missing folder fails as ``open`` would
  (``FileNotFoundError``; with :func:`atomic_path`, whatever the caller's writer raises). Callers that
  want it call ``path.parent.mkdir(parents=True, exist_ok=True)`` first.
- The new file gets the permissions ``open`` would give it (``0o666`` less the umask).
- Temporary names are hidden and unique per call, ``.<name>.<random>.tmp``, so two writers of the same
  file never share a temporary file; with ``keep_suffix=True`` they end in the destination's suffix,
  ``.<stem>.<random>.tmp<suffix>``, for writers that pick the format from it (``cv2.imwrite``,
  ``numpy.save``).
- No ``fsync``: the replace is atomic for readers and against a crash of the writing process, not
  durable against a power cut.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from surgcalib.errors import DataError


def _temp_path(path: Path, keep_suffix: bool) -> Path:
    token = secrets.token_hex(6)
    if keep_suffix and path.suffix:
        return path.with_name(f".{path.stem}.{token}.tmp{path.suffix}")
    return path.with_name(f".{path.name}.{token}.tmp")


@contextmanager
def atomic_path(path: str | os.PathLike[str], *, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary path next to ``path`` for a writer that needs a file name; replaces ``path`` on success.

    The temporary file does not exist yet; the body writes it (``torch.save(obj, tmp)``,
    ``cv2.imwrite(str(tmp), img)``, ``ply.write(str(tmp))``). When the body returns, the file is
    ``os.replace``d onto ``path``; when it raises, the file (if written) is removed and the exception
    propagates.

    Args:
        path: the destination; its folder must exist.
        keep_suffix: end the temporary name in ``path``'s suffix (for writers that choose the format by it).

    Yields:
        The temporary path (same folder as ``path``).
    """
    path = Path(path)
    tmp = _temp_path(path, keep_suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path`` as a :class:`~pathlib.Path`."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "xb") as fh:
        fh.write(data)
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (no newline translation); returns ``path`` as a :class:`~pathlib.Path`."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "x", encoding=encoding, newline="") as fh:
        fh.write(text)
    return path


def atomic_write_json(path: str | os.PathLike[str], obj: Any, *, end: str = "\n", **json_kw: Any) -> Path:
    """Write ``json.dumps(obj, **json_kw) + end`` to ``path`` atomically; returns ``path``.

    ``obj`` is serialised before any file is touched, so a value JSON cannot encode raises
    ``TypeError``/``ValueError`` (as ``json.dumps`` does) and leaves no file behind.

    Args:
        path: the destination; its folder must exist.
        obj: the JSON-able value.
        end: appended after the JSON text (``""`` for none).
        **json_kw: passed to :func:`json.dumps` (``indent``, ``default``, ``allow_nan``, ...).
    """
    return atomic_write_text(path, json.dumps(obj, **json_kw) + end)


def json_safe(obj: Any) -> Any:
    """A strict-JSON copy of ``obj``: arrays to lists, numpy scalars to Python, NaN/inf to None, paths to str."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def read_json(path: str | os.PathLike[str], what: str = "file") -> Any:
    """The parsed JSON of ``path``.

    Raises:
        DataError: the file is missing (``"<path>: <what> not found"``) or not valid JSON (the message
            names the file, line and column).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {what} not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from exc
