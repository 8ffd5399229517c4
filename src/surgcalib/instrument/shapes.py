"""Procedural surface meshes of the Large Needle Driver's four parts, each in its own part frame.

Dimensions come from the dVRK LND facts (``docs/conventions.md``; 8 mm shaft, 9.1 mm from the
wrist-pitch axis to the jaw-pivot (yaw) axis, 10.2 mm jaws). The shapes are simple convex solids,
good for silhouettes and for seeding an appearance fit, not a CAD model:

- ``shaft`` (DH frame 4, origin on the axis at the wrist-pitch axis, z distal): a closed cylinder of
  radius 4 mm over ``z in [-shaft_length, 0]``.
- ``wrist`` (DH frame 5, x from the pitch axis towards the jaw pivot, z = pitch axis, y = yaw-axis
  direction): the clevis between the two axes, the hull of a hub round the pitch axis, an 8 mm
  round body with flats at ``|y| = wrist_half_width`` (where keypoints 2 and 6 sit), and a hub round
  the yaw axis at ``x = 9.1 mm``.
- ``jaw_left`` / ``jaw_right`` (tip frame turned to the jaw; origin at the jaw pivot, x along the
  pivot axis, z distal along the jaw): half of the closed jaw pair, a tapered wedge from a hub round
  the pivot axis to the tip at ``(0, 0, jaw_length)`` (keypoints 4 / 5), on the ``+y`` side for the
  left jaw and the ``-y`` side for the right one (the side each opens towards).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import trimesh

from surgcalib.kinematics import PARTS

__all__ = ["LNDGeometry", "lnd_part_meshes"]


@dataclass(frozen=True)
class LNDGeometry:
    """Dimensions (metres) of the procedural LND.

    Attributes:
        shaft_radius: shaft radius (8 mm shaft).
        shaft_length: modelled shaft length proximal of the wrist-pitch axis. Longer than what is
            visible is harmless (it leaves the image); shorter leaves observed shaft unexplained.
        pitch_to_yaw: wrist-pitch axis to jaw-pivot (yaw) axis (DH ``A`` of joint 6).
        wrist_radius: radius of the wrist clevis body.
        wrist_half_width: half-thickness of the clevis across its flats (along the yaw axis).
        pitch_hub_radius: radius of the clevis hub round the pitch axis.
        yaw_hub_radius: radius of the clevis hub round the yaw axis.
        jaw_length: jaw pivot to jaw tip (keypoints 4 and 5).
        jaw_hub_radius: radius of a jaw's hub round the pivot axis.
        jaw_half_width: half-width of a jaw along the pivot axis at its hub.
        jaw_tip_half_width: half-width of a jaw along the pivot axis at its tip.
        jaw_tip_height: thickness of one jaw at its tip (away from the closing plane).
        sections: facets round every circle of the meshes.
    """

    shaft_radius: float = 0.004
    shaft_length: float = 0.10
    pitch_to_yaw: float = 0.0091
    wrist_radius: float = 0.004
    wrist_half_width: float = 0.0028
    pitch_hub_radius: float = 0.0028
    yaw_hub_radius: float = 0.0026
    jaw_length: float = 0.0102
    jaw_hub_radius: float = 0.002
    jaw_half_width: float = 0.0022
    jaw_tip_half_width: float = 0.0007
    jaw_tip_height: float = 0.0007
    sections: int = 48

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def _circle(n: int, radius: float, start: float = 0.0, stop: float = 2 * np.pi) -> np.ndarray:
    """Points on an arc, ``[n, 2]``."""
    a = np.linspace(start, stop, n, endpoint=stop - start < 2 * np.pi - 1e-9)
    return radius * np.stack([np.cos(a), np.sin(a)], axis=-1)


def _shaft(g: LNDGeometry) -> trimesh.Trimesh:
    mesh = trimesh.creation.cylinder(radius=g.shaft_radius, height=g.shaft_length, sections=g.sections)
    mesh.apply_translation([0.0, 0.0, -g.shaft_length / 2])
    return mesh


def _wrist(g: LNDGeometry) -> trimesh.Trimesh:
    n = g.sections
    pts = []
    hw = g.wrist_half_width
    # Hub round the pitch axis (z), x <= 0 half, spanning the clevis's round body along z.
    for z in (-g.wrist_radius * 0.85, g.wrist_radius * 0.85):
        arc = _circle(n // 2, g.pitch_hub_radius, np.pi / 2, 3 * np.pi / 2)  # (x, y), x <= 0
        pts.append(np.column_stack([arc[:, 0], np.clip(arc[:, 1], -hw, hw), np.full(len(arc), z)]))
    # Round body (circle of wrist_radius in y-z cut by the flats), from just past the pitch axis to
    # just short of the yaw axis.
    ring = _circle(n, g.wrist_radius)
    ring = ring[np.abs(ring[:, 0]) <= hw]
    ring = np.vstack([ring, [[hw, np.sqrt(g.wrist_radius**2 - hw**2)], [hw, -np.sqrt(g.wrist_radius**2 - hw**2)],
                             [-hw, np.sqrt(g.wrist_radius**2 - hw**2)], [-hw, -np.sqrt(g.wrist_radius**2 - hw**2)]]])
    for x in (0.25 * g.pitch_to_yaw, 0.6 * g.pitch_to_yaw):
        pts.append(np.column_stack([np.full(len(ring), x), ring[:, 0], ring[:, 1]]))
    # Hub round the yaw axis (y at x = pitch_to_yaw), x >= pitch_to_yaw half, across the flats.
    arc = _circle(n // 2, g.yaw_hub_radius, -np.pi / 2, np.pi / 2)  # (x, z) offsets, x >= 0
    for y in (-hw, hw):
        pts.append(np.column_stack([g.pitch_to_yaw + arc[:, 0], np.full(len(arc), y), arc[:, 1]]))
    return trimesh.convex.convex_hull(np.vstack(pts))


def _jaw(g: LNDGeometry, side: float) -> trimesh.Trimesh:
    """One jaw; ``side`` = +1 (left, y >= 0) or -1 (right, y <= 0)."""
    n = g.sections
    pts = []
    # Hub: half-cylinder round the pivot axis (x), the half facing the jaw's own side.
    arc = _circle(n // 2, g.jaw_hub_radius, -np.pi / 2, np.pi / 2)  # (y', z) with y' >= 0
    arc = np.vstack([arc, [[0.0, -g.jaw_hub_radius], [0.0, g.jaw_hub_radius]]])
    for x in (-g.jaw_half_width, g.jaw_half_width):
        pts.append(np.column_stack([np.full(len(arc), x), side * arc[:, 0], arc[:, 1]]))
    # Tip: a half-ellipse across the jaw at z = jaw_length, its flat side on the closing plane y = 0.
    e = _circle(n // 2, 1.0, 0.0, np.pi)
    tip = np.column_stack([g.jaw_tip_half_width * e[:, 0], side * g.jaw_tip_height * e[:, 1],
                           np.full(len(e), g.jaw_length)])
    pts.append(tip)
    pts.append(np.array([[0.0, 0.0, g.jaw_length]]))
    return trimesh.convex.convex_hull(np.vstack(pts))


def lnd_part_meshes(geometry: LNDGeometry | None = None) -> dict[str, trimesh.Trimesh]:
    """Closed surface meshes of the LND's parts, each in its part frame (module docstring).

    Args:
        geometry: dimensions; :class:`LNDGeometry` defaults when None.

    Returns:
        ``{part: mesh}`` for every part in :data:`surgcalib.kinematics.PARTS`.
    """
    g = geometry or LNDGeometry()
    meshes = {"shaft": _shaft(g), "wrist": _wrist(g), "jaw_left": _jaw(g, +1.0), "jaw_right": _jaw(g, -1.0)}
    return {p: meshes[p] for p in PARTS}
