"""surgcalib.io: atomic writes replace the destination on success and leave it untouched on failure."""

from __future__ import annotations

import json
import os
import stat

import cv2
import numpy as np
import pytest

from surgcalib.io import atomic_path, atomic_write_bytes, atomic_write_json, atomic_write_text


def _files(folder):
    return sorted(p.name for p in folder.iterdir())


def test_write_text_bytes_json_create_and_overwrite(tmp_path):
    p = tmp_path / "a.txt"
    assert atomic_write_text(p, "first\n") == p
    assert atomic_write_text(str(p), "zweite Zeile é\r\n") == p
    assert p.read_bytes() == "zweite Zeile é\r\n".encode()  # utf-8, no newline translation
    b = tmp_path / "b.bin"
    atomic_write_bytes(b, bytes(range(256)))
    assert b.read_bytes() == bytes(range(256))
    j = tmp_path / "c.json"
    obj = {"x": [1, 2.5, None], "name": "psm1"}
    atomic_write_json(j, obj, indent=2)
    assert j.read_text() == json.dumps(obj, indent=2) + "\n"
    atomic_write_json(j, obj, end="")
    assert j.read_text() == json.dumps(obj)
    assert _files(tmp_path) == ["a.txt", "b.bin", "c.json"]


def test_permissions_follow_the_umask_like_open(tmp_path):
    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a", "x")
        with open(tmp_path / "b", "w") as fh:
            fh.write("x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a").stat().st_mode) == stat.S_IMODE((tmp_path / "b").stat().st_mode) == 0o644


def test_json_error_keeps_old_file_and_leaves_no_temp(tmp_path):
    p = tmp_path / "r.json"
    p.write_text("old")
    with pytest.raises(ValueError):
        atomic_write_json(p, {"v": float("nan")}, allow_nan=False)
    with pytest.raises(TypeError):
        atomic_write_json(p, {"v": object()})
    assert p.read_text() == "old"
    assert _files(tmp_path) == ["r.json"]


def test_atomic_path_error_mid_write_keeps_old_file_and_removes_temp(tmp_path):
    p = tmp_path / "m.pt"
    p.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_path(p) as tmp:
            assert tmp.parent == tmp_path and not tmp.exists()
            tmp.write_bytes(b"half")
            raise RuntimeError("disk full")
    assert p.read_bytes() == b"old"
    assert _files(tmp_path) == ["m.pt"]


def test_atomic_path_error_before_writing_anything(tmp_path):
    p = tmp_path / "x.png"
    with pytest.raises(KeyError):
        with atomic_path(p):
            raise KeyError("nothing written")
    assert _files(tmp_path) == []


def test_atomic_path_success_and_suffix_for_format_picking_writers(tmp_path):
    img = (np.arange(12 * 10) % 4).astype(np.uint8).reshape(12, 10)
    p = tmp_path / "frame3.png"
    with atomic_path(p, keep_suffix=True) as tmp:
        assert tmp.suffix == ".png" and tmp.name.startswith(".frame3.")
        assert cv2.imwrite(str(tmp), img)
    np.testing.assert_array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), img)
    n = tmp_path / "a.npy"
    with atomic_path(n, keep_suffix=True) as tmp:
        np.save(tmp, img)  # would append ".npy" to a name not ending in it
    np.testing.assert_array_equal(np.load(n), img)
    with atomic_path(tmp_path / "c.pt") as tmp:
        assert tmp.name.startswith(".c.pt.") and tmp.name.endswith(".tmp")
        tmp.write_bytes(b"ok")
    assert _files(tmp_path) == ["a.npy", "c.pt", "frame3.png"]


def test_temp_names_are_unique_per_call(tmp_path):
    with atomic_path(tmp_path / "f") as a, atomic_path(tmp_path / "f") as b:
        assert a != b
        a.write_text("a")
        b.write_text("b")
    assert (tmp_path / "f").read_text() == "a"  # the writer that finishes last (the outer one) wins
    assert _files(tmp_path) == ["f"]


def test_missing_parent_is_not_created(tmp_path):
    p = tmp_path / "no" / "such" / "dir" / "a.json"
    with pytest.raises(FileNotFoundError):
        atomic_write_json(p, {})
    with pytest.raises(FileNotFoundError):
        atomic_write_bytes(p, b"")
    assert not (tmp_path / "no").exists()
