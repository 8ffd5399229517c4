"""Instrument models on disk: the standard 3D Gaussian Splatting PLY layout plus a part label.

One ``vertex`` element, binary little-endian, one row per Gaussian, float32 properties in the order
3DGS writes them: ``x y z nx ny nz f_dc_0..2 f_rest_0..(3(K-1)-1) opacity scale_0..2 rot_0..3``,
then ``part`` (int32, index into ``PARTS``). As in 3DGS: ``opacity`` is a logit, ``scale_*`` are
natural logs of the standard deviations, ``rot_*`` is the quaternion in **(w, x, y, z)** order
(the model holds (x, y, z, w), docs/conventions.md), ``f_rest`` is channel-major (all of R's
higher-band coefficients, then G's, then B's), and the normals are zero.

Positions and rotations are in each Gaussian's **part frame** (a generic 3DGS viewer shows the parts
at their own origins, overlapping). The header carries ``comment surgcalib_instrument_version 1``,
``comment surgcalib_parts shaft wrist jaw_left jaw_right`` and ``comment surgcalib_meta {json}``.
A float32 model round-trips bit for bit.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement, PlyParseError

from surgcalib.errors import DataError
from surgcalib.instrument.model import InstrumentModel
from surgcalib.instrument.sh import MAX_SH_DEGREE
from surgcalib.io import atomic_path
from surgcalib.kinematics import PARTS

__all__ = ["PLY_VERSION", "load_ply", "save_ply"]

PLY_VERSION = 1
_VERSION_KEY = "surgcalib_instrument_version"
_PARTS_KEY = "surgcalib_parts"
_META_KEY = "surgcalib_meta"
_FLOAT_KINDS = ("f4", "f8")
_INT_KINDS = ("i1", "u1", "i2", "u2", "i4", "u4")


def _float_names(n_rest: int) -> list[str]:
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(n_rest)] + ["opacity", "scale_0", "scale_1", "scale_2"]
            + [f"rot_{i}" for i in range(4)])


def save_ply(model: InstrumentModel, path: str | Path) -> None:
    """Write a model (atomically: a temporary file then a rename).

    Float64 models are rounded to float32, the precision of the format.

    Args:
        model: the model.
        path: destination ``.ply`` file.
    """
    path = Path(path)
    m = model.detach().to(device="cpu")
    n, k = m.n, m.sh.shape[1]
    n_rest = 3 * (k - 1)
    names = _float_names(n_rest)
    dtype = [(name, "<f4") for name in names] + [("part", "<i4")]
    data = np.empty(n, dtype=dtype)

    def f32(x: torch.Tensor) -> np.ndarray:
        return x.to(torch.float32).numpy()

    means, quats = f32(m.means), f32(m.quats)
    for i, c in enumerate("xyz"):
        data[c] = means[:, i]
    for c in ("nx", "ny", "nz"):
        data[c] = 0.0
    sh = f32(m.sh)  # [N, K, 3]
    for c in range(3):
        data[f"f_dc_{c}"] = sh[:, 0, c]
    rest = sh[:, 1:, :].transpose(0, 2, 1).reshape(n, n_rest)  # channel-major, as 3DGS
    for i in range(n_rest):
        data[f"f_rest_{i}"] = rest[:, i]
    data["opacity"] = f32(m.opacity_logits)
    log_scales = f32(m.log_scales)
    for i in range(3):
        data[f"scale_{i}"] = log_scales[:, i]
    for i, j in enumerate((3, 0, 1, 2)):  # (w, x, y, z) on disk
        data[f"rot_{i}"] = quats[:, j]
    data["part"] = m.part_index.numpy().astype(np.int32)
    meta = json.dumps(m.metadata, sort_keys=True, default=str).replace("\n", " ")
    comments = [f"{_VERSION_KEY} {PLY_VERSION}", f"{_PARTS_KEY} {' '.join(PARTS)}", f"{_META_KEY} {meta}"]
    ply = PlyData([PlyElement.describe(data, "vertex")], text=False, byte_order="<", comments=comments)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "xb") as f:
        ply.write(f)


def _header(ply: PlyData, path: Path) -> tuple[int, dict]:
    version, meta, parts = None, {}, None
    for c in ply.comments:
        key, _, value = c.partition(" ")
        if key == _VERSION_KEY:
            try:
                version = int(value)
            except ValueError:
                raise DataError(f"{path}: header: expected '{_VERSION_KEY} <int>', got {c!r}") from None
        elif key == _PARTS_KEY:
            parts = tuple(value.split())
        elif key == _META_KEY:
            try:
                meta = json.loads(value)
            except json.JSONDecodeError:
                meta = {"unparsed_meta": value}
    if version is None:
        raise DataError(f"{path}: not a surgcalib instrument PLY (no '{_VERSION_KEY}' header comment); "
                        "a plain 3DGS file has no part labels")
    if version > PLY_VERSION or version < 1:
        raise DataError(f"{path}: format version {version} is not supported (this surgcalib reads "
                        f"version 1..{PLY_VERSION})")
    if parts is not None and parts != PARTS:
        raise DataError(f"{path}: header lists parts {parts}, expected {PARTS}")
    return version, meta


def _vertex_layout(ply: PlyData, path: Path) -> tuple[PlyElement, int, int, list[str]]:
    """``(vertex element, number of f_rest_*, SH degree, float properties read)`` of a checked layout."""
    if "vertex" not in [el.name for el in ply.elements]:
        raise DataError(f"{path}: expected a 'vertex' element (one row per Gaussian), found "
                        f"{[el.name for el in ply.elements]}")
    el = ply["vertex"]
    kinds = {p.name: np.dtype(p.val_dtype).str[1:] for p in el.properties}
    n_rest = sum(1 for name in kinds if name.startswith("f_rest_"))
    degree = next((d for d in range(MAX_SH_DEGREE + 1) if 3 * ((d + 1) ** 2 - 1) == n_rest), None)
    if degree is None:
        raise DataError(f"{path}: {n_rest} f_rest_* properties match no SH degree (expected 0, 9, 24 or 45)")
    required = [n for n in _float_names(n_rest) if n not in ("nx", "ny", "nz")]
    for name in required + ["part"]:
        if name not in kinds:
            raise DataError(f"{path}: vertex element lacks the property '{name}' (3DGS layout + 'part' expected)")
    for name in required:
        if kinds[name] not in _FLOAT_KINDS:
            raise DataError(f"{path}: property '{name}' must be float or double, got {kinds[name]}")
    if kinds["part"] not in _INT_KINDS:
        raise DataError(f"{path}: property 'part' must be an integer type, got {kinds['part']}")
    return el, n_rest, degree, required


def _part_labels(el: PlyElement, n: int, path: Path) -> np.ndarray:
    """``int64 [n]`` part labels of the vertices, each checked to name one of :data:`PARTS`."""
    part = np.asarray(el["part"]).astype(np.int64)
    if n and (part.min() < 0 or part.max() >= len(PARTS)):
        bad = int(np.flatnonzero((part < 0) | (part >= len(PARTS)))[0])
        raise DataError(f"{path}: vertex {bad} has part {int(part[bad])}, expected 0..{len(PARTS) - 1} {PARTS}")
    return part


def load_ply(path: str | Path) -> InstrumentModel:
    """Read a model written by :func:`save_ply` (float32 tensors on the CPU).

    Raises:
        DataError: the file is missing or not a PLY, is not a surgcalib instrument file, has an
            unsupported version, lacks a property or has one of the wrong type, has a number of
            ``f_rest_*`` that is no SH degree, non-finite values, zero quaternions, or part labels
            out of range. The message names the file and what was expected.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: instrument model file not found")
    try:
        ply = PlyData.read(str(path))
    except (PlyParseError, ValueError, OSError, IndexError, KeyError, EOFError) as e:
        raise DataError(f"{path}: not a readable PLY file: {e}") from e
    _, meta = _header(ply, path)
    el, n_rest, degree, required = _vertex_layout(ply, path)
    col = {name: np.asarray(el[name]) for name in required}
    n = len(el.data)
    floats = np.stack([col[name] for name in required], axis=1) if n else np.zeros((0, len(required)))
    if not np.isfinite(floats).all():
        bad = int(np.flatnonzero(~np.isfinite(floats).all(axis=1))[0])
        raise DataError(f"{path}: vertex {bad} holds NaN or inf")
    part = _part_labels(el, n, path)

    def t(names: list[str]) -> torch.Tensor:
        if not names:
            return torch.zeros(n, 0, dtype=torch.float32)
        return torch.from_numpy(np.stack([col[c] for c in names], axis=1).astype(np.float32))

    quats = t(["rot_1", "rot_2", "rot_3", "rot_0"])  # (w, x, y, z) on disk -> (x, y, z, w)
    if n and bool((torch.linalg.vector_norm(quats, dim=-1) < 1e-12).any()):
        bad = int(torch.nonzero(torch.linalg.vector_norm(quats, dim=-1) < 1e-12)[0, 0])
        raise DataError(f"{path}: vertex {bad} has a zero quaternion (rot_0..3)")
    k = (degree + 1) ** 2
    dc = t(["f_dc_0", "f_dc_1", "f_dc_2"])
    rest = t([f"f_rest_{i}" for i in range(n_rest)]).reshape(n, 3, k - 1).transpose(1, 2)
    sh = torch.cat([dc.unsqueeze(1), rest], dim=1).contiguous()
    return InstrumentModel(
        means=t(["x", "y", "z"]),
        quats=quats,
        log_scales=t(["scale_0", "scale_1", "scale_2"]),
        opacity_logits=torch.from_numpy(col["opacity"].astype(np.float32)),
        sh=sh,
        part_index=torch.from_numpy(part),
        metadata=meta,
    )
