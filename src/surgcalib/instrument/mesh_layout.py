"""Where each instrument mesh sits in the part frames: the dVRK URDF layout and user layouts.

A *layout* lists, per part, the mesh files that make it up and the rigid placement
``T_part_mesh`` of each (mesh coordinates -> part frame, docs/conventions.md), or the keyword
``procedural`` for a part that has no mesh and takes the procedural LND shape
(:mod:`surgcalib.instrument.shapes`).

The built-in :data:`DVRK_CAUDIER_LAYOUT` is the dVRK ROS model's (``psm.base.urdf.xacro`` and
``psm.tool.caudier.urdf.xacro``, jhu-dvrk/dvrk-ros). Its URDF link frames coincide with the
modified-DH frames of the PSM (checked numerically in the tests), so:

- ``tool_wrist_shaft_link`` = DH frame 4 = our ``shaft`` frame: the pitch pin
  ``tool_wrist_shaft_link.dae`` (the dVRK meshes folder has no shaft tube, so the tube is procedural);
- ``tool_wrist_caudier_link`` = DH frame 5 = ``wrist``: the clevis ``tool_wrist_caudier_link_1.stl``;
- ``tool_wrist_caudier_link_shaft`` = DH frame 6: the yaw pin ``tool_wrist_caudier_link_1_shaft.stl``,
  a cylinder on the yaw axis; it is attached to the wrist (placed at q6 = 0), which changes nothing
  but its 0.2 mm offset, since turning a cylinder about its own axis leaves it in place;
- the jaw links are DH frame 6 at ``theta = q6 +- jaw/2`` (the right one turned by Rx(pi)); our jaw
  frames are those times the LND tool-tip offset, so ``T_jaw_mesh = tooltip^-1 (Rx(pi)) T_visual``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from surgcalib.errors import ConfigError, DataError
from surgcalib.geometry.se3 import make_T
from surgcalib.kinematics import PARTS

__all__ = ["MeshPlacement", "urdf_origin", "DVRK_CAUDIER_LAYOUT", "TOOLTIP_OFFSET", "load_layout",
           "load_mesh", "MESH_SUFFIXES"]

MESH_SUFFIXES = (".obj", ".stl", ".dae", ".ply", ".off", ".glb", ".gltf")

#: The LND tool-tip offset (rotation only): ``T_dh6_tip``.
TOOLTIP_OFFSET = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def urdf_origin(xyz: Sequence[float], rpy: Sequence[float]) -> np.ndarray:
    """The 4x4 transform of a URDF ``<origin xyz rpy>``: ``Trans(xyz) Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return make_T(Rz @ Ry @ Rx, np.array([float(v) for v in xyz]))


