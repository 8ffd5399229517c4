"""Building an instrument model without downloads: from the LND's geometry or from meshes.

- :func:`procedural`: the LND of :mod:`surgcalib.instrument.shapes` (8 mm shaft, wrist clevis, two
  10.2 mm jaws), surface-sampled into flat Gaussians with part labels.
- :func:`from_meshes`: one or more mesh files per part (OBJ/STL/DAE via trimesh; DAE needs pycollada),
  placed by a layout (:mod:`surgcalib.instrument.mesh_layout`; by default the dVRK URDF placement of the
  dVRK ROS meshes), then sampled the same way.

Both return float32 models with SH degree 0 (add bands with ``with_sh_degree`` before fitting).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from surgcalib.errors import DataError
from surgcalib.instrument.mesh_layout import DVRK_CAUDIER_LAYOUT, MeshPlacement, load_layout, load_mesh
from surgcalib.instrument.model import InstrumentModel
from surgcalib.instrument.shapes import LNDGeometry, lnd_part_meshes
from surgcalib.instrument.surface import gaussians_on_meshes
from surgcalib.kinematics import PARTS

__all__ = ["procedural", "from_meshes", "part_meshes_from_layout"]



def procedural(n_gaussians: int = 20000, *, seed: int = 0, geometry: LNDGeometry | None = None,
               colors: Mapping[str, tuple[float, float, float]] | None = None,
               part_weights: Mapping[str, float] | None = None, opacity: float = 0.95,
               size_factor: float = 0.7, inset: float = 0.5, flatness: float = 0.1,
               sh_degree: int = 0) -> InstrumentModel:
    """The procedural Large Needle Driver as Gaussians on its surface.

    Args:
        n_gaussians: total number of Gaussians.
        seed: sampling seed (same seed, same model).
        geometry: dimensions (:class:`~surgcalib.instrument.shapes.LNDGeometry`; e.g. ``shaft_length``).
        colors, part_weights, opacity, size_factor, inset, flatness, sh_degree: see
            :func:`~surgcalib.instrument.surface.gaussians_on_meshes`.

    Returns:
        The model (float32, CPU).

    Example:
        >>> model = procedural(20000, seed=0, geometry=LNDGeometry(shaft_length=0.08))
    """
    g = geometry or LNDGeometry()
    return gaussians_on_meshes(lnd_part_meshes(g), n_gaussians, seed=seed, colors=colors,
                               part_weights=part_weights, opacity=opacity, size_factor=size_factor,
                               inset=inset, flatness=flatness, sh_degree=sh_degree,
                               metadata={"builder": "procedural", "geometry": g.as_dict()})


def part_meshes_from_layout(folder: str | Path, layout: Sequence[MeshPlacement], *,
                            geometry: LNDGeometry | None = None,
                            jaw_length: float | None = 0.0102) -> dict[str, trimesh.Trimesh]:
    """Load and place the meshes of a layout, one merged mesh per part, in the part frames.

    Args:
        folder: the folder the layout's file names are relative to.
        layout: placements (parts without any entry take the procedural shape).
        geometry: dimensions of procedural parts.
        jaw_length: when given, the jaw meshes are stretched along their own z (distal) axis so the
            jaw reaches exactly this far from the pivot (the LND's 10.2 mm, where keypoints 4/5 are);
            the dVRK's Caudier jaws are ~20 mm. None keeps the meshes as they are.

    Returns:
        ``{part: mesh}`` for every part.

    Raises:
        DataError: a missing or unreadable mesh file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: mesh folder not found")
    procedural_meshes = lnd_part_meshes(geometry)
    pieces: dict[str, list[trimesh.Trimesh]] = {p: [] for p in PARTS}
    for entry in layout:
        if entry.file == "procedural":
            pieces[entry.part].append(procedural_meshes[entry.part].copy())
        else:
            pieces[entry.part].append(load_mesh(folder / entry.file, entry.scale, entry.T_part_mesh))
    out = {}
    for part in PARTS:
        mesh = trimesh.util.concatenate(pieces[part]) if pieces[part] else procedural_meshes[part].copy()
        if jaw_length is not None and part.startswith("jaw") and pieces[part]:
            reach = float(mesh.vertices[:, 2].max())
            if reach <= 0:
                raise DataError(f"{folder}: the {part} mesh does not extend along +z (distal) of the pivot; "
                                "check its placement")
            stretch = np.diag([1.0, 1.0, jaw_length / reach, 1.0])
            mesh.apply_transform(stretch)
        out[part] = mesh
    return out


def from_meshes(folder: str | Path, *, layout: Sequence[MeshPlacement] | str | Path | None = None,
                n_gaussians: int = 20000, seed: int = 0, geometry: LNDGeometry | None = None,
                jaw_length: float | None = 0.0102, colors: Mapping[str, tuple[float, float, float]] | None = None,
                part_weights: Mapping[str, float] | None = None, opacity: float = 0.95,
                size_factor: float = 0.7, inset: float = 0.5, flatness: float = 0.1,
               sh_degree: int = 0) -> InstrumentModel:
    """An instrument model sampled on meshes, one or more per part.

    Args:
        folder: folder with the mesh files (e.g. a copy of the dVRK ROS model's ``meshes/psm``).
        layout: placements (:class:`MeshPlacement` list), a layout JSON file
            (:func:`~surgcalib.instrument.mesh_layout.load_layout`), or None for ``layout.json`` in the
            folder if there is one, else the dVRK URDF layout :data:`DVRK_CAUDIER_LAYOUT`.
        n_gaussians, seed, colors, part_weights, opacity, size_factor, inset, flatness, sh_degree: as in
            :func:`procedural`.
        geometry: dimensions of the parts that take the procedural shape (e.g. the dVRK shaft tube).
        jaw_length: see :func:`part_meshes_from_layout`.

    Returns:
        The model (float32, CPU); ``metadata["meshes"]`` lists the files used per part.
    """
    folder = Path(folder)
    if layout is None:
        layout = load_layout(folder / "layout.json") if (folder / "layout.json").is_file() else DVRK_CAUDIER_LAYOUT
    elif isinstance(layout, (str, Path)):
        layout = load_layout(layout)
    meshes = part_meshes_from_layout(folder, layout, geometry=geometry, jaw_length=jaw_length)
    used: dict[str, Any] = {p: [e.file for e in layout if e.part == p] or ["procedural"] for p in PARTS}
    return gaussians_on_meshes(meshes, n_gaussians, seed=seed, colors=colors, part_weights=part_weights,
                               opacity=opacity, size_factor=size_factor, inset=inset, flatness=flatness,
                               sh_degree=sh_degree, metadata={"builder": "meshes", "folder": str(folder), "meshes": used,
                                         "jaw_length": jaw_length})