def _dh(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    """Modified-DH link transform ``Rx(alpha) Tx(a) Rz(theta) Tz(d)``."""
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array([[ct, -st, 0, a], [st * ca, ct * ca, -sa, -sa * d], [st * sa, ct * sa, ca, ca * d], [0, 0, 0, 1]])


@dataclass(frozen=True)
class MeshPlacement:
    """One mesh of one part.

    Attributes:
        part: a name from :data:`PARTS`.
        file: mesh file relative to the mesh folder, or ``"procedural"`` for the procedural shape.
        T_part_mesh: mesh coordinates -> part frame (metres after ``scale``).  # [4, 4]
        scale: factor from the file's units to metres (e.g. 0.001 for a mesh in mm).
        note: what the mesh is.
    """

    part: str
    file: str
    T_part_mesh: np.ndarray
    scale: float = 1.0
    note: str = ""


_T_DH5_DH6_Q0 = _dh(-np.pi / 2, 0.0091, -np.pi / 2, 0.0)  # wrist -> DH frame 6 at q6 = 0 (LND joint 6)
_T_JAW_DH6 = np.linalg.inv(TOOLTIP_OFFSET)
_RX_PI = urdf_origin((0, 0, 0), (np.pi, 0, 0))

#: The dVRK ROS model's instrument meshes (``../shared/dvrk/meshes`` in this project's checkout),
#: placed by the URDF visual origins (numbers copied from the xacro files; see the module docstring).
DVRK_CAUDIER_LAYOUT: tuple[MeshPlacement, ...] = (
    MeshPlacement("shaft", "procedural", np.eye(4), note="shaft tube (not in the dVRK meshes folder)"),
    MeshPlacement("shaft", "tool_wrist_shaft_link.dae", urdf_origin((0, 0.00401, 0), (1.5708, 0, 0)),
                  note="pitch pin (tool_wrist_shaft_link visual)"),
    MeshPlacement("wrist", "tool_wrist_caudier_link_1.stl", urdf_origin((-0.0024, 0, 0), (0, -1.5708, 0)),
                  note="wrist clevis (tool_wrist_caudier_link visual)"),
    MeshPlacement("wrist", "tool_wrist_caudier_link_1_shaft.stl",
                  _T_DH5_DH6_Q0 @ urdf_origin((0, -0.0002, 0), (0, 1.5708, 0)),
                  note="yaw pin (tool_wrist_caudier_link_shaft visual, placed at q6 = 0)"),
    MeshPlacement("jaw_left", "tool_wrist_caudier_link_2.stl", _T_JAW_DH6 @ urdf_origin((0, 0, 0.00195), (0, 0, 0)),
                  note="left jaw (tool_wrist_caudier_link_2_left visual)"),
    MeshPlacement("jaw_right", "tool_wrist_caudier_link_2.stl",
                  _T_JAW_DH6 @ _RX_PI @ urdf_origin((0, 0, 0.00195), (0, 0, -3.1415926)),
                  note="right jaw (tool_wrist_caudier_link_2_right visual, joint origin Rx(pi))"),
)


def load_layout(path: str | Path) -> tuple[MeshPlacement, ...]:
    """Read a layout JSON file.

    Format: ``{"meshes": [{"part": "wrist", "file": "wrist.stl", "xyz": [..], "rpy": [..],
    "scale": 0.001}, ...]}``: ``xyz``/``rpy`` as a URDF ``<origin>`` of the mesh in the part frame
    (metres, radians; both default to zero), or ``"T_part_mesh": [[4x4]]`` instead; ``"file":
    "procedural"`` for the procedural shape of the part.

    Raises:
        ConfigError: unreadable JSON, an unknown part, a bad transform.
    """
    path = Path(path)
    try:
        cfg = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: cannot read the mesh layout JSON: {e}") from e
    entries = cfg.get("meshes") if isinstance(cfg, dict) else None
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{path}: expected {{\"meshes\": [...]}} with at least one entry")
    out = []
    for i, e in enumerate(entries):
        where = f"{path}: meshes[{i}]"
        if not isinstance(e, dict) or "part" not in e or "file" not in e:
            raise ConfigError(f"{where}: expected an object with 'part' and 'file'")
        if e["part"] not in PARTS:
            raise ConfigError(f"{where}: unknown part {e['part']!r}, expected one of {PARTS}")
        try:
            if "T_part_mesh" in e:
                T = np.asarray(e["T_part_mesh"], dtype=np.float64)
                if T.shape != (4, 4):
                    raise ConfigError(f"{where}: T_part_mesh must be 4x4, got shape {list(T.shape)}")
            else:
                T = urdf_origin(e.get("xyz", (0, 0, 0)), e.get("rpy", (0, 0, 0)))
            scale = float(e.get("scale", 1.0))
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{where}: bad number in the placement: {err}") from err
        out.append(MeshPlacement(e["part"], str(e["file"]), T, scale, str(e.get("note", ""))))
    return tuple(out)


def load_mesh(path: Path, scale: float = 1.0, T: np.ndarray | None = None) -> trimesh.Trimesh:
    """Load one mesh file (OBJ/STL/DAE/...) as a single triangle mesh, scaled and placed.

    Raises:
        DataError: missing file, unknown format, or no triangles in it.
    """
    if not path.is_file():
        raise DataError(f"{path}: mesh file not found")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise DataError(f"{path}: unsupported mesh format {path.suffix!r}, expected one of {MESH_SUFFIXES}")
    try:
        loaded: Any = trimesh.load(str(path), force="mesh")
    except Exception as e:  # trimesh raises many types for bad files
        raise DataError(f"{path}: cannot read the mesh: {e}") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise DataError(f"{path}: expected a triangle mesh, found no triangles")
    mesh = loaded.copy()
    if scale != 1.0:
        mesh.apply_scale(scale)
    if T is not None:
        mesh.apply_transform(T)
    return mesh
